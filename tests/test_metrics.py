"""``/metrics``: the latency windows of ``coordinator/service/metrics.py`` and the API's
collector over a real (unstarted) service and store in-process, then a running ``voa
coordinator``'s whole output after two robots' activity, all parsed back with
prometheus_client's own parsers."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import two_robots_decided
from prometheus_client import generate_latest
from prometheus_client.exposition import choose_encoder
from prometheus_client.metrics_core import Metric
from prometheus_client.openmetrics.parser import (
    text_string_to_metric_families as openmetrics_families,
)
from prometheus_client.parser import text_string_to_metric_families

from coordinator.api.metrics import metrics_registry
from coordinator.service.core import Service
from coordinator.service.metrics import QUANTILES, Histogram, LatencyWindow, nearest_rank
from coordinator.service.store import Store
from coordinator.settings import CoordinatorSettings
from robots.model.costmap import CostMap

#: Every family the coordinator exposes today, by the name the parser gives it (counters
#: lose ``_total``), and its type.  The first-ACK summary comes only with a drone dispatcher.
FAMILIES = {
    "voa_messages": "counter",
    "voa_messages_rejected": "counter",
    "voa_messages_recovered": "counter",
    "voa_computation_seconds": "histogram",
    "voa_decisions": "gauge",
    "voa_robots_online": "gauge",
    "voa_compute_errors": "counter",
    "voa_refused_transitions": "counter",
    "voa_belief_to_voa_seconds": "summary",
    "voa_belief_to_decision_table_seconds": "summary",
    "voa_belief_to_decision_recompute_seconds": "summary",
    "voa_beliefs_superseded": "counter",
    "voa_table_hits": "counter",
    "voa_table_computations": "counter",
    "voa_table_fills": "counter",
}
PROCESS_FAMILIES = {
    "process_cpu_seconds": "counter",
    "process_resident_memory_bytes": "gauge",
    "process_open_fds": "gauge",
    "python_info": "gauge",
    "python_gc_collections": "counter",
}


class AckTimer:
    """What ``/metrics`` reads of a drone dispatcher: its first-ACK window and its drones
    (none here)."""

    has_drone = False

    def __init__(self) -> None:
        self.first_ack = LatencyWindow()


@pytest.fixture
def service(tmp_path: Path) -> Iterator[Service]:
    """A service that is built but not entered: no bus, no workers; its counters and
    latency windows are the real ones the collector reads."""
    with Store(tmp_path / "voa.db") as store:
        yield Service(CoordinatorSettings(), store, CostMap(np.zeros((4, 4))), AckTimer())


def families(text: str) -> dict[str, Metric]:
    return {f.name: f for f in text_string_to_metric_families(text)}


def value(family: Metric, name: str, **labels: str) -> float:
    (v,) = [s.value for s in family.samples if s.name == name and s.labels == labels]
    return v


def test_nearest_rank_rounds_half_up_and_clamps() -> None:
    data = [float(v) for v in range(1, 11)]
    assert nearest_rank(data, (0.0, 0.04, 0.05, 0.5, 0.94, 0.95, 1.0)) == (
        1.0,  # rank 0 clamps to the smallest
        1.0,
        1.0,  # 0.5 rounds half up to rank 1
        5.0,
        9.0,
        10.0,
        10.0,
    )
    assert all(math.isnan(v) for v in nearest_rank([], QUANTILES))


def test_summary_quantiles_are_over_the_window_count_and_sum_over_all() -> None:
    s = LatencyWindow(size=10)
    for v in range(1, 6):
        s.observe(v / 1000)
    assert s.snapshot((0.0, 1.0)).values == (0.001, 0.005)  # not yet full: the five seen
    for v in range(6, 101):
        s.observe(v / 1000)
    snap = s.snapshot((0.5, 1.0))
    assert snap.values == (0.095, 0.1)  # the last ten: 0.091 … 0.100
    assert snap.total == 100 and snap.sum == pytest.approx(5.05)
    with pytest.raises(ValueError):
        LatencyWindow(size=0)


def test_histogram_counts_are_cumulative_with_inclusive_bounds() -> None:
    h = Histogram(buckets=(0.1, 1.0), counts=[0, 0])
    for v in (0.05, 0.1, 0.5, 1.0, 3.0):
        h.observe(v)
    snap = h.snapshot()
    assert snap.counts == (2, 4) and snap.total == 5 and snap.sum == pytest.approx(4.65)


def test_every_metric_parses_with_its_type_and_the_figures_observed(service: Service) -> None:
    fleet = service.fleet
    fleet.ingest("belief", service.keys.belief("r1"), b"{not json", 0.0)
    fleet.ingest("plan", service.keys.plan("r1"), b"[]", 0.0)
    for ms in range(1, 101):
        service.pipeline.belief_latency.observe(ms / 1000)
    for s in (0.003, 0.02, 0.02, 7.0):
        service.pipeline.voa_seconds.observe(s)
    service.pipeline.decision_latency["table"].observe(0.25)
    assert isinstance(service.dispatcher, AckTimer)
    service.dispatcher.first_ack.observe(0.04)
    service.pipeline.table_computations["first"] += 2
    pipeline = service.pipeline
    pipeline.table_hits, pipeline.table_fills, pipeline.beliefs_superseded = 5, 3, 1

    fams = families(generate_latest(metrics_registry(service, service.store)).decode())
    expected = FAMILIES | {"voa_decision_to_first_ack_seconds": "summary"} | PROCESS_FAMILIES
    assert {name: fams[name].type for name in expected if name in fams} == expected

    assert value(fams["voa_messages"], "voa_messages_total", kind="belief") == 1
    assert value(fams["voa_messages"], "voa_messages_total", kind="plan") == 1
    # Both refused, each under whatever reason the decoder gave, as one labelled sample.
    assert {kind for kind, _ in fleet.rejected} == {"belief", "plan"}
    for (kind, reason), n in fleet.rejected.items():
        rejected = fams["voa_messages_rejected"]
        assert value(rejected, "voa_messages_rejected_total", kind=kind, reason=reason) == n == 1
    assert value(fams["voa_robots_online"], "voa_robots_online") == 0

    latency = fams["voa_belief_to_voa_seconds"]
    for q, want in (("0.5", 0.05), ("0.9", 0.09), ("0.99", 0.099), ("0.999", 0.1)):
        assert value(latency, "voa_belief_to_voa_seconds", quantile=q) == want
    assert value(latency, "voa_belief_to_voa_seconds_count") == 100
    assert value(latency, "voa_belief_to_voa_seconds_sum") == pytest.approx(5.05)
    ack = fams["voa_decision_to_first_ack_seconds"]
    assert value(ack, "voa_decision_to_first_ack_seconds", quantile="0.99") == 0.04
    recompute = fams["voa_belief_to_decision_recompute_seconds"]
    assert math.isnan(value(recompute, "voa_belief_to_decision_recompute_seconds", quantile="0.5"))
    assert value(recompute, "voa_belief_to_decision_recompute_seconds_count") == 0

    engine = fams["voa_computation_seconds"]
    buckets = {s.labels["le"]: s.value for s in engine.samples if s.name.endswith("_bucket")}
    assert (buckets["0.005"], buckets["0.025"], buckets["5.0"], buckets["10.0"]) == (1, 3, 3, 4)
    assert buckets["+Inf"] == value(engine, "voa_computation_seconds_count") == 4
    assert value(engine, "voa_computation_seconds_sum") == pytest.approx(7.043)

    computations = fams["voa_table_computations"]
    assert value(computations, "voa_table_computations_total", reason="first") == 2
    assert value(fams["voa_table_hits"], "voa_table_hits_total") == 5
    assert value(fams["voa_table_fills"], "voa_table_fills_total") == 3
    assert value(fams["voa_beliefs_superseded"], "voa_beliefs_superseded_total") == 1
    assert value(fams["process_cpu_seconds"], "process_cpu_seconds_total") > 0


def test_without_a_drone_there_is_no_first_ack_summary(tmp_path: Path) -> None:
    with Store(tmp_path / "voa.db") as store:
        service = Service(CoordinatorSettings(), store, CostMap(np.zeros((4, 4))))
        fams = families(generate_latest(metrics_registry(service, store)).decode())
    assert "voa_decision_to_first_ack_seconds" not in fams
    assert {name: fams[name].type for name in FAMILIES} == FAMILIES


def test_each_app_has_its_own_registry(tmp_path: Path) -> None:
    """Two coordinators in one process register the same names without a clash, and each
    exposes its own service's figures."""
    with Store(tmp_path / "a.db") as a, Store(tmp_path / "b.db") as b:
        cmap = CostMap(np.zeros((4, 4)))
        one, two = (Service(CoordinatorSettings(), st, cmap) for st in (a, b))
        one.pipeline.table_hits = 7
        texts = [generate_latest(metrics_registry(s, s.store)).decode() for s in (one, two)]
    hits = [value(families(t)["voa_table_hits"], "voa_table_hits_total") for t in texts]
    assert hits == [7, 0]


