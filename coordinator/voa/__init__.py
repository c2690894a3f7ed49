"""The VOA engine: pure, typed numerics (numpy/scipy), no I/O.

What the rest of the project uses:

- :func:`compute_voa` — VOA of relocation or localization at candidate steps of one plan
  (docs/model.md §5–7), with :class:`Belief` the belief it starts from, :data:`Kind` and
  :data:`Method` (``exact`` or the paper's recipe);
- :func:`unassisted_costs` — E M(N(p_k, Σ_k)) along the plan, the cost without help (§4);
- :func:`run_aecd` — the paired Monte Carlo that checks it (§8);
- :mod:`coordinator.voa.oracle` — direct summation, the reference the benchmark and the
  tests compare against.

The modules behind them: ``gaussian_cost`` (exact expected cost of one Gaussian, §7),
``axis_masses``, ``smoothed_maps``, ``localization_quadrature``, ``localization_fourier`` and
``gaussian_fourier`` (the exact rules for §6), ``blas`` (one BLAS thread per worker process).
"""

from coordinator.voa.aecd import run_aecd
from coordinator.voa.engine import (
    OUTER_SIGMAS,
    Belief,
    Kind,
    Method,
    VoaResult,
    compute_voa,
    unassisted_costs,
)

__all__ = [
    "OUTER_SIGMAS",
    "Belief",
    "Kind",
    "Method",
    "VoaResult",
    "compute_voa",
    "run_aecd",
    "unassisted_costs",
]
