"""Design study over the excitation frequency f (Hz) (other parameters: the seed's example).

See experiments/study.py for what is computed; `--quick` runs in about a minute.
Writes results/frequency_study/{frequency_study.json, frequency_study_bifurcation.png,
frequency_study_performance.png}.
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import study


def main(argv=None):
    args = study.parser(__doc__.splitlines()[0]).parse_args(argv)
    return study.run("frequency_study", "frequency", "excitation frequency f (Hz)", lambda n: np.linspace(5e3, 40e3, n), args,
                     log=False)


if __name__ == "__main__":
    from vibrojax import distributed

    distributed.use_cores()  # one JAX CPU device per core: the designs split over them
    main()
