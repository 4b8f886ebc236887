"""vibrojax: set-oriented global analysis of vibro-impact drilling devices in JAX."""

__version__ = "0.1.0"

from .models import FreeMassDrill, ImpactInfo, Status, impact_map, pinch_outcome  # noqa: E402

__all__ = ["FreeMassDrill", "ImpactInfo", "Status", "impact_map", "pinch_outcome", "__version__"]
