"""Interval enclosures of jittable maps (vibrojax/interval.py).

References: random points inside each box evaluated by the map itself (containment),
mpmath's interval arithmetic at 200 bits on the same single-occurrence expressions, where
naive interval evaluation gives the exact range (containment and tightness), the closed-form
range of the Hénon map, and mpmath values of exp/log/... (the ulp assumption).
"""

import functools
import zlib

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from helpers import henon
from jax import lax

from vibrojax.interval import (
    SUPPORTED_PRIMITIVES,
    TRANSCENDENTAL_ULPS,
    Interval,
    enclosure,
    eval_jaxpr_interval,
)

iv = mpmath.iv
MP_PREC = 200


def leslie(z):
    return jnp.stack([(19.6 * z[0] + 23.68 * z[1]) * jnp.exp(-0.1 * (z[0] + z[1])), 0.7 * z[0]])


def mix_arith(z):
    """Every arithmetic and transcendental rule, variables used repeatedly."""
    x, y, w = z[0], z[1], z[2]
    c0 = jnp.sin(x) * jnp.cos(y) + jnp.tanh(w) - jnp.sqrt(y**2 + 1) + jnp.log(x**2 + 2)
    c1 = jnp.maximum(x, y) - jnp.minimum(w, 0.5) / (y**2 + 3) + jnp.abs(x - w) + jnp.square(w)
    c2 = jnp.exp(-0.1 * (x + y)) * x**3 - (y**2 + 0.5) ** -2 + jnp.expm1(w) + jax.nn.sigmoid(x)
    return jnp.stack([c0, c1 * x * x, c2])


@jax.jit
def _inner(u):
    return u * jnp.cos(u) - 0.5


def mix_struct(z):
    """Structural primitives, calls, reductions, conversions and a constant mask."""
    g = z[jnp.array([2, 0, 1])]  # gather with constant indices
    d = lax.dynamic_slice(z, (1,), (2,))
    p = jnp.pad(z, (1, 1), constant_values=0.25)[1:4][::-1]  # pad, slice, rev
    m = jnp.where(jnp.array([True, False, True]), z, -z)  # select_n, constant predicate
    m = m + jnp.where(jnp.asarray([1.0, 2.0, 3.0], z.dtype) > 1.5, z, 2 * z)  # constant test
    t = z.reshape(3, 1).T.reshape(3)
    c = jnp.clip(z, -1, 1) + jax.nn.relu(z) + jax.checkpoint(jnp.sin)(z) + _inner(z)
    r = jnp.concatenate([d, z[:1]]) + jnp.sum(z) + jnp.max(z) * jnp.linalg.norm(z)
    f32 = (z * 1.1).astype(jnp.float32).astype(z.dtype) + jnp.floor(10 * z) / 10
    a = jnp.asarray([[1.0, -2.0, 0.5], [0.0, 3.0, 1.0], [-1.0, 0.25, 0.0]], z.dtype)
    dots = a @ z + (z @ z) * jnp.dot(z, a) + jnp.outer(z, z[::-1]) @ jnp.sin(z)  # dot_general
    return g * p - m + t * c + r + f32 + dots


def partial_domain(z):
    return jnp.stack([jnp.sqrt(z[0]) + z[1], jnp.log(z[1]) * z[0]])


def constant_component(z):
    return jnp.stack([z[0] * z[1], jnp.asarray(2.5, z.dtype)])


MAPS = {
    "henon": (henon, 2, 1.5),
    "leslie": (leslie, 2, 20.0),
    "mix_arith": (mix_arith, 3, 2.0),
    "mix_struct": (mix_struct, 3, 2.0),
    "partial_domain": (partial_domain, 2, 1.0),
    "constant_component": (constant_component, 2, 1.0),
}


@functools.cache
def jitted_bound(f, n):
    """One jitted enclosure per map, so that tests with equal shapes compile once."""
    return jax.jit(enclosure(f, n))


