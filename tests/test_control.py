"""The control API against real processes: cancel, pause and resume, an operator's request,
the policy, RTL, the audit trail — and that pause and policy survive a restart.

Without a drone (the first fixture) a decision stays ``proposed`` and holds its robot while
the robot does not pass the step, which the fake robots here never do: each test can act on
it.  With a drone (the last test) a flight is cancelled and sent home mid-air.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from processes import (
    ACTIVE,
    Api,
    DroneSim,
    Fleet,
    belief_bytes,
    fake_robot,
    free_port,
    online,
    voa,
    wait_for,
)

from coordinator.service.store import Store
from coordinator.service.tokens import TokenRepository

pytestmark = pytest.mark.process


def put(api: Api, path: str, body: Any) -> httpx.Response:
    return httpx.put(f"{api.url}{path}", json=body, headers=api.headers, timeout=5)


def active(api: Api) -> list[dict[str, Any]]:
    items = api.get("/decisions", {"limit": 1000}).json()["items"]
    return [d for d in items if d["status"] in ACTIVE]


def viewer_token(db: Path) -> str:
    with Store(db) as store:
        return TokenRepository(store).create("viewer", "tests")[1]


Ctx = tuple[Api, Path, Callable[[], None]]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Ctx]:
    """The API, the coordinator's database, and ``news()``: each robot sends a new belief at
    the same step (a robot whose decision was cancelled is decided again only from new
    inputs)."""
    tmp = tmp_path_factory.mktemp("control")
    f = Fleet(tmp, "test/control")
    db = tmp / "voa.db"
    with (
        f.router(),
        f.coordinator(db, VOA_MAX_CANDIDATES="4") as (_proc, api),
        f.session() as bus,
    ):
        tokens = [fake_robot(bus, rid, steps=3, known=online(api, rid)) for rid in ("a1", "b2")]
        seqs = itertools.count(3)

        def news() -> None:
            seq = next(seqs)
            for rid in ("a1", "b2"):
                bus.session.put(bus.keys.belief(rid), belief_bytes(rid, seq, 2))

        wait_for(lambda: active(api), 30, "a first decision")
        yield api, db, news
        del tokens


def test_cancel_ends_the_decision_with_who_and_why(fleet: Ctx) -> None:
    api, db, _ = fleet
    d = wait_for(lambda: active(api), 20, "an active decision")[0]
    viewer = api.as_(viewer_token(db))
    assert viewer.post(f"/decisions/{d['id']}/cancel", {"reason": "x"}).status_code == 403
    assert api.as_(None).post(f"/decisions/{d['id']}/cancel", {"reason": "x"}).status_code == 401
    for bad in ({}, {"reason": ""}, {"reason": "x", "extra": 1}, {"reason": 5}):
        r = api.post(f"/decisions/{d['id']}/cancel", bad)
        assert r.status_code == 422, (bad, r.text)
        assert isinstance(r.json()["detail"], list)
    assert api.post("/decisions/d-nope/cancel", {"reason": "x"}).status_code == 404

    r = api.post(f"/decisions/{d['id']}/cancel", {"reason": "operator test"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "cancelled"
    last = body["history"][-1]
    assert last["status"] == "cancelled" and last["reason"] == "operator test"
    assert last["by"].startswith("token:")
    stored = api.get(f"/decisions/{d['id']}").json()
    assert stored["status"] == "cancelled" and stored["history"][-1]["by"] == last["by"]

    again = api.post(f"/decisions/{d['id']}/cancel", {"reason": "twice"})
    assert again.status_code == 409 and "already ended" in again.json()["detail"]

    audit = api.get("/audit", {"action": "decision.cancel"}).json()
    assert audit["total"] >= 1
    event = audit["items"][0]
    assert event["target"] == d["id"] and event["actor"] == last["by"]
    assert event["detail"]["reason"] == "operator test"
    # The robot is free again: the service decides anew.
    wait_for(lambda: [a for a in active(api) if a["id"] != d["id"]], 20, "the next decision")


def test_pause_holds_new_decisions_and_resume_releases_them(
    fleet: Ctx,
) -> None:
    api, _, news = fleet
    r = api.post("/dispatch/pause", {"reason": "maintenance"})
    assert r.status_code == 200 and r.json()["paused"] and r.json()["reason"] == "maintenance"
    assert api.get("/dispatch").json()["paused"] is True
    for d in active(api):  # the active one goes on unless cancelled: cancel it
        api.post(f"/decisions/{d['id']}/cancel", {"reason": "clear for the pause test"})
    total = api.get("/decisions").json()["total"]
    news()
    refused = api.post("/robots/a1/assist", {"kind": "relocation"})
    assert refused.status_code == 409 and "paused" in refused.json()["detail"]
    with pytest.raises(AssertionError):  # nothing new while paused
        wait_for(lambda: api.get("/decisions").json()["total"] > total, 2.0, "no decision")
    assert not active(api)

    r = api.post("/dispatch/resume")
    assert r.status_code == 200 and r.json()["paused"] is False
    news()
    wait_for(lambda: active(api), 20, "a decision after resuming")
    actions = [e["action"] for e in api.get("/audit").json()["items"]]
    assert actions.index("dispatch.resume") < actions.index("dispatch.pause")  # newest first


def test_operator_request_is_scored_recorded_and_refused_when_infeasible(
    fleet: Ctx,
) -> None:
    api, _, _ = fleet
    policy = api.get("/policy").json()
    # A threshold no automatic choice passes, so the helper is free for the request.
    high = {k: policy[k] for k in ("normalisation", "kinds", "localization_method")}
    assert put(api, "/policy", high | {"threshold": 1e12}).status_code == 200
    for d in active(api):
        api.post(f"/decisions/{d['id']}/cancel", {"reason": "free the helper"})
    assert not active(api)

    assert api.post("/robots/zz9/assist", {"kind": "relocation"}).status_code == 404
    for bad in ({"kind": "teleport"}, {}, {"kind": "relocation", "step": 0}, {"step": 3}):
        assert api.post("/robots/a1/assist", bad).status_code == 422, bad
    past = api.post("/robots/a1/assist", {"kind": "relocation", "step": 1})
    assert past.status_code == 409 and "not ahead" in past.json()["detail"]
    beyond = api.post("/robots/a1/assist", {"kind": "relocation", "step": 10_000})
    assert beyond.status_code == 409

    scores = wait_for(lambda: api.get("/robots/a1/voa").json()["kinds"], 20, "a1's scores")
    offered = scores["localization"]["candidates"]
    best = max(offered, key=lambda c: c["score"])
    r = api.post("/robots/a1/assist", {"kind": "localization"})
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["status"] == "proposed" and d["kind"] == "localization" and d["step"] == best["step"]
    assert d["record"]["requested_by"].startswith("token:")
    assert d["record"]["choice"]["voa"] == pytest.approx(best["voa"], rel=1e-9)
    assert d["record"]["policy_version"] == api.get("/policy").json()["version"]
    full = wait_for(lambda: api.get(f"/decisions/{d['id']}").json(), 10, "stored")
    assert set(full["record"]["robots"]) == {"a1"}
    busy = api.post("/robots/b2/assist", {"kind": "relocation"})
    assert busy.status_code == 409 and "busy" in busy.json()["detail"]

    # At a given step: that step's own VOA.
    api.post(f"/decisions/{d['id']}/cancel", {"reason": "next"})
    step = offered[-1]["step"]
    r = api.post("/robots/b2/assist", {"kind": "relocation", "step": step})
    assert r.status_code == 201 and r.json()["step"] == step
    event = api.get("/audit", {"action": "robot.assist"}).json()["items"][0]
    assert event["target"] == "b2" and event["detail"]["step"] == step
    api.post(f"/decisions/{r.json()['id']}/cancel", {"reason": "done"})
    put(api, "/policy", high | {"threshold": policy["threshold"]})


def test_policy_is_validated_versioned_and_applied(fleet: Ctx) -> None:
    api, db, news = fleet
    before = api.get("/policy").json()
    assert set(before) == {
        "normalisation",
        "threshold",
        "kinds",
        "localization_method",
        "version",
        "at",
        "actor",
    }
    body = {k: before[k] for k in ("normalisation", "threshold", "kinds", "localization_method")}
    bad_bodies = [
        body | {"version": 7},
        body | {"normalisation": "loudest"},
        body | {"kinds": []},
        body | {"kinds": ["flying"]},
        {k: v for k, v in body.items() if k != "threshold"},
    ]
    for bad in bad_bodies:
        r = put(api, "/policy", bad)
        assert r.status_code == 422, (bad, r.text)
    nan = httpx.put(
        f"{api.url}/policy",
        content=json.dumps(body | {"threshold": math.nan}),
        headers=api.headers | {"content-type": "application/json"},
        timeout=5,
    )
    assert nan.status_code == 422
    assert put(api.as_(viewer_token(db)), "/policy", body).status_code == 403
    assert api.get("/policy").json()["version"] == before["version"]

    new = body | {"normalisation": "none", "kinds": ["relocation"]}
    r = put(api, "/policy", new)
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["version"] == before["version"] + 1 and got["normalisation"] == "none"
    assert got["actor"].startswith("token:")
    for d in active(api):
        api.post(f"/decisions/{d['id']}/cancel", {"reason": "make room for the new policy"})

    def under_new_policy() -> dict[str, Any] | None:
        for d in active(api):
            full = api.get(f"/decisions/{d['id']}").json()
            if full["record"]["policy_version"] == got["version"]:
                return full
        return None

    news()
    full = wait_for(under_new_policy, 20, "a decision under the new policy")
    assert full["kind"] == "relocation" and full["record"]["strategy"] == "none"
    assert full["record"]["model"]["kinds"] == ["relocation"]
    voa_now = wait_for(
        lambda: (v := api.get("/robots/a1/voa").json())["strategy"] == "none" and v, 10, "rescored"
    )
    assert set(voa_now["kinds"]) == {"relocation"}
    event = api.get("/audit", {"action": "policy.set"}).json()["items"][0]
    assert event["detail"]["version"] == got["version"]
    assert put(api, "/policy", body).json()["version"] == got["version"] + 1


def test_rtl_without_a_drone_is_409(fleet: Ctx) -> None:
    api, _, _ = fleet
    r = api.post("/drone/rtl")
    assert r.status_code == 409 and "no drone" in r.json()["detail"]


def test_pause_and_policy_survive_a_restart(tmp_path: Path) -> None:
    f = Fleet(tmp_path, "test/control-restart")
    db = tmp_path / "voa.db"
    with f.router():
        with f.coordinator(db) as (_proc, api):
            assert api.post("/dispatch/pause", {"reason": "overnight"}).status_code == 200
            policy = api.get("/policy").json()
            body = {k: policy[k] for k in ("normalisation", "kinds", "localization_method")}
            set_to = put(api, "/policy", body | {"threshold": 0.125}).json()
        with f.coordinator(db) as (_proc, api):
            state = api.get("/dispatch").json()
            assert state["paused"] is True and state["reason"] == "overnight"
            again = api.get("/policy").json()
            assert again["version"] == set_to["version"] and again["threshold"] == 0.125
            actions = {e["action"] for e in api.get("/audit").json()["items"]}
            assert {"dispatch.pause", "policy.set"} <= actions


def _scenario(tmp: Path) -> Path:
    """One robot on a straight 80 m path 40 m from the drone's home: a flight of seconds."""
    path = tmp / "scenario.json"
    spec = {"id": "r1", "waypoints": [[10.0, 40.0], [90.0, 40.0]], "noise": {"delta_sigma": 0.2}}
    path.write_text(json.dumps({"map": "paper:0", "robots": [spec]}))
    return path


