"""The REST face of the coordinator, assembled in one place.

:func:`create_app` builds the FastAPI app; its lifespan enters the store and the service (which
opens the bus session and starts the worker) as context managers, so a test — or uvicorn —
starts and stops the whole coordinator cleanly.  The routes live in one module per concern
(``reads``: robots, decisions, drone, metrics), each an ``APIRouter`` included here with the
role it needs (``auth.py``): ``/health`` is open, reads need a viewer token (or
``--public-read``), writes an operator token.  The lifespan also adds the tokens file's tokens
(``--tokens-file``) to the store.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI
from fastapi.exceptions import RequestValidationError

from coordinator.api import control
from coordinator.api.auth import AUTH_RESPONSES, Authenticator, require_viewer
from coordinator.api.console import router as console
from coordinator.api.console import viewer as console_viewer
from coordinator.api.errors import validation_failed
from coordinator.api.events import router as events
from coordinator.api.health import router as health
from coordinator.api.maps import router as maps
from coordinator.api.metrics import metrics_registry
from coordinator.api.reads import router as reads
from coordinator.service.core import Service
from coordinator.service.shared import Dispatcher
from coordinator.service.store import Store
from coordinator.service.tokens import TokenRepository, TokenUsage, read_tokens_file
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap
from robots.model.sensing import Landmarks


def create_app(
    settings: CoordinatorSettings,
    cmap: CostMap,
    dispatcher: Dispatcher | None = None,
    landmarks: Landmarks | None = None,
    on_lead_lost: Callable[[], None] | None = None,
) -> FastAPI:
    """``landmarks``: the ``--landmarks`` file's (None: the service loads
    ``settings.landmarks`` itself when it names one).  ``on_lead_lost``: what to do when,
    active on a shared store, the coordinator loses the lead (``voa coordinator`` stops)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        with Store(settings.db) as store:
            tokens = TokenRepository(store)
            if settings.tokens_file:  # before the service starts: a bad file stops it here
                tokens.load_file(read_tokens_file(settings.tokens_file))
            service = Service(settings, store, cmap, dispatcher, landmarks=landmarks)
            if on_lead_lost is not None:
                service.on_lead_lost = on_lead_lost
            with service:
                app.state.store = store
                app.state.service = service
                app.state.metrics = metrics_registry(service, store)
                usage = TokenUsage(tokens)
                app.state.auth = Authenticator(tokens, usage, public_read=settings.public_read)
                try:
                    yield
                finally:
                    usage.close()  # before the store closes: its last writes need it

    app = FastAPI(
        title="VOA fleet coordinator",
        summary="Which robot the helper should assist, where and when (Value of Assistance).",
        version="1",
        lifespan=lifespan,
    )
    app.add_exception_handler(RequestValidationError, validation_failed)
    app.include_router(health)
    app.include_router(console)  # the page loads without a token, then asks for one
    app.include_router(console_viewer)  # each route takes its viewer
    app.include_router(maps, dependencies=[Depends(require_viewer)], responses=AUTH_RESPONSES)
    app.include_router(reads, dependencies=[Depends(require_viewer)], responses=AUTH_RESPONSES)
    app.include_router(events, dependencies=[Depends(require_viewer)], responses=AUTH_RESPONSES)
    app.include_router(
        control.readers, dependencies=[Depends(require_viewer)], responses=AUTH_RESPONSES
    )
    app.include_router(control.writers, responses=AUTH_RESPONSES)  # each takes its operator
    return app
