"""The coordinator with landmarks (docs/model.md §11) and approximate localization (§12), in
process: the settings and the policy take the third kind and refuse it with the paper method;
each plan's fixes come from the landmarks and the robot's sensing; a VOA table predicts the
post-fix beliefs, so a predicted fix keeps the table and an unpredicted one makes a new one;
jobs with fixes pickle; an approx_localization assist carries the helper's fix covariance and
is seen through like a localization; ``/robots/{id}/voa`` shows the third kind's scores."""

from __future__ import annotations

import argparse
import json
import pickle
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from factories import Sample, a_decision
from fastapi.testclient import TestClient
from pydantic import ValidationError

from coordinator.api.app import create_app
from coordinator.api.auth import Authenticator
from coordinator.api.metrics import metrics_registry
from coordinator.decide.scoring import (
    TableJob,
    as_cov,
    compute_table,
    fill_job,
    helper_fix_cov,
)
from coordinator.service.core import Service
from coordinator.service.dispatcher import (
    DroneConfig,
    DroneDispatcher,
    _reset_seen,
    assist_message,
)
from coordinator.service.fleet import FleetState
from coordinator.service.policy import Policy
from coordinator.service.store import Decision, DecisionStatus, Store
from coordinator.service.tokens import TokenRepository, TokenUsage
from coordinator.service.voa_pool import VoaPool
from coordinator.settings import CoordinatorSettings
from drone.client.mapframe import MapFrame
from drone.client.pilot import PilotConfig
from drone.frames import Geodetic
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, belief_covariances, step_covariances
from robots.model.sensing import Fixes, Landmarks, Sensing, plan_fixes, predict
from robots.wire.config import ConfigError, add_options, load
from robots.wire.protocol import AssistMsg, BeliefMsg, Keys, PlanMsg

CMAP = CostMap(np.random.default_rng(11).random((24, 24)), resolution=0.5)
WAYPOINTS = [[1.0, 1.0], [10.0, 2.0], [10.0, 10.0]]
PLAN = Plan.from_waypoints(WAYPOINTS, step_length=1.0)
NOISE = MotionNoise.isotropic(0.02)
Q = [[0.02, 0.0], [0.0, 0.02]]
#: One landmark by the planned point of step 6 (and no other): step 6 is the fixed step.
FIXED = 6
LANDMARKS = Landmarks(
    PLAN.points[[FIXED]] + np.array([[0.1, 0.0]]), Sensing.of(0.3, [0.004, 0.0, 0.004])
)
ALL = ["relocation", "localization", "approx_localization"]
R_H = (0.01, 0.0, 0.01)


def settings(**kw: Any) -> CoordinatorSettings:
    base: dict[str, Any] = {
        "helper_home": (6.0, 6.0),
        "helper_speed": 2.0,
        "max_candidates": 6,
        "kinds": ALL,
        "fix_cov": R_H,
        "debounce_s": 0.0,
        "workers": 0,
    }
    return CoordinatorSettings(**(base | kw))


def fixes() -> Fixes:
    found = plan_fixes(PLAN, LANDMARKS, LANDMARKS.sensing)
    assert found is not None and found.indices == [FIXED]
    return found


def post_fix(step: int, fx: Fixes | None = None, start: int = 0, cov: Any = None) -> np.ndarray:
    """What a robot with fixes ``fx`` believes at ``step`` from ``(start, cov)``: P_step."""
    c = np.zeros((2, 2)) if cov is None else np.asarray(cov)
    return predict(step_covariances(PLAN, NOISE), fx, start, c)[1][step]


# --- settings and policy ----------------------------------------------------------------------


def parsed(words: list[str]) -> CoordinatorSettings:
    parser = argparse.ArgumentParser()
    add_options(parser, CoordinatorSettings)
    return load(CoordinatorSettings, parser.parse_args(words))