def random_boxes(rng, n_boxes, n, scale, dtype):
    """Boxes with centres in [-scale, scale]^n and widths 10^U(-8, 0) * scale per side."""
    centre = rng.uniform(-scale, scale, (n_boxes, n))
    width = scale * 10.0 ** rng.uniform(-8, 0, (n_boxes, n))
    lo = (centre - width / 2).astype(dtype)
    hi = (centre + width / 2).astype(dtype)
    return lo, np.maximum(hi, lo)


def points_in(rng, lo, hi, n_pts):
    """Uniform points in each box, plus its corners (first 2^n rows are the corners)."""
    n = lo.shape[1]
    corners = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T
    u = np.concatenate([corners, rng.uniform(0, 1, (n_pts, n))])
    pts = lo[:, None, :] + u[None] * (hi - lo)[:, None, :]
    return np.clip(pts, lo[:, None, :], hi[:, None, :]).astype(lo.dtype)


# ---------------------------------------------------------------------------------------
# Containment: the map's own values at many points lie in the enclosure, always.
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("name", list(MAPS))
def test_contains_map_values(name, dtype):
    f, n, scale = MAPS[name]
    rng = np.random.default_rng(zlib.crc32(f"{name}-{dtype.__name__}".encode()))
    lo, hi = random_boxes(rng, 96, n, scale, dtype)
    pts = points_in(rng, lo, hi, 200)
    lo2, hi2 = (np.asarray(a) for a in jitted_bound(f, n)(jnp.asarray(lo), jnp.asarray(hi)))
    assert lo2.dtype == dtype and lo2.shape == (96, n)
    vals = np.asarray(jax.jit(jax.vmap(jax.vmap(f)))(jnp.asarray(pts)))
    if dtype == np.float32:  # a float32 enclosure also holds the near-exact float64 values
        vals64 = np.asarray(jax.jit(jax.vmap(jax.vmap(f)))(jnp.asarray(pts, np.float64)))
        fin64 = np.isfinite(vals64)
        assert vals64.dtype == np.float64 and fin64.mean() > 0.2
        inside64 = (vals64 >= lo2[:, None, :]) & (vals64 <= hi2[:, None, :])
        assert np.all(inside64 | ~fin64)
    fin = np.isfinite(vals)
    assert fin.mean() > (0.2 if name == "partial_domain" else 0.99)
    inside = (vals >= lo2[:, None, :]) & (vals <= hi2[:, None, :])
    assert np.all(inside | ~fin)
    # an empty (NaN) enclosure only where the map is NaN at every sampled point
    empty = np.isnan(lo2) | np.isnan(hi2)
    assert not np.any(fin & empty[:, None, :])
    if name == "partial_domain":
        assert empty.any() and (~empty).any()
        return
    assert not empty.any()
    if name in ("henon", "leslie"):  # not trivially wide: near the sampled range
        spread = vals.max(1) - vals.min(1)
        width = hi2 - lo2
        assert np.median(width / np.maximum(spread, np.finfo(dtype).eps)) < 3


# ---------------------------------------------------------------------------------------
# Against mpmath's interval arithmetic on single-occurrence expressions.
# ---------------------------------------------------------------------------------------


def _mono(fn, x):
    """Range of an increasing function over an mpmath interval, as an enclosing interval."""
    a, b = fn(mpmath.mpf(x.a)), fn(mpmath.mpf(x.b))  # exact endpoints (zero-width)
    pad = mpmath.mpf(2) ** (-MP_PREC + 20)
    return iv.mpf([a - pad * (1 + abs(a)), b + pad * (1 + abs(b))])


def _ivmax(x, c):
    return iv.mpf([max(mpmath.mpf(x.a), c), max(mpmath.mpf(x.b), c)])


def _ivmin(x, c):
    return iv.mpf([min(mpmath.mpf(x.a), c), min(mpmath.mpf(x.b), c)])


C = np.array([1.5, -2.0, 0.25, 3.0])

