"""vibrojax: set-oriented global analysis of vibro-impact drilling devices in JAX.

Pipeline: model -> impact map -> boxes -> transfer operator -> attractors, basins,
drilling measures. See README.md and docs/contact_rules.md.
"""

__version__ = "0.1.0"

from .boxes import BoxGrid, BoxSet
from .models import (
    FreeMassDrill,
    ImpactInfo,
    Status,
    drill_map,
    impact_map,
    pinch_outcome,
)
from .setoriented import relative_attractor, unstable_set
from .simulate import Orbit, phase_of_time, reconstruct, simulate
from .transfer import (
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
    "BoxGrid",
    "BoxSet",
    "FreeMassDrill",
    "ImpactInfo",
    "Orbit",
    "Status",
    "TransferOperator",
    "__version__",
    "attractors",
    "basin_fractions",
    "basins",
    "conditionally_invariant_measure",
    "density",
    "drill_map",
    "escape_rate",
    "impact_map",
    "invariant_measure",
    "mean_lifetime",
    "phase_of_time",
    "pinch_outcome",
    "reconstruct",
    "relative_attractor",
    "simulate",
    "transition_matrix",
    "unstable_set",
]
