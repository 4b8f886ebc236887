"""vibrojax: set-oriented global analysis of vibro-impact drilling devices in JAX.

Pipeline: model -> impact map -> boxes -> transfer operator -> attractors, basins,
drilling measures. See README.md and docs/contact_rules.md.
"""

__version__ = "0.1.0"

from . import classify, measures, sweep, transient
from .boxes import BoxGrid, BoxSet
from .classify import (
    classify_attractors,
    find_period,
    lyapunov_exponent,
    lyapunov_spectrum,
    merge_touching,
    periodic_orbit,
)
from .measures import RemovalModel, TimeAverages, time_averages
from .models import (
    PINCH_RULES,
    FreeMassDrill,
    ImpactInfo,
    Status,
    drill_map,
    impact_map,
    pinch_outcome,
    simultaneous_pinch,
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
from .transient import ensemble_lifetimes, lifetime_statistics

__all__ = [
    "PINCH_RULES",
    "BoxGrid",
    "BoxSet",
    "FreeMassDrill",
    "ImpactInfo",
    "Orbit",
    "RemovalModel",
    "Status",
    "TimeAverages",
    "TransferOperator",
    "__version__",
    "attractors",
    "basin_fractions",
    "basins",
    "classify",
    "classify_attractors",
    "conditionally_invariant_measure",
    "density",
    "drill_map",
    "ensemble_lifetimes",
    "escape_rate",
    "find_period",
    "impact_map",
    "invariant_measure",
    "lifetime_statistics",
    "lyapunov_exponent",
    "lyapunov_spectrum",
    "mean_lifetime",
    "measures",
    "merge_touching",
    "periodic_orbit",
    "phase_of_time",
    "pinch_outcome",
    "reconstruct",
    "relative_attractor",
    "simulate",
    "simultaneous_pinch",
    "sweep",
    "time_averages",
    "transient",
    "transition_matrix",
    "unstable_set",
]
