"""/metrics: the coordinator's figures in the Prometheus exposition formats."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Annotated, Any

from fastapi import Path
from prometheus_client import CollectorRegistry, GCCollector, PlatformCollector, ProcessCollector
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
    SummaryMetricFamily,
)
from pydantic import BaseModel

from coordinator.service.core import Service
from coordinator.service.metrics import QUANTILES, LatencyWindow
from coordinator.service.store import (
    Store,
)
from robots.wire.protocol import BeliefMsg, Kind, KindScores, VoaTableRef

RobotIdPath = Annotated[str, Path(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class Health(BaseModel):
    ok: bool
    bus_connected: bool
    store_open: bool
    robots_online: int


class RobotSummary(BaseModel):
    """A robot as listed: presence, where it is on its plan, its latest belief."""

    robot_id: str
    online: bool
    #: When it last came online, went offline or changed plan (unix s).
    last_change: float
    #: When a plan or belief of it was last accepted (unix s; None: never).
    last_seen: float | None
    plan_id: str | None
    step: int | None
    #: ``step / m`` (spec §2's τ) of the latest belief.
    progress: float | None
    belief: dict[str, Any] | None
    active_decision: str | None


class Robot(RobotSummary):
    """One robot in full: its summary and its plan."""

    plan: dict[str, Any] | None


class RobotVoa(BaseModel):
    """A robot's latest scores: per kind its candidates (``protocol.KindScores``, the shape a
    decision record holds too) and the belief they answer."""

    robot_id: str
    plan_id: str | None
    strategy: str
    computed_at: float | None
    belief: BeliefMsg | None
    kinds: dict[Kind, KindScores]
    #: The VOA table the values came from: id, when it was computed, from which belief.
    table: VoaTableRef | None = None


class Drone(BaseModel):
    url: str | None = None
    link: bool
    link_error: str | None = None
    mode: str | None = None
    armed: bool | None = None
    position: dict[str, float] | None = None
    battery_pct: float | None = None
    job: dict[str, Any] | None = None


def metrics_registry(service: Service, store: Store) -> CollectorRegistry:
    """This coordinator's metrics and the process's own (CPU, memory, descriptors, GC).

    A registry per app rather than prometheus_client's global one: a test process builds
    several apps, and each must expose its own service's figures."""
    registry = CollectorRegistry()
    registry.register(_VoaCollector(service, store))
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    return registry


class _VoaCollector:
    """Reads the service, its dispatcher and the store at each scrape; owns no state."""

    def __init__(self, service: Service, store: Store) -> None:
        self._service, self._store = service, store

    def collect(self) -> Iterator[Metric]:
        service = self._service
        received, rejected, online = service.counters()
        with service.lock:
            recovered = dict(service.fleet.recovered)
        yield _counter(
            "voa_messages_total",
            "Messages received from the bus, by kind.",
            received.items(),
            "kind",
        )
        messages_rejected = CounterMetricFamily(
            "voa_messages_rejected_total",
            "Messages refused, by kind and reason.",
            labels=["kind", "reason"],
        )
        for (k, r), n in sorted(rejected.items()):
            messages_rejected.add_metric([k, r], n)
        yield messages_rejected
        yield _counter(
            "voa_messages_recovered_total",
            "Beliefs refused because their plan had not come yet, taken when it came just"
            " after them.",
            recovered.items(),
            "kind",
        )
        h = service.pipeline.voa_seconds.snapshot()
        yield HistogramMetricFamily(
            "voa_computation_seconds",
            "Time of one VOA engine call (one robot, one kind).",
            buckets=[
                *((str(b), c) for b, c in zip(h.buckets, h.counts, strict=True)),
                ("+Inf", h.total),
            ],
            sum_value=h.sum,
        )
        yield _gauge(
            "voa_decisions",
            "Decisions in the store, by status.",
            self._store.count_by_status().items(),
            "status",
        )
        yield GaugeMetricFamily(
            "voa_robots_online", "Robots whose liveliness token is present.", value=online
        )
        yield CounterMetricFamily(
            "voa_compute_errors_total",
            "VOA computations that failed.",
            value=service.pipeline.compute_errors,
        )
        yield CounterMetricFamily(
            "voa_refused_transitions_total",
            "Decision status changes the lifecycle does not allow, refused (store.TRANSITIONS).",
            value=service.decisions.refused_transitions,
        )
        first_ack = getattr(service.dispatcher, "first_ack", None)
        if isinstance(first_ack, LatencyWindow):
            yield _latency(
                "voa_decision_to_first_ack_seconds",
                "Decision handed to the drone → the vehicle's first COMMAND_ACK for it.",
                first_ack,
            )
        yield _latency(
            "voa_belief_to_voa_seconds",
            "Belief received → VOA from it stored (quantiles over the latest samples).",
            service.pipeline.belief_latency,
        )
        for path, latency in service.pipeline.decision_latency.items():
            yield _latency(
                f"voa_belief_to_decision_{path}_seconds",
                "Belief received → the first decision cycle whose inputs include it, for beliefs"
                + (
                    " scored from a VOA table their robot already had when they came in."
                    if path == "table"
                    else " that waited for the engine (a new table or a piece of one)."
                ),
                latency,
            )
        yield CounterMetricFamily(
            "voa_beliefs_superseded_total",
            "Beliefs replaced by a newer one before a VOA from them was stored.",
            value=service.pipeline.beliefs_superseded,
        )
        yield CounterMetricFamily(
            "voa_table_hits_total",
            "Beliefs scored from their robot's VOA table (the belief followed the model's"
            " prediction).",
            value=service.pipeline.table_hits,
        )
        yield _counter(
            "voa_table_computations_total",
            "VOA tables computed, by why the previous one could not serve (first, plan, assist,"
            " departed, offline).",
            service.pipeline.table_computations.items(),
            "reason",
        )
        yield CounterMetricFamily(
            "voa_table_fills_total",
            "Pieces of VOA tables filled in after their first answer.",
            value=service.pipeline.table_fills,
        )
        clients, dropped, published = service.shared.events.figures()
        yield GaugeMetricFamily(
            "voa_event_clients", "Clients reading the live event stream (/events).", value=clients
        )
        yield CounterMetricFamily(
            "voa_event_clients_dropped_total",
            "Event stream clients dropped for not keeping up (they may reconnect).",
            value=dropped,
        )
        yield _counter(
            "voa_events_published_total",
            "Events put on the live stream, by event.",
            published.items(),
            "event",
        )


def _counter(name: str, help_text: str, counts: Iterable[tuple[str, int]], label: str) -> Metric:
    """A counter with one label, its samples in label order."""
    family = CounterMetricFamily(name, help_text, labels=[label])
    for k, n in sorted(counts):
        family.add_metric([k], n)
    return family


def _gauge(name: str, help_text: str, values: Iterable[tuple[str, int]], label: str) -> Metric:
    """A gauge with one label, its samples in label order."""
    family = GaugeMetricFamily(name, help_text, labels=[label])
    for k, n in sorted(values):
        family.add_metric([k], n)
    return family


def _latency(name: str, help_text: str, latency: LatencyWindow) -> Metric:
    """A Prometheus summary: nearest-rank quantiles of the kept samples (NaN while there are
    none), sum and count of all.  prometheus_client's own Summary keeps no quantiles, so they
    are added here as the samples the text format defines for them."""
    snap = latency.snapshot(QUANTILES)
    family = SummaryMetricFamily(name, help_text, labels=[])
    for q, v in zip(snap.quantiles, snap.values, strict=True):
        family.add_sample(name, {"quantile": str(q)}, v)
    family.add_metric([], snap.total, snap.sum)
    return family
