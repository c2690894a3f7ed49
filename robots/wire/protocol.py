"""The wire contract of the fleet: key expressions and JSON messages (one place for both).

Every message is a JSON object carrying ``"schema": "<name>/<version>"`` and is published
with encoding ``application/json;<schema>``.  Keys live under a fleet prefix
(default ``voa/default``):

==============================  ===================  ========================================
key                             message              meaning
==============================  ===================  ========================================
``robots/<id>/plan``            :class:`PlanMsg`     waypoints, step length, noise, speed, plan id
``robots/<id>/belief``          :class:`BeliefMsg`   plan id, seq, stamp, step, mean, covariance
``robots/<id>/assist``          :class:`AssistMsg`   a decision's assistance (kind, step)
``robots/<id>/truth``           :class:`TruthMsg`    simulator ground truth, evaluation only
``decisions``                   :class:`DecisionMsg` each decision as made and as it changes
``drones/<id>``                 :class:`DroneMsg`    a drone's status (the coordinator's, 2 Hz)
``alive/robots/<id>``           liveliness token     the robot process is up
``alive/coordinator``           liveliness token     the coordinator is up
==============================  ===================  ========================================

Decoding never trusts the sender: oversized, malformed, unknown-schema, NaN/inf, wrongly
shaped or non-PSD messages raise :class:`ProtocolError` with a short machine-readable
``reason`` that the receiver counts.
"""

from __future__ import annotations

import json
import math
import re
from typing import Annotated, Any, ClassVar, Final, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from robots.model.motion import PSD_TOLERANCE

#: Largest payload accepted, in bytes (a 1000-waypoint plan is ~40 kB).
MAX_PAYLOAD = 64 * 1024
#: Largest decision message accepted: its record holds every robot considered, 1–3 kB each
#: (plan, belief, every candidate of every kind), so a thousand robots make 1–3 MB.
MAX_DECISION_PAYLOAD = 64 * 1024 * 1024
DEFAULT_FLEET = "voa/default"
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

