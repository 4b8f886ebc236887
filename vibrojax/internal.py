"""Pieces of the package that its benchmarks and diagnostics may use, without a promise of
stability (as ``equinox.internal``): the phases of the impact map, for profiling.

- ``map_constants(model, dtype)``: the dimensionless constants of one model;
- ``start_legs(constants, z)``: the loop state of the first leg of every lane (``z``
  dimensionless, ``(N, 4)``), with the lanes' validity and pinch flags;
- ``run_legs(constants, state, n)``: at most ``n`` iterations of the general leg machine
  (every leg kind);
- ``flight_legs(constants, state, cap, n)``: at most ``n`` iterations of the lean flight
  loop (flights and deflector bounces; each lane up to ``cap`` iterations in all), the
  state handed back for the general machine;
- ``legs(constants, state, budget, retry)``: the map's whole root finder (flight loop,
  general pass, retry tiers).
"""

from vibrojax.models.free_mass import flight_legs, legs, map_constants, run_legs, start_legs

__all__ = ["flight_legs", "legs", "map_constants", "run_legs", "start_legs"]
