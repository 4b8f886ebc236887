"""Design study over the mass ratio μ = M/m (other parameters: the seed's example).

See experiments/study.py for what is computed; `--quick` runs in about a minute.
Writes results/mass_study/{mass_study.json, mass_study_bifurcation.png,
mass_study_performance.png}.
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import study


def main(argv=None):
    args = study.parser(__doc__.splitlines()[0]).parse_args(argv)
    return study.run("mass_study", "mass_ratio", "mass ratio μ = M/m", lambda n: np.geomspace(2.0, 1000.0, n), args,
                     log=True)


if __name__ == "__main__":
    from vibrojax import distributed

    distributed.use_cores()  # one JAX CPU device per core: the designs split over them
    main()
