"""Model hierarchy: one module per model (parameters, event geometry, impact laws).

- `free_mass.FreeMassDrill`: the seed's four-dimensional free-mass drill (oscillator, ball,
  rigid stem), the package's main model;
- `fixed_oscillator.FixedOscillator`: the one-degree-of-freedom model, the oscillator held
  at a fixed stand-off (a two-dimensional map);
- `rod.RodDrill`: the drill stem as an elastic rod with unilateral rock contact, driven by
  the ball's impacts (one-way or two-way coupled to the free-mass drill).
"""

from . import fixed_oscillator, free_mass, rod
from .fixed_oscillator import FixedImpactInfo, FixedOscillator
from .free_mass import (
    CHATTER_MARGIN,
    PINCH_RULES,
    FreeMassDrill,
    ImpactInfo,
    PinchOutcome,
    Status,
    impact_map,
    pinch_chatter_bound,
    pinch_outcome,
    simultaneous_pinch,
)
from .rod import RodDrill

__all__ = ["CHATTER_MARGIN", "PINCH_RULES", "FixedImpactInfo", "FixedOscillator",
           "FreeMassDrill", "ImpactInfo", "PinchOutcome", "RodDrill", "Status",
           "fixed_oscillator", "free_mass", "impact_map", "pinch_chatter_bound",
           "pinch_outcome", "rod", "simultaneous_pinch"]
