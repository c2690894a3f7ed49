"""The REST face of the coordinator, assembled in one place.

:func:`create_app` builds the FastAPI app; its lifespan enters the store and the service (which
opens the bus session and starts the worker) as context managers, so a test — or uvicorn —
starts and stops the whole coordinator cleanly.  The routes live in one module per concern
(``reads``: robots, decisions, drone, metrics), each an ``APIRouter`` included here.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from coordinator.api.metrics import metrics_registry
from coordinator.api.reads import router as reads
from coordinator.service.core import Service
from coordinator.service.shared import Dispatcher
from coordinator.service.store import Store
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap


def create_app(
    settings: CoordinatorSettings, cmap: CostMap, dispatcher: Dispatcher | None = None
) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        with Store(settings.db) as store, Service(settings, store, cmap, dispatcher) as service:
            app.state.store = store
            app.state.service = service
            app.state.metrics = metrics_registry(service, store)
            yield

    app = FastAPI(
        title="VOA fleet coordinator",
        summary="Which robot the helper should assist, where and when (Value of Assistance).",
        version="1",
        lifespan=lifespan,
    )
    app.include_router(reads)
    return app
