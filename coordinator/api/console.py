"""The web console: ``GET /`` serves the page, ``GET /console/<file>`` its script and style.

The files are package data (``coordinator/api/console/``: ``index.html``, ``console.js`` —
a plain ES module, no build step —, ``console.css``), read through importlib.resources, so an
installed wheel serves them from any directory.  Nothing here needs a token: the page itself
asks for one and sends it with every API call it makes (``Authorization: Bearer``); the data
it shows all come from routes that check it.  Nothing is fetched from elsewhere (the page
runs offline), which the Content-Security-Policy states too.

``GET /whoami`` (any valid token) tells the page who it is called by, so it shows the
operator's controls to operators only (the API refuses the others' writes anyway).
"""

from __future__ import annotations

from importlib import resources
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Response
from pydantic import BaseModel

from coordinator.api.auth import AUTH_RESPONSES, Principal, Role, require_viewer

#: The page's own files and their media types (nothing else is served from the folder).
FILES: dict[str, str] = {
    "index.html": "text/html; charset=utf-8",
    "console.js": "text/javascript; charset=utf-8",
    "console.css": "text/css; charset=utf-8",
}

#: Only this origin's scripts, styles and API; images also from blob: (the map image is
#: fetched with the token and drawn from a blob).
POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    # Small files, read fresh: a browser revalidates instead of running a stale script.
    "Cache-Control": "no-cache",
}


def console_file(name: str) -> bytes:
    """One of the console's files, from the installed package."""
    if name not in FILES:
        raise KeyError(name)
    return resources.files("coordinator.api").joinpath("console", name).read_bytes()


def _serve(name: str) -> Response:
    try:
        body = console_file(name)
    except (KeyError, FileNotFoundError):
        raise HTTPException(404, f"no console file {name!r}") from None
    return Response(body, media_type=FILES[name], headers=HEADERS)


router = APIRouter(include_in_schema=False)


@router.get("/")
def index() -> Response:
    return _serve("index.html")


@router.get("/console/{name}")
def asset(name: str) -> Response:
    return _serve(name)


class WhoAmI(BaseModel):
    """The caller: its role and the actor name the audit trail records for it."""

    role: Role
    actor: str


#: Routes of the console that need a token (the page's own files need none).
viewer = APIRouter(responses=AUTH_RESPONSES)


@viewer.get("/whoami")
async def whoami(principal: Annotated[Principal, Depends(require_viewer)]) -> WhoAmI:
    """Who this token is: ``{"role": "viewer"|"operator", "actor": "token:<id>"}``."""
    return WhoAmI(role=principal.role, actor=principal.actor)
