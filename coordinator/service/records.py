"""Decision records as JSON, assembled from per-robot fragments.

A decision records every robot it considered — plan, belief, every candidate's raw and
normalised score (spec §10) — so with a thousand robots a record is one to three megabytes.
Building that as one object and serialising it at decision time took tens of milliseconds
of interpreter time per decision, during which no belief got its VOA.  Instead each robot's
part is serialised once, when its scores are computed (:func:`robot_fragment`: the wire
contract's :class:`~robots.wire.protocol.RobotInputs`, dumped by pydantic's serialiser), and a
record is the join of those fragments plus, per robot, the step it was at when the decision
was made (``current_step``, which makes each one a
:class:`~robots.wire.protocol.RobotRecord`: the candidates it could still take are those with
a larger step).  The shapes are the models' own; only the joins are done by hand here.

The service never turns that JSON back into objects: the decisions it holds carry the
record's header (``record.robots`` empty), and a whole decision, for the bus or REST, is the
stored text spliced into the header's JSON (:func:`decision_json`, :func:`whole_json`).
"""

from __future__ import annotations

from collections.abc import Iterable

import orjson

from robots.wire.protocol import DECISION_SCHEMA, Decision, DecisionRecord, RobotInputs

#: How a :class:`~robots.wire.protocol.DecisionMsg` opens: its schema first.
_SCHEMA_FIRST = b'{"schema":"%s",' % DECISION_SCHEMA.encode()
#: The field :class:`~robots.wire.protocol.RobotRecord` adds to a fragment, as JSON.
_CURRENT_STEP = b',"current_step":'
#: What a record's header leaves out: the robots are spliced in, the outcome is kept apart
#: (the store holds it in a column of its own).
_NOT_IN_HEADER = {"robots", "outcome"}


def robot_fragment(inputs: RobotInputs) -> bytes:
    """One robot's inputs and scores as a JSON object (without ``current_step``)."""
    return inputs.model_dump_json().encode()


def robots_json(entries: Iterable[tuple[str, bytes, int]]) -> bytes:
    """``{"<id>": {...fragment, "current_step": n}, ...}`` from (id, fragment, step): the
    ``robots`` of a :class:`~robots.wire.protocol.DecisionRecord`."""
    parts = []
    for rid, fragment, current in entries:
        if not fragment.endswith(b"}"):
            raise ValueError(f"robot {rid}: no record fragment")
        parts.append(orjson.dumps(rid) + b":" + fragment[:-1] + _CURRENT_STEP + b"%d}" % current)
    return b"{" + b",".join(parts) + b"}"


def header_json(record: DecisionRecord) -> bytes:
    """``record`` without its robots and outcome, as JSON: what the service works with."""
    return record.model_dump_json(exclude=_NOT_IN_HEADER).encode()


def record_json(record: DecisionRecord, robots: bytes) -> bytes:
    """``record`` (which must not hold robots yet) without its outcome, with the robots'
    JSON (:func:`robots_json`) spliced in: the record as the store keeps it, which begins
    with its :func:`header_json`."""
    if record.robots:
        raise ValueError("record already holds robots")
    return _with_raw(header_json(record), "robots", robots)


def whole_json(d: Decision, record: bytes) -> bytes:
    """``d`` as JSON with ``record`` — its whole record as stored (:func:`record_json`) — in
    place of ``d.record``, and ``d``'s outcome, if it has one, added to it."""
    return _whole(d, record, b"{")


def decision_json(d: Decision, record: bytes) -> bytes:
    """``d`` as its :class:`~robots.wire.protocol.DecisionMsg`, the message of the
    ``decisions`` key: :func:`whole_json` with ``schema`` first."""
    return _whole(d, record, _SCHEMA_FIRST)


def _whole(d: Decision, record: bytes, opening: bytes) -> bytes:
    if d.record.outcome is not None:
        record = _with_raw(record, "outcome", d.record.outcome.model_dump_json().encode())
    head = opening + d.model_dump_json(exclude={"record"}).encode()[1:]
    return _with_raw(head, "record", record)


def _with_raw(head: bytes, key: str, raw: bytes) -> bytes:
    """The JSON object ``head`` with ``key`` set to ``raw``, JSON already serialised, last."""
    key_json = orjson.dumps(key) + b":"
    return head[:-1] + (b"," if len(head) > 2 else b"") + key_json + raw + b"}"