# Each component uses each variable at most once: interval evaluation gives the exact
# range, so the reference interval is the range (up to 2^-200).
SINGLE = [
    (
        lambda z: 1 - 1.4 * z[0] ** 2 + z[1],
        lambda x, y, w, v: 1 - iv.mpf(1.4) * x**2 + y,
    ),
    (
        lambda z: jnp.sin(z[0]) * jnp.cos(z[1]) + jnp.tanh(z[2]) - jnp.sqrt(z[3]),
        lambda x, y, w, v: iv.sin(x) * iv.cos(y) + _mono(mpmath.tanh, w) - iv.sqrt(v),
    ),
    (
        lambda z: jnp.exp(z[0]) / (z[1] ** 2 + 2) + jnp.log(z[3]) * jnp.expm1(z[2]),
        lambda x, y, w, v: iv.exp(x) / (y**2 + 2) + iv.log(v) * iv.expm1(w),
    ),
    (
        lambda z: (
            jnp.abs(z[0] - 0.3)
            + jnp.maximum(z[1], 0.2)
            - jnp.minimum(z[2], 0.7)
            + jax.nn.sigmoid(z[3])
        ),
        lambda x, y, w, v: (
            abs(x - iv.mpf(0.3))
            + _ivmax(y, mpmath.mpf(0.2))
            - _ivmin(w, mpmath.mpf(0.7))
            + _mono(lambda t: 1 / (1 + mpmath.exp(-t)), v)
        ),
    ),
    (
        lambda z: z[0] ** 3 - z[3] ** -2 + z[1] ** 4 * 0.5 - z[2] ** 5,
        lambda x, y, w, v: x**3 - v**-2 + y**4 * iv.mpf(0.5) - w**5,
    ),
    (
        lambda z: jnp.sum(jnp.asarray(C, z.dtype) * z),
        lambda x, y, w, v: sum(iv.mpf(float(c)) * t for c, t in zip(C, (x, y, w, v))),
    ),
    (
        lambda z: jnp.dot(jnp.asarray(C, z.dtype), z),
        lambda x, y, w, v: sum(iv.mpf(float(c)) * t for c, t in zip(C, (x, y, w, v))),
    ),
]


def _single_map(z):
    return jnp.stack([e(z) for e, _ in SINGLE[:4]])


def _reference_boxes(rng, width):
    """Centres in [-2, 2] for x, y, w; v in [0.5, 3] (sqrt, log, v**-2); some on extrema."""
    k = 48
    centre = np.column_stack([rng.uniform(-2, 2, (k, 3)), rng.uniform(0.5, 3, (k, 1))])
    centre[:8, 0] = np.pi / 2 + rng.uniform(-width / 3, width / 3, 8)  # sin maximum
    centre[8:16, 1] = rng.uniform(-width / 3, width / 3, 8)  # cos maximum, y**4 at 0
    centre[16:24, 0] = 0.3 + rng.uniform(-width / 3, width / 3, 8)  # abs kink
    centre[24:32, 1] = np.pi + rng.uniform(-width / 3, width / 3, 8)  # cos minimum
    return centre - width / 2, centre + width / 2


@functools.cache
def _as_map(expr_jnp):
    def f(z):
        return jnp.stack([expr_jnp(z), z[1], z[2], z[3]])

    return f


def _check_against_mpmath(expr_jnp, expr_iv, lo, hi, ratio_tol):
    n = 4
    f = _as_map(expr_jnp)

    lo2, hi2 = (np.asarray(a)[:, 0] for a in jitted_bound(f, n)(lo, hi))
    worst = mpmath.mpf(0)
    with mpmath.workprec(MP_PREC):
        iv.prec = MP_PREC
        for b in range(lo.shape[0]):
            args = [iv.mpf([float(lo[b, i]), float(hi[b, i])]) for i in range(n)]
            ref = expr_iv(*args)
            ra, rb = mpmath.mpf(ref.a), mpmath.mpf(ref.b)
            ours_lo, ours_hi = mpmath.mpf(float(lo2[b])), mpmath.mpf(float(hi2[b]))
            assert ours_lo <= ra and ours_hi >= rb
            if ratio_tol is not None:
                worst = max(worst, (ours_hi - ours_lo) / (rb - ra) - 1)
    if ratio_tol is not None:
        assert worst < ratio_tol
    return float(worst)


