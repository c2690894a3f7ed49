"""The web console (``GET /``, ``coordinator/api/console/``) in a real browser: Debian's
Chromium, headless, driven by Playwright, against a real fleet on 127.0.0.1 — ``voa router``,
``voa drone-sim``, ``voa coordinator --mavlink`` and ``voa robot`` with three robots on the
bundled paper map.  The page loads without a token and asks for one; with an operator token
it shows the fleet's robots, follows ``GET /events`` so a decision is in its timeline within
seconds of being made, and an operator's cancel from the page ends that decision
(``cancelled``, the history naming who).  No console errors or page errors all along.

Also, without a browser: the map image (``GET /map.png``) against the map's cells, the
routes' tokens (the page and its files open, the map and ``/whoami`` a viewer's), and the
console's files as package data.
"""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image
from processes import Api, Fleet, coordinator_args, free_port, operator_token, voa, wait_for

from coordinator.api.console import FILES, console_file
from coordinator.api.maps import DARKEST, cost_range, map_png
from coordinator.service.store import Store
from coordinator.service.tokens import TokenRepository
from robots.model.costmap import CostMap

MAP = "example:paper_map_seed0"
CHROMIUM = "/usr/bin/chromium"
#: The browser as the console's users would not run it, but as a test on any machine must:
#: headless, no sandbox (root in a container), nothing fetched from the network by itself.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TERMINAL = {"completed", "failed", "cancelled"}
#: Three robots on long paths across the bundled map (160–180 m: a minute and a half at
#: time scale 2, so decisions keep coming while the test watches); r2's noise is larger
#: across its path than along it, so its belief is an ellipse, not a circle.
SCENARIO = {
    "map": MAP,
    "robots": [
        {"id": "r1", "waypoints": [[8, 8], [90, 15], [60, 55], [92, 92]]},
        {
            "id": "r2",
            "waypoints": [[8, 92], [50, 60], [15, 35], [88, 42]],
            "noise": {"q": [[0.04, 0.0], [0.0, 0.16]], "frame": "path"},
        },
        {"id": "r3", "waypoints": [[45, 5], [35, 50], [75, 75], [10, 80]]},
    ],
}
for _robot in SCENARIO["robots"]:
    _robot.setdefault("noise", {"delta_sigma": 0.1})


# --- without a browser -------------------------------------------------------------------------


def test_map_png_has_one_grey_pixel_per_cell_top_row_first() -> None:
    values = np.zeros((3, 4))
    values[0, 0] = 1.0  # the lowest row (iy = 0), leftmost cell: the image's bottom left
    values[2, 3] = 0.5  # the top row, rightmost cell: the image's top right
    cmap = CostMap(values, resolution=0.5, origin=(-1.0, 2.0))
    image = Image.open(io.BytesIO(map_png(cmap)))
    assert image.format == "PNG" and image.mode == "L" and image.size == (4, 3)
    pixels = np.asarray(image)
    assert pixels[2, 0] == DARKEST and pixels[0, 3] == round(255 - 0.5 * (255 - DARKEST))
    assert (pixels[pixels != pixels[2, 0]] >= pixels[0, 3]).all()
    assert pixels[1, 1] == 255  # free: white
    assert cost_range(cmap) == (0.0, 1.0)
    # A map of one value (all free) is white, not a division by zero.
    flat = np.asarray(Image.open(io.BytesIO(map_png(CostMap(np.zeros((2, 2)))))))
    assert (flat == 255).all()


def test_console_files_are_package_data() -> None:
    for name in FILES:
        assert console_file(name), name
    page = console_file("index.html").decode()
    assert '<script type="module" src="/console/console.js">' in page
    assert 'href="/console/console.css"' in page
    # Offline: the page, script and style name no other origin.
    for name in FILES:
        text = console_file(name).decode()
        assert "http://" not in text and "https://" not in text, name
    with pytest.raises(KeyError):
        console_file("../app.py")


# --- a real fleet --------------------------------------------------------------------------------


@dataclass
class ConsoleFleet:
    api: Api  # called with an operator token
    viewer: str
    operator_actor: str
    #: Starts the robot process (once): a test may open the page before the robots come.
    start_robots: Callable[[], None]


def viewer_token(db: Path) -> str:
    with Store(db) as store:
        return TokenRepository(store).create("viewer", "console test")[1]


