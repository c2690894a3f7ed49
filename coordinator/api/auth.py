"""Who may call the REST API: bearer tokens with a role, checked on every request.

A route (or a whole router, ``app.include_router(r, dependencies=[Depends(require_viewer)])``)
depends on :func:`require_viewer` or :func:`require_operator`; a handler that needs to know who
called takes the :class:`Principal` they return (``who: Annotated[Principal,
Depends(require_operator)]``; ``who.actor`` is what the audit trail records).

- no token, or one the store does not know or has revoked → 401 with ``WWW-Authenticate:
  Bearer`` and ``{"detail": "..."}`` (:class:`AuthError`);
- a valid token whose role is too small → 403, same body;
- with public read (``--public-read``), a request without a token passes the viewer check as
  the anonymous viewer (actor ``public``); a token given is still checked.

Each request looks its token up by hash (one indexed SELECT on the thread's WAL reader): a
token revoked by another process (``voa token revoke`` on the same database) is refused at
once.  The app's :class:`Authenticator` (``app.state.auth``) holds the repository and the
public-read flag; an app without one refuses every protected request (401).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel

from coordinator.service.tokens import Role, TokenRepository, TokenUsage

__all__ = [
    "AUTH_RESPONSES",
    "AuthError",
    "Authenticator",
    "Principal",
    "Role",
    "require_operator",
    "require_viewer",
]

#: Each role's rank: a role may do what every role of lower or equal rank may.
RANKS: dict[Role, int] = {"viewer": 0, "operator": 1}


@dataclass(frozen=True)
class Principal:
    """Who is calling: the token's id and role (``token_id`` None: anonymous public read)."""

    token_id: str | None
    role: Role

    @property
    def actor(self) -> str:
        return f"token:{self.token_id}" if self.token_id is not None else "public"

    def may(self, role: Role) -> bool:
        return RANKS[self.role] >= RANKS[role]


class AuthError(BaseModel):
    """The body of a 401 or 403."""

    detail: str


def _json_error(description: str) -> dict[str, Any]:
    # The schema is written out rather than given as ``model``: FastAPI files a model's
    # response under the route's own media type, so /metrics (text/plain) and /events
    # (text/event-stream) would document their JSON 401 as plain text or an event stream.
    schema = AuthError.model_json_schema()
    return {"description": description, "content": {"application/json": {"schema": schema}}}


#: The responses a protected route may give, for its OpenAPI entry
#: (``app.include_router(r, dependencies=[...], responses=AUTH_RESPONSES)``).
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: _json_error("no bearer token, or an unknown or revoked one"),
    403: _json_error("the token's role may not do this"),
}

_bearer = HTTPBearer(
    auto_error=False,
    description="An API token (`voa token create`); roles: viewer (reads), operator (writes).",
)
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


class Authenticator:
    """What the dependencies ask: who a presented token is (looked up in the store every time;
    its use noted for ``last_used``), and whether anonymous reads are allowed."""

    def __init__(
        self, tokens: TokenRepository, usage: TokenUsage | None = None, *, public_read: bool = False
    ) -> None:
        self.tokens = tokens
        self.usage = usage
        self.public_read = public_read

    def identify(self, secret: str) -> Principal | None:
        record = self.tokens.lookup(secret)
        if record is None:
            return None
        if self.usage is not None:
            self.usage.seen(record)
        return Principal(token_id=record.id, role=record.role)


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})


def _principal(
    request: Request, credentials: HTTPAuthorizationCredentials | None, *, anonymous: bool
) -> Principal:
    """The caller, or 401.  ``anonymous``: a request without a token may pass as the public
    viewer when public read is on (a write without one is asked for a token, 401, not 403)."""
    auth: Authenticator | None = getattr(request.app.state, "auth", None)
    if credentials is None:
        # A header that is there but is not "Bearer <token>" is refused, not read as absent.
        if request.headers.get("authorization"):
            raise _unauthorized("the Authorization header must be 'Bearer <token>'")
        if anonymous and auth is not None and auth.public_read:
            return Principal(token_id=None, role="viewer")
        raise _unauthorized("a bearer token is required (voa token create)")
    principal = auth.identify(credentials.credentials) if auth is not None else None
    if principal is None:
        raise _unauthorized("unknown or revoked token")
    return principal


# Async: the lookup is a microsecond query on the event loop's own reader connection, cheaper
# than the thread-pool hop a plain function would cost every request.
async def require_viewer(request: Request, credentials: Credentials) -> Principal:
    """Any valid token (or nobody, with public read)."""
    return _principal(request, credentials, anonymous=True)


async def require_operator(request: Request, credentials: Credentials) -> Principal:
    """A valid operator token."""
    principal = _principal(request, credentials, anonymous=False)
    if not principal.may("operator"):
        raise HTTPException(403, f"role {principal.role!r} may not do this; operator needed")
    return principal
