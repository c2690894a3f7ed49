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

from coordinator.scoring import KindScores


def robot_fragment(
    plan: dict[str, Any],
    belief: dict[str, Any],
    online_since: float,
    kinds: dict[str, KindScores],
) -> bytes:
    """One robot's inputs and scores as a JSON object (without ``current_step``)."""
    doc = {
        "plan": plan,
        "belief": belief,
        "online_since": online_since,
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
    if "robots" in record:
        raise ValueError("record already holds robots")
    head = orjson.dumps(record)
    return head[:-1] + (b',"robots":' if len(head) > 2 else b'"robots":') + robots + b"}"