@contextmanager
def console_fleet(
    tmp: Path,
    time_scale: str = "2",
    kinds: str = "relocation",
    scenario_doc: dict[str, Any] = SCENARIO,
    **env: str,
) -> Iterator[ConsoleFleet]:
    """Router, drone-sim and coordinator (flying the drone, assistance of ``kinds``) on the
    bundled map, and — once ``start_robots`` is called — a robot process with
    ``scenario_doc``'s robots (:data:`SCENARIO`); each stopped on the way out.  ``env``: more
    ``VOA_*`` settings of the coordinator."""
    scenario = tmp / "scenario.json"
    scenario.write_text(json.dumps(scenario_doc), encoding="utf-8")
    robots = len(scenario_doc["robots"])
    fleet = Fleet(tmp, "test/console")
    mavlink = free_port()
    db = tmp / "voa.db"
    token, viewer = operator_token(db), viewer_token(db)
    port = free_port()
    with ExitStack() as stack:
        stack.enter_context(fleet.router())
        stack.enter_context(
            voa(
                "drone-sim",
                *("--mavlink", f"tcpin:127.0.0.1:{mavlink}", "--time-scale", time_scale),
                log=tmp / "drone.log",
            )
        )
        env = {
            "VOA_MAVLINK": f"tcp:127.0.0.1:{mavlink}",
            "VOA_MAP": MAP,
            "VOA_KINDS": kinds,
            "VOA_DEBOUNCE_S": "0.05",
        } | env
        stack.enter_context(
            voa(
                *coordinator_args(fleet.endpoint, fleet.fleet, port, db),
                log=tmp / "coordinator.log",
                env=env,
            )
        )
        api = Api(f"http://127.0.0.1:{port}", token)
        # Generous: the coordinator starts its VOA worker first (~10 s on a loaded machine).
        wait_for(lambda: api.get("/health", timeout=1).json()["ok"], 60, "the coordinator")
        started: list[bool] = []

        def start_robots() -> None:
            if started:
                return
            started.append(True)
            stack.enter_context(
                voa(
                    "robot",
                    *("--connect", fleet.endpoint, "--fleet", fleet.fleet),
                    *("--scenario", str(scenario), "--seed", "0", "--time-scale", time_scale),
                    log=tmp / "robot.log",
                )
            )
            wait_for(lambda: api.get("/robots").json()["total"] == robots, 30, "the robots")

        actor = api.get("/whoami").json()["actor"]
        yield ConsoleFleet(api, viewer, actor, start_robots)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ConsoleFleet]:
    with console_fleet(tmp_path_factory.mktemp("console")) as f:
        yield f


@pytest.mark.process
def test_page_is_open_and_the_map_needs_a_viewer(fleet: ConsoleFleet) -> None:
    anyone = fleet.api.as_(None)
    page = anyone.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in page.headers["content-security-policy"]
    script = anyone.get("/console/console.js")
    assert script.status_code == 200 and "javascript" in script.headers["content-type"]
    assert anyone.get("/console/nothing.js").status_code == 404
    for path in ("/map", "/map.png", "/whoami"):
        r = anyone.get(path)
        assert r.status_code == 401 and r.json()["detail"], path

    viewer = fleet.api.as_(fleet.viewer)
    assert viewer.get("/whoami").json()["role"] == "viewer"
    assert fleet.api.get("/whoami").json() == {"role": "operator", "actor": fleet.operator_actor}
    info = viewer.get("/map").json()
    assert info["spec"] == MAP and (info["width"], info["height"]) == (100, 100)
    assert info["resolution"] == 1.0 and info["extent"] == [0.0, 0.0, 100.0, 100.0]
    png = viewer.get(info["image"])
    assert png.headers["content-type"] == "image/png"
    assert png.headers["etag"] == f'"{info["version"]}"'
    assert Image.open(io.BytesIO(png.content)).size == (100, 100)
    again = httpx.get(
        f"{fleet.api.url}/map.png",
        headers=viewer.headers | {"If-None-Match": png.headers["etag"]},
        timeout=5,
    )
    assert again.status_code == 304 and not again.content


