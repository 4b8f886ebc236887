"""The fast map against the independent mpmath reference (tests/reference.py).

States: every state of a long orbit of the seed's example (chaotic bouncing, the
squeeze and pinch that end it, the hopping regime), plus random states spread over
the region the attractor occupies. Compared: status, the contact sequence (number
of deflector impacts where no Zeno tail was closed, rest/pinch/carry), impact time,
next state, impulse and energy.
"""

import math

import numpy as np
import pytest
from helpers import SEED_Z0, compare_to_reference

import vibrojax as vj
from vibrojax import Status
from vibrojax.simulate import simulate

MODEL = vj.FreeMassDrill()
OMEGA = 2 * math.pi * 20e3


def _orbit_states(n_before=450, n_after=150, n_spread=400):
    """States of a long orbit from the seed's initial condition: the approach to the
    first landing (squeeze, pinch), the hops after it, and a spread over the rest."""
    orb = simulate(MODEL, SEED_Z0, t_end=20.0)
    landed = np.nonzero(orb.status == Status.LANDED)[0]
    j = int(landed[0]) if len(landed) else len(orb) - n_after
    near = np.arange(max(0, j - n_before), min(len(orb), j + n_after))
    spread = np.linspace(0, max(0, j - n_before), n_spread, endpoint=False).astype(int)
    return orb.states[np.unique(np.concatenate([spread, near]))]


def _random_states(n, seed):
    rng = np.random.default_rng(seed)
    u0, w = 10e-6, OMEGA * 10e-6
    ph = rng.uniform(0, 2 * np.pi, n)
    x = rng.uniform(0, 4e-3, n) * rng.choice([1.0, 1e-2], n, p=[0.8, 0.2])
    xd = rng.uniform(-0.3, 0.3, n)
    yd = xd + w * np.sin(ph) - rng.uniform(0, 3, n)
    x = np.maximum(x, u0 * np.cos(ph) + 1e-9)
    return np.stack([ph, x, xd, yd], -1)


@pytest.mark.slow
def test_long_orbit_states_match_reference():
    states = _orbit_states()
    st, bad = compare_to_reference(MODEL, states)
    assert not bad, bad[:5]
    kinds = set(np.unique(st))
    assert {Status.OK, Status.LANDED} <= kinds  # bouncing and hopping both covered


def test_random_states_match_reference():
    states = _random_states(600, seed=11)
    st, bad = compare_to_reference(MODEL, states)
    assert not bad, bad[:5]
    assert (st == Status.OK).mean() > 0.5
