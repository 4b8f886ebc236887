"""Pieces of the package that its benchmarks and diagnostics may use, without a promise of
stability (as ``equinox.internal``): the phases of the impact map, for profiling.

- ``map_constants(model, dtype)``: the dimensionless constants of one model;
- ``start_legs(constants, z)``: the loop state of the first leg of every lane (``z``
  dimensionless, ``(N, 4)``), with the lanes' validity and pinch flags;
- ``run_legs(constants, state, n)``: at most ``n`` certified root-finder iterations.
"""

from vibrojax.models.free_mass import map_constants, run_legs, start_legs

__all__ = ["map_constants", "run_legs", "start_legs"]