RobotId = Annotated[str, Field(pattern=_ID.pattern)]
#: Plan and decision ids: opaque, non-empty, short.
Label = Annotated[str, Field(min_length=1, max_length=64)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = tuple[Finite, Finite]
Matrix = tuple[tuple[Finite, Finite], tuple[Finite, Finite]]
#: The kinds of assistance (§5 relocation, §6 localization, §12 approximate localization).
Kind = Literal["relocation", "localization", "approx_localization"]


def _absent(value: object) -> bool:
    """An optional field added later is left out when unset: such a message is written as
    before the field existed."""
    return value is None


class ProtocolError(ValueError):
    """A message that is refused; ``reason`` is the counter label."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _psd(matrix: Matrix, name: str) -> Matrix:
    # Closed form for 2×2 (every belief passes here: numpy's eigvalsh costs ~10× more).
    (a, b1), (b2, c) = matrix
    scale = max(abs(a), abs(b1), abs(b2), abs(c), 1e-300)
    if abs(b1 - b2) > PSD_TOLERANCE * scale:
        raise ValueError(f"{name} is not symmetric")
    b = 0.5 * (b1 + b2)
    smallest = 0.5 * (a + c) - math.hypot(0.5 * (a - c), b)
    if smallest < -PSD_TOLERANCE * scale:
        raise ValueError(f"{name} is not positive semi-definite")
    return matrix


class _Msg(BaseModel):
    # Dumped by alias everywhere (``"schema"``, also inside a decision record's plan and
    # belief), whoever serialises: ``encode``, FastAPI, ``model_dump_json``.
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, serialize_by_alias=True)
    #: Largest payload :func:`decode` accepts for this message, bytes.
    max_payload: ClassVar[int] = MAX_PAYLOAD


class NoiseMsg(_Msg):
    frame: Literal["world", "path"] = "world"
    q: Matrix

    @field_validator("q")
    @classmethod
    def _q_psd(cls, v: Matrix) -> Matrix:
        return _psd(v, "noise q")


class SensingMsg(_Msg):
    """A robot's landmark sensing (§11): a fix of covariance ``cov`` at every step whose
    planned point is within ``range`` of a landmark; ``range`` 0 senses nothing."""

    range: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    cov: Matrix

    @field_validator("cov")
    @classmethod
    def _cov_psd(cls, v: Matrix) -> Matrix:
        return _psd(v, "sensing cov")


def _false(value: object) -> bool:
    return value is False


class PlanMsg(_Msg):
    schema_: Literal["voa.plan/1"] = Field("voa.plan/1", alias="schema")
    robot_id: RobotId
    plan_id: Label
    waypoints: Annotated[list[Point], Field(min_length=2, max_length=1000)]
    step_length: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    noise: NoiseMsg
    #: Ground speed in m/s (one step takes step_length / speed seconds).
    speed: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    #: The robot's own landmark sensing; absent: the fleet's (the coordinator's landmarks
    #: file).  Optional so that senders written before it still validate.
    sensing: SensingMsg | None = Field(None, exclude_if=_absent)
    #: The robot takes a localization as the position the helper measured (the assist's
    #: ``fix``) rather than drawing its own: a ROS 2 robot's AMCL takes an ``initialpose``
    #: (docs/ros2.md).  Left out (false) for our simulated robots.
    measured_fix: bool = Field(False, exclude_if=_false)


class BeliefMsg(_Msg):
    schema_: Literal["voa.belief/1"] = Field("voa.belief/1", alias="schema")
    robot_id: RobotId
    plan_id: Label
    seq: Annotated[int, Field(ge=0)]
    #: Simulated time in seconds since the robot process started its clock.
    stamp: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    step: Annotated[int, Field(ge=0)]
    mean: Point
    cov: Matrix
    #: True while driving a corrective path after localization (the step does not advance).
    correcting: bool = False
    #: True when this belief includes a landmark fix taken at this step (§11).
    fixed: bool = Field(False, exclude_if=_false)
    #: The publishing process's run: new at every start of it.  A receiver refuses beliefs of
    #: a run it has seen replaced (a replay of an earlier run, whose plan id and sequence
    #: numbers may well repeat).  Optional so that senders written before it still validate.
    run_id: Label | None = Field(None, exclude_if=_absent)

    @field_validator("cov")
    @classmethod
    def _cov_psd(cls, v: Matrix) -> Matrix:
        return _psd(v, "belief covariance")


class AssistMsg(_Msg):
    schema_: Literal["voa.assist/1"] = Field("voa.assist/1", alias="schema")
    robot_id: RobotId
    decision_id: Label
    kind: Kind
    step: Annotated[int, Field(ge=1)]
    #: The plan the step refers to; a robot refuses an assist for another plan. Optional so
    #: that senders written before it still validate.
    plan_id: Label | None = None
    #: The robot's run (its beliefs' ``run_id``) the decision was made for; a robot refuses
    #: an assist for another run (one replayed from before it restarted).  Optional as above.
    run_id: Label | None = Field(None, exclude_if=_absent)
    #: approx_localization (§12): the helper's fix covariance R, required for that kind and
    #: refused for the others; ``fix`` the position the helper measured, for either kind of
    #: localization (absent for our simulated robots, which draw ``z = x_l + v`` against
    #: their true position; sent to a robot whose plan has ``measured_fix``).
    fix_cov: Matrix | None = Field(None, exclude_if=_absent)
    fix: Point | None = Field(None, exclude_if=_absent)

    @field_validator("fix_cov")
    @classmethod
    def _fix_cov_psd(cls, v: Matrix | None) -> Matrix | None:
        return None if v is None else _psd(v, "fix_cov")

    @model_validator(mode="after")
    def _fix_for_kind(self) -> AssistMsg:
        if self.kind == "approx_localization" and self.fix_cov is None:
            raise ValueError("approx_localization needs fix_cov (the helper's fix covariance)")
        if self.kind != "approx_localization" and self.fix_cov is not None:
            raise ValueError(f"fix_cov is for approx_localization, not {self.kind}")
        if self.kind == "relocation" and self.fix is not None:
            raise ValueError("fix is for localization, not relocation")
        return self


class TruthMsg(_Msg):
    schema_: Literal["voa.truth/1"] = Field("voa.truth/1", alias="schema")
    robot_id: RobotId
    plan_id: str
    seq: Annotated[int, Field(ge=0)]
    stamp: Finite
    step: Annotated[int, Field(ge=0)]
    position: Point
    executed_cost: Finite
    finished: bool = False


# --- decisions -------------------------------------------------------------------------------
#
# What the coordinator publishes on ``decisions`` (and stores, and serves over REST): each
# decision with its record, everything needed to recompute and explain it.

#: A decision's lifecycle (the coordinator's ``store.TRANSITIONS`` says which change is
#: allowed): ``proposed → dispatched → en_route → assisting → completed``, or ``failed`` /
#: ``cancelled`` before the end.
DecisionStatus = Literal[
    "proposed",
    "dispatched",
    "en_route",
    "assisting",
    "completed",
    "failed",
    "cancelled",
]
DECISION_SCHEMA: Final = "voa.decision/1"


class StatusChange(_Msg):
    status: DecisionStatus
    #: Unix seconds.
    at: float
    reason: str = ""
    #: Who made the change when it was a person's, through the API (``token:<id>``); empty
    #: for the service's own changes.
    by: str = ""


class CandidateScore(_Msg):
    """One candidate step of one kind: the helper's flight to its intercept, the raw VOA
    (spec §5–6, cost units) and the normalised score (spec §10; None where the strategy
    gives none; a non-finite score is written as null)."""

    step: int
    #: Seconds of flight from the helper to the intercept point.
    flight_s: float
    voa: float
    score: float | None = None


class KindScores(_Msg):
    """One kind's candidates of one robot, with the quantities the scores were normalised by:
    the expected unassisted cost of the rest of the plan and the plan's length (m)."""

    expected_cost: float
    path_length: float
    candidates: tuple[CandidateScore, ...] = ()


class VoaTableRef(_Msg):
    """Which VOA table a robot's values came from: its id, when it was computed (unix s) and
    the belief (``step``, ``seq``, ``cov`` in m²) it was computed from, by ``method``."""

    id: str
    computed_at: float
    step: int
    seq: int
    cov: Matrix
    method: str


class RobotInputs(_Msg):
    """One robot as a decision considered it: its plan and belief as received, when it came
    online (unix s), the table its VOA came from and its scores per kind."""

    plan: PlanMsg
    belief: BeliefMsg
    online_since: float
    table: VoaTableRef | None = None
    kinds: dict[Kind, KindScores]


class RobotRecord(RobotInputs):
    """:class:`RobotInputs` and the step the robot was at when the decision was made (its
    candidates with a larger step were open to the choice)."""

    current_step: int


class HelperParams(_Msg):
    """The configured helper: where it waits (map m), its speed (m/s), its out-and-back
    flight budget (m)."""

    home: Point
    speed: float
    range: float


#: A decision record writes the landmarks' positions when there are at most this many (40 kB
#: of JSON); a larger set is named by its file's path, SHA-256 and count only.
MAX_RECORDED_LANDMARKS = 1000
_RecordedPoints = Annotated[tuple[Point, ...], Field(max_length=MAX_RECORDED_LANDMARKS)]


class LandmarksParams(_Msg):
    """The landmarks the coordinator's VOA used (§11, ``--landmarks``): the file as given
    (``path``) and the SHA-256 of its bytes as read at start-up (both left out for landmarks
    given in process, without a file), how many there are, the fleet's ``sensing`` (what a
    plan without its own gets; null: the file has none, and such a plan gets no fix) and, for
    at most :data:`MAX_RECORDED_LANDMARKS`, their ``points`` — all in the map's own frame, as
    the engine used them (the file's are turned into a rotated map's frame)."""

    path: str | None = Field(None, exclude_if=_absent)
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] | None = Field(
        None, exclude_if=_absent
    )
    count: Annotated[int, Field(ge=0)]
    sensing: SensingMsg | None = None
    points: _RecordedPoints | None = Field(None, exclude_if=_absent)

    @model_validator(mode="after")
    def _points_counted(self) -> LandmarksParams:
        if self.points is not None and len(self.points) != self.count:
            raise ValueError(f"{len(self.points)} landmark points for a count of {self.count}")
        return self


