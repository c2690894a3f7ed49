"""Every knob of the coordinator service in one typed object (env prefix ``VOA_``).

Command-line options of ``voa coordinator`` win over the environment, which wins over the
defaults below.  Lists (``VOA_CONNECT``, ``VOA_KINDS``) are comma-separated, the same way
``robots/wire/bus.py`` reads ``VOA_CONNECT``, so one environment configures the whole fleet.

==========================  ==============================  =====================================
variable                    default                         meaning
==========================  ==============================  =====================================
``VOA_CONNECT``             ``tcp/127.0.0.1:7447``          Zenoh router endpoint(s)
``VOA_FLEET``               ``voa/default``                 fleet key prefix
``VOA_API_HOST``            ``127.0.0.1``                   REST bind address
``VOA_API_PORT``            ``8080``                        REST port
``VOA_DB``                  ``voa.db``                      SQLite file of decisions and events
``VOA_MAP``                 ``paper:0``                     cost map (file or ``paper:SEED``)
``VOA_NORMALISATION``       ``path_length``                 none, path_length, remaining_cost,
                                                            per_flight_second (spec §10)
``VOA_THRESHOLD``           ``0``                           a score must be strictly above it
``VOA_DEBOUNCE_S``          ``0.02``                        wait this long after a belief
``VOA_KINDS``               ``relocation,localization``     assistance kinds considered
``VOA_LOCALIZATION_METHOD`` ``exact``                       engine method for localization
``VOA_TABLE_RTOL``          ``1e-9``                        a belief whose covariance is within
                                                            this (relative) of the predicted one
                                                            is scored from its robot's VOA table
``VOA_MAX_CANDIDATES``      ``15``                          evenly spaced feasible steps per robot
``VOA_WORKERS``             ``1``                           processes computing VOA (0: in the
                                                            service's own process)
``VOA_HELPER_SPEED``        ``5.0``                         helper ground speed, m/s
``VOA_HELPER_RANGE``        ``1000``                        out-and-back flight budget, m
``VOA_HELPER_HOME``         ``0,0``                         where the helper waits, m
``VOA_MAVLINK``             (none)                          the drone's pymavlink URL (e.g.
                                                            ``tcp:127.0.0.1:5760``); none: no
                                                            drone, decisions stay ``proposed``
``VOA_MAP_ORIGIN``          ``-35.363261,149.165230,584``   lat, lon, alt AMSL of map (0, 0)
``VOA_TAKEOFF_ALT``         ``10``                          flight altitude above the map, m
``VOA_HELPER_BATTERY_S``    ``1200``                        flight time on a full battery, s
``VOA_HELPER_RESERVE_S``    ``60``                          battery kept back after returning, s
``VOA_HELPER_OVERHEAD_S``   ``10``                          simulated s added to every outbound
                                                            flight (mode, arm, take off, links)
==========================  ==============================  =====================================
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from robots.wire.protocol import DEFAULT_FLEET, Keys

Strategy = Literal["none", "path_length", "remaining_cost", "per_flight_second"]
KindName = Literal["relocation", "localization"]


def _split(value: object) -> object:
    if isinstance(value, str):
        return [part.strip() for part in value.split(",") if part.strip()]
    return value


class CoordinatorSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VOA_", extra="ignore")

    connect: Annotated[list[str], NoDecode] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    fleet: str = DEFAULT_FLEET
    api_host: str = "127.0.0.1"
    api_port: Annotated[int, Field(ge=0, le=65535)] = 8080
    db: str = "voa.db"
    map: str = "paper:0"
    normalisation: Strategy = "path_length"
    threshold: float = 0.0
    #: Long enough to gather a burst (each robot is scored once per cycle however many of its
    #: beliefs came), short beside the 100 ms a decision may lag a belief.
    debounce_s: Annotated[float, Field(ge=0, le=60)] = 0.02
    kinds: Annotated[list[KindName], NoDecode] = Field(
        default_factory=lambda: list[KindName](["relocation", "localization"])
    )
    #: ``exact`` as the model says: the paper recipe is biased on fine maps (outside the Monte
    #: Carlo interval on 0.05 m maps) and, summing a Gaussian per cell, slower there too.
    localization_method: Literal["exact", "paper"] = "exact"
    #: The engine's own accuracy (1e-9 of max|M|): a covariance this close to the predicted
    #: one changes the VOA by no more than the engine's error, so the table still holds.
    table_rtol: Annotated[float, Field(ge=0, le=1e-3)] = 1e-9
    #: The engine's cost grows with the number of candidates; the paper itself uses 15.
    max_candidates: Annotated[int, Field(ge=1, le=1000)] = 15
    #: One engine process beside the service: the engine is most of the CPU, and kept out of
    #: the service's interpreter it cannot delay ingest or REST (coordinator/service/voa_pool.py).
    workers: Annotated[int, Field(ge=0, le=64)] = 1
    helper_speed: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 5.0
    helper_range: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1000.0
    helper_home: Annotated[tuple[float, float], NoDecode] = (0.0, 0.0)
    mavlink: str | None = None
    #: Where map point (0, 0) lies on the earth (SITL's default home, where drone-sim boots).
    map_origin: Annotated[tuple[float, float, float], NoDecode] = (-35.363261, 149.165230, 584.0)
    takeoff_alt: Annotated[float, Field(gt=0, le=500, allow_inf_nan=False)] = 10.0
    helper_battery_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1200.0
    helper_reserve_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 60.0
    helper_overhead_s: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 10.0
    #: Seconds the REST server waits for open requests at SIGTERM.
    shutdown_timeout_s: Annotated[float, Field(gt=0)] = 2.0

    @field_validator("connect", "kinds", mode="before")
    @classmethod
    def _comma_list(cls, value: object) -> object:
        return _split(value)

    @field_validator("helper_home", "map_origin", mode="before")
    @classmethod
    def _point(cls, value: object) -> object:
        return _split(value)

    @field_validator("kinds")
    @classmethod
    def _some_kind(cls, value: list[KindName]) -> list[KindName]:
        if not value:
            raise ValueError("at least one assistance kind is needed")
        return list(dict.fromkeys(value))

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, value: str) -> str:
        return Keys(value).fleet
