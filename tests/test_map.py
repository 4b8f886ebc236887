"""The impact map: parameters, impact laws, momentum identity, non-penetration, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SEED_Z0

import vibrojax as vj
from vibrojax import Status
from vibrojax.drill_analysis import attractor_region_states
from vibrojax.simulate import reconstruct, simulate


@pytest.fixture(scope="module")
def model():
    return vj.FreeMassDrill()


@pytest.fixture(scope="module")
def orbit(model):
    return simulate(model, SEED_Z0, t_end=0.3)


# --- parameters -------------------------------------------------------------------------
def test_defaults_are_the_seed_example(model):
    assert model.to_dict() == {"u0": 10e-6, "frequency": 20e3, "mass_ratio": 200.0,
                               "alpha1": 0.9, "alpha2": 0.7, "preload": 10.0, "gravity": 9.81}


@pytest.mark.parametrize("field,value", [
    ("u0", -1e-6), ("frequency", 0.0), ("frequency", -5.0), ("mass_ratio", 0.0),
    ("mass_ratio", -2.0), ("alpha1", -0.1), ("alpha1", 1.5), ("alpha2", 1.01),
    ("preload", -9.81), ("preload", -20.0), ("gravity", 0.0), ("u0", float("nan")),
    ("alpha2", float("nan")), ("preload", float("inf")),
])
def test_invalid_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        vj.FreeMassDrill(**{field: value})


def test_bad_state_shape_raises(model):
    with pytest.raises(ValueError, match="shape"):
        vj.impact_map(model, jnp.zeros((3,)))


# --- invalid states -----------------------------------------------------------------------
def test_invalid_states_get_status_and_are_returned(model):
    u0, w = 10e-6, 2 * np.pi * 20e3 * 10e-6
    z = jnp.array([
        [0.0, u0 - 1e-6, 0.0, 0.0],            # ball below the deflector (u < 0)
        [np.pi / 2, 1e-3, 0.0, w + 0.5],       # ball moving up into the plunger
        [0.0, np.nan, 0.0, 0.0],               # not finite
        [0.0, np.inf, 0.0, 0.0],
    ])
    zn, info = vj.impact_map(model, z)
    assert np.all(np.asarray(info.status) == Status.INVALID)
    np.testing.assert_array_equal(np.asarray(zn), np.asarray(z))
    assert np.all(np.asarray(info.flight_time) == 0)


# --- laws at every impact -------------------------------------------------------------------
def test_restitution_and_momentum_at_plunger_impacts(model, orbit):
    """On the seed's orbit and on one step from 4096 states over the attractor's region
    (a chaotic orbit's own legs depend on rounding; the population's do not)."""
    mu, a1 = 200.0, 0.9
    g, a = 9.81, 10.0
    Zp = vj.drill_analysis.attractor_region_states(4096)
    Zn, info_p = vj.impact_map(model, jnp.asarray(Zp))
    Z0 = np.concatenate([orbit.states[:-1], Zp])
    Z1 = np.concatenate([orbit.states[1:], np.asarray(Zn)])
    info = jax.tree_util.tree_map(lambda x, y: np.concatenate([np.asarray(x), np.asarray(y)]),
                                  orbit.info, info_p)
    st = np.asarray(info.status)
    T = np.asarray(info.flight_time)
    ok = np.isin(st, [Status.OK, Status.GRAZING, Status.STICKING])
    assert ok.sum() > 1000
    ph, _x, xd, yd = Z1.T
    p_after = xd + model.u0 * model.omega * np.sin(ph)
    # restitution: relative velocity after = α1 · approach speed
    np.testing.assert_allclose((p_after - yd)[ok], a1 * np.asarray(info.impact_speed)[ok],
                               rtol=1e-9, atol=1e-12)
    # momentum: legs without deflector impacts have ẏ⁻ = ẏ − gT and ẋ⁻ = ẋ − (g+a)T
    nohit = ok & (np.asarray(info.deflector_hits) == 0)
    assert nohit.sum() > 100
    before = (Z0[:, 3] - g * T) + mu * (Z0[:, 2] - (g + a) * T)
    after = Z1[:, 3] + mu * Z1[:, 2]
    np.testing.assert_allclose(after[nohit], before[nohit], rtol=1e-12, atol=1e-12)


def test_momentum_identity_every_leg(model, orbit):
    """Σ deflector impulses = (1+μ)gT + μ(F_A/M)T + [ẏ + μẋ] on every single leg."""
    mu, g, a = 200.0, 9.81, 10.0
    Z, info = orbit.states, orbit.info
    T = np.asarray(info.flight_time)
    rhs = ((1 + mu) * g + mu * a) * T + (Z[1:, 3] + mu * Z[1:, 2]) - (Z[:-1, 3] + mu * Z[:-1, 2])
    imp = np.asarray(info.deflector_impulse)
    np.testing.assert_allclose(imp, rhs, rtol=1e-10, atol=1e-10 * np.abs(imp).max())


def test_momentum_identity_on_resting_and_stack_legs(model):
    """The same identity per leg on the hopping regime: from stack releases the tip hops on
    the resting ball (support impulse while it rests) and lands plastically (stack
    contact up to the next release), legs the seed's orbit does not reach."""
    mu, g, a = 200.0, 9.81, 10.0
    phases = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    z = jnp.asarray(vj.drill_analysis.release_states(model, phases))
    landed = resting = 0
    for _ in range(6):
        zn, info = vj.impact_map(model, z)
        st = np.asarray(info.status)
        ok = (st != Status.BUDGET) & (st != Status.INVALID)
        Z0, Z1 = np.asarray(z)[ok], np.asarray(zn)[ok]
        T = np.asarray(info.flight_time)[ok]
        rhs = ((1 + mu) * g + mu * a) * T + (Z1[:, 3] + mu * Z1[:, 2]) - (Z0[:, 3] + mu * Z0[:, 2])
        imp = np.asarray(info.deflector_impulse)[ok]
        np.testing.assert_allclose(imp, rhs, rtol=1e-10, atol=1e-10 * np.abs(imp).max())
        landed += int(np.sum(st == Status.LANDED))
        resting += int(np.sum(np.isfinite(np.asarray(info.rest_time))[ok]))
        z = zn
    assert landed > 50 and resting > 50  # the legs in question were exercised


