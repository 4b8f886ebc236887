"""vibrojax: set-oriented global analysis of vibro-impact drilling devices in JAX.

Pipeline: model -> impact map -> boxes -> transfer operator -> attractors, basins,
drilling measures. See README.md and docs/contact_rules.md.
"""

__version__ = "0.1.0"

from .boxes import BoxGrid, BoxSet  # noqa: E402
from .models import (  # noqa: E402
    FreeMassDrill,
    ImpactInfo,
    Status,
    drill_map,
    impact_map,
    pinch_outcome,
)
from .setoriented import relative_attractor, unstable_set  # noqa: E402
from .simulate import Orbit, phase_of_time, reconstruct, simulate  # noqa: E402
from .transfer import (  # noqa: E402
    TransferOperator,
    attractors,
    basin_fractions,
    basins,
    conditionally_invariant_measure,
    density,
    escape_rate,
    invariant_measure,
    mean_lifetime,
    transition_matrix,
)

__all__ = [
    "__version__", "FreeMassDrill", "ImpactInfo", "Status", "drill_map", "impact_map",
    "pinch_outcome", "Orbit", "simulate", "reconstruct", "phase_of_time", "BoxGrid", "BoxSet",
    "relative_attractor", "unstable_set", "TransferOperator", "transition_matrix",
    "invariant_measure", "attractors", "basins", "basin_fractions", "density", "escape_rate",
    "mean_lifetime", "conditionally_invariant_measure",
]