class ModelParams(_Msg):
    kinds: list[Kind]
    localization_method: str
    max_candidates: int
    helper: HelperParams
    #: The helper's fix covariance R_h of approx_localization (§12) in the map's own frame, as
    #: the engine used it; written when that kind is among ``kinds``, left out otherwise.
    fix_cov: Matrix | None = Field(None, exclude_if=_absent)
    #: The landmarks the VOA used (§11); left out without ``--landmarks``.
    landmarks: LandmarksParams | None = Field(None, exclude_if=_absent)

    @field_validator("fix_cov")
    @classmethod
    def _fix_cov_psd(cls, v: Matrix | None) -> Matrix | None:
        return None if v is None else _psd(v, "fix_cov")


class Choice(_Msg):
    """The candidate chosen: robot, kind, step, its VOA and score."""

    robot_id: RobotId
    kind: Kind
    step: int
    voa: float
    score: float | None


class PlannedVisit(_Msg):
    """One assist of a drone's planned flight (docs/model.md §13): the candidate, its score
    and VOA, and when (seconds after the decision, the robot's clock) the robot reaches it."""

    robot_id: RobotId
    kind: Kind
    step: int
    voa: float
    score: float | None
    time_s: float
    #: A second assist: the step of the robot's relocation it follows (valued from the
    #: belief that leaves); left out for a first assist.
    after: int | None = Field(None, exclude_if=_absent)