@pytest.mark.parametrize("mu", [10.0, 200.0])
def test_mean_impulse_rate_identity(mu):
    """Time average over a long orbit: (1+μ)g + μ F_A/M within 1% (physics.md)."""
    m = vj.FreeMassDrill(mass_ratio=mu)
    orb = simulate(m, SEED_Z0, t_end=40.0)
    rate = orb.deflector_impulse_rate()
    expect = (1 + mu) * 9.81 + mu * 10.0
    assert abs(rate / expect - 1) < 0.01, (rate, expect, len(orb))


def test_non_penetration_on_fine_grid(model, orbit):
    t = np.linspace(orbit.times[0], orbit.times[-1], 400_001)
    r = reconstruct(orbit, t)
    scale = 1e-12
    assert r["y"].min() >= -scale
    assert (r["u"] - r["y"]).min() >= -scale
    # continuity: the reconstruction ends each leg where the next state starts
    rr = reconstruct(orbit, orbit.times[1:])
    np.testing.assert_allclose(rr["x"], orbit.states[1:, 1], atol=1e-12)


# --- batching, jit, vmap, dtypes ------------------------------------------------------------
def _random_states(n, seed=0):
    return attractor_region_states(n, seed=seed)


def test_jit_vmap_and_batch_agree(model):
    z = jnp.asarray(_random_states(64))
    zb, ib = jax.jit(lambda z: vj.impact_map(model, z))(z)
    zv, iv = jax.vmap(lambda z: vj.impact_map(model, z))(z)
    # different compilations round differently; roots agree to the convergence tolerance
    np.testing.assert_allclose(np.asarray(zb), np.asarray(zv), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(ib.status), np.asarray(iv.status))
    z2 = z.reshape(8, 8, 4)
    zr, ir = vj.impact_map(model, z2)
    assert zr.shape == (8, 8, 4) and ir.status.shape == (8, 8)
    np.testing.assert_allclose(np.asarray(zr).reshape(64, 4), np.asarray(zb), rtol=1e-9, atol=1e-12)


def test_float32_works_and_is_close(model):
    z = _random_states(2000, seed=3)
    _z64, i64 = vj.impact_map(model, jnp.asarray(z))
    z32, i32 = vj.impact_map(model, jnp.asarray(z, jnp.float32))
    assert z32.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(z32)))
    same = np.asarray(i64.status) == np.asarray(i32.status)
    assert same.mean() > 0.99
    t64, t32 = np.asarray(i64.flight_time), np.asarray(i32.flight_time)
    rel = np.abs(t32 - t64) / t64
    assert np.median(rel[same]) < 1e-4


@pytest.mark.slow
def test_budget_retry_resolves_lanes(model):
    z = jnp.asarray(_random_states(4000, seed=5))
    z_lo, i_lo = vj.impact_map(model, z, budget=2, retry=())
    st = np.asarray(i_lo.status)
    assert (st == Status.BUDGET).sum() > 100
    # unfinished lanes hand back their input
    np.testing.assert_array_equal(np.asarray(z_lo)[st == Status.BUDGET], np.asarray(z)[st == Status.BUDGET])
    z_hi, i_hi = vj.impact_map(model, z, budget=4, retry=((64, 1.0), (4096, 0.1)))
    z_ref, i_ref = vj.impact_map(model, z, budget=4096, retry=())
    assert not np.any(np.asarray(i_hi.status) == Status.BUDGET)
    np.testing.assert_array_equal(np.asarray(i_hi.status), np.asarray(i_ref.status))
    np.testing.assert_allclose(np.asarray(z_hi), np.asarray(z_ref), rtol=1e-12, atol=1e-15)


def test_absolute_time_does_not_degrade_accuracy(model):
    """Starting at t0 = 1e3 s in phase with the excitation gives the same orbit."""
    from vibrojax.simulate import phase_of_time
    t0 = 1000.0 + 3.7e-6
    ph0 = phase_of_time(model, t0)
    np.testing.assert_allclose(ph0, np.mod(2 * np.pi * 20e3 * 3.7e-6, 2 * np.pi), atol=1e-9)
    z = np.array(SEED_Z0)
    z[0] = ph0
    a = simulate(model, z, t0=0.0, n=50)
    b = simulate(model, z, t0=t0, n=50)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_allclose(b.times - t0, a.times, atol=1e-12)
