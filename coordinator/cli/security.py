"""``voa security init``: a security directory for the fleet's bus (and its drone link).

``voa security init DIR --robot-process NAME=r1,r2 [--robot-process ...] [--router-host HOST ...]
[--fleet PREFIX] [--days N] [--router-dir PATH] [--force]`` writes into ``DIR``:

- ``ca.crt`` and ``ca.key``: a new private CA (keep ``ca.key`` to issue more; no process needs it);
- ``router.crt``/``.key``: the router's certificate, its subject alternative names every
  ``--router-host`` (default ``localhost`` and ``127.0.0.1``): the names clients dial;
- ``coordinator.crt``/``.key``, ``observer.crt``/``.key`` and ``robots-NAME.crt``/``.key`` per
  robot process: the identities of ``robots/wire/security.py``;
- ``mavlink-signing.key``: a random passphrase on one line (the drone link's key is its SHA-256);
- ``router.json5``: the router's Zenoh configuration — a TLS listener that requires client
  certificates, and the access control of ``docs/security.md`` for these robot processes.

Private keys and the passphrase are written 0600.  A directory that already holds any of these
files is refused (exit 2) unless ``--force`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
from pathlib import Path

from robots.wire import security as sec
from robots.wire.certs import DEFAULT_DAYS, issue, new_authority
from robots.wire.protocol import DEFAULT_FLEET, Keys
from robots.wire.security import RobotProcess, SecurityError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, parser_class=type(p))
    init = sub.add_parser("init", help="a CA, every identity's certificate, router.json5")
    init.add_argument("dir", metavar="DIR", help="the security directory to write")
    init.add_argument(
        "--robot-process",
        action="append",
        default=[],
        metavar="NAME=ROBOT[,ROBOT...]",
        help="a robot process (certificate robots-NAME) and the robots it may speak for; "
        "repeat for each process",
    )
    init.add_argument(
        "--router-host",
        action="append",
        default=[],
        metavar="HOST",
        help="a DNS name or IP address clients reach the router by (repeatable; "
        "default localhost and 127.0.0.1)",
    )
    init.add_argument(
        "--fleet",
        default=os.environ.get("VOA_FLEET") or DEFAULT_FLEET,
        metavar="PREFIX",
        help=f"key prefix of the fleet (env VOA_FLEET; default {DEFAULT_FLEET})",
    )
    init.add_argument(
        "--days", type=int, default=None, metavar="N", help="certificates' validity (825 days)"
    )
    init.add_argument(
        "--router-dir",
        metavar="PATH",
        help="where the router will find these files, written into router.json5 "
        "(default DIR itself; e.g. /run/secrets in a container)",
    )
    init.add_argument(
        "--force", action="store_true", help="overwrite the files of an existing directory"
    )


def run(args: argparse.Namespace) -> int:
    days = DEFAULT_DAYS if args.days is None else args.days
    try:
        if days < 1:
            raise SecurityError(f"--days {days}: must be at least 1")
        processes = [RobotProcess.parse(text) for text in args.robot_process]
        sec.check_processes(processes)
        keys = _keys(args.fleet)
        written = init_directory(
            Path(args.dir),
            processes,
            hosts=args.router_host or ["localhost", "127.0.0.1"],
            keys=keys,
            days=days,
            router_dir=args.router_dir,
            force=args.force,
        )
    except (SecurityError, OSError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    print(
        f"security directory {args.dir}: {len(written)} files; router: voa router --security "
        f"{args.dir} --listen tls/HOST:PORT (or zenohd -c router.json5)"
    )
    return 0


def _keys(fleet: str) -> Keys:
    try:
        return Keys(fleet)
    except ValueError as exc:
        raise SecurityError(f"--fleet: {exc}") from None


def init_directory(
    folder: Path,
    processes: list[RobotProcess],
    *,
    hosts: list[str],
    keys: Keys,
    days: int,
    router_dir: str | None,
    force: bool,
) -> list[Path]:
    """Write every file into ``folder`` (made if missing); the paths written, in order.
    Refuses (:class:`SecurityError`) to replace existing files unless ``force``."""
    identities = [sec.ROUTER, sec.COORDINATOR, sec.OBSERVER, *(p.identity for p in processes)]
    names = [sec.CA_CERT, sec.CA_KEY, sec.MAVLINK_KEY, sec.ROUTER_CONFIG]
    for identity in identities:
        names += [sec.cert_file("", identity).name, sec.key_file("", identity).name]
    existing = [n for n in names if (folder / n).exists()]
    if existing and not force:
        raise SecurityError(
            f"{folder} already holds {_some(existing)}: give --force to replace them "
            "(every certificate is then issued anew, by a new CA)"
        )
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca = new_authority(f"voa fleet CA ({keys.fleet})", days=days)
    files: list[tuple[str, bytes, int]] = [
        (sec.CA_CERT, ca.issued.cert_pem, 0o644),
        (sec.CA_KEY, ca.issued.key_pem, 0o600),
    ]
    for identity in identities:
        router = identity == sec.ROUTER
        leaf = issue(ca, identity, hosts=hosts if router else (), server=router, days=days)
        files.append((sec.cert_file("", identity).name, leaf.cert_pem, 0o644))
        files.append((sec.key_file("", identity).name, leaf.key_pem, 0o600))
    files.append((sec.MAVLINK_KEY, (secrets.token_urlsafe(32) + "\n").encode(), 0o600))
    document = sec.router_document(router_dir or folder.resolve(), keys, processes)
    header = (
        "// The fleet's Zenoh router (voa security init): a TLS listener requiring client\n"
        "// certificates of this directory's CA, and access control by certificate name\n"
        "// (docs/security.md). zenohd -c router.json5 runs it as it is; voa router --security\n"
        "// DIR takes its access_control and finds its certificates in DIR.\n"
    )
    text = header + json.dumps(document, indent=2) + "\n"
    files.append((sec.ROUTER_CONFIG, text.encode(), 0o644))
    written = []
    for name, data, mode in files:
        _write(folder / name, data, mode)
        written.append(folder / name)
    return written


def _some(names: list[str]) -> str:
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def _write(path: Path, data: bytes, mode: int) -> None:
    """``data`` into ``path`` with ``mode``, whole or not at all (a temporary file renamed):
    a key is never readable by others, not even while it is being written."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, data)
        os.fchmod(fd, mode)
    finally:
        os.close(fd)
    os.replace(tmp, path)