@pytest.fixture
def browser() -> Iterator[Any]:
    """Debian's Chromium, headless, a fresh profile; closed on the way out."""
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (.ci/run does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
        try:
            yield b
        finally:
            b.close()


class Watched:
    """A page and every console error and uncaught exception it had."""

    def __init__(self, browser: Any, url: str) -> None:
        self.context = browser.new_context(viewport={"width": 1400, "height": 950})
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("console", self._console)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.goto(url)

    def _console(self, m: Any) -> None:
        if m.type == "error":
            self.errors.append(f"{m.text} ({m.location.get('url', '')})")

    def shown_decisions(self) -> dict[str, str]:
        """Decision id → status, as the page's timeline shows them."""
        return dict(
            self.page.eval_on_selector_all(
                "#decisions .decision",
                "items => items.map(li => [li.dataset.decisionId, li.dataset.status])",
            )
        )


def decisions(api: Api) -> list[dict[str, Any]]:
    return list(api.get("/decisions", params={"limit": 100}).json()["items"])


@pytest.mark.process
@pytest.mark.timeout(240)
def test_console_in_a_browser(fleet: ConsoleFleet, browser: Any) -> None:
    api = fleet.api
    w = Watched(browser, f"{api.url}/")
    page = w.page
    # Without a token: the page asks for one, and calls nothing.
    page.wait_for_selector("#token-input", state="visible", timeout=10_000)
    assert page.is_visible("#login") and not page.is_visible("#console")
    assert page.inner_text("#stream-state") == "not connected"

    page.fill("#token-input", api.token)
    page.click("#token-submit")
    page.wait_for_selector("#console[data-loaded]", timeout=20_000)
    assert page.inner_text("#who").startswith("operator")
    page.wait_for_selector("#stream-state[data-state=live]", timeout=10_000)
    assert page.evaluate("localStorage.getItem('voa.console.token')") == api.token
    assert page.is_visible("#controls") and page.is_visible("#policy-panel")
    assert api.get("/robots").json()["total"] == 0 and api.get("/decisions").json()["total"] == 0

    # The robots come after the page: it learns of them, their plans and beliefs from the
    # stream alone.
    fleet.start_robots()
    ids = [r["robot_id"] for r in api.get("/robots").json()["items"]]
    # (Predicates as functions: an expression would be eval()ed, which the page's CSP refuses.)
    page.wait_for_function(
        "n => document.querySelectorAll('#robots .robot').length === n",
        arg=len(ids),
        timeout=10_000,
    )
    cards = page.eval_on_selector_all("#robots .robot", "cs => cs.map(c => c.dataset.robotId)")
    assert cards == ids

    # The first decision reaches the timeline by the stream, seconds after it was made, and
    # its status there follows its own.
    made = wait_for(lambda: decisions(api)[-1], 60, "a decision")
    page.wait_for_selector(f'.decision[data-decision-id="{made["id"]}"]', timeout=5_000)
    shown = time.time()
    assert shown - made["created_at"] < 10.0, (made["created_at"], shown)
    wait_for(
        lambda: (
            w.shown_decisions().get(made["id"])
            == api.get(f"/decisions/{made['id']}").json()["status"]
        ),
        10,
        "the page's status to match GET /decisions/{id}",
    )

    # The map: the image under the plans, beliefs and drone (many colours, not a blank
    # canvas), and each robot's VOA chart with its candidates.
    drawn = page.evaluate(
        """() => {
        const c = document.querySelector('#map');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const colours = new Set();
        for (let i = 0; i < d.length; i += 4 * 97) {
            colours.add(d[i] * 65536 + d[i + 1] * 256 + d[i + 2]);
        }
        return {width: c.width, height: c.height, colours: colours.size};
    }"""
    )
    assert drawn["width"] > 300 and drawn["height"] > 300 and drawn["colours"] > 10, drawn
    # The chosen robot's chart: its candidates as the decision saw them (the service scores
    # none while the drone is busy), the best one named as GET /decisions/{id} has it.
    card = f'#robots .robot[data-robot-id="{made["robot_id"]}"]'
    page.wait_for_selector(f"{card} .best:has-text('relocation best')", timeout=10_000)
    record = api.get(f"/decisions/{made['id']}").json()["record"]
    scores = record["robots"][made["robot_id"]]["kinds"]["relocation"]["candidates"]
    top = max(scores, key=lambda c: c["voa"])
    assert f"@ {top['step']}" in page.inner_text(f"{card} .best"), scores
    inked = page.eval_on_selector(
        f"{card} canvas",
        """c => {
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++;
        return n;
    }""",
    )
    assert inked > 200, inked
    assert not w.errors, w.errors

    # An operator cancels it from the page: without a reason the API's 422 is shown, with one
    # the decision ends cancelled, its history naming who.
    item = f'.decision[data-decision-id="{made["id"]}"]'
    status = api.get(f"/decisions/{made['id']}").json()["status"]
    assert status not in TERMINAL, status  # it waits over a step the robot reaches later
    page.click(f"{item} button.cancel")
    page.wait_for_selector("#errors .error", timeout=5_000)
    assert "422" in page.inner_text("#errors") and "reason" in page.inner_text("#errors")
    w.errors = [e for e in w.errors if "422" not in e]  # the browser logs the refused call
    page.fill(f"{item} input.reason", "console test: not needed")
    page.click(f"{item} button.cancel")
    body = wait_for(
        lambda: (b := api.get(f"/decisions/{made['id']}").json())["status"] in TERMINAL and b,
        10,
        "the decision to end",
    )
    assert body["status"] == "cancelled", body["history"]
    last = body["history"][-1]
    assert last["by"] == fleet.operator_actor and last["reason"] == "console test: not needed"
    page.wait_for_selector(f'{item}[data-status="cancelled"]', timeout=5_000)
    assert fleet.operator_actor in page.inner_text(item)
    assert not page.is_visible(f"{item} button.cancel")  # an ended decision has no cancel
    assert not w.errors, w.errors
    w.context.close()


@pytest.mark.process
@pytest.mark.timeout(120)
def test_stream_parsing_resume_and_resync(fleet: ConsoleFleet, browser: Any) -> None:
    """``GET /events`` played by the test (the rest is the real API): events split over CRLF
    lines, a comment and a two-line ``data``; the stream's end makes the page reconnect with
    ``Last-Event-ID``; a ``resync`` makes it read the state over REST again."""
    api = fleet.api
    streams: list[dict[str, str]] = []
    reads: list[str] = []
    made = time.time()
    event = {
        "id": "d-played",
        "robot_id": "nobody",
        "kind": "relocation",
        "step": 7,
        "status": "proposed",
        "created_at": made,
        "updated_at": made,
        "choice": {"robot_id": "nobody", "kind": "relocation", "step": 7, "voa": 0.5},
        "history": [{"status": "proposed", "at": made, "reason": ""}],
    }
    text = json.dumps(event)
    half = text.index('"step"')  # between two members: the joined lines are one JSON text

    resync: list[int] = []  # the number of the stream that sent it

    def events(route: Any) -> None:
        streams.append(dict(route.request.headers))
        hello = 'event: hello\r\ndata: {"boot": "b0", "last_id": "b0-4"}\r\n\r\n'
        if len(streams) == 1:
            body = (
                hello
                + ": a comment\r\n\r\n"
                + f"id: b0-5\r\nevent: decision\r\ndata: {text[:half]}\r\n"
                + f"data:{text[half:]}\r\n\r\n"
            )
        elif want_resync and not resync:
            resync.append(len(streams))
            body = hello + 'event: resync\ndata: {"reason": "too_old"}\n\n'
        else:
            body = hello  # and the end: the page comes back a second later
        route.fulfill(status=200, headers={"content-type": "text/event-stream"}, body=body)

    want_resync = False

    w = Watched(browser, "about:blank")
    w.context.route("**/events", events)
    w.page.on("request", lambda r: reads.append(r.url) if "/decisions?" in r.url else None)
    w.page.goto(f"{api.url}/#token={api.token}")
    page = w.page
    page.wait_for_selector('.decision[data-decision-id="d-played"]', timeout=15_000)
    assert "#token" not in page.url  # taken from the fragment and removed from the address
    # Each stream ended: the page came back with the last id it was given.
    pump(page, lambda: len(streams) >= 2, 10, "a resumed stream")
    assert "last-event-id" not in streams[0] and streams[1]["last-event-id"] == "b0-5"
    # A resync makes it read the decisions again (which do not hold the played one) and go on
    # from where that stream's hello said it started.
    reads_before = len(reads)
    want_resync = True
    pump(page, lambda: resync and len(streams) > resync[0], 10, "a stream after the resync")
    assert streams[resync[0]]["last-event-id"] == "b0-4"
    pump(page, lambda: len(reads) > reads_before, 10, "the decisions read again")
    page.wait_for_selector(
        '.decision[data-decision-id="d-played"]', state="detached", timeout=10_000
    )
    assert all(s["authorization"] == f"Bearer {api.token}" for s in streams)
    # The page asked for the played decision's record, which the real API does not have.
    assert "GET /decisions/d-played: 404" in page.inner_text("#errors")
    w.errors = [e for e in w.errors if "/decisions/d-played" not in e]
    assert not w.errors, w.errors
    w.context.close()


def pump(page: Any, condition: Callable[[], Any], timeout: float, what: str) -> None:
    """Wait for ``condition`` while Playwright runs its handlers (the sync API runs a route's
    handler only inside a call to it, not while the test sleeps)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        page.wait_for_timeout(50)


@pytest.mark.process
@pytest.mark.timeout(120)
def test_tokens_roles_and_controls(fleet: ConsoleFleet, browser: Any) -> None:
    """A refused token brings the token box back; a viewer sees no controls; an operator's
    pause, refused request (409), resume and policy edit reach the API, each in the audit."""
    api = fleet.api
    fleet.start_robots()  # (started already when the whole module runs)
    w = Watched(browser, f"{api.url}/#token=not-a-token-of-ours")
    page = w.page
    page.wait_for_selector("#errors .error", timeout=10_000)
    assert "The token was refused (unknown or revoked token)" in page.inner_text("#errors")
    assert page.is_visible("#token-input") and not page.is_visible("#console")
    assert page.evaluate("localStorage.getItem('voa.console.token')") is None
    assert w.errors and all("401" in e for e in w.errors), w.errors
    w.errors.clear()

    page.fill("#token-input", fleet.viewer)
    page.click("#token-submit")
    page.wait_for_selector("#console[data-loaded]", timeout=20_000)
    assert page.inner_text("#who").startswith("viewer")
    assert not page.is_visible("#controls") and not page.is_visible("#policy-panel")
    assert not page.is_visible("#decisions button.cancel")

    # The operator, in the same page (Forget token, then the operator's).
    page.click("#token-forget")
    assert page.is_visible("#token-input")
    page.fill("#token-input", api.token)
    page.click("#token-submit")
    page.wait_for_selector("#console[data-loaded]", timeout=20_000)
    assert page.is_visible("#controls")

    page.click("#dispatch-pause")
    page.wait_for_selector("#dispatch-state:has-text('paused')", timeout=5_000)
    assert api.get("/dispatch").json()["paused"] is True
    page.wait_for_selector("#assist-robot option[value=r1]", state="attached", timeout=5_000)
    page.select_option("#assist-robot", "r1")
    page.select_option("#assist-kind", "relocation")
    page.click("#assist-submit")  # refused while paused: the 409's detail is shown
    page.wait_for_selector("#errors .error:has-text('409')", timeout=15_000)
    assert "paused" in page.inner_text("#errors .error")
    w.errors = [e for e in w.errors if "409" not in e]
    page.click("#dispatch-resume")
    page.wait_for_selector("#dispatch-state:has-text('running')", timeout=5_000)
    assert api.get("/dispatch").json()["paused"] is False

    before = api.get("/policy").json()
    edited = {k: before[k] for k in ("normalisation", "kinds", "localization_method")}
    page.fill("#policy-text", json.dumps(edited | {"threshold": 0.25}))
    page.click("#policy-save")
    page.wait_for_selector(f"#policy-version:has-text('version {before['version'] + 1}')")
    after = api.get("/policy").json()
    assert after["threshold"] == 0.25 and after["version"] == before["version"] + 1
    assert after["actor"] == fleet.operator_actor
    page.fill("#policy-text", "{not json")
    page.click("#policy-save")
    page.wait_for_selector("#errors .error:has-text('the policy is not JSON')", timeout=5_000)
    page.fill("#policy-text", json.dumps(edited | {"threshold": 0.25, "colour": "red"}))
    page.click("#policy-save")
    page.wait_for_selector("#errors .error:has-text('422')", timeout=5_000)
    assert "colour" in page.inner_text("#errors .error")
    w.errors = [e for e in w.errors if "422" not in e]

    actions = [a["action"] for a in api.get("/audit", params={"limit": 20}).json()["items"]]
    assert {"dispatch.pause", "dispatch.resume"} <= set(actions), actions
    assert any("policy" in a for a in actions), actions
    page.wait_for_selector("#audit li:has-text('dispatch.pause')", timeout=5_000)
    assert not w.errors, w.errors
    w.context.close()
