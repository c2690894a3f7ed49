"""/metrics: the coordinator's figures in the Prometheus exposition formats."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from prometheus_client import CollectorRegistry, GCCollector, PlatformCollector, ProcessCollector
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
    SummaryMetricFamily,
)

from coordinator.service.core import Service
from coordinator.service.metrics import QUANTILES, LatencyWindow
from coordinator.service.store import (
    Store,
)


def _fleet_of_helpers(service: Service) -> Iterator[Metric]:
    """The drones (linked, busy, battery) and the flight planner's latest plan (§13)."""
    helpers = service.shared.helpers()
    if not helpers:
        return
    linked = GaugeMetricFamily(
        "voa_drone_linked", "1 while the drone's link answers with a position.", labels=["drone"]
    )
    busy = GaugeMetricFamily("voa_drone_busy", "1 while the drone has a job.", labels=["drone"])
    battery = GaugeMetricFamily(
        "voa_drone_battery_seconds", "Flight time the drone's battery holds.", labels=["drone"]
    )
    for h in helpers:
        linked.add_metric([h.id], float(h.state is not None))
        busy.add_metric([h.id], float(h.busy is not None))
        if h.state is not None:
            battery.add_metric([h.id], h.state.battery_left_s)
    yield from (linked, busy, battery)
    book = service.decisions
    yield CounterMetricFamily(
        "voa_planner_plans_total", "Flight plans made over every drone.", value=book.plans
    )
    last = book.last_plan
    if last is not None:
        yield GaugeMetricFamily(
            "voa_planner_objective", "The latest plan's total score.", value=last.objective
        )
        yield GaugeMetricFamily(
            "voa_planner_greedy_objective",
            "The greedy alternative's total score on the same inputs.",
            value=last.greedy_objective,
        )
        yield GaugeMetricFamily(
            "voa_planner_seconds", "Time the latest plan took.", value=last.elapsed_s
        )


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
        pool = service.pipeline.pool
        yield CounterMetricFamily(
            "voa_pool_restarts_total",
            "VOA pools rebuilt after a worker died, or Dask clients made after a lost scheduler.",
            value=pool.restarts if pool is not None else 0,
        )
        if pool is not None and hasattr(pool, "scheduler_losses"):
            yield CounterMetricFamily(
                "voa_dask_scheduler_losses_total",
                "Times the Dask cluster computing VOA was lost: its scheduler, or every worker.",
                value=pool.scheduler_losses,
            )
        yield CounterMetricFamily(
            "voa_refused_transitions_total",
            "Decision status changes the lifecycle does not allow, refused (store.TRANSITIONS).",
            value=service.decisions.refused_transitions,
        )
        yield from _fleet_of_helpers(service)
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
