"""Model hierarchy: one module per model (parameters, event geometry, impact laws)."""

from .free_mass import FreeMassDrill, ImpactInfo, Status, drill_map, impact_map, pinch_outcome

__all__ = ["FreeMassDrill", "ImpactInfo", "Status", "drill_map", "impact_map", "pinch_outcome"]
