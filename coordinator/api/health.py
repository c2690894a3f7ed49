"""``GET /health``: the one route open to everyone (container probes call it without a token)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel

from coordinator.service.core import Service
from coordinator.service.store import Store


class Health(BaseModel):
    ok: bool
    bus_connected: bool
    store_open: bool
    robots_online: int
    #: ``standby``: another coordinator on the same store leads; this one serves reads.
    role: Literal["active", "standby"] = "active"
    #: The active coordinator's REST URL (this one's, when active; None: not known yet).
    active_url: str | None = None


router = APIRouter()


@router.get("/health", responses={503: {"model": Health, "description": "not healthy"}})
async def health(request: Request, response: Response) -> Health:
    """200 when the bus reaches a router and the store is open, else 503 (same body)."""
    service: Service = request.app.state.service
    store: Store = request.app.state.store
    ok = service.connected and store.is_open
    if not ok:
        response.status_code = 503
    # Only a standby asks the store who leads: the active one is this process.
    leader = service.leadership.leader() if service.standby else None
    active_url = service.leadership.url if not service.standby else leader.url if leader else None
    return Health(
        ok=ok,
        bus_connected=service.connected,
        store_open=store.is_open,
        robots_online=service.online_count(),
        role="standby" if service.standby else "active",
        active_url=active_url,
    )
