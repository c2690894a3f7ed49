"""``voa token``: create, list and revoke the coordinator's API tokens in its database.

- ``voa token create --role operator|viewer --db FILE [--label TEXT]`` prints the token's id,
  then the token itself alone on the last line: the only time it is shown (the store keeps its
  SHA-256);
- ``voa token list --db FILE [--json]``: every token with its role, label, when it was created
  and last used, and whether it is revoked;
- ``voa token revoke ID --db FILE``: refused from the next request on, also by a coordinator
  running on the same database.

An unknown id or a bad argument exits 2 with ``voa: error: ...``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict

from coordinator.service.tokens import ROLES, TokenError, TokenRecord


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, parser_class=type(p))
    create = sub.add_parser("create", help="a new token, printed once")
    create.add_argument("--role", required=True, choices=ROLES, help="viewer: reads; operator: all")
    create.add_argument("--label", default="", help="what the token is for (shown by list)")
    listing = sub.add_parser("list", help="every token (never their secrets)")
    listing.add_argument("--json", action="store_true", help="one JSON array")
    revoke = sub.add_parser("revoke", help="refuse a token from now on")
    revoke.add_argument("id", help="the token's id (voa token list)")
    for q in (create, listing, revoke):
        q.add_argument("--db", required=True, metavar="FILE", help="the coordinator's SQLite file")


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from coordinator.service.audit import AuditLog
    from coordinator.service.databases import is_postgres, redact
    from coordinator.service.store import Store
    from coordinator.service.tokens import TokenRepository

    # create makes the database (a token may be made before the coordinator first runs); the
    # others only read or change one that exists.
    if args.action != "create" and not is_postgres(args.db) and not Path(args.db).is_file():
        print(f"voa: error: {args.db}: no such database", file=sys.stderr)
        return 2
    store = Store(args.db)
    try:
        with store:
            tokens = TokenRepository(store)
            # Token changes are in the audit trail beside the API's own (actor: this command).
            audit = AuditLog(store, time.time)
            if args.action == "create":
                record, secret = tokens.create(args.role, args.label)
                audit.record("cli", "token.create", record.id, role=record.role, label=args.label)
                print(f"created {record.role} token {record.id}; it is shown once:")
                print(secret)
            elif args.action == "list":
                _print_list(tokens.list(), args.json)
            else:
                record = tokens.revoke(args.id)
                audit.record("cli", "token.revoke", record.id, role=record.role)
                print(f"revoked token {record.id} ({record.role})")
    except (TokenError, OSError) as exc:
        print(f"voa: error: {exc}", file=sys.stderr)
        return 2
    except store.errors as exc:  # not a database, locked past the busy timeout, no server
        print(f"voa: error: {redact(args.db)}: {exc}", file=sys.stderr)
        return 2
    return 0


def _print_list(records: list[TokenRecord], as_json: bool) -> None:
    if as_json:
        print(json.dumps([asdict(r) for r in records], indent=2))
        return
    rows = [("ID", "ROLE", "CREATED", "LAST USED", "REVOKED", "LABEL")]
    rows += [
        (
            r.id,
            r.role,
            _when(r.created_at),
            _when(r.last_used),
            _when(r.revoked_at) if r.revoked_at else "no",
            r.label,
        )
        for r in records
    ]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip())


def _when(at: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(at)) if at else "never"