@pytest.mark.parametrize("index", range(len(SINGLE)))
def test_contains_mpmath_range_and_is_tight(index):
    expr_jnp, expr_iv = SINGLE[index]
    rng = np.random.default_rng(100 + index)
    lo, hi = _reference_boxes(rng, 1e-3)
    _check_against_mpmath(expr_jnp, expr_iv, lo, hi, 1e-6)
    # wide boxes: containment only (still exact ranges, but do not demand the ratio)
    lo, hi = _reference_boxes(rng, 0.7)
    _check_against_mpmath(expr_jnp, expr_iv, lo, hi, 1e-9)


def test_degenerate_boxes_few_ulps():
    """lo == hi: the enclosure is a few ulps wide and holds mpmath's exact value."""
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-2, 2, (200, 3)), rng.uniform(0.5, 3, (200, 1))])
    lo2, hi2 = (np.asarray(a) for a in jax.jit(enclosure(_single_map, 4))(x, x))
    scale = np.maximum(np.abs(lo2), 1.0)
    scale[:, 0] = 1 + 1.4 * x[:, 0] ** 2 + np.abs(x[:, 1])  # largest intermediate
    ulps = (hi2 - lo2) / np.spacing(scale)
    # arithmetic only (Hénon component): about 2 ulps per operation
    assert ulps[:, 0].max() <= 12
    # with transcendental widening: at most 2 * (sum of allowances) + arithmetic
    assert ulps.max() <= 2 * (16 + 8 + 8 + 16 + 8) + 40
    with mpmath.workprec(MP_PREC):
        iv.prec = MP_PREC
        for b in range(0, 200, 10):
            args = [iv.mpf(float(t)) for t in x[b]]
            for k, (_, e_iv) in enumerate(SINGLE[:4]):
                ref = e_iv(*args)
                assert mpmath.mpf(float(lo2[b, k])) <= mpmath.mpf(ref.a)
                assert mpmath.mpf(float(hi2[b, k])) >= mpmath.mpf(ref.b)


# ---------------------------------------------------------------------------------------
# Tightness as boxes shrink
# ---------------------------------------------------------------------------------------


def _henon_range_width(lo, hi):
    """Exact width of the range of 1 - 1.4 x^2 + y and 0.3 x over a box (closed form)."""
    a, b = lo[:, 0], hi[:, 0]
    sq_max = np.maximum(a**2, b**2)
    sq_min = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(a**2, b**2))
    return np.column_stack([1.4 * (sq_max - sq_min) + (hi[:, 1] - lo[:, 1]), 0.3 * (b - a)])


def test_henon_width_ratio_tends_to_one():
    rng = np.random.default_rng(11)
    bound = jax.jit(enclosure(henon, 2))
    centre = rng.uniform(-1.2, 1.2, (200, 2))
    excess = []
    for w in [1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7]:
        lo, hi = centre - w / 2, centre + w / 2
        lo2, hi2 = (np.asarray(a) for a in bound(lo, hi))
        ratio = (hi2 - lo2) / _henon_range_width(lo, hi)
        assert np.all(ratio >= 1 - 1e-9)
        excess.append(np.max(ratio - 1))
    # single-occurrence components: only rounding, about 1e-16 / w
    assert all(
        e < 1e-15 / w * 50 for e, w in zip(excess, [1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7])
    )
    assert excess[-1] < 1e-7


