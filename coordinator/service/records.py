"""Decision records as JSON, assembled from per-robot fragments.

A decision records every robot it considered — plan, belief, every candidate's raw and
normalised score (spec §10) — so with a thousand robots a record is about a megabyte.
Building that as Python objects and serialising it at decision time took tens of
milliseconds of interpreter time per decision, during which no belief got its VOA.  Instead
each robot's part is serialised once, when its scores are computed (a few microseconds
each with orjson), and a record is the join of those fragments plus, per robot, the step it
was at when the decision was made (``current_step``: the candidates it could still take are
those with a larger step).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import orjson

from coordinator.decide.scoring import KindScores
from coordinator.service.store import Decision


def robot_fragment(
    plan: dict[str, Any],
    belief: dict[str, Any],
    online_since: float,
    kinds: dict[str, KindScores],
    table: dict[str, Any] | None = None,
) -> bytes:
    """One robot's inputs and scores as a JSON object (without ``current_step``); ``table``
    names the VOA table the values came from (``VoaTable.describe()``)."""
    doc = {
        "plan": plan,
        "belief": belief,
        "online_since": online_since,
        "table": table,
        "kinds": {
            kind: {
                "expected_cost": ks.expected_cost,
                "path_length": ks.path_length,
                "candidates": [
                    {"step": st, "flight_s": f, "voa": v, "score": sc}
                    for st, f, v, sc in zip(ks.steps, ks.flight_s, ks.voa, ks.score, strict=True)
                ],
            }
            for kind, ks in kinds.items()
        },
    }
    return orjson.dumps(doc)


def robots_json(entries: Iterable[tuple[str, bytes, int]]) -> bytes:
    """``{"<id>": {...fragment, "current_step": n}, ...}`` from (id, fragment, step)."""
    parts = []
    for rid, fragment, current in entries:
        if not fragment.endswith(b"}"):
            raise ValueError(f"robot {rid}: no record fragment")
        parts.append(orjson.dumps(rid) + b":" + fragment[:-1] + b',"current_step":%d}' % current)
    return b"{" + b",".join(parts) + b"}"


def record_json(record: dict[str, Any], robots: bytes) -> bytes:
    """``record`` (which must not hold ``robots``) with the robots' JSON spliced in."""
    return _with_raw(record, "robots", robots)


def decision_json(d: Decision, schema: str, record: bytes | None = None) -> bytes:
    """``d`` as one JSON object with ``schema`` first — the message of the ``decisions`` key —
    and ``record`` (its record as JSON, from :func:`record_json`) in place of ``d.record``.
    orjson by hand: pydantic's own serialiser takes ~15 ms over a megabyte record."""
    doc = {
        "schema": schema,
        "id": d.id,
        "robot_id": d.robot_id,
        "kind": d.kind,
        "step": d.step,
        "status": d.status,
        "created_at": d.created_at,
        "updated_at": d.updated_at,
        "history": [h.model_dump() for h in d.history],
    }
    if record is None:
        return orjson.dumps(doc | {"record": d.record})
    return _with_raw(doc, "record", record)


def _with_raw(doc: dict[str, Any], key: str, raw: bytes) -> bytes:
    """``doc`` as JSON with ``key`` set to ``raw``, JSON already serialised, last."""
    if key in doc:
        raise ValueError(f"record already holds {key}")
    head = orjson.dumps(doc)
    key_json = orjson.dumps(key) + b":"
    return head[:-1] + (b"," if len(head) > 2 else b"") + key_json + raw + b"}"
