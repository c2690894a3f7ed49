"""Error answers in the shapes the OpenAPI document declares.

FastAPI declares every 422 as ``{"detail": [{"loc", "msg", "type", ...}]}`` (its
``HTTPValidationError``); a check a handler makes itself (two parameters that contradict each
other) must answer in that shape too, not with ``{"detail": "text"}``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from fastapi import Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse


def invalid(loc: Sequence[str | int], msg: str, value: Any = None) -> RequestValidationError:
    """A 422 for the parameter at ``loc`` (e.g. ``("query", "until")``), as FastAPI's own."""
    return RequestValidationError(
        [{"loc": tuple(loc), "msg": msg, "type": "value_error", "input": value}]
    )


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as their names: JSON has no NaN or infinity."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


async def validation_failed(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's 422, with inputs made JSON-safe: its own handler echoes a NaN sent in a body
    (``{"threshold": NaN}``) and then fails to serialise it, answering 500."""
    assert isinstance(exc, RequestValidationError)
    errors = _json_safe(jsonable_encoder(exc.errors()))
    return JSONResponse({"detail": errors}, status_code=422)