@pytest.mark.slow
def test_cancel_and_rtl_in_flight(tmp_path: Path) -> None:
    """A flight cancelled by an operator ends ``cancelled`` and the drone leaves the job; an
    RTL mid-flight ends the next one and the vehicle goes home in RTL."""
    f = Fleet(tmp_path, "test/control-drone")
    mav = free_port()
    drone = DroneSim(tmp_path / "drone.log", f"tcpin:127.0.0.1:{mav}", time_scale=1.0)
    try:
        with (
            f.router(),
            voa(
                "robot",
                *("--scenario", str(_scenario(tmp_path)), "--connect", f.endpoint),
                *("--fleet", f.fleet, "--time-scale", "0.5"),
                log=tmp_path / "robot.log",
            ),
            f.coordinator(
                tmp_path / "voa.db",
                VOA_MAVLINK=f"tcp:127.0.0.1:{mav}",
                VOA_KINDS="relocation",
            ) as (_proc, api),
        ):
            wait_for(lambda: api.get("/drone").json()["link"], 20, "the drone link")

            def flying() -> dict[str, Any] | None:
                job = api.get("/drone").json()["job"]
                return job if job and job["phase"] in ("dispatched", "en_route") else None

            job = wait_for(flying, 60, "a flight")
            r = api.post(f"/decisions/{job['decision_id']}/cancel", {"reason": "abort"})
            assert r.status_code == 200 and r.json()["status"] == "cancelled"
            wait_for(
                lambda: (
                    (j := api.get("/drone").json()["job"]) is None
                    or j["decision_id"] != job["decision_id"]
                ),
                10,
                "the drone to drop the cancelled job",
            )
            assert api.get(f"/decisions/{job['decision_id']}").json()["status"] == "cancelled"

            job = wait_for(flying, 60, "the next flight")
            r = api.post("/drone/rtl", {"reason": "weather"})
            assert r.status_code == 200, r.text
            ended = r.json()["decision"]
            assert ended["id"] == job["decision_id"] and ended["status"] == "cancelled"
            assert "weather" in ended["history"][-1]["reason"]
            wait_for(lambda: api.get("/drone").json()["mode"] == "RTL", 10, "RTL mode")
            assert api.post("/robots/r1/assist", {"kind": "relocation"}).status_code == 409
            assert api.get("/audit", {"action": "drone.rtl"}).json()["total"] == 1
    finally:
        drone.stop()
