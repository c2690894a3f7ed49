"""API authentication: tokens (``coordinator/service/tokens.py``), the role checks of
``coordinator/api/auth.py`` on the real app, the OpenAPI document, ``voa token``, tokens files.

In-process tests build the coordinator's own app (``create_app``) over a real store and an
unstarted service, as ``test_metrics`` does, and call it with Starlette's test client; the
process tests run ``voa coordinator`` and ``voa token`` as an operator would, on one database.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pytest
from fastapi import Depends, FastAPI
from fastapi.testclient import TestClient
from processes import ROOT, Fleet, clean_env, wait_for

from coordinator.api.app import create_app
from coordinator.api.auth import (
    Authenticator,
    AuthError,
    Principal,
    require_operator,
    require_viewer,
)
from coordinator.api.metrics import metrics_registry
from coordinator.service.audit import AuditLog, AuditQuery
from coordinator.service.core import Service
from coordinator.service.store import Store
from coordinator.service.tokens import (
    TokenError,
    TokenRepository,
    TokenUsage,
    file_token_id,
    new_token,
    parse_tokens_file,
    read_tokens_file,
    token_hash,
    touch_due,
)
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap
from robots.wire.config import add_options, load

#: Routes anyone may call: the probes, the documentation, the console.
OPEN = {"/", "/health", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"}


# --- a minimal JSON Schema check (the subset FastAPI's OpenAPI document uses) ------------------


def conforms(value: Any, schema: dict[str, Any], spec: dict[str, Any]) -> list[str]:
    """Where ``value`` breaks ``schema`` (``$ref`` resolved in ``spec``); [] when it conforms."""
    if "$ref" in schema:
        name = schema["$ref"].removeprefix("#/components/schemas/")
        return conforms(value, spec["components"]["schemas"][name], spec)
    if "anyOf" in schema:
        fits = [conforms(value, s, spec) for s in schema["anyOf"]]
        return [] if any(not f for f in fits) else [f"{value!r} fits no anyOf branch"]
    kind = schema.get("type")
    types = {
        "object": dict,
        "array": list,
        "string": str,
        "integer": int,
        "number": (int, float),
        "boolean": bool,
        "null": type(None),
    }
    if kind is not None and not isinstance(value, types[kind]):
        return [f"{value!r} is not {kind}"]
    if kind in ("integer", "number") and isinstance(value, bool):
        return [f"{value!r} is not {kind}"]
    if "enum" in schema and value not in schema["enum"]:
        return [f"{value!r} not in {schema['enum']}"]
    problems: list[str] = []
    if isinstance(value, dict):
        problems += [f"missing {k!r}" for k in schema.get("required", []) if k not in value]
        for k, v in value.items():
            if k in schema.get("properties", {}):
                problems += conforms(v, schema["properties"][k], spec)
            elif schema.get("additionalProperties") is False:
                problems.append(f"unexpected {k!r}")
    if isinstance(value, list) and "items" in schema:
        for item in value:
            problems += conforms(item, schema["items"], spec)
    return problems


def test_the_schema_check_can_fail() -> None:
    spec = {"components": {"schemas": {"E": {"type": "object", "required": ["detail"]}}}}
    ref = {"$ref": "#/components/schemas/E"}
    assert conforms({"detail": 1}, ref, spec) == []
    assert conforms({}, ref, spec) == ["missing 'detail'"]
    assert conforms([1], {"type": "array", "items": {"type": "string"}}, spec)
    assert conforms(True, {"type": "integer"}, spec)


# --- pure helpers -------------------------------------------------------------------------------


def test_tokens_are_256_random_bits_stored_as_their_sha256() -> None:
    tokens = {new_token() for _ in range(100)}
    assert len(tokens) == 100 and all(len(t) == 43 for t in tokens)  # 32 bytes in base64url
    t = next(iter(tokens))
    assert token_hash(t) == __import__("hashlib").sha256(t.encode()).hexdigest()
    assert len(token_hash(t)) == 64 and token_hash(t) != token_hash(t + "x")


def test_a_use_is_written_at_most_once_per_interval() -> None:
    assert touch_due(None, None, 100.0, 10.0)
    assert not touch_due(95.0, None, 100.0, 10.0)  # stored recently (by any process)
    assert not touch_due(None, 91.0, 100.0, 10.0)  # written recently by this one
    assert touch_due(80.0, 90.0, 100.0, 10.0)


GOOD_A = "a" * 32
GOOD_B = "B-_b" * 11


def test_tokens_file_lines_comments_and_blanks() -> None:
    text = f"# the fleet's tokens\n\noperator:{GOOD_A}\n  viewer : {GOOD_B}  # wall\n"
    with pytest.raises(TokenError, match="line 4"):  # a comment after a token is not allowed
        parse_tokens_file(text)
    tokens = parse_tokens_file(f"# the fleet's tokens\n\noperator:{GOOD_A}\n  viewer : {GOOD_B}\n")
    assert [(t.line, t.role, t.secret) for t in tokens] == [
        (3, "operator", GOOD_A),
        (4, "viewer", GOOD_B),
    ]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (f"{GOOD_A}\n", "line 1: expected 'role:token'"),
        (f"# x\nadmin:{GOOD_A}\n", "line 2: unknown role 'admin'"),
        ("viewer:short\n", "line 1: the token must be at least 32"),
        (f"viewer:{GOOD_A} {GOOD_A}\n", "line 1: the token must be"),
        (f"viewer:{GOOD_A}\n\noperator:{GOOD_A}\n", "line 3: the same token as line 1"),
    ],
)
def test_a_malformed_tokens_file_names_its_line(text: str, message: str) -> None:
    with pytest.raises(TokenError, match=message):
        parse_tokens_file(text, "tokens file x")


def test_an_unreadable_tokens_file_is_a_token_error(tmp_path: Path) -> None:
    with pytest.raises(TokenError, match=r"tokens file .*missing"):
        read_tokens_file(str(tmp_path / "missing"))


# --- the repository -----------------------------------------------------------------------------


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store(tmp_path / "voa.db") as s:
        yield s


def test_create_lookup_list_revoke(store: Store, tmp_path: Path) -> None:
    tokens = TokenRepository(store)
    viewer, secret = tokens.create("viewer", "wall display")
    operator, _ = tokens.create("operator")
    found = tokens.lookup(secret)
    assert found is not None and (found.id, found.role, found.label) == (
        viewer.id,
        "viewer",
        "wall display",
    )
    assert tokens.lookup(new_token()) is None
    assert [t.id for t in tokens.list()] == [viewer.id, operator.id]
    revoked = tokens.revoke(viewer.id, at=123.0)
    assert revoked.revoked_at == 123.0 and not revoked.active
    assert tokens.revoke(viewer.id, at=456.0).revoked_at == 123.0  # the first revocation
    assert tokens.lookup(secret) is None
    with pytest.raises(TokenError, match="unknown token id 'nope'"):
        tokens.revoke("nope")
    # Only the hash is stored: the secret appears nowhere in the database file.
    with sqlite3.connect(tmp_path / "voa.db") as db:
        dump = "\n".join(db.iterdump())
    assert secret not in dump and token_hash(secret) in dump


def test_loading_a_tokens_file_is_idempotent_and_keeps_revocations(store: Store) -> None:
    tokens = TokenRepository(store)
    entries = parse_tokens_file(f"operator:{GOOD_A}\nviewer:{GOOD_B}\n")
    assert tokens.load_file(entries) == 2
    assert tokens.load_file(entries) == 0
    listed = tokens.list()
    assert sorted(t.id for t in listed) == sorted([file_token_id(GOOD_A), file_token_id(GOOD_B)])
    tokens.revoke(file_token_id(GOOD_B))
    tokens.load_file(parse_tokens_file(f"viewer:{GOOD_A}\nviewer:{GOOD_B}\n"))
    a, b = tokens.lookup(GOOD_A), tokens.get(file_token_id(GOOD_B))
    assert a is not None and a.role == "viewer"  # the file says its role
    assert b is not None and b.revoked_at is not None  # a revocation outlives the file
    assert tokens.lookup(GOOD_B) is None


def test_usage_is_written_once_per_interval_off_the_caller(store: Store) -> None:
    tokens = TokenRepository(store)
    record, secret = tokens.create("viewer")
    usage = TokenUsage(tokens, interval=0.5)
    try:
        for _ in range(50):
            found = tokens.lookup(secret)
            assert found is not None
            usage.seen(found)
        wait_for(lambda: (r := tokens.get(record.id)) and r.last_used, 5, "last_used")
        assert usage.writes == 1
        time.sleep(0.6)
        found = tokens.lookup(secret)
        assert found is not None
        usage.seen(found)
        wait_for(lambda: usage.writes == 2, 5, "a second write after the interval")
    finally:
        usage.close()
    final = tokens.get(record.id)
    assert final is not None and final.last_used is not None
    assert final.last_used >= record.created_at


# --- the real app, in-process -------------------------------------------------------------------


class Coordinator:
    """The coordinator's app on a real store, its service built but not started (no bus),
    with tokens of each role."""

    def __init__(self, tmp: Path, public_read: bool = False) -> None:
        self.settings = CoordinatorSettings(db=str(tmp / "voa.db"), public_read=public_read)
        self.app = create_app(self.settings, CostMap(np.zeros((4, 4))))
        self.store = Store(self.settings.db).open()
        self.tokens = TokenRepository(self.store)
        self.usage = TokenUsage(self.tokens)
        service = Service(self.settings, self.store, CostMap(np.zeros((4, 4))))
        state = self.app.state
        state.store, state.service = self.store, service
        state.metrics = metrics_registry(service, self.store)
        state.auth = Authenticator(self.tokens, self.usage, public_read=public_read)
        self.viewer_record, self.viewer = self.tokens.create("viewer")
        self.operator_record, self.operator = self.tokens.create("operator")
        self.client = TestClient(self.app)
        self.spec: dict[str, Any] = self.client.get("/openapi.json").json()

    def close(self) -> None:
        self.usage.close()
        self.store.close()

    def get(self, path: str, token: str | None = None, **params: Any) -> Any:
        return self.client.get(path, params=params, headers=bearer(token))

    def routes(self, *methods: str) -> list[tuple[str, str]]:
        """(method, path) of every route in the OpenAPI document, path parameters filled."""
        out = []
        for path, item in self.spec["paths"].items():
            for method in item:
                if method.upper() in methods:
                    out.append((method.upper(), path.replace("{", "x").replace("}", "")))
        return out


def bearer(token: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"} if token is not None else {}


@pytest.fixture
def coordinator(tmp_path: Path) -> Iterator[Coordinator]:
    c = Coordinator(tmp_path)
    yield c
    c.close()


READS = ["/robots", "/decisions", "/drone", "/metrics"]


def test_reads_need_a_token(coordinator: Coordinator) -> None:
    for method, path in coordinator.routes("GET"):
        if path in OPEN:
            continue
        r = coordinator.client.request(method, path)
        assert r.status_code == 401, path
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.json() == {"detail": "a bearer token is required (voa token create)"}


@pytest.mark.parametrize(
    "header",
    ["Bearer " + new_token(), "Bearer ", "Basic dXNlcjpwYXNz", "token-without-a-scheme"],
)
def test_an_unknown_or_malformed_token_is_401(coordinator: Coordinator, header: str) -> None:
    r = coordinator.client.get("/robots", headers={"Authorization": header})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert r.json()["detail"]


def test_a_viewer_reads(coordinator: Coordinator) -> None:
    for path in READS:
        assert coordinator.get(path, coordinator.viewer).status_code == 200, path
    body = coordinator.get("/decisions", coordinator.viewer).json()
    assert body == {"items": [], "total": 0}
    assert coordinator.get("/robots", coordinator.operator).status_code == 200


def test_writes_need_an_operator(coordinator: Coordinator) -> None:
    writes = coordinator.routes("POST", "PUT", "PATCH", "DELETE")
    assert writes, "the app has no write routes to check"
    for method, path in writes:
        anonymous = coordinator.client.request(method, path, json={})
        assert anonymous.status_code == 401, (method, path)
        r = coordinator.client.request(method, path, json={}, headers=bearer(coordinator.viewer))
        assert r.status_code == 403, (method, path)
        assert r.json() == {"detail": "role 'viewer' may not do this; operator needed"}
        # An operator gets past the check: whatever the route answers, it is not 401/403.
        r = coordinator.client.request(method, path, json={}, headers=bearer(coordinator.operator))
        assert r.status_code not in (401, 403), (method, path, r.text)


def test_require_operator_on_a_route_of_its_own(store: Store) -> None:
    """The dependency's contract apart from any route the coordinator has: the principal it
    hands the handler, its actor, 403 below operator."""
    tokens = TokenRepository(store)
    app = FastAPI()
    app.state.auth = Authenticator(tokens)

    @app.post("/act")
    async def act(who: Annotated[Principal, Depends(require_operator)]) -> dict[str, str]:
        return {"actor": who.actor, "role": who.role}

    @app.get("/look")
    async def look(who: Annotated[Principal, Depends(require_viewer)]) -> dict[str, str]:
        return {"actor": who.actor}

    viewer, v_secret = tokens.create("viewer")
    operator, o_secret = tokens.create("operator")
    client = TestClient(app)
    assert client.post("/act", headers=bearer(o_secret)).json() == {
        "actor": f"token:{operator.id}",
        "role": "operator",
    }
    assert client.post("/act", headers=bearer(v_secret)).status_code == 403
    assert client.get("/look", headers=bearer(o_secret)).json() == {"actor": f"token:{operator.id}"}
    assert client.get("/look", headers=bearer(v_secret)).json() == {"actor": f"token:{viewer.id}"}
    assert client.get("/look").status_code == 401
    app.state.auth = Authenticator(tokens, public_read=True)
    assert client.get("/look").json() == {"actor": "public"}
    assert client.post("/act").status_code == 401
    # An app without an authenticator refuses rather than lets anyone in.
    del app.state.auth
    assert client.get("/look", headers=bearer(o_secret)).status_code == 401


def test_a_revoked_token_is_refused_at_once(coordinator: Coordinator, tmp_path: Path) -> None:
    assert coordinator.get("/robots", coordinator.viewer).status_code == 200
    # Revoked through another connection to the database, as another process would.
    with Store(tmp_path / "voa.db") as other:
        TokenRepository(other).revoke(coordinator.viewer_record.id)
    r = coordinator.get("/robots", coordinator.viewer)
    assert r.status_code == 401 and r.json() == {"detail": "unknown or revoked token"}
    assert coordinator.get("/robots", coordinator.operator).status_code == 200


def test_public_read_lets_anonymous_reads_but_not_writes(tmp_path: Path) -> None:
    c = Coordinator(tmp_path, public_read=True)
    try:
        for path in READS:
            assert c.get(path).status_code == 200, path
        assert c.get("/robots", new_token()).status_code == 401  # a bad token is still bad
        for method, path in c.routes("POST", "PUT", "PATCH", "DELETE"):
            assert c.client.request(method, path, json={}).status_code == 401, (method, path)
    finally:
        c.close()


def test_health_docs_and_console_are_open(coordinator: Coordinator) -> None:
    # The service is not started here (no bus): /health answers 503, without asking a token.
    health = coordinator.get("/health")
    assert health.status_code == 503 and health.json()["store_open"] is True
    for path in ("/openapi.json", "/docs"):
        assert coordinator.get(path).status_code == 200, path
    console = [r for r in coordinator.app.routes if getattr(r, "path", None) == "/"]
    if console:  # the web console (coordinator/api/console.py), once it is included
        assert coordinator.get("/").status_code == 200


def test_openapi_declares_the_bearer_scheme_and_401_403(coordinator: Coordinator) -> None:
    spec = coordinator.spec
    schemes = spec["components"]["securitySchemes"]
    assert schemes == {
        "HTTPBearer": {
            "type": "http",
            "scheme": "bearer",
            "description": schemes["HTTPBearer"]["description"],
        }
    }
    protected = 0
    for path, item in spec["paths"].items():
        for method, op in item.items():
            if path in OPEN:
                assert "security" not in op, (method, path)
                continue
            protected += 1
            assert op["security"] == [{"HTTPBearer": []}], (method, path)
            for code in ("401", "403"):
                content = op["responses"][code]["content"]
                assert list(content) == ["application/json"], (method, path, code)
                assert content["application/json"]["schema"] == AuthError.model_json_schema()
    assert protected >= len(READS)


def test_error_bodies_match_their_declared_schemas(coordinator: Coordinator) -> None:
    spec = coordinator.spec

    def declared(path: str, code: str) -> dict[str, Any]:
        return dict(spec["paths"][path]["get"]["responses"][code]["content"]["application/json"])

    r = coordinator.get("/decisions", coordinator.viewer, since=2, until=1)
    assert r.status_code == 422
    assert conforms(r.json(), declared("/decisions", "422")["schema"], spec) == []
    (error,) = r.json()["detail"]
    assert error["loc"] == ["query", "until"] and "before since" in error["msg"]
    # FastAPI's own 422 in the same shape, for comparison.
    r = coordinator.get("/decisions", coordinator.viewer, limit=0)
    assert conforms(r.json(), declared("/decisions", "422")["schema"], spec) == []
    r = coordinator.get("/decisions")
    assert r.status_code == 401
    assert conforms(r.json(), declared("/decisions", "401")["schema"], spec) == []
    # A 403 (a write route with a viewer token) in the shape every route declares.
    method, path = coordinator.routes("POST", "PUT")[0]
    r = coordinator.client.request(method, path, json={}, headers=bearer(coordinator.viewer))
    assert r.status_code == 403
    assert conforms(r.json(), declared("/decisions", "403")["schema"], spec) == []


def test_last_used_is_recorded_within_its_interval(coordinator: Coordinator) -> None:
    def last_used(token_id: str) -> float | None:
        record = coordinator.tokens.get(token_id)
        assert record is not None
        return record.last_used

    viewer = coordinator.viewer_record.id
    assert last_used(viewer) is None
    before = time.time()
    for _ in range(20):
        assert coordinator.get("/robots", coordinator.viewer).status_code == 200
    used = wait_for(lambda: last_used(viewer), 5, "last_used")
    assert before <= used <= time.time()
    assert coordinator.usage.writes == 1  # twenty requests, one write (every 10 s at most)
    assert last_used(coordinator.operator_record.id) is None


def test_public_read_and_tokens_file_are_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    for name in ("VOA_PUBLIC_READ", "VOA_TOKENS_FILE"):
        monkeypatch.delenv(name, raising=False)
    parser = argparse.ArgumentParser()
    add_options(parser, CoordinatorSettings)
    assert load(CoordinatorSettings, parser.parse_args([])).public_read is False
    assert load(CoordinatorSettings, parser.parse_args(["--public-read"])).public_read is True
    monkeypatch.setenv("VOA_PUBLIC_READ", "true")
    monkeypatch.setenv("VOA_TOKENS_FILE", "/run/secrets/voa_tokens")
    settings = load(CoordinatorSettings, parser.parse_args([]))
    assert settings.public_read is True and settings.tokens_file == "/run/secrets/voa_tokens"
    assert load(CoordinatorSettings, parser.parse_args(["--no-public-read"])).public_read is False


# --- processes: voa coordinator and voa token on one database -----------------------------------


def voa_token(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "coordinator.cli.main", "token", *args],
        cwd=ROOT,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.process
def test_token_cli(tmp_path: Path) -> None:
    db = str(tmp_path / "voa.db")
    made = voa_token("create", "--role", "viewer", "--db", db, "--label", "wall")
    assert made.returncode == 0, made.stderr
    *info, secret = made.stdout.strip().splitlines()
    assert len(secret) == 43 and " " not in secret
    listed = json.loads(voa_token("list", "--db", db, "--json").stdout)
    assert [(t["role"], t["label"], t["revoked_at"]) for t in listed] == [("viewer", "wall", None)]
    token_id = listed[0]["id"]
    assert token_id in info[0] and secret not in voa_token("list", "--db", db).stdout
    table = voa_token("list", "--db", db).stdout.splitlines()
    assert table[0].split() == ["ID", "ROLE", "CREATED", "LAST", "USED", "REVOKED", "LABEL"]
    assert table[1].split()[0:2] == [token_id, "viewer"] and "never" in table[1]
    revoked = voa_token("revoke", token_id, "--db", db)
    assert revoked.returncode == 0 and token_id in revoked.stdout
    assert json.loads(voa_token("list", "--db", db, "--json").stdout)[0]["revoked_at"] > 0
    unknown = voa_token("revoke", "nope", "--db", db)
    assert unknown.returncode == 2 and unknown.stderr == "voa: error: unknown token id 'nope'\n"
    bad_role = voa_token("create", "--role", "admin", "--db", db)
    assert bad_role.returncode == 2 and bad_role.stderr.startswith("voa: error: ")
    missing = voa_token("list", "--db", str(tmp_path / "none.db"))
    assert missing.returncode == 2 and "no such database" in missing.stderr
    with Store(db) as store:  # both changes are in the audit trail, by the CLI
        trail = AuditLog(store, time.time).page(AuditQuery())
    assert [(e.actor, e.action, e.target) for e in trail.items] == [
        ("cli", "token.revoke", token_id),
        ("cli", "token.create", token_id),
    ]


def listing(db: Path) -> dict[str, dict[str, Any]]:
    """``voa token list --json`` by id."""
    done = voa_token("list", "--db", str(db), "--json")
    assert done.returncode == 0, done.stderr
    return {t["id"]: t for t in json.loads(done.stdout)}


@pytest.mark.process
@pytest.mark.timeout(120)
def test_a_running_coordinator_with_the_token_cli(tmp_path: Path) -> None:
    """A coordinator with a tokens file; tokens made and revoked by ``voa token`` on its
    database while it runs count from the next request."""
    db = tmp_path / "voa.db"
    file_secret = new_token()
    tokens_file = tmp_path / "tokens.txt"
    tokens_file.write_text(f"# for the test\noperator:{file_secret}\n")
    fleet = Fleet(tmp_path, "test/auth")
    with (
        fleet.router(),
        fleet.coordinator(db, VOA_TOKENS_FILE=str(tokens_file)) as (_proc, api),
    ):
        anonymous = api.as_(None)
        assert anonymous.get("/health").status_code == 200
        r = anonymous.get("/robots")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert file_token_id(file_secret) in listing(db)
        assert api.as_(file_secret).get("/robots").status_code == 200  # the tokens file's
        made = voa_token("create", "--role", "viewer", "--db", str(db))
        assert made.returncode == 0, made.stderr
        viewer = api.as_(made.stdout.strip().splitlines()[-1])
        (viewer_id,) = [i for i, t in listing(db).items() if t["role"] == "viewer"]
        for path in ("/robots", "/decisions", "/drone", "/metrics"):
            assert viewer.get(path).status_code == 200, path
        r = viewer.post("/dispatch/pause", json={"reason": "a viewer may not"})
        assert r.status_code == 403 and r.json()["detail"]
        wait_for(lambda: listing(db)[viewer_id]["last_used"], 15, "the viewer's last_used")
        revoked = voa_token("revoke", viewer_id, "--db", str(db))
        assert revoked.returncode == 0, revoked.stderr
        r = viewer.get("/robots")  # the very next request
        assert r.status_code == 401 and r.json() == {"detail": "unknown or revoked token"}
        assert api.get("/robots").status_code == 200  # the others are untouched
        assert api.as_(file_secret).get("/robots").status_code == 200


@pytest.mark.process
def test_a_malformed_tokens_file_stops_the_coordinator_naming_its_line(tmp_path: Path) -> None:
    tokens_file = tmp_path / "tokens.txt"
    tokens_file.write_text(f"operator:{new_token()}\nviewer {new_token()}\n")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "coordinator.cli.main",
            "coordinator",
            "--db",
            str(tmp_path / "v.db"),
        ],
        cwd=ROOT,
        env=clean_env({"VOA_TOKENS_FILE": str(tokens_file)}),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == (
        f"voa: error: tokens file {tokens_file} line 2: expected 'role:token' "
        "(role one of viewer, operator)"
    )
