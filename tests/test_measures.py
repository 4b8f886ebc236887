"""Drilling measures: time averages, blows and removal, batches of designs, pooling."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SEED_Z0

import vibrojax as vj
from vibrojax import drill_analysis as da
from vibrojax import measures as M
from vibrojax.boxes import BoxGrid, BoxSet, MonteCarlo

SEED_STATE = np.array(SEED_Z0)  # an array: the batch functions take (..., 4)


def _states(model, n, seed=0):
    return vj.sweep.initial_states(model, n, seed=seed)


def test_time_averages_are_the_sums_of_an_orbit():
    # Independent path: simulate() runs the map lane by lane; sums taken here with numpy.
    model = vj.FreeMassDrill()
    n, discard = 300, 25
    a = vj.time_averages(model, SEED_STATE, n, discard=discard)
    o = vj.simulate(model, SEED_STATE, n=n + discard)
    sl = slice(discard, discard + n)
    T = o.times[discard + n] - o.times[discard]
    np.testing.assert_allclose(float(a.time), T, rtol=1e-12)
    np.testing.assert_allclose(float(a.energy_rate), o.info.deflector_energy[sl].sum() / T,
                               rtol=1e-10)
    np.testing.assert_allclose(float(a.impact_rate), o.info.deflector_hits[sl].sum() / T,
                               rtol=1e-12)
    landed = np.isin(o.status[sl], [vj.Status.LANDED, vj.Status.STUCK])
    assert float(a.landed_fraction) == pytest.approx(landed.mean(), abs=1e-15)
    np.testing.assert_allclose(np.asarray(a.final), o.states[discard + n], rtol=1e-9, atol=1e-15)
    assert float(a.plunger_rate) == pytest.approx(n / T, rel=1e-12)


def test_impulse_rate_is_the_momentum_identity_with_its_boundary_term():
    # physics.md: Σ impulses = ((1+μ)g + μF_A/M) T + [ẏ⁺ + μẋ⁺], exactly, for any orbit.
    model = vj.FreeMassDrill(mass_ratio=jnp.array([10.0, 50.0, 200.0]))
    z0 = _states(vj.FreeMassDrill(), 6)[:, None, :]
    a = vj.time_averages(model, z0, 400, discard=10)
    mu = np.array([10.0, 50.0, 200.0])
    ident = (1 + mu) * 9.81 + mu * 10.0
    np.testing.assert_allclose(np.asarray(a.identity), np.broadcast_to(ident, (6, 3)))
    ok = np.asarray(a.time) > 1e-3  # orbits that stall (see sweep.Regime.STALLED) excluded
    lhs = np.asarray(a.impulse)[ok]
    rhs = (np.asarray(a.identity) * np.asarray(a.time) + np.asarray(a.boundary))[ok]
    np.testing.assert_allclose(lhs, rhs, rtol=1e-9)
    assert np.all(np.asarray(a.failed) == 0)


def test_a_batch_of_designs_equals_one_design_at_a_time():
    # (3 steps: the map expands rounding differences by up to ~1e4 per step, so a vmapped
    # and a plain call, which round differently, separate within ~8 steps)
    z0 = _states(vj.FreeMassDrill(), 2, seed=3)
    m2, shape = vj.sweep.designs(mass_ratio=[20.0, 200.0], frequency=[18e3, 20e3, 22e3])
    g = vj.time_averages(m2, z0[:, None, None, :], 3)
    assert shape == (2, 3) and g.time.shape == (2, 2, 3)
    for i, j, mu, f in ((0, 0, 20.0, 18e3), (1, 2, 200.0, 22e3)):
        one = vj.time_averages(vj.FreeMassDrill(mass_ratio=mu, frequency=f), z0, 3)
        for name in ("time", "energy", "impulse", "final"):
            np.testing.assert_allclose(np.asarray(getattr(g, name))[:, i, j],
                                       np.asarray(getattr(one, name)), rtol=1e-9, atol=1e-15)


def test_design_axes_are_found_wherever_they_broadcast():
    mus = jnp.array([10.0, 20.0, 30.0])
    for zshape, B, D, E in (((5, 1), (5, 3), 3, 5), ((3,), (3,), 3, 1), ((2, 5, 3), (2, 5, 3), 3, 10)):
        models, b, perm, d, e = M.design_batch(vj.FreeMassDrill(mass_ratio=mus), zshape)
        assert (tuple(b), d, e) == (B, D, E)
        np.testing.assert_array_equal(np.asarray(models.mass_ratio), mus)
        assert np.asarray(models.u0).shape == (3,)
        z = jnp.arange(np.prod(B) * 4, dtype=float).reshape(B + (4,))
        back = M._from_designs(M._to_designs(z, b, perm, d, e), b, perm)
        np.testing.assert_array_equal(np.asarray(back), np.asarray(z))
        # design index d of the (D, E) layout holds mass_ratio[d]
        lab = jnp.broadcast_to(mus, B)[..., None] * jnp.ones(4)
        np.testing.assert_array_equal(np.asarray(M._to_designs(lab, b, perm, d, e))[:, :, 0],
                                      np.repeat(np.asarray(mus)[:, None], e, axis=1))


def _reference_blows(model, z, info, removal):
    """Blows of one step without a pinch, from first principles: the ball leaves the
    plunger at height U with velocity ẏ (Eq. 7) and hits the deflector at v₁ = √(ẏ² + 2gU);
    each bounce returns at α2 times the previous speed."""
    U = z[1] - model.u0 * math.cos(z[0])
    v = math.sqrt(z[3] ** 2 + 2 * model.gravity * U)
    a2 = model.alpha2
    energies = [0.5 * (1 - a2**2) * (a2**k * v) ** 2 for k in range(int(info["hits"]))]
    eth = removal.threshold / removal.ball_mass
    above = [e for e in energies if e > eth]
    return energies, len(above), sum(e - eth for e in above) / removal.specific_energy


def test_blows_match_the_bounce_sequence_of_free_flight():
    model = vj.FreeMassDrill()
    # the oscillator thrown up (ẋ > 0) so that the ball rattles on the deflector
    z = vj.sweep.initial_states(model, 400, height=(1e-3, 5e-3), separation=0.5)
    up = np.random.default_rng(0).uniform(0.5, 2.0, len(z))
    z[:, 2] += up
    z[:, 3] += up - np.random.default_rng(1).uniform(0.0, 2.0, len(z))
    _, info = vj.impact_map(model, jnp.asarray(z))
    info = vj.ImpactInfo(*(np.asarray(x) for x in info))
    sel = np.flatnonzero(~np.isfinite(info.pinch_time) & (info.deflector_hits > 0)
                         & (info.carry_time == 0))
    assert len(sel) > 50 and (info.deflector_hits[sel] > 1).sum() > 5
    removal = vj.RemovalModel(threshold=2e-4)
    b = M.blows(model, jnp.asarray(z), vj.ImpactInfo(*(jnp.asarray(x) for x in info)), removal)
    for i in sel:
        energies, n_above, removed = _reference_blows(
            model, z[i], {"hits": info.deflector_hits[i]}, removal)
        assert float(b.first[i]) == pytest.approx(energies[0], rel=1e-8)
        assert sum(energies) == pytest.approx(float(info.deflector_energy[i]), rel=1e-8)
        assert float(b.above[i]) == n_above
        assert float(b.removed[i]) == pytest.approx(removed, rel=1e-7, abs=1e-30)


@pytest.mark.parametrize("first,count,r,eth", [
    (1.0, 5.0, 0.49, 0.2), (1.0, np.inf, 0.49, 0.2), (1.0, np.inf, 0.49, 0.0),
    (1.0, 3.0, 0.0, 0.5), (0.1, 4.0, 0.81, 0.2), (2.0, 7.0, 0.81, 0.3), (1.0, 0.0, 0.5, 0.1),
])
def test_threshold_counting_against_enumeration(first, count, r, eth):
    K, over = M._above_threshold(jnp.float64(first), jnp.float64(count), jnp.float64(r),
                                 jnp.float64(eth))
    ks = range(int(min(count, 2000)))
    e = [first * r**k for k in ks]
    above = [x for x in e if x > eth]
    if eth == 0 and math.isinf(count) and r > 0:
        assert math.isinf(float(K))
        assert float(over) == pytest.approx(first / (1 - r), rel=1e-12)
    else:
        assert float(K) == len(above)
        assert float(over) == pytest.approx(sum(x - eth for x in above), rel=1e-12, abs=1e-15)


def test_pool_is_the_ratio_of_sums_with_a_delta_method_interval():
    model = vj.FreeMassDrill()
    acc = model.u0 * model.omega**2
    th = (model.gravity + model.preload) / acc
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 2 * np.pi, 200)
    phi = phi[np.cos(phi) >= th]
    a = vj.time_averages(model, np.asarray(da.release_states(model, jnp.asarray(phi))), 6)
    p = M.pool(a)
    E, T = np.asarray(a.energy), np.asarray(a.time)
    assert p["energy_rate"][0] == pytest.approx(E.sum() / T.sum(), rel=1e-12)
    boot = [(E[i].sum() / T[i].sum()) for i in
            (rng.integers(0, len(E), len(E)) for _ in range(2000))]
    assert p["energy_rate"][1] == pytest.approx(1.96 * np.std(boot), rel=0.25)


def test_invariant_measure_average_agrees_with_orbit_time_averages():
    # The hopping regime (ball at rest, oscillator hopping), a map of the release phase. With
    # a preload of 2e4 m/s^2 the hops are short and the map mildly expanding, so a 1-D Ulam
    # matrix resolves it; its error is measured by the momentum residual (the impulse rate's
    # distance from the exact identity), and the energy rate must agree within ten times that.
    # (For the seed's preload the release map expands by ~1e4 per hop; see README.)
    model = vj.FreeMassDrill(preload=2e4)
    acc = model.u0 * model.omega**2
    th = (model.gravity + model.preload) / acc
    rng = np.random.default_rng(1)
    phi = rng.uniform(0, 2 * np.pi, 4000)
    phi = phi[np.cos(phi) >= th][:1000]
    assert len(phi) == 1000
    a = vj.time_averages(model, np.asarray(da.release_states(model, jnp.asarray(phi))), 200,
                         discard=30)
    p = M.pool(a)
    T = vj.transition_matrix(da.release_map(model),
                             BoxSet.full(BoxGrid([0.0], [2 * np.pi], periodic=[True]), 10),
                             MonteCarlo(32), progress=False)
    atts = vj.attractors(T)
    mu = vj.invariant_measure(T, max(atts, key=len))
    r = da.drilling_rates(T, mu)
    resid = abs(r["impulse_rate"] / da.impulse_identity(model) - 1)
    assert resid < 1e-4
    err = abs(r["energy_rate"] / p["energy_rate"][0] - 1)
    assert err <= 10 * resid + p["energy_rate"][1] / p["energy_rate"][0]


def test_bad_input_raises():
    model = vj.FreeMassDrill()
    with pytest.raises(ValueError, match="shape"):
        vj.time_averages(model, np.zeros(3), 10)
    with pytest.raises(ValueError, match="n_impacts"):
        vj.time_averages(model, SEED_STATE, 0)
    with pytest.raises(ValueError, match="discard"):
        vj.time_averages(model, SEED_STATE, 5, discard=-1)
    with pytest.raises(ValueError, match="broadcast"):
        vj.time_averages(vj.FreeMassDrill(mass_ratio=jnp.ones(3) * 50), np.zeros((4, 4)), 5)
    with pytest.raises(ValueError, match="threshold"):
        vj.RemovalModel(threshold=-1.0)
    with pytest.raises(ValueError, match="ball_mass"):
        vj.RemovalModel(ball_mass=0.0)