def test_leslie_width_is_first_order_natural_extension():
    """x, y occur twice in the Leslie map (dependency): the width is that of naive interval
    arithmetic to first order, E w (43.28 + 0.2 A) with A = 19.6 x + 23.68 y, E = e^{-0.1(x+y)}
    (not the range width E w (|19.6 - 0.1 A| + |23.68 - 0.1 A|)), up to O(w^2)."""
    rng = np.random.default_rng(12)
    bound = jax.jit(enclosure(leslie, 2))
    centre = rng.uniform(1.0, 30.0, (64, 2))
    a = 19.6 * centre[:, 0] + 23.68 * centre[:, 1]
    e = np.exp(-0.1 * centre.sum(1))
    g = np.linspace(0, 1, 21)
    grid = np.array(np.meshgrid(g, g, indexing="ij")).reshape(2, -1).T
    fv = jax.jit(jax.vmap(jax.vmap(leslie)))
    dev = []
    for w in [1e-2, 1e-3, 1e-4, 1e-5]:
        lo, hi = centre - w / 2, centre + w / 2
        lo2, hi2 = (np.asarray(t) for t in bound(lo, hi))
        width = (hi2 - lo2)[:, 0]
        dev.append(np.max(np.abs(width / (e * w * (43.28 + 0.2 * np.abs(a))) - 1)))
        vals = np.asarray(fv(jnp.asarray(lo[:, None] + grid[None] * w)))
        sampled = vals.max(1)[:, 0] - vals.min(1)[:, 0]  # <= range width <= ours
        assert np.all(width >= sampled)
        range_width = e * w * (np.abs(19.6 - 0.1 * a) + np.abs(23.68 - 0.1 * a))
        np.testing.assert_allclose(sampled, range_width, rtol=20 * w + 1e-6)
    # second order in w (here ~4e-3 w^2), until rounding (~1e-9 relative) takes over
    assert np.all(np.array(dev) <= 0.01 * np.array([1e-2, 1e-3, 1e-4, 1e-5]) ** 2 + 2e-8)


# ---------------------------------------------------------------------------------------
# The assumption on XLA's transcendental functions, and FTZ/DAZ
# ---------------------------------------------------------------------------------------

_TRANSC = {
    "exp": (jnp.exp, mpmath.exp, (-700.0, 700.0), (-87.0, 88.0)),
    "log": (jnp.log, mpmath.log, (1e-300, 1e300), (1e-37, 1e37)),
    "sin": (jnp.sin, mpmath.sin, (-1e5, 1e5), (-1e5, 1e5)),
    "cos": (jnp.cos, mpmath.cos, (-1e5, 1e5), (-1e5, 1e5)),
    "tanh": (jnp.tanh, mpmath.tanh, (-25.0, 25.0), (-12.0, 12.0)),
    "expm1": (jnp.expm1, mpmath.expm1, (-40.0, 40.0), (-20.0, 20.0)),
    "logistic": (jax.nn.sigmoid, lambda t: 1 / (1 + mpmath.exp(-t)), (-40.0, 40.0), (-20.0, 20.0)),
}
# Worst points seen in a 4e5-point scan against long double (float64 / float32).
_HARD = {
    "exp": ([-581.8583300271009], [80.804565]),
    "log": ([1.0919725537106435], [1.4130837]),
    "sin": ([3.346727550816082, np.pi, 1e22], [65159.25]),
    "cos": ([-1.8095871779794628, np.pi / 2], [-53543.21]),
    "tanh": ([-16.27522838094163], [-5.9079027]),
    "expm1": ([0.00048753095138064187], [0.0019366015]),
    "logistic": ([-36.75828432678935], [-16.686644]),
}


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_transcendental_error_within_half_allowance(dtype):
    assert set(_TRANSC) == set(TRANSCENDENTAL_ULPS)
    rng = np.random.default_rng(5)
    col = 0 if dtype == np.float64 else 1
    for name, (fj, fm, r64, r32) in _TRANSC.items():
        a, b = (r64, r32)[col]
        if name == "log":
            xs = np.exp(rng.uniform(np.log(a), np.log(b), 600))
        else:
            xs = rng.uniform(a, b, 600)
        small = 10.0 ** rng.uniform(-9, 0, 200) * rng.choice([-1, 1], 200)
        xs = np.concatenate([xs, np.abs(small) if name == "log" else small, _HARD[name][col]])
        xs = xs.astype(dtype)
        ys = np.asarray(jax.jit(fj)(jnp.asarray(xs)))
        worst = 0.0
        with mpmath.workprec(120):
            for x, y in zip(xs, ys):
                ex = fm(mpmath.mpf(float(x)))
                ulp = np.spacing(np.abs(dtype(float(ex))))
                if ulp == 0 or not np.isfinite(ulp):
                    continue
                worst = max(worst, float(abs(mpmath.mpf(float(y)) - ex) / float(ulp)))
        assert worst <= TRANSCENDENTAL_ULPS[name] / 2, (name, worst)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_point_boxes_at_hardest_points_hold_exact_values(dtype):
    """Where XLA errs most (up to 6.6 ulps), the widened bounds still hold the exact value."""
    col = 0 if dtype == np.float64 else 1
    names = list(_TRANSC)
    x = np.array([[_HARD[k][col][0] for k in names]], dtype)
    f = lambda z: jnp.stack([_TRANSC[k][0](z[i]) for i, k in enumerate(names)])
    lo2, hi2 = (np.asarray(a)[0] for a in jax.jit(enclosure(f, len(names)))(x, x))
    with mpmath.workprec(MP_PREC):
        for i, k in enumerate(names):
            ex = _TRANSC[k][1](mpmath.mpf(float(x[0, i])))
            assert mpmath.mpf(float(lo2[i])) <= ex <= mpmath.mpf(float(hi2[i])), k


