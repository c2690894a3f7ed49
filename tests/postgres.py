"""A throwaway PostgreSQL server for tests: ``initdb`` and ``pg_ctl`` in a temp dir, on a
loopback port, as the ``postgres`` user when we are root (both refuse to run as root).

Where the server's binaries are missing the tests that need it skip, saying why — except
where ``VOA_REQUIRE_POSTGRES=1`` (``.ci/run`` sets it, having installed Debian's package):
there they fail, so CI cannot pass by skipping them.
"""

from __future__ import annotations

import glob
import itertools
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from processes import free_port

#: The role the tests connect as (``initdb -U``; trust authentication, loopback only).
USER = "voa"


def server_binaries() -> Path | None:
    """The directory with ``initdb``, ``pg_ctl`` and ``postgres``, or None."""
    found = shutil.which("pg_ctl")
    candidates = [Path(found).resolve().parent] if found else []
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for d in candidates:
        if all((d / b).exists() for b in ("initdb", "pg_ctl", "postgres")):
            return d
    return None


@dataclass
class PgServer:
    bindir: Path
    datadir: Path
    port: int
    _names = itertools.count(1)

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://{USER}@127.0.0.1:{self.port}/{database}"

    def new_database(self) -> str:
        """A fresh, empty database's URL."""
        import psycopg

        name = f"t{os.getpid()}_{next(self._names)}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return self.url(name)


def _as_postgres(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


def start_server() -> PgServer:
    bindir = server_binaries()
    if bindir is None:
        reason = "PostgreSQL's server binaries (initdb, pg_ctl, postgres) are not installed"
        if os.environ.get("VOA_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"{reason}, and VOA_REQUIRE_POSTGRES=1")
        print(f"\nskipping PostgreSQL tests: {reason} (apt-get install postgresql)")
        pytest.skip(reason)
    datadir = Path(tempfile.mkdtemp(prefix="voa-pg-"))
    if os.geteuid() == 0:
        shutil.chown(datadir, "postgres", "postgres")
    os.chmod(datadir, 0o700)
    port = free_port()
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "timeout": 60, "check": True}
    subprocess.run(
        _as_postgres(
            [
                str(bindir / "initdb"),
                "-D",
                str(datadir),
                "-U",
                USER,
                "-A",
                "trust",
                "-E",
                "UTF8",
                "--no-sync",
            ]
        ),
        **quiet,  # type: ignore[call-overload]
    )
    options = (
        f"-p {port} -k {datadir} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=100"
    )
    subprocess.run(
        _as_postgres(
            [
                str(bindir / "pg_ctl"),
                "-D",
                str(datadir),
                "-o",
                options,
                "-l",
                str(datadir / "server.log"),
                "-w",
                "-t",
                "30",
                "start",
            ]
        ),
        **quiet,  # type: ignore[call-overload]
    )
    return PgServer(bindir, datadir, port)


def stop_server(server: PgServer) -> None:
    subprocess.run(
        _as_postgres(
            [
                str(server.bindir / "pg_ctl"),
                "-D",
                str(server.datadir),
                "-m",
                "immediate",
                "-w",
                "stop",
            ]
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=30,
        check=False,
    )
    shutil.rmtree(server.datadir, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PgServer]:
    server = start_server()
    try:
        yield server
    finally:
        stop_server(server)


@pytest.fixture
def postgres_url(postgres_server: PgServer) -> str:
    """An empty database on the session's server."""
    return postgres_server.new_database()
