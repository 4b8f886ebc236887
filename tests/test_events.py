"""The certified root finder never skips a root (vibrojax.events)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from vibrojax.events import contact_step, first_positive_root, materialize, safe_step, taylor_shift
from vibrojax.models.free_mass import TWO_PI, _mod_2pi


def _walk(g0, g1, c2, amp, phi, n=400, tmax=60.0):
    """Iterate certified steps from (g0, g1) at phase phi; return the position reached."""
    cph, sph = jnp.cos(phi), jnp.sin(phi)
    h0 = contact_step(g0, g1, c2, amp, cph, sph, 1e-13)

    def body(_, c):
        s, g0, g1, cph, sph, first = c
        h = jnp.where(first, h0, safe_step(g0, g1, c2, amp, cph, sph))
        h = jnp.minimum(h, tmax - s)
        g0, g1, cph, sph = taylor_shift(g0, g1, c2, amp, cph, sph, h)
        return s + h, g0, g1, cph, sph, jnp.zeros_like(first)

    init = (jnp.zeros_like(g0), g0, g1, cph, sph, jnp.ones(g0.shape, bool))
    return lax.fori_loop(0, n, body, init)[0]


def _gap(c0, c1, c2, amp, phi, s):
    return c0 + c1 * s + c2 * s**2 - amp * (np.cos(phi + s) - np.cos(phi))


def test_first_positive_root_cases():
    r = np.asarray(first_positive_root(jnp.array([1.0, 1.0, 1.0, 0.0, 1.0, 1.0]),
                                       jnp.array([0.0, -3.0, 1.0, -1.0, -3.0, 1.0]),
                                       jnp.array([-1.0, 0.0, 0.0, 2.0, 2.0, 2.0])))
    np.testing.assert_allclose(r[:5], [1.0, 1 / 3, np.inf, 0.0, 0.5])
    assert r[5] == np.inf


def _first_root_branchwise(e0, e1, e2):
    """The first positive root of e0 + e1 t + e2 t², case by case in Python floats (the
    same stable forms, but only the case's own quotient is computed)."""
    disc = e1 * e1 - 4.0 * e2 * e0
    sq = math.sqrt(max(disc, 0.0))
    if e2 < 0:
        r = (e1 + sq) / (-2.0 * e2) if e1 >= 0 else (0.0 if sq - e1 <= 0 else 2.0 * e0 / (sq - e1))
    elif e2 > 0:
        r = 2.0 * e0 / (sq - e1) if (e1 < 0 and disc >= 0 and sq - e1 > 0) else math.inf
    else:
        r = e0 / -e1 if e1 < 0 else math.inf
    return max(r, 0.0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_first_positive_root_is_the_branchwise_quotient(dtype):
    """Every case of the selected-then-divided quotient against the case-by-case form, over
    signs, zeros and magnitudes from 1e-12 to 1e6: the same root to a few ulp (the
    discriminant may be contracted into a fused multiply-add), the same infinities and
    zeros; and each finite root is a root."""
    rng = np.random.default_rng(7)
    n = 20000
    mag = lambda: rng.choice([0.0, 1e-12, 1e-6, 1e-3, 1.0, 1e3, 1e6], n)
    e0 = np.abs(rng.standard_normal(n)) * mag()
    e1 = rng.standard_normal(n) * mag()
    e2 = rng.standard_normal(n) * mag()
    e0, e1, e2 = (np.asarray(v, dtype).astype(np.float64) for v in (e0, e1, e2))
    got = np.asarray(first_positive_root(*(jnp.asarray(v, dtype) for v in (e0, e1, e2))),
                     np.float64)
    want = np.array([_first_root_branchwise(*v) for v in zip(e0, e1, e2)])
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_array_equal(got == 0, want == 0)
    fin = np.isfinite(want) & (want > 0)
    assert fin.sum() > n // 3
    eps = float(jnp.finfo(dtype).eps)
    # the same root up to the discriminant's rounding (its relative error, amplified by
    # cancellation in e1² − 4 e2 e0, is at most eps·(e1² + 4|e2 e0|)/disc)
    disc = e1 * e1 - 4.0 * e2 * e0
    amp = (e1 * e1 + 4.0 * np.abs(e2 * e0)) / np.maximum(np.abs(disc), 1e-300)
    tol = 8 * eps * (1.0 + np.minimum(amp, 1e6))
    np.testing.assert_array_less(np.abs(got - want)[fin], (tol * want)[fin] + 1e-300)
    r = want[fin]
    resid = e0[fin] + e1[fin] * r + e2[fin] * r * r
    scale = e0[fin] + np.abs(e1[fin] * r) + np.abs(e2[fin]) * r * r
    assert np.all(np.abs(resid) <= 1e-6 * scale)


def test_never_skips_a_root_random_gaps():
    """Dense sampling (an independent check): no sampled point before the reached one
    has a negative gap, and the reached point is a root (or the horizon)."""
    rng = np.random.default_rng(1)
    n = 4000
    c1 = rng.uniform(-1, 1.5, n) * rng.choice([1e-6, 1e-3, 1.0], n)
    c2 = -0.5 * rng.uniform(0, 0.2, n)
    amp = rng.uniform(0.2, 1.0, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    # the gap starts at a contact (g0 = 0) and separates (g'(0) = c1 + A sin φ ≥ 0)
    g1 = np.abs(c1 + amp * np.sin(phi))
    c1 = g1 - amp * np.sin(phi)
    s = np.asarray(_walk(jnp.zeros(n), jnp.asarray(g1), jnp.asarray(c2), jnp.asarray(amp),
                         jnp.asarray(phi)))
    grid = np.linspace(0, 1, 20001)[1:]
    for i in range(n):
        ss = grid * s[i]
        g = _gap(0.0, c1[i], c2[i], amp[i], phi[i], ss)
        scale = 1e-12 * (1 + np.abs(c1[i]) * s[i] + abs(c2[i]) * s[i] ** 2)
        assert g[:-1].min() > -scale, f"lane {i}: skipped a root before {s[i]}"
        if s[i] < 60.0 - 1e-9:
            assert abs(_gap(0.0, c1[i], c2[i], amp[i], phi[i], s[i])) < 1e-9 * (1 + s[i] ** 2)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_taylor_shift_matches_direct(dtype):
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 6.3, 100)
    h = 10.0 ** rng.uniform(-8, 1, 100)
    c0, c1, c2, amp = 0.3, -0.2, -0.05, 0.9
    g0 = c0 - amp * np.cos(phi)
    g1 = c1 + amp * np.sin(phi)
    out = taylor_shift(*(jnp.asarray(v, dtype) for v in (g0, g1, c2, amp, np.cos(phi),
                                                           np.sin(phi), h)))
    want = (c0 + c1 * h + c2 * h**2 - amp * np.cos(phi + h),
            c1 + 2 * c2 * h + amp * np.sin(phi + h), np.cos(phi + h), np.sin(phi + h))
    tol = 1e-12 if dtype == jnp.float64 else 2e-5
    for o, w in zip(out, want):
        np.testing.assert_allclose(np.asarray(o), w, atol=tol)


def test_taylor_shift_small_steps_no_cancellation():
    """For tiny steps from a contact the increment is accurate to relative rounding."""
    phi, amp, c2, g1 = 1.0, 1.0, -0.1, 1e-7
    h = 1e-7
    out = taylor_shift(0.0, g1, c2, amp, np.cos(phi), np.sin(phi), h)
    exact = g1 * h + c2 * h**2 + amp * (np.cos(phi) * (1 - np.cos(h)) + np.sin(phi) * (np.sin(h) - h))
    # reference with mpmath
    import mpmath as mp
    with mp.workdps(40):  # local: other tests' reference orbits depend on the global default
        ex = mp.mpf(g1) * h + c2 * mp.mpf(h) ** 2 + amp * (mp.cos(phi) - mp.cos(phi + mp.mpf(h))
                                                           - mp.mpf(h) * mp.sin(phi))
    assert abs(float(out[0]) - float(ex)) <= 1e-14 * abs(float(ex))
    # the naive closed form cancels catastrophically here (the point of the shift)
    assert abs(exact - float(ex)) > 1e-8 * abs(float(ex))


def test_pi_over_two_parts():
    """The Cody–Waite parts of `trig` sum to π/2 (300-bit arithmetic), the leading ones
    with few enough bits that q·part is exact for the quotients the reduction allows."""
    import mpmath

    from vibrojax.events import _PIO2_PARTS

    for size, (p1, p2, p3), qbits, tol in ((8, _PIO2_PARTS[8], 20, 2.0**-120),
                                           (4, _PIO2_PARTS[4], 12, 2.0**-45)):
        with mpmath.workprec(300):  # (never the global precision: the reference map uses it)
            assert abs(mpmath.mpf(p1) + p2 + p3 - mpmath.pi / 2) < tol, size
        for p in (p1, p2):  # at most 53 − 20 (float64), 24 − 12 (float32) significant bits
            mant = abs(float(p))
            while mant != int(mant):
                mant *= 2.0
            assert int(mant).bit_length() <= (53 if size == 8 else 24) - qbits, (size, p)


@pytest.mark.parametrize("dtype, ulps", [(jnp.float64, 3.0), (jnp.float32, 24.0)])
def test_trig_against_mpmath(dtype, ulps):
    """sin x, cos x and 1 − cos x of `trig` to a few ulp of each value (relative) from
    1e-9 to 1e5 rad (6e3 in float32), multiples of π/2 included; the float32 bound is wider
    next to those multiples, where r = x − qπ/2 itself is tiny."""
    import mpmath

    from vibrojax.events import trig

    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, 3000) * 10 ** rng.uniform(-9, 5, 3000)
    x = np.concatenate([x, np.arange(-60, 61) * np.pi / 2, [0.0, np.pi / 4, -np.pi / 4]])
    x = x.astype(dtype)
    if dtype == jnp.float32:
        x = x[np.abs(x) < 6e3]
    got = [np.asarray(v, np.float64) for v in trig(jnp.asarray(x))]
    with mpmath.workprec(120):
        exact = np.array([[float(f(mpmath.mpf(float(v)))) for f in
                           (mpmath.sin, mpmath.cos, lambda t: 2 * mpmath.sin(t / 2) ** 2)]
                          for v in x])
    eps = float(jnp.finfo(dtype).eps)
    tiny = float(jnp.finfo(dtype).tiny)
    for j, name in enumerate(("sin", "cos", "1 - cos")):
        rel = np.abs(got[j] - exact[:, j]) / np.maximum(np.abs(exact[:, j]), tiny)
        assert rel.max() <= ulps * eps, (name, rel.max() / eps, x[np.argmax(rel)])
    # and the shift's sin h − h: relative accuracy below 0.25 (the series), absolute
    # (relative to h, the size of the terms it enters beside) above, where it is sin h − h
    from vibrojax.events import shift_trig

    h = np.geomspace(1e-8, 3.0, 200).astype(dtype)
    smx = np.asarray(shift_trig(jnp.asarray(h))[2], np.float64)
    with mpmath.workprec(120):
        ref = np.array([float(mpmath.sin(mpmath.mpf(float(v))) - mpmath.mpf(float(v)))
                        for v in h])
    scale = np.where(h < 0.25, np.abs(ref), h)
    assert np.max(np.abs(smx - ref) / scale) <= 8 * eps


def _stage_fn(scale):
    # a stage with several outputs that closes over a traced value (as the map's stages
    # close over the model's constants)
    return lambda x, y: (jnp.sin(x) * scale + y, x * y - scale)


def test_materialize_is_fn_also_under_vmap():
    """`materialize` returns fn(*args) bit for bit: plain, under jit, and under vmap with
    mapped and unmapped arguments, a mapped closed-over value and nested vmaps (its
    custom batching rule), and it differentiates in forward mode."""
    x = jnp.linspace(-3.0, 3.0, 24).reshape(4, 6)
    y = jnp.cos(x) + 0.5
    one = jnp.asarray(1, jnp.int32)

    def staged(x, y, scale):
        return materialize(_stage_fn(scale), (x, y), one + 0 * x.reshape(-1)[0].astype(jnp.int32))

    def same(a, b):
        for p, q in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            assert p.shape == q.shape
            np.testing.assert_array_equal(np.asarray(p), np.asarray(q))

    scale = jnp.asarray(1.5)
    same(jax.jit(staged)(x, y, scale), jax.jit(_stage_fn(scale))(x, y))
    scales = jnp.linspace(0.5, 2.0, 4)
    want = jax.jit(jax.vmap(lambda a, b, s: _stage_fn(s)(a, b)))(x, y, scales)
    same(jax.jit(jax.vmap(staged))(x, y, scales), want)
    # one argument unmapped, the closed-over value unmapped
    want = jax.jit(jax.vmap(_stage_fn(scale), in_axes=(0, None)))(x, y[0])
    same(jax.jit(jax.vmap(staged, in_axes=(0, None, None)))(x, y[0], scale), want)
    # nested vmaps
    inner = jax.vmap(staged, in_axes=(0, 0, None))
    want = jax.jit(jax.vmap(jax.vmap(lambda a, b, s: _stage_fn(s)(a, b), in_axes=(0, 0, None))))(
        x, y, scales)
    same(jax.jit(jax.vmap(inner))(x, y, scales), want)
    # forward mode (the root finder is never differentiated in reverse)
    t_got = jax.jvp(lambda a: staged(a, y, scale), (x,), (jnp.ones_like(x),))[1]
    t_want = jax.jvp(lambda a: _stage_fn(scale)(a, y), (x,), (jnp.ones_like(x),))[1]
    for p, q in zip(t_got, t_want):
        np.testing.assert_allclose(np.asarray(p), np.asarray(q), rtol=1e-15, atol=0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_mod_2pi_is_jnp_mod_bit_for_bit(dtype):
    """The loops' phase wrap (free_mass._mod_2pi) gives jnp.mod's bits everywhere: at
    the edges 0, 2π, 4π, below 0, far above, at ±inf and NaN."""
    two_pi = np.asarray(TWO_PI, dtype)
    edges = [0.0, -0.0, 1e-300, np.nextafter(two_pi, 0), two_pi, np.nextafter(two_pi, 10),
             2 * two_pi, np.nextafter(2 * two_pi, 0), np.nextafter(2 * two_pi, 100), 3 * two_pi,
             0.5 * two_pi, 1e6, -1.0, -1e-8, -7.0, np.inf, -np.inf, np.nan]
    rng = np.random.default_rng(1)
    x = np.concatenate([np.asarray(edges, dtype), rng.uniform(0, 5 * float(two_pi), 4096).astype(dtype),
                        (rng.uniform(0, 2 * float(two_pi), 512) + rng.uniform(0, 1, 512)).astype(dtype)])
    got = np.asarray(jax.jit(_mod_2pi)(jnp.asarray(x, dtype)))
    want = np.asarray(jax.jit(lambda v: jnp.mod(v, TWO_PI))(jnp.asarray(x, dtype)))
    assert got.dtype == want.dtype == dtype
    bits = np.uint64 if dtype == jnp.float64 else np.uint32
    fin = np.isfinite(want)
    np.testing.assert_array_equal(got.view(bits)[fin], want.view(bits)[fin])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))

