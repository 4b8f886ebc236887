"""Model hierarchy: one module per model (parameters, event geometry, impact laws)."""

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

__all__ = ["CHATTER_MARGIN", "PINCH_RULES", "FreeMassDrill", "ImpactInfo", "PinchOutcome",
           "Status",
           "impact_map", "pinch_chatter_bound", "pinch_outcome", "simultaneous_pinch"]
