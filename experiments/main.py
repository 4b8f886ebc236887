"""The package's main job on its built-in default (``scripts/run``).

1. Figs. 4-7 of the seed (experiments/time_series.py): the time series of the
   oscillator and the ball from the seed's initial conditions.
2. The relative global attractor of the seed's example, its transfer operator,
   attractors and invariant measure (experiments/attractor.py), at a depth that
   finishes in a few minutes on a 2-core machine; pass --depth to go deeper.

Everything is written under results/; the paths are printed at the end.
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import time_series


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depth", type=int, default=None, help="subdivision depth of the attractor")
    ap.add_argument("--skip-attractor", action="store_true")
    args, rest = ap.parse_known_args(argv)
    from vibrojax import distributed

    distributed.use_cores()  # one JAX CPU device per core: the engine shards over them
    time_series.main([])
    if args.skip_attractor:
        return
    import attractor
    attractor.main(rest + ([] if args.depth is None else ["--depth", str(args.depth)]))


if __name__ == "__main__":
    main()
