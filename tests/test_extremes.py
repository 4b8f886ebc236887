"""Numerical stability at the extremes: grazing, chatter and sticking, rattling to rest,
the pinch, extreme mass ratios and restitutions, u0 → 0, preload near −g, float32.

Each case checks that every state is finite, that the statuses are the expected
ones, that the momentum identity holds on every leg, and that the map agrees with
the independent reference (tests/reference.py) on states of the case's orbit.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as R
from helpers import SEED_Z0, compare_to_reference

import vibrojax as vj
from vibrojax import Status
from vibrojax.simulate import simulate


def _check_orbit(model, z0, n, n_ref=60, t_end=None):
    orb = simulate(model, z0, n=n, t_end=t_end)
    assert np.all(np.isfinite(orb.states))
    st = orb.status
    assert not np.any(np.isin(st, [Status.INVALID, Status.BUDGET])), np.bincount(st)
    mu, g, a = float(model.mass_ratio), float(model.gravity), float(model.preload)
    Z, T = orb.states, np.asarray(orb.info.flight_time)
    rhs = ((1 + mu) * g + mu * a) * T + (Z[1:, 3] + mu * Z[1:, 2]) - (Z[:-1, 3] + mu * Z[:-1, 2])
    imp = np.asarray(orb.info.deflector_impulse)
    np.testing.assert_allclose(imp, rhs, rtol=1e-9, atol=1e-10 * max(1.0, np.abs(imp).max()))
    pick = np.unique(np.linspace(0, len(orb) - 1, n_ref).astype(int))
    _, bad = compare_to_reference(model, orb.states[pick])
    assert not bad, bad[:3]
    return orb


@pytest.mark.parametrize("mu", [1.0, pytest.param(10.0, marks=pytest.mark.slow), 1e6])
def test_extreme_mass_ratios(mu):
    model = vj.FreeMassDrill(mass_ratio=mu)
    _check_orbit(model, SEED_Z0, 400)
    if mu == 10.0:
        # a heavy ball: the tip landing on it pinches; where the pinch separates, it
        # relaunches the ball (an ordinary impact next), from every release phase
        z = jnp.asarray(vj.drill_analysis.release_states(
            model, np.linspace(0, 2 * np.pi, 32, endpoint=False)))
        z1, i1 = vj.impact_map(model, z)
        pinched = np.asarray(i1.status) == Status.PINCH
        assert pinched.sum() >= 8 and np.all(np.isin(i1.status, [Status.PINCH, Status.LANDED]))
        _, i2 = vj.impact_map(model, z1)
        assert np.all(np.asarray(i2.status)[pinched] == Status.OK)


@pytest.mark.parametrize("a1,a2", [(0.0, 0.7), (1.0, 0.7), (0.9, 0.0), (0.9, 1.0), (0.0, 0.0)])
def test_extreme_restitution(a1, a2):
    orb = _check_orbit(vj.FreeMassDrill(alpha1=a1, alpha2=a2), SEED_Z0, 300)
    if a1 == 0.0 and a2 > 0.0:
        # a plastic plunger impact while the plunger pulls away sticks the ball
        assert np.any(np.isin(orb.status, [Status.STICKING, Status.CARRIED]))


def test_chatter_and_sticking_carry_release():
    """α1 = 0.5: chatter closes into sticking; the carry ends at the release phase with
    zero relative velocity and A cos φ = F_A/M (physics.md, "ball carried")."""
    m = vj.FreeMassDrill(alpha1=0.5)
    orb = _check_orbit(m, SEED_Z0, 600)
    carried = orb.status == Status.CARRIED
    assert carried.any()
    ph, _x, xd, yd = orb.states[1:][carried].T
    u0om = float(m.u0) * float(m.omega)
    np.testing.assert_allclose(xd + u0om * np.sin(ph) - yd, 0.0, atol=1e-12)  # r = 0
    np.testing.assert_allclose(float(m.u0) * float(m.omega) ** 2 * np.cos(ph), float(m.preload),
                               rtol=1e-9)


def test_rattling_to_rest_then_pinch():
    """Zero preload: the ball rattles to rest on the deflector (closed Zeno tail)
    and the plunger lands on it."""
    m = vj.FreeMassDrill(preload=0.0, alpha2=0.5)
    orb = _check_orbit(m, SEED_Z0, 300)
    rested = np.isfinite(np.asarray(orb.info.rest_time))
    assert rested.any()
    assert np.any(np.isin(orb.status[rested], [Status.PINCH, Status.LANDED]))


def test_pinch_outcomes_match_reference():
    for mu in (1.0, 10.0, 50.0, 200.0, 1e4, 1e6):
        for start in ((0.0, -1.0), (-1.0, -1.0)):
            v, q, imp, eng, _n, sep, ok = (np.asarray(x) for x in
                                         vj.pinch_outcome(mu, 0.9, 0.7, *start))
            rv, rq, rimp, reng, _rn, rsep = (float(x) for x in
                                            R.pinch_outcome(mu, 0.9, 0.7, start=start))
            assert bool(sep) == bool(rsep) and bool(ok)
            np.testing.assert_allclose([v, q], [rv, rq], atol=1e-12)
            np.testing.assert_allclose(imp, rimp, rtol=1e-10)
            np.testing.assert_allclose(eng, reng, rtol=1e-8)
    # physics.md: 10 sub-impacts at μ = 10, 38 at μ = 50 (both kinds; n counts deflector ones)
    assert int(vj.pinch_outcome(10.0, 0.9, 0.7, 0.0, -1.0).hits) * 2 == 10
    assert int(vj.pinch_outcome(50.0, 0.9, 0.7, 0.0, -1.0).hits) * 2 == 38
    assert not bool(vj.pinch_outcome(200.0, 0.9, 0.7, 0.0, -1.0).separated)


def test_pinch_early_exit_is_the_fixed_loop_and_the_reference():
    """The root finder runs the squeezed balls' sequences and the per-lane models' unit
    sequences with early exit (a while loop, stopped once every lane of the call
    separated; the lanes that separate early wait for the rest). The frozen state of a
    separated sequence makes it the fixed loop's result bit for bit, alone and batched,
    and both match the scalar reference."""
    rng = np.random.default_rng(5)
    n = 64
    mu = np.concatenate([[1.0, 10.0, 50.0, 200.0, 1e4, 1e6], 10 ** rng.uniform(-1, 4, n - 6)])
    a1, a2 = rng.uniform(0.05, 0.95, n), rng.uniform(0.05, 0.95, n)
    v0 = np.where(rng.random(n) < 0.5, 0.0, -1.0)
    q0 = -rng.uniform(0.2, 1.0, n)
    args = [jnp.asarray(x) for x in (mu, a1, a2, v0, q0)]
    fixed = jax.jit(jax.vmap(vj.pinch_outcome))(*args)
    early = jax.jit(jax.vmap(lambda *a: vj.pinch_outcome(*a, early_exit=True)))(*args)
    for f, e in zip(fixed, early):
        np.testing.assert_array_equal(np.asarray(e), np.asarray(f))
    sep = np.asarray(fixed.separated)
    assert sep.any() and (~sep).any()  # sequences that separate and geometric ones
    for i in (0, 3, int(np.argmax(~sep)), n - 1):
        one = vj.pinch_outcome(*(float(x[i]) for x in (mu, a1, a2, v0, q0)), early_exit=True)
        for f, e in zip(fixed, one):
            np.testing.assert_array_equal(np.asarray(e), np.asarray(f)[i])
        rv, rq, rimp, _reng, _rn, rsep = (float(x) for x in R.pinch_outcome(
            mu[i], a1[i], a2[i], start=(v0[i], q0[i])))
        assert bool(one.separated) == bool(rsep)
        np.testing.assert_allclose([float(one.v), float(one.q)], [rv, rq], atol=1e-12)
        np.testing.assert_allclose(float(one.impulse), rimp, rtol=1e-10)


@pytest.mark.slow
def test_u0_to_zero():
    _check_orbit(vj.FreeMassDrill(u0=1e-9), SEED_Z0, 200)
    # without vibration the stack never releases: the orbit ends STUCK (absorbing)
    orb = simulate(vj.FreeMassDrill(u0=0.0), SEED_Z0, n=500)
    assert orb.status[-1] == Status.STUCK
    assert np.all(np.isfinite(orb.states))
    # it ends at rest: ball on the deflector, tip (x - u0 cos phi = x) on the ball
    np.testing.assert_array_equal(orb.states[-1, 1:], 0.0)
    # the momentum identity on every leg (physics.md), per unit ball mass
    mu, g, a = 200.0, 9.81, 10.0
    Z, T = orb.states, np.asarray(orb.info.flight_time)
    rhs = ((1 + mu) * g + mu * a) * T + (Z[1:, 3] + mu * Z[1:, 2]) - (Z[:-1, 3] + mu * Z[:-1, 2])
    imp = np.asarray(orb.info.deflector_impulse)
    np.testing.assert_allclose(imp, rhs, rtol=1e-9, atol=1e-10 * np.abs(imp).max())
    # nothing drives it: the energy delivered to the deflector is at most the initial energy
    # (kinetic, gravity and the preload's work down to x = 0), the rest lost at the plunger
    x0, yd0 = SEED_Z0[1], SEED_Z0[3]
    E0 = 0.5 * yd0**2 + ((1 + mu) * g + mu * a) * x0
    assert 0.0 < np.asarray(orb.info.deflector_energy).sum() <= E0
    _zn, info = vj.impact_map(vj.FreeMassDrill(u0=0.0), jnp.asarray(orb.states[-1:]))
    assert int(info.status[0]) == Status.STUCK and float(info.flight_time[0]) == 0.0


@pytest.mark.slow
def test_preload_near_minus_g():
    """Net downward acceleration of the oscillator 0.01 m/s²: very long hops."""
    _check_orbit(vj.FreeMassDrill(preload=-9.8), SEED_Z0, 150, n_ref=40)


def test_grazing_arrival_bisection():
    """Bisect the ball's launch speed onto the boundary where the first contact
    switches from the plunger to the deflector: at the boundary the plunger contact
    is a grazing one; the map stays finite, flags it, and matches the reference."""
    m = vj.FreeMassDrill()
    w = float(m.u0) * float(m.omega)

    def first(ydot):
        z = jnp.array([[1.0, 2e-4, -0.05, ydot]])
        _zn, info = vj.impact_map(m, z)
        return int(info.deflector_hits[0]), info

    lo, hi = -0.05 + w * math.sin(1.0) - 2.0, -0.05 + w * math.sin(1.0) - 1e-4
    h_lo, h_hi = first(lo)[0], first(hi)[0]
    assert h_lo != h_hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if first(mid)[0] == h_lo:
            lo = mid
        else:
            hi = mid
    statuses = []
    for y in (lo, hi):
        _, info = first(y)
        assert np.isfinite(float(info.flight_time[0]))
        statuses.append(int(info.status[0]))
    # at the boundary (one ulp apart) the plunger contact is a tangency: flagged
    assert Status.GRAZING in statuses
    # a little away from it the contact is decidable: both agree, as the speed → 0
    for dy in (1e-10, 1e-8, 1e-6):
        near = np.array([[1.0, 2e-4, -0.05, y] for y in (lo - dy, hi + dy)])
        _, bad = compare_to_reference(m, near)
        assert not bad, (dy, bad)


@pytest.mark.slow
def test_float32_orbit_finite_and_statistics():
    m = vj.FreeMassDrill()
    z = np.asarray(simulate(m, SEED_Z0, n=300).states)
    z32, i32 = vj.impact_map(m, jnp.asarray(z, jnp.float32))
    _z64, i64 = vj.impact_map(m, jnp.asarray(z))
    assert z32.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(z32)))
    s32, s64 = np.asarray(i32.status), np.asarray(i64.status)
    assert not np.any(s32 == Status.INVALID)
    assert (s32 == s64).mean() > 0.9
