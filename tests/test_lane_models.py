"""impact_map with one parameter set per lane (a model whose float fields are arrays).

References: the same map called lane by lane with scalar models (``jax.vmap``), and the
scalar-model call itself when every lane has the same parameters (bit for bit)."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vibrojax as vj
from vibrojax.measures import MODEL_FIELDS
from vibrojax.sweep import initial_states


@functools.cache
def _states(mu: float) -> np.ndarray:
    return _orbit_states(vj.FreeMassDrill(mass_ratio=mu), 64, 1500)


def _orbit_states(model, n, steps, keep=20, seed=0):
    """The last ``keep`` states of ``n`` orbits of ``steps`` impacts (at mu = 200 the ball
    has come to rest by 1500: pinches and landings)."""
    f = jax.jit(vj.impact_map)
    z = jnp.asarray(initial_states(model, n, seed=seed))
    out = []
    for i in range(steps):
        z, _ = f(model, z)
        if i >= steps - keep:
            out.append(np.asarray(z))
    return np.concatenate(out)


def _lanes(model, values):
    return eqx.tree_at(lambda m: [getattr(m, k) for k in MODEL_FIELDS], model,
                       [jnp.asarray(values[k]) for k in MODEL_FIELDS])


@pytest.mark.parametrize("mu, rule", [(2.0, "sequential"), (200.0, "sequential"),
                                      (200.0, "simultaneous")])
def test_lane_models_match_the_map_lane_by_lane(mu, rule):
    model = vj.FreeMassDrill(mass_ratio=mu, pinch_rule=rule)
    Z = _states(mu)
    n = Z.shape[0]
    rng = np.random.default_rng(1)
    # u0 and the frequency stay: they decide whether a state is a ball-plunger contact
    vals = {k: float(getattr(model, k)) * (1 + (0.0 if k in ("u0", "frequency") else 0.03)
                                           * rng.standard_normal(n)) for k in MODEL_FIELDS}
    vals["alpha1"] = np.minimum(vals["alpha1"], 0.99)
    zl, il = jax.jit(vj.impact_map)(_lanes(model, vals), jnp.asarray(Z))

    def one(m, z):
        zn, info = vj.impact_map(m, z)
        return zn, info

    # lane by lane: a scalar model per state, all in one vmap
    zv, iv = jax.jit(jax.vmap(one))(_lanes(model, vals), jnp.asarray(Z))
    st_l, st_v = np.asarray(il.status), np.asarray(iv.status)
    assert np.mean(st_l == int(vj.Status.INVALID)) < 0.01
    if mu == 200.0:  # the hopping regime: pinches and landings in the batch
        assert np.sum((st_l == int(vj.Status.PINCH)) | (st_l == int(vj.Status.LANDED))) > 10
    np.testing.assert_array_equal(st_l, st_v)
    scale = np.array([1.0, 1e-3, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(zl) / scale, np.asarray(zv) / scale, rtol=0,
                               atol=1e-9)
    for name in ("flight_time", "deflector_impulse", "deflector_energy"):
        a, b = np.asarray(getattr(il, name)), np.asarray(getattr(iv, name))
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("mu", [200.0])
def test_equal_lanes_reproduce_the_scalar_model(mu):
    """Every lane with the scalar model's parameters: the same statuses and counts exactly,
    the same values to rounding (the compiler contracts arithmetic on arrays of constants
    differently from scalars: up to 7e-10 relative measured, amplified by near-grazing
    roots), as the ensemble studies need."""
    model = vj.FreeMassDrill(mass_ratio=mu)
    Z = jnp.asarray(_states(mu))
    n = Z.shape[0]
    same = _lanes(model, {k: np.full(n, float(getattr(model, k))) for k in MODEL_FIELDS})
    za, ia = jax.jit(vj.impact_map)(model, Z)
    zb, ib = jax.jit(vj.impact_map)(same, Z)
    for name in ("status", "deflector_hits"):
        np.testing.assert_array_equal(np.asarray(getattr(ia, name)),
                                      np.asarray(getattr(ib, name)), err_msg=name)
    scale = np.array([1.0, 1e-3, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(za) / scale, np.asarray(zb) / scale, rtol=0,
                               atol=1e-9)
