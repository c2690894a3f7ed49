"""What a ``voa robot`` process simulates: its robots and its map.

A scenario file is JSON or YAML (by extension: ``.json``, ``.yaml``/``.yml``)::

    map: maps/site.npy          # optional; relative to this file; or paper:SEED, floorplan:SEED
    robots:
      - id: r1
        waypoints: [[10, 10], [60, 70]]   # metres, in the map file's frame (see below)
        step_length: 1.0                  # metres per step (default 1)
        noise: {delta_sigma: 0.2}         # m² per step; or {q: [[a, b], [b, c]], frame: world|path}
        speed: 1.0                        # m/s of simulated time (default 1)
        start_delay: 0.0                  # simulated seconds before the first step (default 0)
        sensing: {range: 2.0, cov: [0.01, 0.0, 0.01]}   # optional (§11): this robot's own

With a rotated ROS map (origin yaw ≠ 0) the waypoints, a world-frame ``q`` and a sensing
``cov`` are turned into the map's own frame (``CostMap.yaw``), the frame of every coordinate
the robots publish.

Landmarks (§11) come from a separate file (``voa robot --landmarks``,
:func:`robots.model.sensing.load_landmarks`: positions in the map file's frame and the fleet's
``sensing``). A robot's ``sensing`` (range m, ``cov`` ``[xx, xy, yy]`` m²) overrides the
fleet's; a step whose planned point is within ``range`` of a landmark gets a fix of
covariance ``cov``. A robot given landmarks or its own sensing says so on its plan
(``PlanMsg.sensing``; range 0 with a zero ``cov`` when it senses nothing) and its plan id
covers it; any other robot's plan and plan id are what they were before landmarks existed.

Without a file, :func:`generated_scenario` gives ``N`` robots ``r1…rN`` on the paper's
straight paths (spec §9) with ΔΣ = 0.2 m²; :func:`free_space_scenario` gives them random
paths inside any map's free space (``voa demo --map``).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robots.model.costmap import CostMap, MapError
from robots.model.motion import MotionNoise, Plan
from robots.model.sensing import Landmarks, Sensing, SensingSpec, plan_fixes
from robots.sim.simulator import SimRobot
from robots.wire.protocol import Matrix, NoiseMsg, PlanMsg, Point, RobotId, SensingMsg

#: The default map: the paper's random map for seed 0 (as example:paper_map_seed0).
DEFAULT_MAP = "paper:0"
PAPER_DELTA_SIGMA = 0.2


class ScenarioError(ValueError):
    """A scenario file or map that cannot be used; the message names the problem."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NoiseSpec(_Spec):
    """Either ``delta_sigma`` (isotropic, m² per step) or ``q`` with its ``frame``."""

    delta_sigma: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    q: Matrix | None = None
    frame: Literal["world", "path"] = "world"

    @model_validator(mode="after")
    def _one_of(self) -> NoiseSpec:
        if (self.delta_sigma is None) == (self.q is None):
            raise ValueError("noise needs exactly one of delta_sigma or q")
        return self

    def model(self) -> MotionNoise:
        if self.delta_sigma is not None:
            return MotionNoise.isotropic(self.delta_sigma)
        return MotionNoise(np.asarray(self.q, dtype=np.float64), frame=self.frame)


class RobotSpec(_Spec):
    id: RobotId
    waypoints: Annotated[list[Point], Field(min_length=2, max_length=1000)]
    step_length: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    noise: NoiseSpec = NoiseSpec(delta_sigma=PAPER_DELTA_SIGMA)
    speed: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    start_delay: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    #: This robot's landmark sensing (§11), over the landmarks file's.
    sensing: SensingSpec | None = None


class Scenario(_Spec):
    map: str | None = None
    robots: Annotated[list[RobotSpec], Field(min_length=1)]

    @model_validator(mode="after")
    def _unique_ids(self) -> Scenario:
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be unique, got {ids}")
        return self


