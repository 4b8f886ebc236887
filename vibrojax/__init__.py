"""vibrojax: set-oriented global analysis of vibro-impact drilling devices in JAX.

Pipeline: model -> impact map -> boxes -> box map (sampled, adaptive or outer) ->
transfer operator or box graph -> attractors, Morse graph, basins, drilling measures.
See README.md and docs/contact_rules.md.
"""

from . import (
    classify,
    distributed,
    interval,
    io,
    maps,
    measures,
    models,
    morse,
    response,
    sweep,
    transient,
)
from .boxes import (
    Adaptive,
    BoxFaces,
    BoxGrid,
    BoxSet,
    MonteCarlo,
    Outer,
    QuasiMonteCarlo,
    UniformGrid,
)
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
    FixedOscillator,
    FreeMassDrill,
    ImpactInfo,
    RodDrill,
    Status,
    impact_map,
    pinch_outcome,
    rod,
    simultaneous_pinch,
)
from .morse import MorseGraph, morse_graph
from .response import LinearResponse, linear_response, smoothed_transition, stationary
from .setoriented import Map, box_map, relative_attractor, unstable_set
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
from .version import __version__

__all__ = [
    "PINCH_RULES",
    "Adaptive",
    "BoxFaces",
    "BoxGrid",
    "BoxSet",
    "FixedOscillator",
    "FreeMassDrill",
    "ImpactInfo",
    "LinearResponse",
    "Map",
    "MonteCarlo",
    "MorseGraph",
    "Orbit",
    "Outer",
    "QuasiMonteCarlo",
    "RemovalModel",
    "RodDrill",
    "Status",
    "TimeAverages",
    "TransferOperator",
    "UniformGrid",
    "__version__",
    "attractors",
    "basin_fractions",
    "basins",
    "box_map",
    "classify",
    "classify_attractors",
    "conditionally_invariant_measure",
    "density",
    "distributed",
    "ensemble_lifetimes",
    "escape_rate",
    "find_period",
    "impact_map",
    "interval",
    "invariant_measure",
    "io",
    "lifetime_statistics",
    "linear_response",
    "lyapunov_exponent",
    "lyapunov_spectrum",
    "maps",
    "mean_lifetime",
    "measures",
    "merge_touching",
    "models",
    "morse",
    "morse_graph",
    "periodic_orbit",
    "phase_of_time",
    "pinch_outcome",
    "reconstruct",
    "relative_attractor",
    "response",
    "rod",
    "simulate",
    "simultaneous_pinch",
    "smoothed_transition",
    "stationary",
    "sweep",
    "time_averages",
    "transient",
    "transition_matrix",
    "unstable_set",
]