def test_narrowing_conversion_holds_rounded_and_exact_values():
    """astype(float32) of a float64 box: holds both x and its float32 rounding."""
    f = lambda z: z.astype(jnp.float32).astype(z.dtype) * 1.0
    x = np.array([[0.1, 1 / 3, np.pi]])
    lo2, hi2 = (np.asarray(a)[0] for a in jax.jit(enclosure(f, 3))(x, x))
    r32 = x[0].astype(np.float32).astype(np.float64)
    assert np.all((lo2 <= x[0]) & (x[0] <= hi2) & (lo2 <= r32) & (r32 <= hi2))
    assert np.all(hi2 - lo2 < 4 * np.spacing(x[0].astype(np.float32)))


def test_subnormal_results_and_inputs_stay_enclosed():
    """XLA:CPU flushes subnormals (FTZ/DAZ); the enclosure must still hold the exact values."""
    f = lambda z: jnp.stack([z[0] * 1e-300, z[1] * 1e300])
    lo = np.array([[1e-20, -1e-310]])
    hi = np.array([[1e-20, 0.0]])
    lo2, hi2 = (np.asarray(a)[0] for a in jax.jit(enclosure(f, 2))(lo, hi))
    # exact: 1e-20 * 1e-300 (~1e-320, subnormal) and [-1e-310 * 1e300, 0]
    with mpmath.workprec(MP_PREC):
        p = mpmath.mpf(1e-20) * mpmath.mpf(1e-300)
        q = mpmath.mpf(-1e-310) * mpmath.mpf(1e300)
        assert lo2[0] <= p <= hi2[0]
        assert lo2[1] <= q and hi2[1] >= 0
    # still tight: the subnormal bound -1e-310 is moved out to -2.2e-308 (DAZ safety)
    assert hi2[0] < 1e-307 and lo2[1] > -3e-8


# ---------------------------------------------------------------------------------------
# Empty sets, partial domains, infinities, extrema
# ---------------------------------------------------------------------------------------


def test_domains_empty_and_infinite():
    def f(z):
        return jnp.stack([jnp.sqrt(z[0]) + 0.0 * z[1], jnp.log(z[1]), z[2] / z[0], z[0] * z[2]])

    bound = jax.jit(enclosure(f, 4))
    lo = np.array([[-2.0, -1.0, 1.0, 0.0], [-1.0, -1.0, 1.0, 0.0], [0.0, 1.0, 1.0, 0.0]])
    hi = np.array([[-1.0, np.e, 2.0, 0.0], [4.0, -0.5, 2.0, 0.0], [1.0, 1.0, np.inf, 0.0]])
    lo2, hi2 = (np.asarray(a) for a in bound(lo, hi))
    # row 0: sqrt of [-2, -1] is empty, and empty propagates through 0 * y
    assert np.isnan(lo2[0, 0]) and np.isnan(hi2[0, 0])
    assert lo2[0, 1] == -np.inf and 1 <= hi2[0, 1] < 1 + 1e-14  # log on [0, e]
    assert -2 - 1e-14 < lo2[0, 2] <= -2 and -0.5 <= hi2[0, 2] < -0.5 + 1e-14  # [1, 2] / [-2, -1]
    # row 1: sqrt of [-1, 4] -> [0, 2]; log of [-1, -0.5] empty; division by a box with 0
    assert -1e-300 < lo2[1, 0] <= 0 and 2 <= hi2[1, 0] < 2 + 1e-14  # (+ 0 * y: [-tiny, tiny])
    assert np.isnan(lo2[1, 1]) and np.isnan(hi2[1, 1])
    assert lo2[1, 2] == -np.inf and hi2[1, 2] == np.inf
    # row 2: [0, 1] * [1, inf] = [0, inf] (0 * inf taken as 0)
    assert lo2[2, 3] <= 0 and lo2[2, 3] > -1e-300 and hi2[2, 3] == np.inf
    # dot_general with an infinite bound and a zero coefficient: no NaN, conservative
    g = jitted_bound(lambda z: jnp.asarray([[1.0, 0.0], [0.0, 1.0]], z.dtype) @ z, 2)
    lo3, hi3 = (np.asarray(t) for t in g(np.array([[0.0, 1.0]]), np.array([[np.inf, 2.0]])))
    assert not np.any(np.isnan(lo3) | np.isnan(hi3))
    assert lo3[0, 0] <= 0 and hi3[0, 0] == np.inf and lo3[0, 1] <= 1 and hi3[0, 1] >= 2
    # a box with lo > hi is empty
    lo2, hi2 = (
        np.asarray(a) for a in bound(np.array([[1.0, 1, 1, 1]]), np.array([[0.0, 2, 2, 2]]))
    )
    assert np.all(np.isnan(lo2)) and np.all(np.isnan(hi2))