class FlightPlanParams(_Msg):
    """The flight plan a decision belongs to (§13): its drone's planned ``sequence`` (this
    decision's assist first), the planner's ``objective`` over every drone, the ``greedy``
    alternative's (today's choice applied one drone at a time) it was compared with, the
    ``solver`` (milp: proven optimal when ``optimal``; heuristic), and the instance's size."""

    sequence: list[PlannedVisit]
    objective: float
    greedy_objective: float
    solver: str
    optimal: bool
    drones: int
    candidates: int
    elapsed_s: float


class Outcome(_Msg):
    """What a completed assist realised (from the robot's truth, evaluation only) beside the
    VOA predicted for it; fields are null until known."""

    predicted_voa: float | None = None
    executed_cost_at_assist: float | None = None
    truth_step_at_assist: int | None = None
    executed_cost: float | None = None
    finished: bool = False


class DecisionRecord(_Msg):
    """A decision's inputs and choice: the plan it is for, the normalisation (spec §10
    ``strategy``) and ``threshold``, the map and its version, the model's parameters, the
    choice, the policy version, who requested it (if anyone), every robot considered
    (``robots``, by id; it stays last: ``records`` splices it in) and, once a completed
    assist has one, its ``outcome`` (left out until then)."""

    plan_id: Label
    strategy: str
    threshold: float
    map: str
    map_version: str
    model: ModelParams
    choice: Choice
    #: The decision policy's version it was made under (``GET /policy``).
    policy_version: int | None = None
    #: Who asked for it, when an operator did (``POST /robots/{id}/assist``); None when the
    #: service chose it.
    requested_by: str | None = None
    #: The drone that flies it (``d1``, ``d2``, …; left out without a drone).
    drone_id: Label | None = Field(None, exclude_if=_absent)
    #: The planned flight it belongs to (left out for an operator's request).
    flight: FlightPlanParams | None = Field(None, exclude_if=_absent)
    robots: dict[RobotId, RobotRecord] = Field(default_factory=dict)
    outcome: Outcome | None = Field(default=None, exclude_if=_absent)


class Decision(_Msg):
    """One decision: what it assigns, its status now and every status it went through."""

    id: Label
    robot_id: RobotId
    kind: Kind
    step: int
    status: DecisionStatus
    #: Unix seconds.
    created_at: float
    updated_at: float
    record: DecisionRecord
    history: list[StatusChange] = Field(default_factory=list)

    @property
    def drone_id(self) -> str | None:
        """The drone flying it, as its record says (None: no drone)."""
        return self.record.drone_id


class DecisionMsg(Decision):
    """A :class:`Decision` on the ``decisions`` key: published when it is made and at every
    change of status, history or outcome."""

    max_payload: ClassVar[int] = MAX_DECISION_PAYLOAD
    schema_: Literal["voa.decision/1"] = Field(DECISION_SCHEMA, alias="schema")


# --- drones ----------------------------------------------------------------------------------
#
# What the coordinator publishes on ``drones/<id>`` about each drone it flies: the body of
# ``GET /drones/{id}`` less what only the REST API needs (url, link error, availability).


class DronePosition(_Msg):
    """Where the drone is: map metres, ``alt`` above home."""

    x: Finite
    y: Finite
    alt: Finite


class DroneHome(_Msg):
    """Where it lands and charges, map metres (the vehicle's HOME_POSITION)."""

    x: Finite
    y: Finite


class DroneJob(_Msg):
    """The decision it flies and how far it is (the dispatcher's phase)."""

    decision_id: Label
    robot_id: RobotId
    kind: Kind
    step: int
    phase: str


