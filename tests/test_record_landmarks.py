"""A decision record holds what a landmark (§11) or approx_localization (§12) decision was
computed from: the helper's fix covariance R_h as the engine used it (map frame) and the
landmarks — file path, SHA-256 of its bytes, count, the fleet's sensing and, up to
``MAX_RECORDED_LANDMARKS``, their positions.  Recomputing every robot's VOA from the record
alone (plan with its sensing, table belief, noise, R_h, landmarks → ``plan_fixes`` →
``compute_voa``) gives the recorded values to 1e-9; with more landmarks than that the record
names the file, whose hash the recomputation checks.  Without landmarks (and without the
third kind) a record is byte for byte what it was before these fields existed."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from factories import Sample
from pydantic import ValidationError

from coordinator.decide.normalise import HelperConfig, Scored, feasible_intercepts
from coordinator.decide.scoring import helper_fix_cov
from coordinator.service.core import Service
from coordinator.service.decisions import decision_record, landmarks_params
from coordinator.service.records import record_json, robot_fragment, robots_json
from coordinator.service.store import Store
from coordinator.service.voa_pool import VoaPool
from coordinator.settings import CoordinatorSettings
from coordinator.voa.engine import Belief, compute_voa
from robots.model.costmap import CostMap
from robots.model.motion import MotionNoise, Plan, step_covariances
from robots.model.sensing import Landmarks, Sensing, load_landmarks, plan_fixes, predict
from robots.wire.protocol import (
    MAX_RECORDED_LANDMARKS,
    BeliefMsg,
    CandidateScore,
    DecisionRecord,
    KindScores,
    LandmarksParams,
    ModelParams,
    PlanMsg,
    RobotInputs,
    VoaTableRef,
    decode,
)

ALL = ["relocation", "localization", "approx_localization"]
WAYPOINTS = [[1.0, 1.0], [10.0, 2.0], [10.0, 10.0]]
PLAN = Plan.from_waypoints(WAYPOINTS, step_length=1.0)
Q = [[0.02, 0.0], [0.0, 0.02]]
NOISE = MotionNoise(np.asarray(Q))
#: R_h and the file's sensing R, in the map file's frame.
R_H = (0.01, 0.002, 0.02)
FILE_R = [0.004, 0.001, 0.006]
#: Steps with a landmark next to their planned point (map frame).
NEAR = (4, 9, 13)


def a_map(yaw: float) -> CostMap:
    return CostMap(np.random.default_rng(11).random((12, 12)), resolution=1.0, yaw=yaw)


def landmarks_file(tmp: Path, cmap: CostMap, extra: int = 0) -> Path:
    """Landmarks by the planned points of ``NEAR`` (and ``extra`` more far from the plan), in
    the map file's frame as a file holds them, with the fleet's sensing."""
    near = PLAN.points[list(NEAR)] + np.array([[0.05, 0.0]])
    far = np.random.default_rng(3).uniform(40.0, 60.0, size=(extra, 2))
    points = cmap.from_map_frame(np.concatenate([near, far]))
    doc = {
        "landmarks": [{"x": float(x), "y": float(y)} for x, y in points],
        "sensing": {"range": 0.3, "cov": FILE_R},
    }
    path = tmp / "landmarks.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


class Coordinator:
    """A service (no bus) scoring and deciding in this thread, fed as zenoh would feed it."""

    def __init__(self, tmp: Path, cmap: CostMap, **kw: Any) -> None:
        self.cmap = cmap
        self.store = Store(tmp / "voa.db").open()
        base: dict[str, Any] = {
            "db": str(tmp / "voa.db"),
            "helper_home": (6.0, 6.0),
            "helper_speed": 2.0,
            "max_candidates": 2,
            "kinds": ALL,
            "fix_cov": R_H,
            "debounce_s": 0.0,
            "workers": 0,
            # Some candidates' VOA is negative on this random map: any of them may be chosen.
            "threshold": -1e9,
        }
        self.settings = CoordinatorSettings(**(base | kw))
        self.service = Service(self.settings, self.store, cmap)
        self.service.control.load()
        self.pipeline = self.service.pipeline
        self.pipeline._pool = VoaPool(self.settings, cmap, 0)
        self.pipeline._submit_fills = lambda: None  # type: ignore[method-assign]
        self.keys = self.service.keys

    def close(self) -> None:
        self.store.close()

    def robot(self, rid: str, step: int, cov: Any, sensing: Any = None) -> None:
        plan: dict[str, Any] = {
            "schema": "voa.plan/1",
            "robot_id": rid,
            "plan_id": f"{rid}-p",
            "waypoints": WAYPOINTS,
            "step_length": 1.0,
            "noise": {"frame": "world", "q": Q},
            "speed": 1.0,
        }
        if sensing is not None:
            plan["sensing"] = sensing
        ingest, sh = self.service.ingest, self.service.shared
        ingest.on_sample("plan", Sample(self.keys.plan(rid), json.dumps(plan).encode()))
        with sh.lock:
            sh.fleet.set_online(rid, True, sh.clock())
        belief = {
            "schema": "voa.belief/1",
            "robot_id": rid,
            "plan_id": f"{rid}-p",
            "seq": 0,
            "stamp": 0.0,
            "step": step,
            "mean": [float(v) for v in PLAN.points[step]],
            "cov": np.asarray(cov).tolist(),
        }
        ingest.on_sample("belief", Sample(self.keys.belief(rid), json.dumps(belief).encode()))
        self.pipeline._feed_pool()
        self.pipeline._take_results()

    def decide(self) -> bytes:
        """Decide now and record it as the recorder thread would; the stored record."""
        d = self.service.decisions.decide(self.service.shared.clock())
        assert d is not None, "no decision"
        self.service.recorder._record(*self.service.decisions.to_record.get_nowait())
        text = self.store.record_text(d.id)
        assert text is not None
        return text


@pytest.fixture
def coordinator(tmp_path: Path) -> Any:
    made: list[Coordinator] = []

    def make(cmap: CostMap, **kw: Any) -> Coordinator:
        folder = tmp_path / f"c{len(made)}"
        folder.mkdir()
        made.append(Coordinator(folder, cmap, **kw))
        return made[-1]

    yield make
    for c in made:
        c.close()


def recorded_landmarks(model: dict[str, Any], cmap: CostMap) -> Landmarks:
    """The landmarks a record names: its points, else its file (checked against its hash)."""
    lm = model["landmarks"]
    sensing = lm["sensing"] and Sensing.of(lm["sensing"]["range"], lm["sensing"]["cov"])
    if "points" in lm:
        return Landmarks(np.asarray(lm["points"], dtype=np.float64).reshape(-1, 2), sensing)
    path = Path(lm["path"])
    assert hashlib.sha256(path.read_bytes()).hexdigest() == lm["sha256"], "not the same file"
    loaded = load_landmarks(path, cmap)
    assert len(loaded.points) == lm["count"]
    return Landmarks(loaded.points, sensing)


def recompute(record: dict[str, Any], cmap: CostMap) -> int:
    """Every robot's VOA of every kind from the record's contents alone, against the values it
    holds (rtol 1e-9); the number of candidates compared."""
    model = record["model"]
    landmarks = recorded_landmarks(model, cmap) if "landmarks" in model else None
    helper = HelperConfig(
        tuple(model["helper"]["home"]), model["helper"]["speed"], model["helper"]["range"]
    )
    compared = 0
    for robot in record["robots"].values():
        p, b, table = robot["plan"], robot["belief"], robot["table"]
        plan = Plan.from_waypoints(p["waypoints"], p["step_length"])
        noise = MotionNoise(np.asarray(p["noise"]["q"]), frame=p["noise"]["frame"])
        own = p.get("sensing")
        sensing = (
            Sensing.of(own["range"], own["cov"])
            if own is not None
            else (landmarks.sensing if landmarks is not None else None)
        )
        fixes = plan_fixes(plan, landmarks, sensing)
        n = model["max_candidates"]
        steps = [i.step for i in feasible_intercepts(plan, b["step"], p["speed"], helper, n)]
        for kind, stored in robot["kinds"].items():
            assert steps == [c["step"] for c in stored["candidates"]]
            result = compute_voa(
                cmap,
                plan,
                noise,
                kind,
                steps,
                # The belief the table was computed from: the one the engine saw.
                belief=Belief(table["step"], np.asarray(table["cov"])),
                method=model["localization_method"],
                fixes=fixes,
                fix_cov=model["fix_cov"] if kind == "approx_localization" else None,
            )
            np.testing.assert_allclose(
                result.voa,
                [c["voa"] for c in stored["candidates"]],
                rtol=1e-9,
                atol=0,
                err_msg=kind,
            )
            compared += len(steps)
    return compared


@pytest.mark.parametrize("yaw", [0.0, 0.4], ids=["unrotated", "rotated"])
def test_a_record_names_r_h_and_the_landmarks_and_its_voa_is_recomputed_from_it(
    coordinator: Any, tmp_path: Path, yaw: float
) -> None:
    cmap = a_map(yaw)
    path = landmarks_file(tmp_path, cmap)
    # Given relative to the working directory, as a shell might: recorded absolute.
    c = coordinator(cmap, landmarks=os.path.relpath(path))
    fixes = plan_fixes(PLAN, c.service.landmarks, c.service.landmarks.sensing)
    assert fixes is not None and fixes.indices == list(NEAR)
    # r1 senses by the file's sensing, r2 by its own (another R, the same range).
    own = {"range": 0.3, "cov": [[0.002, 0.0], [0.0, 0.003]]}
    post = predict(step_covariances(PLAN, NOISE), fixes, 0, np.zeros((2, 2)))[1]
    c.robot("r1", 2, post[2])
    c.robot("r2", 1, [[0.03, 0.0], [0.0, 0.02]], sensing=own)
    text = c.decide()
    record = json.loads(text)
    model = record["model"]
    r_h = helper_fix_cov(c.settings, cmap)
    assert model["fix_cov"] == [list(row) for row in r_h]
    if yaw:  # the map file's R_h turned into the map's frame, as the engine used it
        assert model["fix_cov"][0][1] != R_H[1]
    lm = model["landmarks"]
    assert lm["path"] == str(path) and lm["count"] == len(NEAR)
    assert lm["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    np.testing.assert_array_equal(lm["points"], c.service.landmarks.points)
    assert lm["sensing"]["range"] == 0.3
    np.testing.assert_array_equal(lm["sensing"]["cov"], c.service.landmarks.sensing.cov)
    assert set(record["robots"]) == {"r1", "r2"}
    assert record["robots"]["r2"]["plan"]["sensing"] == own
    for robot in record["robots"].values():
        assert set(robot["kinds"]) == set(ALL)
    assert recompute(record, cmap) >= 6  # two robots, three kinds, a step or two each
    # Without the landmarks, or with another R_h, the values differ: the record's landmarks
    # and R_h are what made them.
    blind = dict(record, model={k: v for k, v in model.items() if k != "landmarks"})
    with pytest.raises(AssertionError):
        recompute(blind, cmap)
    exact = dict(record, model=model | {"fix_cov": [[0.0, 0.0], [0.0, 0.0]]})
    with pytest.raises(AssertionError, match="approx_localization"):
        recompute(exact, cmap)
    # The typed record reads back (and its header round-trips unchanged).
    typed = DecisionRecord.model_validate_json(text)
    assert typed.model.landmarks is not None and typed.model.landmarks.count == len(NEAR)
    assert json.loads(typed.model.model_dump_json()) == model


def test_more_landmarks_than_recorded_are_named_by_path_hash_and_count(
    coordinator: Any, tmp_path: Path
) -> None:
    cmap = a_map(0.0)
    extra = MAX_RECORDED_LANDMARKS + 10 - len(NEAR)
    path = landmarks_file(tmp_path, cmap, extra=extra)
    c = coordinator(cmap, landmarks=str(path), kinds=["relocation", "approx_localization"])
    c.robot("r1", 1, [[0.02, 0.0], [0.0, 0.02]])
    record = json.loads(c.decide())
    lm = record["model"]["landmarks"]
    assert "points" not in lm and lm["count"] == MAX_RECORDED_LANDMARKS + 10
    assert lm["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert recompute(record, cmap) >= 2
    # Another file under that path no longer matches the record.
    path.write_text(path.read_text(encoding="utf-8") + "\n", encoding="utf-8")
    with pytest.raises(AssertionError, match="not the same file"):
        recompute(record, cmap)


def test_an_operators_request_records_them_too(coordinator: Any, tmp_path: Path) -> None:
    cmap = a_map(0.0)
    c = coordinator(cmap, landmarks=str(landmarks_file(tmp_path, cmap)), threshold=1e9)
    c.robot("r1", 1, [[0.02, 0.0], [0.0, 0.02]])
    assert c.service.decisions.decide(0.0) is None  # nothing passes the threshold
    d = c.service.control.request_assist("r1", "approx_localization", None, "token:op")
    c.service.recorder._record(*c.service.decisions.to_record.get_nowait())
    text = c.store.record_text(d.id)
    assert text is not None
    record = json.loads(text)
    assert record["requested_by"] == "token:op" and record["model"]["landmarks"]["count"] == 3
    assert record["model"]["fix_cov"] == [list(r) for r in helper_fix_cov(c.settings, cmap)]
    assert recompute(record, cmap) >= 3


# --- without landmarks: as before ------------------------------------------------------------

#: A record of two kinds without landmarks, as written before ModelParams had fix_cov and
#: landmarks (captured from that code): byte for byte what is written now.
BEFORE = (
    '{"plan_id":"p1","strategy":"path_length","threshold":0.0,"map":"paper:0",'
    '"map_version":"v-1","model":{"kinds":["relocation","localization"],'
    '"localization_method":"exact","max_candidates":15,'
    '"helper":{"home":[0.0,0.0],"speed":5.0,"range":1000.0}},'
    '"choice":{"robot_id":"r1","kind":"relocation","step":4,"voa":0.5,"score":0.1},'
    '"policy_version":3,"requested_by":null,"robots":{"r1":{"plan":{"schema":"voa.plan/1",'
    '"robot_id":"r1","plan_id":"p1","waypoints":[[0.0,0.0],[5.0,0.0]],"step_length":1.0,'
    '"noise":{"frame":"world","q":[[0.2,0.0],[0.0,0.2]]},"speed":1.0},'
    '"belief":{"schema":"voa.belief/1","robot_id":"r1","plan_id":"p1","seq":3,"stamp":3.0,'
    '"step":2,"mean":[2.0,0.0],"cov":[[0.4,0.0],[0.0,0.4]],"correcting":false},'
    '"online_since":12.5,"table":{"id":"t-1","computed_at":10.0,"step":1,"seq":2,'
    '"cov":[[0.2,0.0],[0.0,0.2]],"method":"exact"},"kinds":{"relocation":{'
    '"expected_cost":4.5,"path_length":5.0,"candidates":[{"step":3,"flight_s":1.5,'
    '"voa":0.25,"score":0.05},{"step":4,"flight_s":2.0,"voa":0.5,"score":0.1}]},'
    '"localization":{"expected_cost":4.5,"path_length":5.0,"candidates":[]}},'
    '"current_step":2}}}'
)


def old_inputs() -> RobotInputs:
    return RobotInputs(
        plan=PlanMsg(
            robot_id="r1",
            plan_id="p1",
            waypoints=[(0.0, 0.0), (5.0, 0.0)],
            noise={"frame": "world", "q": ((0.2, 0.0), (0.0, 0.2))},
        ),
        belief=BeliefMsg(
            robot_id="r1",
            plan_id="p1",
            seq=3,
            stamp=3.0,
            step=2,
            mean=(2.0, 0.0),
            cov=((0.4, 0.0), (0.0, 0.4)),
        ),
        online_since=12.5,
        table=VoaTableRef(
            id="t-1", computed_at=10.0, step=1, seq=2, cov=((0.2, 0.0), (0.0, 0.2)), method="exact"
        ),
        kinds={
            "relocation": KindScores(
                expected_cost=4.5,
                path_length=5.0,
                candidates=(
                    CandidateScore(step=3, flight_s=1.5, voa=0.25, score=0.05),
                    CandidateScore(step=4, flight_s=2.0, voa=0.5, score=0.1),
                ),
            ),
            "localization": KindScores(expected_cost=4.5, path_length=5.0),
        },
    )


def test_without_landmarks_a_record_is_byte_for_byte_as_before() -> None:
    choice = Scored("r1", "relocation", 4, 0.5, 0.1)
    robots = robots_json([("r1", robot_fragment(old_inputs()), 2)])
    # As the service calls it now: R_h given, no landmarks; the kinds do not include §12.
    header = decision_record(
        CoordinatorSettings(), "v-1", "p1", choice, 3, fix_cov=((0.01, 0.0), (0.0, 0.01))
    )
    assert record_json(header, robots).decode() == BEFORE
    assert record_json(decision_record(CoordinatorSettings(), "v-1", "p1", choice, 3), robots) == (
        BEFORE.encode()
    )
    # And an old record reads as it always did, its new fields absent.
    old = DecisionRecord.model_validate_json(BEFORE)
    assert old.model.fix_cov is None and old.model.landmarks is None


def test_a_service_without_landmarks_records_neither(coordinator: Any) -> None:
    c = coordinator(a_map(0.0), kinds=["relocation", "localization"])
    assert c.service.shared.landmarks is None
    c.robot("r1", 1, [[0.02, 0.0], [0.0, 0.02]])
    record = json.loads(c.decide())
    assert list(record["model"]) == ["kinds", "localization_method", "max_candidates", "helper"]
    assert recompute(record, c.cmap) >= 2


def test_the_third_kind_without_landmarks_records_r_h_only(coordinator: Any) -> None:
    c = coordinator(a_map(0.0), kinds=["approx_localization"])
    c.robot("r1", 1, [[0.02, 0.0], [0.0, 0.02]])
    record = json.loads(c.decide())
    assert "landmarks" not in record["model"]
    assert record["model"]["fix_cov"] == [[0.01, 0.002], [0.002, 0.02]]
    assert recompute(record, c.cmap) >= 1


# --- the wire models ---------------------------------------------------------------------------


def test_landmarks_params_in_process_have_no_file_and_are_checked() -> None:
    lm = landmarks_params(Landmarks([[1.0, 2.0], [3.0, 4.0]]))
    assert lm.model_dump() == {"count": 2, "sensing": None, "points": ((1.0, 2.0), (3.0, 4.0))}
    many = landmarks_params(Landmarks(np.zeros((MAX_RECORDED_LANDMARKS + 1, 2))))
    assert many.model_dump() == {"count": MAX_RECORDED_LANDMARKS + 1, "sensing": None}
    with pytest.raises(ValidationError, match="2 landmark points for a count of 3"):
        LandmarksParams(count=3, points=((0.0, 0.0), (1.0, 1.0)))
    with pytest.raises(ValidationError):
        LandmarksParams(count=1, sha256="not-a-hash")
    helper = {"home": (0.0, 0.0), "speed": 1.0, "range": 10.0}
    base = {"kinds": ["approx_localization"], "localization_method": "exact", "max_candidates": 1}
    with pytest.raises(ValidationError, match="positive semi-definite"):
        ModelParams(**base, helper=helper, fix_cov=((-1.0, 0.0), (0.0, 1.0)))
    # A decision message with them decodes (the bus's and the store's path).
    record = decision_record(
        CoordinatorSettings(kinds=["approx_localization"]),
        "v",
        "p1",
        Scored("r1", "approx_localization", 4, 0.5, 0.1),
        fix_cov=((0.01, 0.0), (0.0, 0.01)),
        landmarks=lm,
    )
    msg = {
        "schema": "voa.decision/1",
        "id": "d-1",
        "robot_id": "r1",
        "kind": "approx_localization",
        "step": 4,
        "status": "proposed",
        "created_at": 0.0,
        "updated_at": 0.0,
        "record": json.loads(record.model_dump_json()),
    }
    from robots.wire.protocol import DecisionMsg

    got = decode(json.dumps(msg), DecisionMsg).record.model
    assert got.landmarks == lm and got.fix_cov == ((0.01, 0.0), (0.0, 0.01))
