"""impact_map with one parameter set per lane (a model whose float fields are arrays).

References: the same map called lane by lane with scalar models (``lax.map``: a loop, one
state and one scalar model at a time), and the scalar-model call itself when every lane has
the same parameters (bit for bit). Also ``jax.vmap`` of the map, which is routed to these
per-lane models (the custom_vmap rule of impact_map), against the batched call."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import orbit_states

import vibrojax as vj
from vibrojax.measures import MODEL_FIELDS


@functools.cache
def _states(mu: float) -> np.ndarray:
    return orbit_states(vj.FreeMassDrill(mass_ratio=mu), 64, 1500)


def _lanes(model, values):
    return eqx.tree_at(lambda m: [getattr(m, k) for k in MODEL_FIELDS], model,
                       [jnp.asarray(values[k]) for k in MODEL_FIELDS])


@pytest.mark.parametrize("mu, rule", [  # each rule compiles its own map: one by default
    pytest.param(2.0, "sequential", marks=pytest.mark.slow),
    pytest.param(200.0, "sequential", marks=pytest.mark.slow), (200.0, "simultaneous")])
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

    # lane by lane: a scalar model per state, one state at a time (a loop; vmap would be
    # folded into the per-lane batched call under test)
    zv, iv = jax.jit(lambda m, z: jax.lax.map(lambda a: one(*a), (m, z)))(
        _lanes(model, vals), jnp.asarray(Z))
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


@pytest.mark.slow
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


def _assert_same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_vmap_over_states_is_the_batched_call():
    """A vmap over single states runs as one batched call (custom_vmap): bit for bit the
    batched result, nested vmaps too, and its gradients are the batched Jacobian's
    diagonal blocks."""
    model = vj.FreeMassDrill(mass_ratio=2.0)
    Z = jnp.asarray(_states(2.0)[:512])
    one = lambda z: vj.impact_map(model, z, budget=4)  # small budget: retry tiers in use
    batched = jax.jit(one)(Z)
    assert np.mean(np.asarray(batched[1].iterations) > 4) > 0.05
    _assert_same(jax.jit(jax.vmap(one))(Z), batched)
    _assert_same(jax.jit(jax.vmap(jax.vmap(one)))(Z.reshape(16, 32, 4)),
                 jax.tree_util.tree_map(lambda x: x.reshape((16, 32) + x.shape[1:]), batched))
    # vmap over a batch axis of batches (the inner call already batched)
    _assert_same(jax.jit(jax.vmap(one))(Z.reshape(8, 64, 4)),
                 jax.tree_util.tree_map(lambda x: x.reshape((8, 64) + x.shape[1:]), batched))
    # gradients through the vmapped map: the state Jacobian lane by lane (to rounding,
    # amplified next to grazing, where the derivative grows like 1/sqrt)
    out = lambda z: one(z)[0][..., 2] + one(z)[1].deflector_impulse
    g = np.asarray(jax.jit(jax.vmap(jax.grad(out)))(Z[:32]))
    J = np.asarray(jnp.einsum("iij->ij", jax.jit(jax.jacfwd(out))(Z[:32])))
    scale = np.abs(J).max(axis=1, keepdims=True)
    np.testing.assert_allclose(g / scale, J / scale, rtol=0, atol=1e-8)


def _assert_close(a, b):
    (za, ia), (zb, ib) = a, b
    np.testing.assert_array_equal(np.asarray(ia.status), np.asarray(ib.status))
    np.testing.assert_array_equal(np.asarray(ia.deflector_hits), np.asarray(ib.deflector_hits))
    scale = np.array([1.0, 1e-3, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(za) / scale, np.asarray(zb) / scale, rtol=0,
                               atol=1e-9)


@pytest.mark.slow
def test_vmap_over_models_is_the_per_lane_call():
    """vmap over designs (a model field mapped, states mapped or shared) is batched lane by
    lane (vmap's own batching: a design's rounding must not depend on the other designs in
    the call); it agrees with the per-lane model's batched call, and the design gradient
    with the per-lane one."""
    model = vj.FreeMassDrill()
    Z = jnp.asarray(_states(200.0)[:256])
    mus = jnp.linspace(100.0, 400.0, 8)
    f = lambda mu, z: vj.impact_map(eqx.tree_at(lambda m: m.mass_ratio, model, mu), z)
    per_lane = jax.jit(f)(mus[:, None], Z.reshape(8, 32, 4))
    _assert_close(jax.jit(jax.vmap(f))(mus, Z.reshape(8, 32, 4)), per_lane)
    shared = jax.jit(jax.vmap(f, in_axes=(0, None)))(mus, Z[:32])
    _assert_close(shared, jax.jit(f)(mus[:, None], jnp.broadcast_to(Z[:32], (8, 32, 4))))
    # and a design comes out the same alone as beside the others (bit for bit)
    _assert_same(jax.tree_util.tree_map(lambda x: x[:2], jax.jit(jax.vmap(f))(mus, Z.reshape(8, 32, 4))),
                 jax.jit(jax.vmap(f))(mus[:2], Z.reshape(8, 32, 4)[:2]))
    dmu = lambda mu, z: jnp.sum(f(mu, z)[0][..., 2])
    g = jax.jit(jax.vmap(jax.grad(dmu)))(mus, Z.reshape(8, 32, 4))
    ref = [jax.grad(dmu)(mus[i], Z.reshape(8, 32, 4)[i]) for i in range(3)]
    np.testing.assert_allclose(np.asarray(g[:3]), np.asarray(ref), rtol=1e-9)
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
