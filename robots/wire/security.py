"""The secured bus: which certificate each process presents and what Zenoh's router lets each
of them do (``docs/security.md`` has the whole table and the reasons).

A security directory, written by ``voa security init`` (``coordinator/cli/security.py``),
holds one private CA and a certificate per identity; the certificate's common name *is* the
identity, and the router's access control (Zenoh's own ``access_control``, subjects bound by
``cert_common_names``, default deny) grants each identity only its part of the fleet's keys
(:class:`~robots.wire.protocol.Keys`):

- ``robots-NAME``: one robot process and its robots (``--robot-process NAME=r1,r2``): puts its
  robots' ``plan``, ``belief`` and ``truth``, answers plan queries on their ``plan`` keys,
  holds their liveliness tokens and takes their ``assist``;
- ``coordinator``: puts ``assist``, ``decisions`` and its drones' ``drones/<id>``; subscribes
  to and queries the robots;
- ``observer``: subscribes and queries anything of the fleet, puts nothing (health probes,
  recorders, benchmarks);
- ``router``: the router's own (server) certificate.

Everything here is pure: file names, the Zenoh configuration sections as dicts.  Reading the
router's access control back from ``router.json5`` is the one I/O (:func:`read_access_control`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robots.wire.protocol import Keys

CA_CERT = "ca.crt"
CA_KEY = "ca.key"
ROUTER_CONFIG = "router.json5"
#: The MAVLink signing passphrase (drone/signing.py reads it; SHA-256 of it is the key).
MAVLINK_KEY = "mavlink-signing.key"

ROUTER = "router"
COORDINATOR = "coordinator"
OBSERVER = "observer"
#: A robot process's identity is this prefix and its name.
ROBOTS_PREFIX = "robots-"
#: The one link protocol a secured process opens (plain tcp would bypass the certificates).
PROTOCOL = "tls"
#: Names of robot processes: they become common names and file names.
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,57}$")
_ROBOT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class SecurityError(ValueError):
    """A security directory or identity that cannot be used; the message says what to do."""


@dataclass(frozen=True)
class RobotProcess:
    """One robot process of the fleet and the robots it may speak for."""

    name: str
    robots: tuple[str, ...]

    @property
    def identity(self) -> str:
        return robots_identity(self.name)

    @classmethod
    def parse(cls, text: str) -> RobotProcess:
        """``NAME=r1,r2,...`` (the ``--robot-process`` option)."""
        name, sep, ids = text.partition("=")
        name = name.strip()
        robots = tuple(dict.fromkeys(r.strip() for r in ids.split(",") if r.strip()))
        if not sep or not robots:
            raise SecurityError(f"robot process {text!r}: write NAME=ROBOT[,ROBOT...]")
        if not _NAME.match(name):
            raise SecurityError(
                f"robot process name {name!r}: 1-57 letters, digits, '-' or '_' "
                "(it becomes a certificate name and a file name)"
            )
        for rid in robots:
            if not _ROBOT_ID.match(rid):
                raise SecurityError(f"robot id {rid!r} of {name}: 1-64 letters, digits, - or _")
        return cls(name, robots)


def robots_identity(name: str) -> str:
    """The identity (certificate common name) of robot process ``name``."""
    return f"{ROBOTS_PREFIX}{name}"


def check_processes(processes: Sequence[RobotProcess]) -> None:
    """Each process named once, each robot in one process only (two processes that may both
    speak for a robot would make its beliefs anyone's of the two)."""
    seen: dict[str, str] = {}
    names: set[str] = set()
    if not processes:
        raise SecurityError("give at least one --robot-process NAME=ROBOT[,ROBOT...]")
    for p in processes:
        if p.name in names:
            raise SecurityError(f"robot process {p.name} is given twice")
        names.add(p.name)
        for rid in p.robots:
            if rid in seen:
                raise SecurityError(f"robot {rid} is in both {seen[rid]} and {p.name}")
            seen[rid] = p.name


def cert_file(directory: str | Path, identity: str) -> Path:
    return Path(directory) / f"{identity}.crt"


def key_file(directory: str | Path, identity: str) -> Path:
    return Path(directory) / f"{identity}.key"


def client_tls(directory: str | Path, identity: str) -> dict[str, Any]:
    """``transport/link/tls`` of a client presenting ``identity``'s certificate."""
    return {
        "root_ca_certificate": str(Path(directory) / CA_CERT),
        "enable_mtls": True,
        "connect_certificate": str(cert_file(directory, identity)),
        "connect_private_key": str(key_file(directory, identity)),
        # The router's name or address must be in its certificate (rustls checks it).
        "verify_name_on_connect": True,
    }


def router_tls(directory: str | Path) -> dict[str, Any]:
    """``transport/link/tls`` of the router: its certificate, and client certificates
    required and checked against the fleet's CA."""
    return {
        "root_ca_certificate": str(Path(directory) / CA_CERT),
        "enable_mtls": True,
        "listen_certificate": str(cert_file(directory, ROUTER)),
        "listen_private_key": str(key_file(directory, ROUTER)),
        # Also the certificate it shows when it dials another router.
        "connect_certificate": str(cert_file(directory, ROUTER)),
        "connect_private_key": str(key_file(directory, ROUTER)),
    }


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def access_control(keys: Keys, processes: Sequence[RobotProcess]) -> dict[str, Any]:
    """The router's ``access_control``: default deny, and per identity the rules of
    ``docs/security.md``.

    ``ingress`` rules say what an identity may send the router, ``egress`` rules what the
    router may hand it; both are needed for a message to pass.  Zenoh matches a message's key
    expression by *inclusion* in a rule's: a wildcard query (``robots/*/plan``) is not let
    through by a rule naming ``robots/r1/plan``, so a robot process's queryables are open to
    the fleet's plan queries as a whole (a query carries no data); what each may *reply* is
    its own robots' keys."""
    check_processes(processes)
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []

    def identity(name: str, own: list[dict[str, Any]], shared: Sequence[str] = ()) -> None:
        rules.extend(own)
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append(
            {"id": name, "subjects": [name], "rules": [r["id"] for r in own] + list(shared)}
        )

    plan_queries = "robots-take-plan-queries"
    rules.append(_rule(plan_queries, ["query"], "egress", [keys.all_plans()]))
    # A declared publisher sends only while it knows of a matching subscriber, and it learns
    # of them from the subscribers' declarations the router hands it: without these, every
    # publisher of the fleet stays silent.  A declaration names a key expression, no data.
    declarations = "learn-the-fleet-s-subscribers"
    rules.append(_rule(declarations, ["declare_subscriber"], "egress", [f"{keys.fleet}/**"]))
    for p in processes:
        ids, me = p.robots, p.identity
        own = (
            [keys.plan(r) for r in ids]
            + [keys.belief(r) for r in ids]
            + [keys.truth(r) for r in ids]
        )
        identity(
            me,
            [
                _rule(f"{me}-publish", ["put"], "ingress", own),
                _rule(
                    f"{me}-answer-plans",
                    ["declare_queryable", "reply"],
                    "ingress",
                    [keys.plan(r) for r in ids],
                ),
                _rule(
                    f"{me}-presence",
                    ["liveliness_token"],
                    "ingress",
                    [keys.alive_robot(r) for r in ids],
                ),
                _rule(
                    f"{me}-take-assist",
                    ["declare_subscriber"],
                    "ingress",
                    [keys.assist(r) for r in ids],
                ),
                _rule(f"{me}-receive-assist", ["put"], "egress", [keys.assist(r) for r in ids]),
            ],
            [plan_queries, declarations],
        )
    robot_data = [keys.all_plans(), keys.all_beliefs(), keys.all_truths()]
    identity(
        COORDINATOR,
        [
            _rule(
                "coordinator-publish",
                ["put"],
                "ingress",
                [f"{keys.fleet}/robots/*/assist", keys.decisions, keys.all_drones()],
            ),
            _rule("coordinator-subscribe", ["declare_subscriber"], "ingress", robot_data),
            _rule("coordinator-query", ["query"], "ingress", [keys.all_plans()]),
            _rule(
                "coordinator-presence", ["liveliness_token"], "ingress", [keys.alive_coordinator]
            ),
            _rule(
                "coordinator-watch",
                ["declare_liveliness_subscriber", "liveliness_query"],
                "ingress",
                [keys.all_alive_robots()],
            ),
            _rule("coordinator-receive", ["put", "reply"], "egress", robot_data),
            _rule(
                "coordinator-receive-presence",
                ["liveliness_token"],
                "egress",
                [keys.all_alive_robots()],
            ),
        ],
        [declarations],
    )
    everything = [f"{keys.fleet}/**"]
    identity(
        OBSERVER,
        [
            _rule(
                "observer-watch",
                [
                    "declare_subscriber",
                    "query",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                ],
                "ingress",
                everything,
            ),
            _rule("observer-receive", ["put", "reply", "liveliness_token"], "egress", everything),
        ],
    )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_document(
    files_at: str | Path,
    keys: Keys,
    processes: Sequence[RobotProcess],
    listen: Sequence[str] = ("tls/0.0.0.0:7447",),
) -> dict[str, Any]:
    """``router.json5``: a whole router configuration (``zenohd -c router.json5`` takes it as
    it is; ``voa router --security DIR`` takes its ``access_control`` and finds its own
    files in DIR).  ``files_at``: where that router finds this directory's files."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": [PROTOCOL], "tls": router_tls(files_at)}},
        "access_control": access_control(keys, processes),
    }


def read_access_control(directory: str | Path) -> dict[str, Any]:
    """The ``access_control`` of ``directory``'s ``router.json5``."""
    import json5

    path = Path(directory) / ROUTER_CONFIG
    try:
        doc = json5.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SecurityError(f"cannot read {path}: {exc}") from None
    acl = doc.get("access_control") if isinstance(doc, dict) else None
    if not isinstance(acl, dict) or not acl.get("enabled"):
        raise SecurityError(f"{path} has no enabled access_control (voa security init writes it)")
    return acl


def required_files(directory: str | Path, identity: str) -> list[Path]:
    """What ``identity`` needs from ``directory`` to join the secured bus."""
    files = [
        Path(directory) / CA_CERT,
        cert_file(directory, identity),
        key_file(directory, identity),
    ]
    if identity == ROUTER:
        files.append(Path(directory) / ROUTER_CONFIG)
    return files


def check_directory(directory: str | Path, identity: str) -> None:
    """Refuse, naming what is missing, a directory that lacks ``identity``'s files."""
    missing = [p.name for p in required_files(directory, identity) if not p.is_file()]
    if missing:
        hint = ""
        if identity.startswith(ROBOTS_PREFIX):
            hint = (
                f" (voa security init ... --robot-process {identity[len(ROBOTS_PREFIX) :]}=ROBOTS)"
            )
        raise SecurityError(
            f"security directory {directory} lacks {', '.join(missing)} for {identity}{hint}"
        )


def check_endpoints(endpoints: Iterable[str], option: str) -> None:
    """A secured process speaks TLS only: a plain ``tcp/`` endpoint would carry no certificate."""
    for endpoint in endpoints:
        if not endpoint.startswith(f"{PROTOCOL}/"):
            raise SecurityError(
                f"{option} {endpoint!r}: with --security every endpoint is tls/HOST:PORT"
            )