def test_openmetrics_when_the_scraper_asks_for_it(service: Service) -> None:
    service.pipeline.belief_latency.observe(0.01)
    encode, content_type = choose_encoder("application/openmetrics-text; version=1.0.0")
    assert content_type.startswith("application/openmetrics-text")
    text = encode(metrics_registry(service, service.store)).decode()
    fams = {f.name: f for f in openmetrics_families(text)}  # the strict parser: raises if bad
    latency = fams["voa_belief_to_voa_seconds"]
    assert value(latency, "voa_belief_to_voa_seconds", quantile="0.99") == 0.01
    assert fams["voa_messages"].type == "counter"


@pytest.mark.process
def test_a_running_coordinator_exposes_every_metric(tmp_path: Path) -> None:
    """Every line of a real coordinator's /metrics through the parser, after two robots'
    plans and beliefs have been scored into decisions."""
    with two_robots_decided(tmp_path, "test/metrics") as api:
        r = api.get("/metrics", timeout=5)
    assert r.status_code == 200 and "version=0.0.4" in r.headers["content-type"]
    fams = families(r.text)
    assert {n: fams[n].type for n in FAMILIES if n in fams} == FAMILIES
    assert {n: fams[n].type for n in PROCESS_FAMILIES if n in fams} == PROCESS_FAMILIES
    assert "voa_decision_to_first_ack_seconds" not in fams  # no drone attached

    assert value(fams["voa_messages"], "voa_messages_total", kind="belief") >= 1
    assert value(fams["voa_messages"], "voa_messages_total", kind="plan") >= 2
    assert value(fams["voa_robots_online"], "voa_robots_online") == 2
    assert value(fams["voa_decisions"], "voa_decisions", status="proposed") >= 1
    engine = fams["voa_computation_seconds"]
    buckets = [s.value for s in engine.samples if s.name.endswith("_bucket")]
    assert buckets == sorted(buckets) and buckets[-1] == value(engine, engine.name + "_count") >= 1
    assert value(engine, engine.name + "_sum") > 0
    latency = fams["voa_belief_to_voa_seconds"]
    qs = [value(latency, latency.name, quantile=str(q)) for q in QUANTILES]
    assert 0 < qs[0] <= qs[1] <= qs[2] <= qs[3] < 30
    assert value(latency, latency.name + "_count") >= 1
    assert value(fams["process_cpu_seconds"], "process_cpu_seconds_total") > 0
    assert value(fams["process_resident_memory_bytes"], "process_resident_memory_bytes") > 1e6
