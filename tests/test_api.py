"""The REST API against a running ``voa coordinator`` (uvicorn) with httpx: shapes, 404, 422,
metrics text, OpenAPI.  Robots are played by the test's own Zenoh session."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from processes import Api, two_robots_decided, wait_for


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    with two_robots_decided(tmp_path_factory.mktemp("api"), "test/api") as api:
        yield api


def get(api: Api, path: str, **params: Any) -> httpx.Response:
    """``path`` as an operator calls it (the fixture's token)."""
    return api.get(path, params)


def test_health(api: Api) -> None:
    body = get(api, "/health").json()
    assert body == {
        "ok": True,
        "bus_connected": True,
        "store_open": True,
        "robots_online": 2,
        "role": "active",  # alone on its SQLite store
        "active_url": api.url,
    }


def test_robots(api: Api) -> None:
    page = get(api, "/robots").json()
    assert page["total"] == 2 and [r["robot_id"] for r in page["items"]] == ["a1", "b2"]
    a1 = get(api, "/robots/a1").json()
    assert a1["online"] and a1["plan"]["plan_id"] == "p1" and a1["belief"]["seq"] == 2
    assert a1["step"] == a1["belief"]["step"] and a1["last_seen"] >= a1["last_change"] > 0
    assert a1["progress"] == pytest.approx(a1["step"] / 30)  # (2,2)→(26,20): 30 steps
    listed = page["items"][0]
    assert "plan" not in listed and listed == {k: v for k, v in a1.items() if k != "plan"}


def test_robots_pages_and_filters(api: Api) -> None:
    assert [r["robot_id"] for r in get(api, "/robots", limit=1, offset=1).json()["items"]] == ["b2"]
    assert get(api, "/robots", offset=5).json() == {"items": [], "total": 2}
    assert get(api, "/robots", online="true").json()["total"] == 2
    assert get(api, "/robots", online="false").json() == {"items": [], "total": 0}
    for bad in ({"limit": 0}, {"limit": 5000}, {"offset": -1}, {"online": "maybe"}):
        r = get(api, "/robots", **bad)
        assert r.status_code == 422 and r.json()["detail"], bad


def test_robot_events(api: Api) -> None:
    page = get(api, "/robots/a1/events").json()
    assert {e["event"] for e in page["items"]} == {"online", "plan"} and page["total"] == 2
    assert get(api, "/robots/a1/events", limit=1).json()["items"][0]["robot_id"] == "a1"
    assert get(api, "/robots/zz/events").status_code == 404


def test_robot_voa_has_raw_and_normalised_scores_per_kind(api: Api) -> None:
    body = wait_for(lambda: (b := get(api, "/robots/a1/voa").json())["kinds"] and b, 20, "voa")
    assert body["strategy"] == "path_length" and set(body["kinds"]) == {
        "relocation",
        "localization",
    }
    for kind in body["kinds"].values():
        assert 0 < len(kind["candidates"]) <= 4
        for c in kind["candidates"]:
            assert c["step"] > body["belief"]["step"]
            assert c["score"] == pytest.approx(c["voa"] / kind["path_length"])


def test_decisions_list_and_item(api: Api) -> None:
    page = get(api, "/decisions").json()
    assert set(page) == {"items", "total"} and page["total"] == len(page["items"]) >= 1
    d = page["items"][0]
    full = get(api, f"/decisions/{d['id']}").json()
    assert get(api, "/decisions", full="true").json()["items"][0] == full
    rec = full.pop("record")
    assert (
        rec["strategy"] == "path_length"
        and rec["map_version"]
        and rec["choice"]["step"] == d["step"]
    )
    # A list item is the decision without its record: what it chose, its history, the drone
    # its record names (none here).
    assert d == {**full, "choice": rec["choice"], "outcome": None, "drone_id": None}
    assert "drone_id" not in rec
    assert d["history"][0]["status"] == "proposed"
    assert (
        get(api, "/decisions", robot=d["robot_id"], status="proposed", kind=d["kind"]).json()[
            "total"
        ]
        >= 1
    )
    assert get(api, "/decisions", robot="nobody").json() == {"items": [], "total": 0}
    assert get(api, "/decisions", since=d["created_at"] + 1).json()["total"] == 0
    assert get(api, "/decisions", until=d["created_at"]).json()["total"] == 0
    assert get(api, "/decisions", limit=1, offset=5).json()["items"] == []


@pytest.mark.parametrize(
    "path",
    ["/robots/zz", "/robots/zz/voa", "/robots/zz/events", "/decisions/d-unknown", "/robots/a1/x"],
)
def test_unknown_is_404(api: Api, path: str) -> None:
    r = get(api, path)
    assert r.status_code == 404 and r.json()["detail"]


@pytest.mark.parametrize(
    "params",
    [
        {"limit": 0},
        {"limit": 100000},
        {"limit": "x"},
        {"offset": -1},
        {"offset": 10**20},
        {"status": "bogus"},
        {"kind": "teleport"},
        {"since": "nan"},
        {"since": "inf"},
        {"since": "yesterday"},
        {"since": 10, "until": 5},
        {"robot": "../etc"},
    ],
)
def test_bad_parameters_are_422_with_a_message(api: Api, params: dict[str, Any]) -> None:
    r = get(api, "/decisions", **params)
    assert r.status_code == 422, r.text
    assert r.json()["detail"]


@pytest.mark.parametrize(
    "path", ["/robots/" + "x" * 100, "/robots/a%20b", "/decisions/" + "d" * 99]
)
def test_bad_ids_are_4xx_never_500(api: Api, path: str) -> None:
    assert 400 <= get(api, path).status_code < 500


def test_metrics_text(api: Api) -> None:
    r = get(api, "/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in (
        "voa_messages_total",
        "voa_messages_rejected_total",
        "voa_computation_seconds",
        "voa_decisions",
        "voa_robots_online",
    ):
        assert f"# TYPE {name} " in text
    assert 'voa_messages_total{kind="belief"}' in text
    assert 'voa_decisions{status="proposed"}' in text
    assert "voa_robots_online 2" in text
    count = [ln for ln in text.splitlines() if ln.startswith("voa_computation_seconds_count")]
    assert float(count[0].split()[1]) >= 1


def test_drone_without_a_drone_is_200_with_no_link(api: Api) -> None:
    r = get(api, "/drone")
    assert r.status_code == 200
    assert r.json() == {
        "url": None,
        "link": False,
        "link_error": "no drone attached (start with --mavlink)",
        "mode": None,
        "armed": None,
        "position": None,
        "battery_pct": None,
        "job": None,
        "id": None,
        "home": None,
        "charging": None,
        "available_in_s": None,
    }
    assert get(api, "/drones").json() == {"items": [], "total": 0}
    assert get(api, "/drones/d1").status_code == 404


def test_openapi_and_docs(api: Api) -> None:
    spec = get(api, "/openapi.json").json()
    assert {
        "/health",
        "/robots",
        "/robots/{robot_id}",
        "/robots/{robot_id}/voa",
        "/decisions",
        "/decisions/{decision_id}",
        "/metrics",
        "/drone",
    } <= set(spec["paths"])
    assert get(api, "/docs").status_code == 200
