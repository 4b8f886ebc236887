"""The fast map against the independent mpmath reference (tests/reference.py).

States: every state of a long orbit of the seed's example (chaotic bouncing, the
squeeze and pinch that end it, the hopping regime), plus random states spread over
the region the attractor occupies. Compared: status, the contact sequence (number
of deflector impacts where no Zeno tail was closed, rest/pinch/carry), impact time,
next state, impulse and energy.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import vibrojax as vj
from vibrojax import Status
from vibrojax.simulate import simulate

import reference as R  # noqa: E402  (tests/ is on sys.path under pytest rootdir conftest)

MODEL = vj.FreeMassDrill()
OMEGA = 2 * math.pi * 20e3


def _orbit_states(n_before=450, n_after=150, n_spread=400):
    """States of a long orbit from the seed's initial condition: the approach to the
    first landing (squeeze, pinch), the hops after it, and a spread over the rest."""
    orb = simulate(MODEL, [0.0, 1e-3, 0.0, -1e-3], t_end=20.0)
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


def _compare(states, rtol_t=1e-10):
    zn, info = vj.impact_map(MODEL, jnp.asarray(states))
    zn = np.asarray(zn)
    st = np.asarray(info.status)
    bad = []
    for i, z in enumerate(states):
        ref = R.reference_step(tuple(float(v) for v in z))
        name = Status(int(st[i])).name
        if name != ref["status"]:
            bad.append((i, "status", name, ref["status"], ref["events"]))
            continue
        if name == "INVALID":
            continue
        T, Tr = float(info.flight_time[i]), ref["flight_time"]
        # relative to the flight time, with a floor of 1e-14 rad for sub-ps chatter
        if abs(T - Tr) * OMEGA > rtol_t * Tr * OMEGA + 1e-14:
            bad.append((i, "time", T, Tr, ref["events"]))
            continue
        zr = np.array(ref["z"])
        dphi = (zn[i, 0] - zr[0] + np.pi) % (2 * np.pi) - np.pi
        scale = np.array([1e-3, 1.0, 1.0])
        if abs(dphi) > 1e-9 or np.any(np.abs(zn[i, 1:] - zr[1:]) > 1e-9 * (np.abs(zr[1:]) + scale)):
            bad.append((i, "state", zn[i], zr, ref["events"]))
            continue
        for key in ("deflector_impulse", "deflector_energy"):
            a, b = float(getattr(info, key)[i]), ref[key]
            if abs(a - b) > 1e-9 * (abs(b) + 1.0):
                bad.append((i, key, a, b, ref["events"]))
        if "Z" not in ref["events"] and not np.isfinite(float(info.rest_time[i])):
            if int(info.deflector_hits[i]) != ref["deflector_hits"]:
                bad.append((i, "hits", int(info.deflector_hits[i]), ref["deflector_hits"],
                            ref["events"]))
    return st, bad


def test_long_orbit_states_match_reference():
    states = _orbit_states()
    st, bad = _compare(states)
    assert not bad, bad[:5]
    kinds = set(np.unique(st))
    assert {Status.OK, Status.LANDED} <= kinds  # bouncing and hopping both covered


def test_random_states_match_reference():
    states = _random_states(600, seed=11)
    st, bad = _compare(states)
    assert not bad, bad[:5]
    assert (st == Status.OK).mean() > 0.5
