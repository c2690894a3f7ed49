"""The ``voa ros2-adapter`` configuration file: which ROS 2 robots it serves and how.

YAML (or JSON), one entry per robot::

    robots:
      - id: tb3_1                 # its id in our fleet
        namespace: /tb3_1         # its ROS namespace ("" or "/": none)
        domain: 0                 # ROS_DOMAIN_ID
        distro: jazzy             # humble | jazzy | kilted (type hashes differ)
        node: amcl                # the node whose liveliness token says the robot is up
        step_length: 0.25         # metres per step of our plan (the Nav2 path is resampled)
        speed: 0.26               # m/s along the path (a step takes step_length / speed s)
        q: [0.0025, 0.0, 0.0025]  # motion noise per step, m² (xx, xy, yy)
        topics: {plan: plan, pose: amcl_pose, initialpose: initialpose}
        accept_relocation: false  # see docs/ros2.md

Topic names without a leading ``/`` are relative to the namespace.  Everything but ``id`` and
``q`` has the default shown.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from robots.ros2.distros import Distro
from robots.wire.protocol import RobotId


class ConfigFileError(ValueError):
    """A configuration file that cannot be used; the message says where and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Topics(_Strict):
    plan: str = "plan"
    pose: str = "amcl_pose"
    initialpose: str = "initialpose"


class Ros2Robot(_Strict):
    id: RobotId
    namespace: str = ""
    domain: Annotated[int, Field(ge=0, le=232)] = 0
    distro: Distro = "jazzy"
    node: Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")] = "amcl"
    step_length: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 0.25
    speed: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 0.26
    q: tuple[float, float, float]
    topics: Topics = Topics()
    #: Relocation means someone puts the robot back on its plan at step l; the adapter then
    #: tells AMCL it is there (initialpose at p_l, zero covariance).  Off: refused.
    accept_relocation: bool = False
    #: How far (m) the pose may be from the plan for the progress to move on, and how many
    #: steps ahead the nearest step is looked for.
    progress_tolerance_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    progress_window: Annotated[int, Field(ge=1, le=100_000)] = 40
    #: A new Nav2 path replaces the plan only when it leaves the current one by more than
    #: this (m) or ends elsewhere: Nav2 re-plans about once a second, and each new plan
    #: would cost the robot its VOA table.
    replan_tolerance_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 0.5
    #: Variance (rad²) of the yaw in the initialpose the adapter sends (AMCL's own default
    #: spread for a set pose is about (π/12)²).
    initialpose_yaw_var: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.068

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, v: str) -> str:
        v = v.strip()
        if v in ("", "/"):
            return ""
        if not v.startswith("/"):
            v = "/" + v
        if v.endswith("/") or "//" in v:
            raise ValueError(f"namespace {v!r}: no trailing or double slash")
        return v

    @field_validator("q")
    @classmethod
    def _q_psd(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        from robots.model.sensing import as_cov

        as_cov(v, "noise q")  # a ValueError naming what is wrong
        return v

    def topic(self, name: str) -> str:
        """The fully qualified name of topic ``name`` (relative names join the namespace)."""
        return name if name.startswith("/") else f"{self.namespace}/{name}"


class AdapterConfig(_Strict):
    robots: Annotated[list[Ros2Robot], Field(min_length=1)]

    @field_validator("robots")
    @classmethod
    def _distinct(cls, v: list[Ros2Robot]) -> list[Ros2Robot]:
        ids = [r.id for r in v]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"robot ids must be distinct: {', '.join(dup)} repeated")
        return v


def load_config(path: str | Path) -> AdapterConfig:
    """The configuration in ``path`` (YAML or JSON); ConfigFileError naming the file and the
    field when it cannot be used."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigFileError(f"{p}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text) if p.suffix == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        raise ConfigFileError(f"{p}: not valid {p.suffix[1:] or 'YAML'}: {exc}") from None
    try:
        return AdapterConfig.model_validate(doc)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise ConfigFileError(f"{p}: {where}: {first['msg']}") from None
