"""Design study over the preload F_A/M (m/s²) (other parameters: the seed's example).

See experiments/study.py for what is computed; `--quick` runs in about a minute.
Writes results/preload_study/{preload_study.json, preload_study_bifurcation.png,
preload_study_performance.png}.
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import study


def main(argv=None):
    args = study.parser(__doc__.splitlines()[0]).parse_args(argv)
    return study.run("preload_study", "preload", "preload F_A/M (m/s²)", lambda n: np.linspace(0.0, 200.0, n), args,
                     log=False)


if __name__ == "__main__":
    from vibrojax import distributed

    distributed.use_cores()  # one JAX CPU device per core: the designs split over them
    main()
