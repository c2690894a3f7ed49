"""The faults a chaos run injects, drawn from its seed: which process, what happens to it,
when, for how long.

Pure and deterministic: the same seed, duration and spacing give the same plan, so a run that
found a violation can be repeated fault for fault.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Literal

Target = Literal["coordinator", "robots", "drone", "router"]
Action = Literal["kill", "stop"]

TARGETS: tuple[Target, ...] = ("coordinator", "robots", "drone", "router")
#: How often each target is picked: the coordinator (whose restarts the invariants are most
#: about) twice as often as each of the others.
WEIGHTS: tuple[float, ...] = (2.0, 1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Fault:
    #: Seconds from the start of the run.
    at: float
    target: Target
    #: ``kill``: SIGKILL, restarted after ``down_s``; ``stop``: SIGSTOP, SIGCONT after ``down_s``.
    action: Action
    down_s: float

    def describe(self) -> str:
        verb = "SIGKILL, restart" if self.action == "kill" else "SIGSTOP, SIGCONT"
        return f"{self.target}: {verb} after {self.down_s:.1f} s"


def fault_plan(seed: int, duration_s: float, every_s: float, warmup_s: float) -> list[Fault]:
    """Faults from ``warmup_s`` on, about every ``every_s`` seconds (uniform jitter ±40 %), each
    over before the next begins and before the run's last ``every_s`` (so the last one's
    recovery is watched too)."""
    if every_s <= 0 or duration_s <= 0:
        raise ValueError("the run and the spacing of faults must be positive")
    rng = random.Random(seed)
    faults: list[Fault] = []
    t = warmup_s
    while True:
        t += every_s * rng.uniform(0.6, 1.4)
        down = rng.uniform(1.0, min(6.0, 0.5 * every_s))
        if t + down > duration_s - every_s:
            return faults
        target = rng.choices(TARGETS, WEIGHTS)[0]
        action: Action = "kill" if rng.random() < 0.6 else "stop"
        faults.append(Fault(round(t, 3), target, action, round(down, 3)))
        t += down