@pytest.mark.usefixtures("no_voa_environment")
def test_settings_take_the_third_kind_landmarks_and_a_fix_covariance(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = parsed(["--kinds", ",".join(ALL), "--landmarks", "lm.yaml", "--fix-cov", "0.1,0.02,0.3"])
    assert s.kinds == ALL and s.landmarks == "lm.yaml" and s.fix_cov == (0.1, 0.02, 0.3)
    assert CoordinatorSettings().fix_cov == (0.0, 0.0, 0.0)  # an exact fix by default
    assert CoordinatorSettings().landmarks is None
    monkeypatch.setenv("VOA_KINDS", "approx_localization")
    monkeypatch.setenv("VOA_FIX_COV", "0.2, 0, 0.2")
    monkeypatch.setenv("VOA_LANDMARKS", "other.json")
    s = parsed([])
    assert s.kinds == ["approx_localization"] and s.fix_cov == (0.2, 0.0, 0.2)
    assert s.landmarks == "other.json"


@pytest.mark.usefixtures("no_voa_environment")
@pytest.mark.parametrize(
    ("words", "says"),
    [
        (["--fix-cov", "0.1,0.2"], "--fix-cov '0.1,0.2'"),
        (["--fix-cov=-0.1,0,0.1"], "--fix-cov"),
        (["--fix-cov", "0.1,0.5,0.1"], "--fix-cov"),  # not positive semi-definite
        (["--kinds", "approx_localization", "--localization-method", "paper"], "paper recipe"),
        (["--kinds", "relocation,approx_localization,teleport"], "--kinds"),
    ],
)
def test_settings_refuse_a_bad_fix_covariance_and_approx_with_the_paper_method(
    words: list[str], says: str
) -> None:
    with pytest.raises(ConfigError, match=says.replace("(", r"\(")):
        parsed(words)


def test_the_paper_method_stays_fine_without_the_third_kind() -> None:
    s = CoordinatorSettings(kinds=["relocation", "localization"], localization_method="paper")
    assert s.localization_method == "paper"


def test_a_policy_takes_the_third_kind_but_not_with_the_paper_method() -> None:
    good = {
        "normalisation": "none",
        "threshold": 0.0,
        "kinds": ALL,
        "localization_method": "exact",
    }
    assert Policy(**good).kinds == ALL
    assert Policy(**good).engine_part() == (tuple(sorted(ALL)), "exact")
    with pytest.raises(ValidationError, match="no paper recipe"):
        Policy(**(good | {"localization_method": "paper"}))
    Policy(**(good | {"localization_method": "paper", "kinds": ["localization"]}))


# --- the fixes of a plan ----------------------------------------------------------------------


def plan_msg(rid: str = "r1", plan_id: str = "p1", sensing: Any = None) -> PlanMsg:
    doc: dict[str, Any] = {
        "schema": "voa.plan/1",
        "robot_id": rid,
        "plan_id": plan_id,
        "waypoints": WAYPOINTS,
        "step_length": 1.0,
        "noise": {"q": Q},
    }
    if sensing is not None:
        doc["sensing"] = sensing
    return PlanMsg.model_validate(doc)


def tracked_fixes(landmarks: Landmarks | None, sensing: Any = None) -> Fixes | None:
    fleet = FleetState(Keys("t"), landmarks)
    msg = plan_msg(sensing=sensing)
    verdict = fleet.ingest("plan", Keys("t").plan("r1"), msg.model_dump_json().encode(), 0.0)
    assert verdict.accepted, verdict
    view = fleet.robot("r1")
    assert view is not None and view.plan is not None
    return view.plan.fixes


def test_a_plans_fixes_come_from_the_landmarks_and_the_robots_sensing_or_else_the_files() -> None:
    by_file = tracked_fixes(LANDMARKS)
    assert by_file is not None and by_file.indices == [FIXED]
    np.testing.assert_array_equal(by_file.cov, LANDMARKS.sensing.cov)  # type: ignore[union-attr]
    # The robot's own sensing: a longer range reaches the neighbouring steps too, its R is its.
    own = tracked_fixes(LANDMARKS, {"range": 1.2, "cov": [[0.03, 0.0], [0.0, 0.03]]})
    assert own is not None and own.indices == [FIXED - 1, FIXED, FIXED + 1]
    np.testing.assert_array_equal(own.cov, [[0.03, 0.0], [0.0, 0.03]])
    # Range 0 senses nothing, even a landmark right on a planned point.
    on_point = Landmarks(PLAN.points[[FIXED]], LANDMARKS.sensing)
    assert tracked_fixes(on_point, {"range": 0.0, "cov": [[0.01, 0], [0, 0.01]]}) is None
    # No landmarks file: nothing predicted, whatever the robot senses.
    assert tracked_fixes(None, {"range": 1.2, "cov": [[0.03, 0.0], [0.0, 0.03]]}) is None
    # A file without sensing, a robot without its own: no fixes.
    assert tracked_fixes(Landmarks(LANDMARKS.points)) is None


# --- VOA tables with fixes --------------------------------------------------------------------


#: The candidates tabulated (a few: the engine's cost grows with them; the prediction and
#: the expected costs cover the whole plan whatever they are).
STEPS = (3, 8, 12)


def job(
    step: int,
    cov: Any,
    fx: Fixes | None,
    kinds: Any = tuple(ALL),
    steps: tuple[int, ...] = STEPS,
    **kw: Any,
) -> TableJob:
    return TableJob(
        "r1",
        "p1",
        PLAN,
        NOISE,
        step,
        as_cov(np.asarray(cov).tolist()),
        step,
        tuple(s for s in steps if s > step),
        kinds=kinds,
        method="exact",
        fixes=fx,
        **kw,
    )


def test_a_table_with_fixes_predicts_the_post_fix_beliefs_and_passes_them_to_the_engine() -> None:
    from coordinator.voa.engine import Belief, compute_voa

    fx, s = fixes(), settings()
    start = np.asarray(post_fix(2, fx))
    result = compute_table(s, CMAP, job(2, start, fx))
    assert result.error is None and result.table is not None
    t = result.table
    np.testing.assert_array_equal(
        t.predicted, predict(step_covariances(PLAN, NOISE), fx, 2, start)[1]
    )
    # The fix shrinks the prediction at the fixed step (and after it), not before.
    no_fix = belief_covariances(PLAN, NOISE, 2, start)
    np.testing.assert_array_equal(t.predicted[:FIXED], no_fix[:FIXED])
    assert np.trace(t.predicted[FIXED]) < np.trace(no_fix[FIXED])
    steps = list(STEPS)
    for kind in ALL:
        extra = {"fix_cov": R_H} if kind == "approx_localization" else {}
        want = compute_voa(
            CMAP, PLAN, NOISE, kind, steps, Belief(2, start), "exact", fixes=fx, **extra
        )
        np.testing.assert_array_equal(t.voa[kind][steps], want.voa)
        np.testing.assert_allclose(t.unassisted, want.unassisted, rtol=1e-12)
    assert t.fixes is fx and t.fix_cov == helper_fix_cov(s, CMAP)
    # An uncertain fix is not an exact one; the settings' exact fix (R_h = 0) is §6's.
    assert np.abs(t.voa["approx_localization"][steps] - t.voa["localization"][steps]).min() > 0
    exact = compute_table(settings(fix_cov=(0.0, 0.0, 0.0)), CMAP, job(2, start, fx)).table
    assert exact is not None
    np.testing.assert_array_equal(exact.voa["approx_localization"], exact.voa["localization"])
    # Its fill-in job repeats the same fixes and fix covariance.
    again = fill_job(t, PLAN, NOISE, [4, 5])
    assert again.fixes is fx and again.fix_cov == t.fix_cov


def test_a_predicted_fix_keeps_the_table_and_an_unpredicted_one_does_not() -> None:
    fx, rtol = fixes(), settings().table_rtol
    start = post_fix(2, fx)
    with_landmarks = compute_table(settings(), CMAP, job(2, start, fx, ("relocation",))).table
    assert with_landmarks is not None
    for k in range(2, PLAN.m + 1):  # the robot's every later belief, the fix included
        assert with_landmarks.follows("p1", k, as_cov(post_fix(k, fx).tolist()), rtol), k
    # The same robot's belief at the fixed step without its fix departs from the prediction.
    unfixed = belief_covariances(PLAN, NOISE, 2, start)[FIXED]
    assert not with_landmarks.follows("p1", FIXED, as_cov(unfixed.tolist()), rtol)
    # A coordinator without landmarks predicts no fix: the robot's fix departs, and its next
    # table, from the fixed belief, is followed again.
    without = compute_table(settings(), CMAP, job(2, start, None, ("relocation",))).table
    assert without is not None
    assert without.follows("p1", FIXED - 1, as_cov(post_fix(FIXED - 1, fx).tolist()), rtol)
    assert not without.follows("p1", FIXED, as_cov(post_fix(FIXED, fx).tolist()), rtol)
    after = compute_table(
        settings(), CMAP, job(FIXED, post_fix(FIXED, fx), None, ("relocation",))
    ).table
    assert after is not None
    assert after.follows("p1", FIXED + 3, as_cov(post_fix(FIXED + 3, fx).tolist()), rtol)


def test_without_landmarks_a_table_is_what_it_was() -> None:
    start = np.diag([0.05, 0.03])
    t = compute_table(settings(), CMAP, job(2, start, None, ("relocation",))).table
    assert t is not None and t.fixes is None
    np.testing.assert_array_equal(t.predicted, belief_covariances(PLAN, NOISE, 2, start))


def test_a_job_with_fixes_pickles_whole() -> None:
    j = job(
        2,
        post_fix(2, fixes()),
        fixes(),
        ("relocation", "approx_localization"),
        (8,),
        fix_cov=((0.01, 0.0), (0.0, 0.02)),
    )
    back = pickle.loads(pickle.dumps(j))
    assert back.fixes is not None and back.fix_cov == j.fix_cov
    np.testing.assert_array_equal(back.fixes.steps, fixes().steps)
    np.testing.assert_array_equal(back.fixes.cov, fixes().cov)
    a = compute_table(settings(), CMAP, back).table
    b = compute_table(settings(), CMAP, j).table
    assert a is not None and b is not None
    for kind in ("relocation", "approx_localization"):
        np.testing.assert_array_equal(a.voa[kind], b.voa[kind])
    result = pickle.loads(pickle.dumps(compute_table(settings(), CMAP, j)))
    assert result.table is not None and result.table.fixes is not None


@pytest.mark.process  # a spawned worker process
def test_a_worker_process_computes_a_job_with_fixes_as_this_process_does() -> None:
    j = job(2, post_fix(2, fixes()), fixes())
    pool = VoaPool(settings(workers=1), CMAP, 1)
    got: list[Any] = []
    done = threading.Event()
    try:
        pool.submit([j], lambda results: (got.extend(results), done.set()))
        assert done.wait(60), "no result from the worker"
    finally:
        pool.close()
    (remote,) = got
    local = compute_table(settings(), CMAP, j)
    assert remote.error is None and remote.table is not None and local.table is not None
    for kind in ALL:
        np.testing.assert_allclose(remote.table.voa[kind], local.table.voa[kind], rtol=1e-12)
    np.testing.assert_array_equal(remote.table.predicted, local.table.predicted)


def test_the_fix_covariance_is_turned_into_a_rotated_maps_frame() -> None:
    yaw = np.pi / 2
    rotated = CostMap(np.zeros((4, 4)), yaw=yaw)
    r = helper_fix_cov(settings(fix_cov=(0.04, 0.0, 0.01)), rotated)
    np.testing.assert_allclose(r, [[0.01, 0.0], [0.0, 0.04]], atol=1e-15)
    assert helper_fix_cov(settings(fix_cov=(0.04, 0.0, 0.01)), CMAP) == ((0.04, 0.0), (0.0, 0.01))


# --- the pipeline: plans and beliefs in, tables and scores out --------------------------------


class Fleet:
    """A service (not entered: no bus) scoring in this thread, fed as zenoh would feed it."""

    def __init__(self, tmp: Path, landmarks: Landmarks | None, **kw: Any) -> None:
        self.store = Store(tmp / "voa.db").open()
        self.settings = settings(db=str(tmp / "voa.db"), **({"max_candidates": 3} | kw))
        self.service = Service(self.settings, self.store, CMAP, landmarks=landmarks)
        self.service.control.load()
        self.keys = Keys(self.settings.fleet)
        self.pipeline = self.service.pipeline
        self.pipeline._pool = VoaPool(self.settings, CMAP, 0)
        # The rest of each table is filled in while the pool is idle: not what is tested
        # here, and most of the engine's time.
        self.pipeline._submit_fills = lambda: None  # type: ignore[method-assign]
        self.seq = 0

    def close(self) -> None:
        self.store.close()

    def plan(self, rid: str = "r1", sensing: Any = None) -> None:
        msg = plan_msg(rid, sensing=sensing)
        self.service.ingest.on_sample(
            "plan", Sample(self.keys.plan(rid), msg.model_dump_json().encode())
        )
        sh = self.service.shared
        with sh.lock:
            sh.fleet.set_online(rid, True, sh.clock())

    def belief(self, step: int, cov: np.ndarray, fixed: bool = False, rid: str = "r1") -> None:
        doc = {
            "schema": "voa.belief/1",
            "robot_id": rid,
            "plan_id": "p1",
            "seq": self.seq,
            "stamp": float(self.seq),
            "step": step,
            "mean": [float(v) for v in PLAN.points[step]],
            "cov": np.asarray(cov).tolist(),
            "fixed": fixed,
        }
        self.seq += 1
        self.service.ingest.on_sample(
            "belief", Sample(self.keys.belief(rid), json.dumps(doc).encode())
        )
        self.pipeline._feed_pool()
        self.pipeline._take_results()

    @property
    def computed(self) -> int:
        return sum(self.pipeline.table_computations.values())


@pytest.fixture
def make_fleet(tmp_path: Path) -> Iterator[Any]:
    made: list[Fleet] = []

    def make(landmarks: Landmarks | None, **kw: Any) -> Fleet:
        folder = tmp_path / str(len(made))
        folder.mkdir()
        made.append(Fleet(folder, landmarks, **kw))
        return made[-1]

    yield make
    for f in made:
        f.close()


def test_the_pipeline_keeps_a_table_through_a_predicted_fix(make_fleet: Any) -> None:
    fleet, fx = make_fleet(LANDMARKS), fixes()
    fleet.plan()
    fleet.belief(2, post_fix(2, fx))
    assert fleet.computed == 1 and fleet.pipeline.table_hits == 0
    for k in range(3, 10):
        fleet.belief(k, post_fix(k, fx), fixed=k == FIXED)
    assert fleet.computed == 1 and fleet.pipeline.table_hits == 7
    scores = fleet.service.scores("r1")
    assert scores is not None and set(scores.kinds) == set(ALL)
    assert scores.belief.step == 9 and scores.belief.fixed is False
    assert all(c.step > 9 for c in scores.kinds["approx_localization"].candidates)
    # A robot with sensing of its own (the file's range, another R): its fixes are predicted
    # with its R, so its first table serves its fixed belief too.
    fleet.plan("r2", sensing={"range": 0.3, "cov": [[0.002, 0.0], [0.0, 0.002]]})
    other = Fixes(fx.steps, np.diag([0.002, 0.002]))
    before = fleet.computed
    fleet.belief(2, post_fix(2, other), rid="r2")
    fleet.belief(5, post_fix(5, other), rid="r2")
    assert fleet.computed == before + 1
    fleet.belief(FIXED, post_fix(FIXED, other), fixed=True, rid="r2")
    assert fleet.computed == before + 1


def test_the_pipeline_makes_a_new_table_for_an_unpredicted_fix(make_fleet: Any) -> None:
    fleet = make_fleet(None)  # no --landmarks: no fix predicted
    fleet.plan(sensing={"range": 0.3, "cov": [[0.004, 0.0], [0.0, 0.004]]})
    fleet.belief(2, post_fix(2, fixes()))
    fleet.belief(FIXED - 1, post_fix(FIXED - 1, fixes()))
    assert fleet.computed == 1 and fleet.pipeline.table_hits == 1
    fleet.belief(FIXED, post_fix(FIXED, fixes()), fixed=True)
    assert fleet.computed == 2 and fleet.pipeline.table_computations["departed"] == 1
    fleet.belief(FIXED + 1, post_fix(FIXED + 1, fixes()))
    assert fleet.computed == 2 and fleet.pipeline.table_hits == 2


def test_rest_shows_the_third_kinds_scores(make_fleet: Any) -> None:
    fleet = make_fleet(LANDMARKS)
    fleet.plan()
    fleet.belief(2, post_fix(2, fixes()))
    app = create_app(fleet.settings, CMAP)
    state = app.state
    state.store, state.service = fleet.store, fleet.service
    state.metrics = metrics_registry(fleet.service, fleet.store)
    usage = TokenUsage(TokenRepository(fleet.store))
    state.auth = Authenticator(TokenRepository(fleet.store), usage, public_read=True)
    try:
        client = TestClient(app)
        body = client.get("/robots/r1/voa").json()
        assert set(body["kinds"]) == set(ALL)
        approx = body["kinds"]["approx_localization"]["candidates"]
        assert approx and all(np.isfinite(c["voa"]) for c in approx)
        table = fleet.pipeline._tables["r1"]
        for c in approx:
            assert c["voa"] == table.voa["approx_localization"][c["step"]]
        spec = client.get("/openapi.json").json()
        kinds = [
            p["schema"]
            for p in spec["paths"]["/decisions"]["get"]["parameters"]
            if p["name"] == "kind"
        ]
        assert "approx_localization" in json.dumps(kinds)
        assert "approx_localization" in json.dumps(spec["components"]["schemas"]["AssistBody"])
        # The policy takes the third kind with the exact method only (an operator's PUT).
        operator = TokenRepository(fleet.store).create("operator")[1]
        auth = {"Authorization": f"Bearer {operator}"}
        policy = {
            "normalisation": "path_length",
            "threshold": 0.0,
            "kinds": ["approx_localization"],
            "localization_method": "paper",
        }
        refused = client.put("/policy", json=policy, headers=auth)
        assert refused.status_code == 422 and "no paper recipe" in refused.text
        taken = client.put("/policy", json=policy | {"localization_method": "exact"}, headers=auth)
        assert taken.status_code == 200, taken.text
        assert fleet.service.settings.kinds == ["approx_localization"]
    finally:
        usage.close()


# --- the assist and the drone -----------------------------------------------------------------


def approx_decision(step: int = 40, status: DecisionStatus = "proposed") -> Decision:
    d = a_decision(step=step, status=status)
    return d.model_copy(update={"kind": "approx_localization"})


def test_an_approx_localization_assist_carries_the_fix_covariance() -> None:
    r = ((0.01, 0.0), (0.0, 0.02))
    msg = assist_message(approx_decision(), "run-1", r)
    assert msg.kind == "approx_localization" and msg.fix_cov == r and msg.fix is None
    assert AssistMsg.model_validate_json(msg.model_dump_json()) == msg
    assert json.loads(msg.model_dump_json())["fix_cov"] == [[0.01, 0.0], [0.0, 0.02]]
    # The other kinds carry none (the wire refuses it there).
    plain = assist_message(a_decision(step=40), "run-1", r)
    assert plain.fix_cov is None and "fix_cov" not in json.loads(plain.model_dump_json())


def belief(step: int, var: float, correcting: bool = False) -> BeliefMsg:
    return BeliefMsg(
        schema="voa.belief/1",
        robot_id="r1",
        plan_id="p1",
        seq=step,
        stamp=float(step),
        step=step,
        mean=(0.0, 0.0),
        cov=((var, 0.0), (0.0, var)),
        correcting=correcting,
    )


def test_an_approx_localization_is_seen_through_like_a_localization() -> None:
    q, tr_r = 0.4, 0.02
    # A corrective path at step l, then the plan resumed.
    assert _reset_seen("approx_localization", 10, belief(10, 0.3, True), q, False, tr_r) == (
        False,
        True,
    )
    assert _reset_seen("approx_localization", 10, belief(11, 0.3), q, True, tr_r) == (True, True)
    # No correction needed: the posterior at step l, below the fix's own covariance.
    assert _reset_seen("approx_localization", 10, belief(10, 0.008), q, False, tr_r)[0]
    assert not _reset_seen("approx_localization", 10, belief(10, 0.5), q, False, tr_r)[0]
    # With R_h = 0 it is localization's own rule.
    assert _reset_seen("approx_localization", 10, belief(10, 0.0), q, False, 0.0)[0]
    assert not _reset_seen("approx_localization", 10, belief(10, 0.008), q, False, 0.0)[0]


class ApproxFleet:
    """One robot on a 60 m line at step 10; its assist comes back as the posterior of the
    helper's fix at step l with no correction needed."""

    def __init__(self, fix_var: float) -> None:
        self.fix_var = fix_var
        self.plan = PlanMsg(
            schema="voa.plan/1",
            robot_id="r1",
            plan_id="p1",
            waypoints=[[10.0, 30.0], [70.0, 30.0]],
            noise={"q": [[0.2, 0.0], [0.0, 0.2]]},
        )
        self.belief: BeliefMsg = belief(10, 2.0)
        self.assists: list[AssistMsg] = []

    def belief_of(self, robot_id: str) -> BeliefMsg | None:
        return self.belief

    def plan_of(self, robot_id: str) -> PlanMsg | None:
        return self.plan

    def is_online(self, robot_id: str) -> bool:
        return True

    def send_assist(self, msg: AssistMsg) -> None:
        self.assists.append(msg)
        self.belief = belief(msg.step, 0.5 * self.fix_var)  # the posterior, at step l


class VehicleAtOnce:
    """A vehicle that is wherever it is told to be, at once (no link to lose)."""

    link_ok = True
    home = None  # no HOME_POSITION heard: the configured home holds

    def __init__(self, config: PilotConfig) -> None:
        self.timings: list[Any] = []
        self.mode: str | None = "STABILIZE"
        self.armed = False
        self.pos = (0.0, 0.0, 0.0)

    def position_map(self) -> tuple[float, float, float]:
        return self.pos

    def battery_remaining(self) -> float | None:
        return 100.0

    def set_mode(self, name: str) -> None:
        self.mode = name

    def wait_ready(self, timeout: float = 0.0) -> None:
        pass

    def arm(self) -> None:
        self.armed = True

    def takeoff(self, alt: float) -> None:
        self.pos = (self.pos[0], self.pos[1], alt)

    def goto(self, x: float, y: float, alt: float) -> None:
        self.pos = (x, y, alt)

    def rtl(self) -> None:
        self.mode = "RTL"

    def close(self) -> None:
        pass


def test_the_drone_flies_an_approx_localization_and_its_assist_carries_r_h() -> None:
    r = ((0.04, 0.0), (0.0, 0.04))
    config = DroneConfig(
        url="tcp:127.0.0.1:1",
        frame=MapFrame(Geodetic(-35.363261, 149.165230, 584.0)),
        poll_s=0.005,
        linger_s=0.2,
        fix_cov=r,
    )
    fleet = ApproxFleet(fix_var=0.04)
    reports: list[tuple[str, str]] = []
    d = DroneDispatcher(config, pilot_factory=VehicleAtOnce)  # type: ignore[arg-type]
    d.bind(fleet)
    d.start()
    try:
        d.dispatch(approx_decision(step=40), lambda _id, s, why: reports.append((s, why)))
        deadline = time.monotonic() + 5
        while not (reports and reports[-1][0] in ("completed", "failed", "cancelled")):
            assert time.monotonic() < deadline, reports
            time.sleep(0.01)
    finally:
        d.close()
    assert [s for s, _ in reports] == ["dispatched", "en_route", "assisting", "completed"]
    (sent,) = {a.decision_id: a for a in fleet.assists}.values()
    assert sent.kind == "approx_localization" and sent.fix_cov == r and sent.step == 40