def load_scenario(path: str | Path) -> tuple[Scenario, Path]:
    """Read a scenario file; returns it and the folder its relative map path starts from."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        doc = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
        return Scenario.model_validate(doc), p.parent
    except (OSError, ValueError, yaml.YAMLError) as exc:
        first = exc.errors()[0] if isinstance(exc, ValidationError) else None
        detail = f"{'.'.join(map(str, first['loc']))}: {first['msg']}" if first else str(exc)
        raise ScenarioError(f"{p}: {detail}") from None


def generated_scenario(count: int, seed: int) -> Scenario:
    """``count`` robots ``r1…r<count>`` on the paper's straight paths (10a, 10b) → (10c, 10d),
    a, b ∈ {1, 2}, c, d ∈ {6, 7}: the 16 paths in an order shuffled by ``seed``, so up to 16
    robots get distinct paths (more repeat them)."""
    if count < 1:
        raise ScenarioError(f"--robots needs at least one robot, got {count}")
    paths = [
        ((10.0 * a, 10.0 * b), (10.0 * c, 10.0 * d))
        for a in (1, 2)
        for b in (1, 2)
        for c in (6, 7)
        for d in (6, 7)
    ]
    order = np.random.default_rng(seed).permutation(len(paths))
    robots = [
        RobotSpec(id=f"r{i + 1}", waypoints=list(paths[order[i % len(paths)]]))
        for i in range(count)
    ]
    return Scenario(robots=robots)


def free_space_scenario(
    cmap: CostMap,
    count: int,
    seed: int,
    *,
    length_m: float,
    step_length: float,
    noise_per_m: float = PAPER_DELTA_SIGMA,
    map_spec: str | None = None,
) -> Scenario:
    """``count`` robots ``r1…r<count>`` on random waypoint paths ``length_m`` long inside
    the free space of ``cmap`` (``mapgen.free_space_path``; robot ``i``'s path from seed
    ``[seed, i]``), ``step_length`` metres per step and isotropic noise of ``noise_per_m``
    m² per metre driven (the paper's ΔΣ = 0.2 per 1 m step; 0.05 per 0.25 m step).
    Waypoints are written in the map file's frame, as a scenario file holds them."""
    from robots.model.mapgen import FreeSpace

    if count < 1:
        raise ScenarioError(f"--robots needs at least one robot, got {count}")
    try:
        space = FreeSpace.of(cmap)
        paths = [space.path(np.random.default_rng([seed, i]), length_m) for i in range(count)]
    except MapError as exc:
        raise ScenarioError(f"no robot paths on this map: {exc}") from None
    noise = NoiseSpec(delta_sigma=noise_per_m * step_length)
    robots = [
        RobotSpec(
            id=f"r{i + 1}",
            waypoints=[(float(x), float(y)) for x, y in cmap.from_map_frame(path)],
            step_length=step_length,
            noise=noise,
        )
        for i, path in enumerate(paths)
    ]
    return Scenario(map=map_spec, robots=robots)


def load_cost_map(spec: str, base: Path | None = None) -> CostMap:
    """A cost map from a file (.npy, .csv, ROS .yaml; relative to ``base`` if given), a
    bundled ``example:NAME``, or ``paper:SEED`` / ``floorplan:SEED[:WxH]`` (generated)."""
    from robots.model.mapfiles import is_named, load_map

    path: str | Path = spec
    if base is not None and not is_named(spec) and not Path(spec).is_absolute():
        path = base / spec
    try:
        return load_map(path)
    except MapError as exc:
        raise ScenarioError(str(exc)) from None


def build_robots(
    scenario: Scenario, cmap: CostMap, seed: int, landmarks: Landmarks | None = None
) -> list[SimRobot]:
    """One :class:`SimRobot` per robot spec; robot ``i`` draws from child ``i`` of ``seed``
    (so adding robots at the end leaves earlier robots' noise unchanged).

    ``landmarks`` are in ``cmap``'s own frame (``load_landmarks(path, cmap)`` turns a rotated
    map's). Each robot takes its fixes from them with its own ``sensing`` if the spec has one,
    else the landmarks file's (§11, :func:`~robots.model.sensing.plan_fixes`)."""
    children = np.random.SeedSequence([seed, 1]).spawn(len(scenario.robots))
    robots = []
    for spec, child in zip(scenario.robots, children, strict=True):
        # Waypoints and a world-frame Q are in the map file's frame; a rotated map is used
        # in its own (identity for unrotated maps), so the whole fleet shares that frame.
        plan = Plan.from_waypoints(cmap.to_map_frame(spec.waypoints), spec.step_length)
        noise = spec.noise.model()
        if noise.frame == "world" and cmap.yaw != 0.0:
            noise = MotionNoise(cmap.cov_to_map_frame(noise.q), frame="world")
        sensing = sensing_of(spec, cmap, landmarks)
        robots.append(
            SimRobot(
                spec.id,
                plan,
                noise,
                cmap,
                seed=child,
                plan_id=plan_id_of(spec, sensing),
                speed=spec.speed,
                start_delay=spec.start_delay,
                fixes=plan_fixes(plan, landmarks, sensing),
                sensing=sensing,
            )
        )
    return robots


#: What a robot given landmarks without any sensing senses: nothing.
NO_SENSING = Sensing(0.0, np.zeros((2, 2)))


def sensing_of(spec: RobotSpec, cmap: CostMap, landmarks: Landmarks | None) -> Sensing | None:
    """A robot's sensing in ``cmap``'s frame: its own, else the landmarks file's, else
    :data:`NO_SENSING` when there are landmarks; ``None`` (nothing said of it) when neither
    the robot nor a landmarks file has any."""
    if spec.sensing is not None:
        own = spec.sensing.model()
        if cmap.yaw == 0.0:
            return own
        return Sensing(own.range, cmap.cov_to_map_frame(own.cov))
    if landmarks is None:
        return None
    return landmarks.sensing or NO_SENSING


def plan_id_of(spec: RobotSpec, sensing: Sensing | None = None) -> str:
    """A plan id that changes whenever the plan does (a content hash): the plan's fields and,
    for a robot that reports one, its ``sensing`` (as :func:`sensing_of` gives it)."""
    doc = spec.model_dump(include={"waypoints", "step_length", "noise", "speed"})
    if sensing is not None:
        doc["sensing"] = {"range": sensing.range, "cov": _matrix(sensing.cov)}
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]
    return f"{spec.id}-{digest}"


def _matrix(a: np.ndarray) -> Matrix:
    return ((float(a[0, 0]), float(a[0, 1])), (float(a[1, 0]), float(a[1, 1])))


def plan_message(robot: SimRobot) -> PlanMsg:
    """The wire form of a robot's plan; ``sensing`` only when the robot reports one."""
    sensing = robot.sensing
    return PlanMsg(
        schema="voa.plan/1",
        robot_id=robot.robot_id,
        plan_id=robot.plan_id,
        waypoints=[(float(x), float(y)) for x, y in robot.plan.waypoints],
        step_length=robot.plan.step_length,
        noise=NoiseMsg(frame=robot.noise.frame, q=_matrix(robot.noise.q)),
        speed=robot.speed,
        sensing=None
        if sensing is None
        else SensingMsg(range=sensing.range, cov=_matrix(sensing.cov)),
        measured_fix=False,  # it draws its own fix (robots/sim/simulator.py)
    )