def test_empty_propagates_through_every_rule():
    """sqrt of a negative box is empty (NaN); every rule must keep it empty."""
    rules = [
        lambda e, y: e + y,
        lambda e, y: y - e,
        lambda e, y: -e,
        lambda e, y: e * y,
        lambda e, y: 0.0 * e,
        lambda e, y: e * e,
        lambda e, y: y / e,
        lambda e, y: e / y,
        lambda e, y: e / (y - 1.0),  # denominator box contains 0
        lambda e, y: e**2,
        lambda e, y: e**3,
        lambda e, y: e**-1,
        jnp.maximum,
        jnp.minimum,
        lambda e, y: jnp.abs(e),
        lambda e, y: jnp.square(e),
        lambda e, y: jnp.sqrt(e),
        lambda e, y: jnp.exp(e),
        lambda e, y: jnp.expm1(e),
        lambda e, y: jnp.log(e),
        lambda e, y: jnp.sin(e),
        lambda e, y: jnp.cos(e),
        lambda e, y: jnp.tanh(e),
        lambda e, y: jax.nn.sigmoid(e),
        lambda e, y: jnp.sum(jnp.stack([e, y, y, y])),
        lambda e, y: jnp.floor(e),
        lambda e, y: e.astype(jnp.float32).astype(e.dtype),
        lambda e, y: jnp.dot(jnp.stack([e, y]), jnp.asarray([1.0, 2.0], y.dtype)),
        lambda e, y: jnp.stack([y, e]) @ jnp.stack([y, y]),
    ]

    def f(z):
        e = jnp.sqrt(z[0])
        return jnp.stack([r(e, z[1]) for r in rules])

    m = len(rules)
    lo = np.full((2, m), 0.5)
    hi = np.full((2, m), 2.0)
    lo[0, 0], hi[0, 0] = -2.0, -1.0  # sqrt empty
    lo[1, 0], hi[1, 0] = 1.0, 4.0  # sqrt fine: the control row
    lo2, hi2 = (np.asarray(a) for a in jax.jit(enclosure(lambda z: f(z), m))(lo, hi))
    assert np.all(np.isnan(lo2[0]) & np.isnan(hi2[0]))
    assert not np.any(np.isnan(lo2[1]) | np.isnan(hi2[1]))


