"""The decision policy: what an operator may change while the service runs, and its versions.

A policy is the part of the settings a decision is taken under — the §10 normalisation, the
threshold, the kinds of assistance and the localization method — and nothing else: the map,
the helper and the engine's tolerances stay start-up settings.  Each accepted policy is a new
version in the store (1 is the one the service started with when none was stored), so every
decision can say which it used and a restart resumes the latest.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from coordinator.service.store import Store
from coordinator.settings import CoordinatorSettings, KindName, Strategy, refuse_paper_approx


class Policy(BaseModel):
    """A whole policy, as ``PUT /policy`` takes it (every field, no version)."""

    model_config = ConfigDict(extra="forbid")

    normalisation: Strategy
    threshold: Annotated[float, Field(allow_inf_nan=False)]
    kinds: Annotated[list[KindName], Field(min_length=1)]
    localization_method: Literal["exact", "paper"]

    @field_validator("kinds")
    @classmethod
    def _distinct(cls, value: list[KindName]) -> list[KindName]:
        return list(dict.fromkeys(value))

    @model_validator(mode="after")
    def _paper_has_no_approx(self) -> Policy:
        # Refused (PUT /policy: 422), as at start-up: approx_localization is computed by the
        # exact rule only, and a policy naming the paper one would not say how it was.
        refuse_paper_approx(self.kinds, self.localization_method)
        return self

    def engine_part(self) -> tuple[tuple[str, ...], str]:
        """What the VOA tables depend on: a change here makes every table stale (the others
        only change how tables are scored)."""
        return tuple(sorted(self.kinds)), self.localization_method


class VersionedPolicy(Policy):
    """A policy as stored: its version, when and by whom it was set."""

    model_config = ConfigDict(extra="ignore")

    version: int
    at: float
    actor: str

    def policy(self) -> Policy:
        """The policy itself, without its version."""
        return Policy(**self.model_dump(exclude={"version", "at", "actor"}))


def policy_of(settings: CoordinatorSettings) -> Policy:
    return Policy(
        normalisation=settings.normalisation,
        threshold=settings.threshold,
        kinds=list(settings.kinds),
        localization_method=settings.localization_method,
    )


def applied(settings: CoordinatorSettings, policy: Policy) -> CoordinatorSettings:
    """``settings`` with ``policy`` in place of their policy fields."""
    return settings.model_copy(update=policy.model_dump())


class PolicyVersions:
    """The ``policies`` table: every version, the latest in force."""

    def __init__(self, store: Store) -> None:
        self.store = store

    def latest(self) -> VersionedPolicy | None:
        with self.store.reading() as db:
            row = db.execute(
                "SELECT version, at, actor, policy FROM policies ORDER BY version DESC LIMIT 1"
            ).fetchone()
        if row is None:
            return None
        version, at, actor, text = row
        return VersionedPolicy(**json.loads(text), version=version, at=at, actor=actor)

    def add(self, policy: Policy, actor: str, at: float) -> VersionedPolicy:
        """Store ``policy`` as the next version."""
        text = policy.model_dump_json()
        with self.store.transaction() as db:
            row = db.execute("SELECT COALESCE(MAX(version), 0) FROM policies").fetchone()
            version = int(row[0]) + 1
            db.execute(
                "INSERT INTO policies (version, at, actor, policy) VALUES (?, ?, ?, ?)",
                (version, at, actor, text),
            )
        return VersionedPolicy(**policy.model_dump(), version=version, at=at, actor=actor)
