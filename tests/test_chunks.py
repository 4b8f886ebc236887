"""A batch of more than CHUNK lanes runs in chunks (free_mass._search): each lane's result
is the one it gets in a small batch, in whatever chunk and position it lands, for the
common and the rare legs, per-lane models and the derivatives. The reference is the map
on small batches (below CHUNK: no chunks, the path every other test checks against the
independent references)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import orbit_states

import vibrojax as vj
from vibrojax import distributed
from vibrojax.drill_analysis import attractor_region_states
from vibrojax.models.free_mass import CHUNK


def _population(model, n):
    """Attractor-region flights, and states of long orbits (rests, carries, pinches,
    landings) spread through the batch."""
    z = np.array(attractor_region_states(n, seed=3, model=model))
    # The orbits are chaotic: which of their states go on to rest, pinch or land moves
    # with any change of rounding, so take those first (from the last 32 states of each
    # orbit) and fill up with the others.
    rare = orbit_states(model, 16, 1500, keep=32)
    info = jax.jit(vj.impact_map)(model, jnp.asarray(rare))[1]
    plain = (np.asarray(info.status) == vj.Status.OK) & ~np.isfinite(np.asarray(info.rest_time))
    rare = rare[np.argsort(plain, kind="stable")[:128]]
    idx = np.random.default_rng(0).choice(n, rare.shape[0], replace=False)
    z[idx] = rare
    return z


def _small_batches(model, z, size=1000):
    """The map on batches of ``size`` lanes; a per-lane model split with them."""
    f = jax.jit(vj.impact_map)
    lanes = [k for k in ("mass_ratio", "alpha2") if np.ndim(getattr(model, k))]
    parts = []
    for s in range(0, z.shape[0], size):
        m = eqx.tree_at(lambda m: [getattr(m, k) for k in lanes], model,
                        [getattr(model, k)[s:s + size] for k in lanes]) if lanes else model
        parts.append(jax.tree_util.tree_map(np.asarray, f(m, jnp.asarray(z[s:s + size]))))
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x), *parts)


def _agree(out, ref):
    (zn, info), (zr, ir) = out, ref
    for name in ("status", "deflector_hits", "iterations"):
        np.testing.assert_array_equal(np.asarray(getattr(info, name)), getattr(ir, name),
                                      err_msg=name)
    # the same arithmetic, but XLA may round a fused product differently in the chunked
    # program, and a root then moves within the root finder's tolerance (16 eps of the
    # time flown): agreement to 1e-11 of the state's scale (rad, m, m/s, m/s), far below
    # anything a lane mixed up with another would show
    np.testing.assert_array_less(np.abs(np.asarray(zn) - zr),
                                 1e-11 * (np.abs(zr) + [1.0, 1e-3, 1.0, 1.0]))
    for name in ("flight_time", "deflector_impulse", "deflector_energy", "impact_speed"):
        r = getattr(ir, name)
        np.testing.assert_allclose(np.asarray(getattr(info, name)), r, rtol=1e-11,
                                   atol=1e-11 * np.median(np.abs(r[np.isfinite(r)])), err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("mu", [200.0, 2.0])
def test_chunked_batch_matches_small_batches(mu):
    model = vj.FreeMassDrill(mass_ratio=mu)
    n = 2 * CHUNK + 37  # three chunks, the last padded
    z = _population(model, n)
    out = jax.jit(vj.impact_map)(model, jnp.asarray(z))
    ref = _small_batches(model, z)
    status = ref[1].status
    # the flights, and the rare kinds too: balls that come to rest, pinches or landings
    assert (status == vj.Status.OK).sum() > 0.9 * n
    assert np.isin(status, [vj.Status.PINCH, vj.Status.LANDED]).sum() >= 2
    assert np.isfinite(ref[1].rest_time).sum() >= 2
    _agree(out, ref)
    # a batch of batches: the same lanes in the same chunks
    out2 = jax.jit(vj.impact_map)(model, jnp.asarray(z[: 2 * CHUNK]).reshape(4, -1, 4))
    np.testing.assert_array_equal(np.asarray(out2[0]).reshape(-1, 4), np.asarray(out[0])[: 2 * CHUNK])


@pytest.mark.slow
def test_chunked_per_lane_models_and_vmap():
    base = vj.FreeMassDrill()
    n = CHUNK + 500
    z = _population(base, n)
    rng = np.random.default_rng(4)
    model = eqx.tree_at(lambda m: (m.mass_ratio, m.alpha2), base,
                        (jnp.asarray(200.0 * (1 + 0.05 * rng.standard_normal(n))),
                         jnp.asarray(0.7 * (1 + 0.05 * rng.standard_normal(n)))))
    _agree(jax.jit(vj.impact_map)(model, jnp.asarray(z)), _small_batches(model, z))
    # a vmap over states folds into the batched (chunked) call: bit for bit
    zb, ib = jax.jit(lambda z: vj.impact_map(base, z))(jnp.asarray(z))
    zv, iv = jax.jit(jax.vmap(lambda z: vj.impact_map(base, z)))(jnp.asarray(z))
    np.testing.assert_array_equal(np.asarray(zv), np.asarray(zb))
    np.testing.assert_array_equal(np.asarray(iv.status), np.asarray(ib.status))


@pytest.mark.slow
def test_chunked_derivatives_match_small_batches():
    model = vj.FreeMassDrill()
    n = CHUNK + 9
    z = jnp.asarray(attractor_region_states(n, seed=5))
    t = jnp.asarray(np.random.default_rng(6).standard_normal((n, 4)) * [1e-3, 1e-5, 1e-3, 1e-3])

    def tangent(m, z, t, dmu):
        dm = jax.tree_util.tree_map(jnp.zeros_like, m)
        dm = eqx.tree_at(lambda d: d.mass_ratio, dm, jnp.asarray(dmu))
        return jax.jvp(lambda m, z: vj.impact_map(m, z)[0], (m, z), (dm, t))[1]

    f = jax.jit(tangent)
    whole = np.asarray(f(model, z, t, 1.0))
    parts = np.concatenate([np.asarray(f(model, z[s:s + 1000], t[s:s + 1000], 1.0))
                            for s in range(0, n, 1000)])
    assert np.isfinite(whole).mean() > 0.99
    np.testing.assert_allclose(whole, parts, rtol=1e-9, atol=1e-12)


def test_use_cores_checks_its_argument_and_comes_too_late_quietly():
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match="positive integer"):
            distributed.use_cores(bad)
    jax.devices()  # the backend is up (the tests' process): nothing changes
    assert distributed.use_cores(2) is None
    assert distributed.use_cores() is None