class DroneMsg(_Msg):
    """One drone's status on ``drones/<id>``, from the coordinator at about 2 Hz while it
    flies one: its link, mode, arming, position, battery and job; ``home`` and ``charging``
    once its home is known; fields the vehicle has not reported are null."""

    schema_: Literal["voa.drone/1"] = Field("voa.drone/1", alias="schema")
    #: ``d1``, ``d2``, … in ``--mavlink`` order.
    id: RobotId
    link: bool
    mode: str | None = None
    armed: bool | None = None
    position: DronePosition | None = None
    battery_pct: Finite | None = None
    job: DroneJob | None = None
    home: DroneHome | None = None
    #: Landed at home below the recharge level: charging to full before its next job.
    charging: bool | None = None
    #: Unix seconds of the coordinator's clock when it was read.
    stamp: Finite


M = TypeVar("M", bound=_Msg)
SCHEMAS: dict[str, type[_Msg]] = {
    "voa.plan/1": PlanMsg,
    "voa.belief/1": BeliefMsg,
    "voa.assist/1": AssistMsg,
    "voa.truth/1": TruthMsg,
    DECISION_SCHEMA: DecisionMsg,
    "voa.drone/1": DroneMsg,
}


def encode(msg: _Msg) -> bytes:
    return msg.model_dump_json(by_alias=True).encode()


def encoding_of(msg: _Msg | str) -> str:
    """The Zenoh encoding string for a message (or a schema name)."""
    schema = msg if isinstance(msg, str) else msg.schema_  # type: ignore[attr-defined]
    return f"application/json;{schema}"


def decode(payload: bytes | str, expected: type[M]) -> M:
    """Parse and validate one message of type ``expected``; raise ProtocolError."""
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > expected.max_payload:
        raise ProtocolError("oversized", f"{len(raw)} bytes > {expected.max_payload}")
    try:
        doc: Any = json.loads(raw, parse_constant=_refuse_constant)
    except _NonFinite as exc:
        raise ProtocolError("non_finite", str(exc)) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ProtocolError("malformed", f"not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ProtocolError("malformed", "not a JSON object")
    schema = doc.get("schema")
    wanted = expected.model_fields["schema_"].default
    if schema != wanted:
        raise ProtocolError("unknown_schema", f"schema {schema!r}, expected {wanted!r}")
    try:
        return expected.model_validate(doc)
    except ValidationError as exc:
        first = exc.errors()[0]
        text = f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
        if "semi-definite" in text or "symmetric" in text:
            reason = "non_psd"
        elif first["type"] == "finite_number":
            reason = "non_finite"
        else:
            reason = "invalid"
        raise ProtocolError(reason, text) from None


class _NonFinite(ValueError):
    pass


def _refuse_constant(name: str) -> float:
    raise _NonFinite(f"{name} is not a finite number")


class Keys:
    """Key expressions of one fleet."""

    def __init__(self, fleet: str = DEFAULT_FLEET) -> None:
        fleet = fleet.strip("/")
        if not fleet or any(c in fleet for c in "*$?#"):
            raise ValueError(f"bad fleet prefix {fleet!r}")
        self.fleet = fleet

    def plan(self, robot_id: str) -> str:
        return f"{self.fleet}/robots/{robot_id}/plan"

    def belief(self, robot_id: str) -> str:
        return f"{self.fleet}/robots/{robot_id}/belief"

    def assist(self, robot_id: str) -> str:
        return f"{self.fleet}/robots/{robot_id}/assist"

    def truth(self, robot_id: str) -> str:
        return f"{self.fleet}/robots/{robot_id}/truth"

    def all_plans(self) -> str:
        return f"{self.fleet}/robots/*/plan"

    def all_beliefs(self) -> str:
        return f"{self.fleet}/robots/*/belief"

    def all_truths(self) -> str:
        return f"{self.fleet}/robots/*/truth"

    @property
    def decisions(self) -> str:
        return f"{self.fleet}/decisions"

    def drone(self, drone_id: str) -> str:
        return f"{self.fleet}/drones/{drone_id}"

    def all_drones(self) -> str:
        return f"{self.fleet}/drones/*"

    def alive_robot(self, robot_id: str) -> str:
        return f"{self.fleet}/alive/robots/{robot_id}"

    def all_alive_robots(self) -> str:
        return f"{self.fleet}/alive/robots/*"

    @property
    def alive_coordinator(self) -> str:
        return f"{self.fleet}/alive/coordinator"

    def robot_of(self, key: str) -> str | None:
        """The robot id in a ``.../robots/<id>/...`` or ``alive/robots/<id>`` key."""
        parts = str(key).split("/")
        for i, part in enumerate(parts[:-1]):
            if part == "robots" and _ID.match(parts[i + 1]):
                return parts[i + 1]
        return None
