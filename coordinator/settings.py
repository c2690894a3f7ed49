"""Every knob of the coordinator service in one typed object (variables ``VOA_<FIELD>``).

Command-line options of ``voa coordinator`` win over the environment, which wins over the
defaults below; ``voa coordinator --help`` lists every option with its variable and default.
Both come from this class (``robots/wire/config.py``), the same way every fleet process reads
its settings, so one environment configures the whole fleet: ``VOA_CONNECT`` and ``VOA_FLEET``
are the bus options every process shares (``robots/wire/bus.py``), lists (``VOA_CONNECT``,
``VOA_KINDS``) and points (``VOA_HELPER_HOME``) are comma-separated.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from robots.wire.bus import BusOptions
from robots.wire.config import Metavar

Strategy = Literal["none", "path_length", "remaining_cost", "per_flight_second"]
KindName = Literal["relocation", "localization", "approx_localization"]


def refuse_paper_approx(kinds: list[KindName], method: str) -> None:
    """approx_localization has no paper recipe (docs/model.md §12): a policy asking for both
    is refused rather than computed by another method than the one it names."""
    if "approx_localization" in kinds and method == "paper":
        raise ValueError(
            "approx_localization has no paper recipe (docs/model.md §12): use "
            "localization_method exact, or leave approx_localization out of the kinds"
        )


class CoordinatorSettings(BusOptions):
    api_host: Annotated[str, Metavar("HOST")] = Field("127.0.0.1", description="REST bind address")
    api_port: Annotated[int, Field(ge=0, le=65535), Metavar("PORT")] = Field(
        8080, description="REST port"
    )
    db: Annotated[str, Metavar("FILE|URL")] = Field(
        "voa.db",
        description="store of decisions and events: a SQLite file, or postgresql://… "
        "(several coordinators on one: one active, the others standby)",
    )
    advertise_url: Annotated[str, Metavar("URL")] = Field(
        "",
        description="this coordinator's REST URL as clients reach it, which a standby names "
        "when it refuses a write (default http://API_HOST:API_PORT)",
    )
    map: Annotated[str, Metavar("SPEC")] = Field(
        "paper:0",
        description="cost map: .npy, .csv, ROS .yaml, example:NAME, floorplan:SEED or paper:SEED",
    )
    normalisation: Strategy = Field("path_length", description="score normalisation, §10")
    threshold: Annotated[float, Metavar("SCORE")] = Field(
        0.0, description="a score must be strictly above it"
    )
    #: Long enough to gather a burst (each robot is scored once per cycle however many of its
    #: beliefs came), short beside the 100 ms a decision may lag a belief.
    debounce_s: Annotated[float, Field(ge=0, le=60), Metavar("SECONDS")] = Field(
        0.02, description="wait this long after a belief before scoring"
    )
    kinds: list[KindName] = Field(
        default_factory=lambda: list[KindName](["relocation", "localization"]),
        description="assistance kinds considered",
    )
    #: ``exact`` as the model says: the paper recipe is biased on fine maps (outside the Monte
    #: Carlo interval on 0.05 m maps) and, summing a Gaussian per cell, slower there too.
    localization_method: Literal["exact", "paper"] = Field(
        "exact", description="engine method for localization"
    )
    #: Landmarks (§11): each robot's fixed steps come from its plan, these landmarks and its
    #: own sensing (its plan's ``sensing``) or else this file's; without it the coordinator
    #: predicts no fix, and a robot that reports one gets a new VOA table.
    landmarks: Annotated[str | None, Metavar("FILE")] = Field(
        None,
        description="landmarks file (YAML or JSON: landmarks [{x, y}], optional sensing "
        "{range, cov}) in the map file's frame; robots get fixes near them (docs/model.md §11)",
    )
    #: R_h of §12, in the map file's frame like the waypoints (turned into the map's own).
    #: 0 is an exact fix: approx_localization is then localization exactly.
    fix_cov: Annotated[tuple[float, float, float], Metavar("RXX,RXY,RYY")] = Field(
        (0.0, 0.0, 0.0),
        description="the helper's fix covariance R_h (m²) for approx_localization, §12",
    )
    #: The engine's own accuracy (1e-9 of max|M|): a covariance this close to the predicted
    #: one changes the VOA by no more than the engine's error, so the table still holds.
    table_rtol: Annotated[float, Field(ge=0, le=1e-3), Metavar("R")] = Field(
        1e-9,
        description="a belief whose covariance is within this (relative) of the predicted one "
        "is scored from its robot's VOA table",
    )
    #: The engine's cost grows with the number of candidates; the paper itself uses 15.
    max_candidates: Annotated[int, Field(ge=1, le=1000), Metavar("N")] = Field(
        15, description="evenly spaced feasible steps scored per robot"
    )
    #: One engine process beside the service: the engine is most of the CPU, and kept out of
    #: the service's interpreter it cannot delay ingest or REST (coordinator/service/voa_pool.py).
    workers: Annotated[int, Field(ge=0, le=64), Metavar("N")] = Field(
        1, description="processes computing VOA, 0 = in this process"
    )
    #: The engine on a cluster's workers instead (coordinator/service/voa_dask.py): each
    #: needs the project installed; ``workers`` is then unused.
    dask_scheduler: Annotated[str, Metavar("URL")] = Field(
        "",
        description="Dask scheduler computing VOA on its workers, e.g. tcp://host:8786 "
        "(empty: the local worker processes of --workers)",
    )
    helper_speed: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("M/S")] = Field(
        5.0, description="helper ground speed, m/s"
    )
    helper_range: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("M")] = Field(
        1000.0, description="out-and-back flight budget, m"
    )
    helper_home: Annotated[tuple[float, float], Metavar("X,Y")] = Field(
        (0.0, 0.0), description="where the helper waits, map metres"
    )
    #: Each occurrence (or comma-separated item) is one drone, ``d1``, ``d2``, … in this order.
    mavlink: Annotated[list[str], Metavar("URL")] = Field(
        default_factory=list,
        description="a helper drone's pymavlink connection, e.g. tcp:127.0.0.1:5760; repeat "
        "for several drones (d1, d2, … in order); without one no drone is attached and "
        "decisions stay proposed",
    )
    #: 1 is one job at a time, the choice of spec §10 exactly (docs/model.md §13).
    flight_assists: Annotated[int, Field(ge=1, le=20), Metavar("N")] = Field(
        3, description="most assists the planner puts in one drone's flight"
    )
    #: One more VOA table per robot (from the belief its best relocation candidate leaves),
    #: computed while the pool is otherwise idle; only with drones and relocation.
    second_assists: bool = Field(
        True,
        description="plan a second assist to a robot after a relocation (docs/model.md §13)",
    )
    #: The exact MILP answers small instances within this; larger ones get the heuristic.
    planner_budget_s: Annotated[
        float, Field(gt=0, le=10, allow_inf_nan=False), Metavar("SECONDS")
    ] = Field(0.05, description="time the flight planner may take per plan")
    #: 0: charging is not modelled (a landed drone is planned with the charge it reports).
    helper_charge_rate: Annotated[
        float, Field(ge=0, le=6000, allow_inf_nan=False), Metavar("PCT_PER_MIN")
    ] = Field(0.0, description="how fast a drone charges at home, percent per simulated minute")
    helper_recharge_pct: Annotated[
        float, Field(ge=0, le=100, allow_inf_nan=False), Metavar("PCT")
    ] = Field(
        50.0,
        description="a drone landed at home below this charges to full before its next job "
        "(with --helper-charge-rate)",
    )
    #: The 32-byte key is SHA-256 of the passphrase, as MAVProxy's ``signing key`` derives it.
    mavlink_signing_key: Annotated[str | None, Metavar("FILE")] = Field(
        None,
        description="sign the drone link (MAVLink 2) with the passphrase in FILE, one line; "
        "the drone must use the same one",
    )
    #: Shared by every secured part of the coordinator; each takes the file it knows from it
    #: and leaves the others alone.
    security: Annotated[str | None, Metavar("DIR")] = Field(
        None,
        description="security directory of voa security init: the bus over mTLS with its "
        "coordinator certificate, and its mavlink-signing.key, when present, as the drone "
        "link's signing key (--mavlink-signing-key wins)",
    )
    #: Where map point (0, 0) lies on the earth (SITL's default home, where drone-sim boots).
    map_origin: Annotated[tuple[float, float, float], Metavar("LAT,LON,ALT")] = Field(
        (-35.363261, 149.165230, 584.0),
        description="latitude, longitude (degrees) and altitude AMSL (m) of map point (0, 0)",
    )
    takeoff_alt: Annotated[float, Field(gt=0, le=500, allow_inf_nan=False), Metavar("M")] = Field(
        10.0, description="flight altitude above the map, m"
    )
    helper_battery_s: Annotated[float, Field(gt=0, allow_inf_nan=False), Metavar("SECONDS")] = (
        Field(1200.0, description="flight time on a full battery")
    )
    helper_reserve_s: Annotated[float, Field(ge=0, allow_inf_nan=False), Metavar("SECONDS")] = (
        Field(60.0, description="battery kept back after returning")
    )
    helper_overhead_s: Annotated[float, Field(ge=0, allow_inf_nan=False), Metavar("SECONDS")] = (
        Field(
            10.0,
            description="simulated seconds added to every outbound flight for mode changes, "
            "arming, take-off and links",
        )
    )
    #: About 30 s of a 300-robot fleet at 1 Hz: a client reconnecting within that resumes.
    events_ring: Annotated[int, Field(ge=1, le=10_000_000), Metavar("N")] = Field(
        10_000, description="events kept for /events clients resuming with Last-Event-ID"
    )
    events_robot_hz: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False), Metavar("HZ")] = (
        Field(1.0, description="most belief and VOA events per robot per second on /events")
    )
    #: Each wake-up costs a write per client (and the client a read): ten a second keep a
    #: console live while fifty clients cost the loop a few hundred writes a second.
    events_wake_s: Annotated[
        float, Field(ge=0.001, le=10, allow_inf_nan=False), Metavar("SECONDS")
    ] = Field(0.05, description="shortest time between two writes to an /events client")
    #: Reads (robots, decisions, drone, metrics) without a token, for a trusted network or a
    #: wall display; writes always need an operator token.
    public_read: bool = Field(False, description="let requests without a token read the API")
    tokens_file: Annotated[str | None, Metavar("FILE")] = Field(
        None,
        description="API tokens to accept, one role:token a line (# comments), "
        "added to the store at start-up, e.g. a docker secret",
    )
    #: A record holds every robot considered (about 10 kB per robot), so the store grows by
    #: that much per decision; older decisions keep their summary, history, choice, outcome
    #: and the record's header, which is what lists, the console and the evaluation read.
    record_retention: Annotated[int, Field(ge=0), Metavar("N")] = Field(
        500,
        description="keep the whole record (every robot considered) of the newest N "
        "decisions, 0 = of all",
    )
    shutdown_timeout_s: Annotated[float, Field(gt=0), Metavar("SECONDS")] = Field(
        2.0, description="how long the REST server waits for open requests at SIGTERM"
    )

    @field_validator("kinds")
    @classmethod
    def _some_kind(cls, value: list[KindName]) -> list[KindName]:
        if not value:
            raise ValueError("at least one assistance kind is needed")
        return list(dict.fromkeys(value))

    @field_validator("fix_cov")
    @classmethod
    def _fix_cov_psd(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        from robots.model.sensing import as_cov

        as_cov(value, "fix covariance R_h")  # a LandmarkError is a ValueError
        return value

    def advertised_url(self) -> str:
        """Where clients reach this coordinator's REST API (``advertise_url`` or the bind)."""
        return self.advertise_url or f"http://{self.api_host}:{self.api_port}"

    @model_validator(mode="after")
    def _paper_has_no_approx(self) -> CoordinatorSettings:
        refuse_paper_approx(self.kinds, self.localization_method)
        return self