def test_sin_cos_extrema_far_out():
    """Boxes around pi/2 + 2 pi k (k up to 1e6) reach 1; a 2 pi wide box gives [-1, 1]."""
    bound = jax.jit(enclosure(lambda z: jnp.stack([jnp.sin(z[0]), jnp.cos(z[1])]), 2))
    k = np.array([0, 1, -3, 1000, -123456, 10**6])
    with mpmath.workprec(MP_PREC):
        peak = np.array([float(mpmath.pi / 2 + 2 * mpmath.pi * int(j)) for j in k])
        trough = np.array([float(mpmath.pi + 2 * mpmath.pi * int(j)) for j in k])
    # boxes [peak, peak + 1e-9] (sin) and [trough - 1e-9, trough] (cos) touch the extremum
    lo = np.column_stack([peak, trough - 1e-9])
    hi = np.column_stack([peak + 1e-9, trough])
    lo2, hi2 = (np.asarray(a) for a in bound(lo, hi))
    assert np.all(hi2[:, 0] == 1.0) and np.all(lo2[:, 1] == -1.0)
    assert np.all(lo2[:, 0] > 1 - 1e-12) and np.all(hi2[:, 1] < -1 + 1e-12)
    # a box away from the extrema is not widened to them
    lo2, hi2 = (np.asarray(a) for a in bound(np.array([[0.1, 0.1]]), np.array([[0.2, 0.2]])))
    assert hi2[0, 0] < np.sin(0.2) + 3e-15 and lo2[0, 1] > np.cos(0.2) - 3e-15
    lo2, hi2 = (np.asarray(a) for a in bound(np.array([[5.0, 5.0]]), np.array([[11.3, 11.3]])))
    assert np.all(lo2 == -1) and np.all(hi2 == 1)


def test_bound_matches_eval_jaxpr_interval_per_box():
    """The vmapped bound equals the interpreter run on each box alone (rows independent)."""
    rng = np.random.default_rng(2)
    lo, hi = random_boxes(rng, 3, 2, 1.5, np.float64)
    b = jitted_bound(henon, 2)(lo, hi)
    assert isinstance(b, Interval)
    closed = jax.make_jaxpr(henon)(jax.ShapeDtypeStruct((2,), jnp.float64))
    one = jax.jit(lambda l, h: eval_jaxpr_interval(closed, Interval(l, h))[0])
    for r in range(3):
        out = one(lo[r], hi[r])
        np.testing.assert_array_equal(np.asarray(out.lo), np.asarray(b.lo[r]))
        np.testing.assert_array_equal(np.asarray(out.hi), np.asarray(b.hi[r]))


# ---------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------


def test_branches_and_unsupported_primitives_raise():
    with pytest.raises(ValueError, match=r"'gt'.*branches"):
        enclosure(lambda z: jnp.where(z[0] > 0, z, -z), 2)
    with pytest.raises(ValueError, match="'cond'"):
        enclosure(lambda z: lax.cond(True, lambda u: u, lambda u: -u, z * 2), 2)
    with pytest.raises(ValueError, match="'while'"):
        enclosure(
            lambda z: lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 2), (0, z))[1],
            2,
        )
    with pytest.raises(ValueError, match="'pow'"):
        enclosure(lambda z: z**0.5, 2)
    with pytest.raises(ValueError, match="convert_element_type"):
        enclosure(lambda z: jnp.floor(z).astype(jnp.int32).astype(z.dtype), 2)
    assert {"mul", "sin", "gather", "jit", "custom_jvp_call"} <= SUPPORTED_PRIMITIVES


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="positive integer"):
        enclosure(henon, 0)
    with pytest.raises(ValueError, match="positive integer"):
        enclosure(henon, 2.0)
    with pytest.raises(ValueError, match=r"\(2,\) float array"):
        enclosure(lambda z: jnp.concatenate([z, z]), 2)
    with pytest.raises(ValueError, match="float array"):
        enclosure(lambda z: z > 0, 2)
    bound = enclosure(henon, 2)
    ok = np.zeros((4, 2))
    for lo, hi in [
        (np.zeros((4, 3)), np.zeros((4, 3))),
        (np.zeros(2), np.zeros(2)),
        (ok, np.zeros((5, 2))),
    ]:
        with pytest.raises(ValueError, match=r"shape \(B, 2\)"):
            bound(lo, hi)
    with pytest.raises(ValueError, match="float arrays"):
        bound(np.zeros((4, 2), np.int32), np.zeros((4, 2), np.int32))
    with pytest.raises(ValueError, match="float arrays"):
        bound(ok.astype(np.float32), ok)
