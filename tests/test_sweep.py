"""Parameter studies: design grids, initial states, regime classification, batched sweeps,
the momentum identity along a sweep, and the dimensionless scaling of the map."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import vibrojax as vj
from vibrojax import sweep
from vibrojax.measures import StepSamples


def test_designs_make_grids_and_validate():
    m, shape = sweep.designs(mass_ratio=[10.0, 20.0, 30.0])
    assert shape == (3,) and np.asarray(m.mass_ratio).shape == (3,)
    assert float(m.frequency) == 20e3
    m, shape = sweep.designs(mass_ratio=[10.0, 20.0], preload=[0.0, 5.0, 10.0])
    assert shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(m.preload)[1], [0.0, 5.0, 10.0])
    np.testing.assert_array_equal(np.asarray(m.mass_ratio)[:, 2], [10.0, 20.0])
    with pytest.raises(ValueError, match="alpha1"):
        sweep.designs(alpha1=[0.5, 1.5])
    with pytest.raises(ValueError, match="unknown"):
        sweep.designs(mass=[1.0])
    with pytest.raises(ValueError, match="one or two"):
        sweep.designs()


def test_initial_states_are_valid_contact_states_for_every_design():
    m, _ = sweep.designs(frequency=[5e3, 20e3, 40e3])
    z = sweep.initial_states(m, 64, seed=1)
    assert z.shape == (64, 3, 4)
    for j, f in enumerate([5e3, 20e3, 40e3]):
        model = vj.FreeMassDrill(frequency=f)
        _, info = vj.impact_map(model, jnp.asarray(z[:, j]))
        assert not np.any(np.asarray(info.status) == vj.Status.INVALID)
        # the ball leaves the plunger: ydot <= plunger velocity, and lies below it
        w = model.u0 * model.omega
        assert np.all(z[:, j, 3] <= z[:, j, 2] + w * np.sin(z[:, j, 0]) + 1e-15)
        assert np.all(z[:, j, 1] - model.u0 * np.cos(z[:, j, 0]) >= 0.3e-3 - 1e-15)
    assert sweep.initial_states(vj.FreeMassDrill(), 5).shape == (5, 4)
    with pytest.raises(ValueError, match="positive"):
        sweep.initial_states(vj.FreeMassDrill(), 0)


def _samples(states, status, flight):
    n = states.shape[-2]
    zeros = np.zeros(states.shape[:-1])
    return StepSamples(states, np.broadcast_to(flight, zeros.shape), zeros, zeros, zeros, zeros,
                       zeros, np.broadcast_to(status, zeros.shape).astype(np.int32)[..., :n])


def test_classify_orbits_finds_periods_regimes_and_wraps_the_phase():
    model = vj.FreeMassDrill()
    rng = np.random.default_rng(0)
    K = 64
    cycle = np.array([[2 * np.pi - 1e-12, 1e-3, 0.1, -1.0], [1.0, 2e-3, 0.2, -2.0],
                      [3.0, 3e-3, -0.1, -0.5]])
    per3 = np.stack([cycle[k % 3] for k in range(K)])
    # every other return of the first state lies just across 2π (phase 1e-12 instead of
    # 2π − 1e-12): the same phase, so still a period-3 recurrence
    per3[::6, 0] = 1e-12
    rand = np.stack([rng.uniform(0, 2 * np.pi, K), rng.uniform(0, 5e-3, K),
                     rng.uniform(-1, 1, K), rng.uniform(-3, 0, K)], -1)
    states = np.stack([per3, rand, rand, per3, rand])
    status = np.zeros((5, K), np.int32)
    status[2, 10] = vj.Status.LANDED
    status[4, 3] = vj.Status.BUDGET
    flight = np.full((5, K), 1e-3)
    flight[3] = 1e-13  # time stops
    r = sweep.classify_orbits(model, _samples(states, status, flight), max_period=8)
    assert list(r.regime) == [sweep.Regime.PERIODIC, sweep.Regime.CHAOTIC, sweep.Regime.HOPPING,
                              sweep.Regime.STALLED, sweep.Regime.FAILED]
    assert r.period[0] == 3 and r.period[1] == 0
    fr = sweep.regime_fractions(sweep.Regimes(r.regime[:, None], r.period[:, None],
                                              r.spread[:, None]))
    assert fr["periodic"][0] == pytest.approx(0.2) and fr["period"][0] == 3
    with pytest.raises(ValueError, match="max_period"):
        sweep.classify_orbits(model, _samples(states[:, :10], status[:, :10], flight[:, :10]),
                              max_period=8)


def test_a_thousand_value_sweep_is_one_batched_call_and_matches_single_designs():
    mus = np.geomspace(5.0, 1000.0, 1000)
    m, _ = sweep.designs(mass_ratio=mus)
    z0 = sweep.initial_states(vj.FreeMassDrill(), 2, seed=4)
    b = sweep.bifurcation(m, z0, n_keep=4, discard=2, max_period=2)
    assert b.samples.states.shape == (2, 1000, 4, 4)
    assert b.regimes.regime.shape == (2, 1000)
    for j in (0, 617, 999):  # three steps in: before rounding differences grow (measures tests)
        one = vj.measures.step_samples(vj.FreeMassDrill(mass_ratio=float(mus[j])), z0, 1,
                                       discard=2)
        np.testing.assert_allclose(b.samples.states[:, j, 0], np.asarray(one.states)[:, 0],
                                   rtol=1e-9, atol=1e-15)


def test_impulse_identity_holds_along_a_sweep():
    # physics.md: the mean impulse rate is (1+μ)g + μF_A/M for every design; over finite
    # orbits the boundary term [ẏ + μẋ]/T is what is left, so pooled over many orbits the
    # rate is within a few per cent and converges as 1/T.
    mus = np.array([5.0, 20.0, 80.0, 200.0, 600.0])
    m, _ = sweep.designs(mass_ratio=mus)
    z0 = sweep.initial_states(vj.FreeMassDrill(), 24, seed=2)[:, None, :]
    a = vj.time_averages(m, z0, 1500, discard=100)
    p = vj.measures.pool(a, axis=0)
    ident = (1 + mus) * 9.81 + mus * 10.0
    np.testing.assert_allclose(p["impulse_rate"][0], ident, rtol=0.02)
    exact = np.asarray(a.identity) * np.asarray(a.time) + np.asarray(a.boundary)
    np.testing.assert_allclose(np.asarray(a.impulse), exact, rtol=1e-9)


def test_designs_with_equal_dimensionless_groups_have_the_same_dimensionless_orbit():
    # (A, ε, a) = (u0, g, F_A/M) / (ℓ, ℓΩ², ℓΩ²), ℓ = u0 + (g + |F_A/M|)/Ω², with μ, α1, α2:
    # u0 → λu0 with Ω → Ω/√λ keeps them; so does scaling u0, g and F_A/M together at fixed Ω.
    base = vj.FreeMassDrill()
    lam = 4.0
    twins = [vj.FreeMassDrill(u0=base.u0 * lam, frequency=base.frequency / math.sqrt(lam)),
             vj.FreeMassDrill(u0=base.u0 * 3, gravity=base.gravity * 3, preload=base.preload * 3)]
    z0 = sweep.initial_states(base, 8, seed=5)

    def units(model):
        ell, om, vel = (float(v) for v in model.scales())
        return np.array([1.0, ell, vel, vel]), om, vel

    sb = units(base)[0]

    def dimensionless(model, n):
        s, om, vel = units(model)
        a = vj.time_averages(model, jnp.asarray(z0 / sb * s), n)  # the same start, rescaled
        return np.asarray(a.final) / s, np.asarray(a.time) * om, np.asarray(a.energy) / vel**2

    zb, tb, eb = dimensionless(base, 3)
    for twin in twins:
        np.testing.assert_allclose(np.asarray(twin.dimensionless()),
                                   np.asarray(base.dimensionless()), rtol=1e-12)
        zt, tt, et = dimensionless(twin, 3)
        np.testing.assert_allclose(zt, zb, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(tt, tb, rtol=1e-8)
        np.testing.assert_allclose(et, eb, rtol=1e-7, atol=1e-12)
    # a design with other groups does not give the same orbit
    zo, _, _ = dimensionless(vj.FreeMassDrill(u0=base.u0 * lam), 3)
    assert np.max(np.abs(zo - zb)) > 1e-3


def test_match_attractors_follows_branches():
    prev = [np.array([0.1, 0.1]), np.array([0.8, 0.5])]
    cur = [np.array([0.82, 0.52]), np.array([0.4, 0.9]), np.array([0.12, 0.08])]
    assert sweep.match_attractors(prev, cur) == [1, None, 0]
    assert sweep.match_attractors([], cur) == [None, None, None]
