"""Interval enclosures of jittable maps (vibrojax/interval.py).

References: random points inside each box evaluated by the map itself (containment),
mpmath's interval arithmetic at 200 bits on the same single-occurrence expressions, where
naive interval evaluation gives the exact range (containment and tightness), the closed-form
range of the Hénon map, and mpmath values of exp/log/... (the ulp assumption).
"""

import functools
import zlib
from fractions import Fraction

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from helpers import henon
from jax import lax

from vibrojax.interval import (
    SQRT_ULPS,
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


# ---------------------------------------------------------------------------------------
# Adversarial boxes: straddling or touching 0, degenerate, 1e-12 to 3 wide
# ---------------------------------------------------------------------------------------


def _quad(z):
    return jnp.stack([z[0] ** 2 - z[1] * z[1], z[0] * z[1]])


def _cubic(z):
    x, y = z[0], z[1]
    return jnp.stack([x**3 - 2.0 * x * y + 0.5, 0.25 * y**3 - x * x * y])


def _roots_logs(z):
    return jnp.stack([jnp.sqrt(jnp.abs(z[0])), jnp.log(z[1] ** 2 + 0.5)])


def _divisions(z):
    """By constants (XLA makes x / c into x * fl(1/c)), by boxes, and by boxes holding 0."""
    x, y = z[0], z[1]
    return jnp.stack(
        [x / 3.0 - y / 49.0 + x / 7.0 / 11.0 + y / (x - 5.0), (x + 1.0) / (y * y + 0.25) + 1.0 / x]
    )


ADVERSARIAL = {
    "henon": henon,
    "quad": _quad,
    "cubic": _cubic,
    "roots_logs": _roots_logs,
    "divisions": _divisions,
}


def adversarial_boxes(rng, n_boxes, n, dtype):
    """Per coordinate one of: straddles 0, [0, w], [-w, 0], degenerate (some at +-0), or
    centred in [-3, 3]; widths w = 10^U(-12, log10 3)."""
    kind = rng.integers(0, 5, (n_boxes, n))
    w = 10.0 ** rng.uniform(-12, np.log10(3), (n_boxes, n))
    s = rng.uniform(0, 1, (n_boxes, n))
    c = rng.uniform(-3, 3, (n_boxes, n))
    c[::5] = 0.0
    c[1::10] = -0.0
    lo = np.select([kind == 0, kind == 1, kind == 2, kind == 3], [-s * w, 0 * w, -w, c], c - w / 2)
    hi = np.select([kind == 0, kind == 1, kind == 2, kind == 3], [(1 - s) * w, w, 0 * w, c], c + w / 2)
    lo, hi = lo.astype(dtype), hi.astype(dtype)
    return lo, np.maximum(hi, lo)


def adversarial_points(rng, lo, hi, n_pts):
    """Points of each box: its 2^n corners (exactly lo or hi, never lo + 1 * (hi - lo), which
    can round outside), the point nearest 0, -0.0 where the box holds 0, the neighbours of
    the corners inside, then uniform points clipped into the box."""
    n, dt = lo.shape[1], lo.dtype
    bits = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T.astype(bool)
    corners = np.where(bits[None], hi[:, None], lo[:, None])
    zero = np.clip(np.zeros_like(lo), lo, hi)
    mzero = np.where((lo <= 0) & (hi >= 0), -np.zeros_like(lo), zero)
    inner = [np.nextafter(lo, np.asarray(np.inf, dt)), np.nextafter(hi, np.asarray(-np.inf, dt))]
    special = np.concatenate([corners, np.stack([zero, mzero, *inner], axis=1)], axis=1)
    u = rng.uniform(0, 1, (lo.shape[0], n_pts - special.shape[1], n))
    lo64, hi64 = lo.astype(np.float64)[:, None], hi.astype(np.float64)[:, None]
    uniform = (lo64 + u * (hi64 - lo64)).astype(dt)
    pts = np.concatenate([special, uniform], axis=1)
    return np.clip(pts, lo[:, None], hi[:, None])


@functools.cache
def _points_map(f):
    return jax.jit(jax.vmap(jax.vmap(f)))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("name", list(ADVERSARIAL))
def test_adversarial_boxes_hold_the_map_at_every_point(name, dtype):
    f = ADVERSARIAL[name]
    rng = np.random.default_rng(zlib.crc32(f"adv-{name}-{dtype.__name__}".encode()))
    lo, hi = adversarial_boxes(rng, 300, 2, dtype)
    pts = adversarial_points(rng, lo, hi, 4000)
    assert np.all((pts >= lo[:, None]) & (pts <= hi[:, None]))
    lo2, hi2 = (np.asarray(a) for a in jitted_bound(f, 2)(jnp.asarray(lo), jnp.asarray(hi)))
    vals = np.asarray(_points_map(f)(jnp.asarray(pts)))
    assert vals.dtype == dtype and lo2.dtype == dtype
    inside = (vals >= lo2[:, None]) & (vals <= hi2[:, None])
    bad = ~inside & ~np.isnan(vals)
    if bad.any():
        b, p, i = np.argwhere(bad)[0]
        pytest.fail(
            f"{bad.sum()} misses; box {lo[b]!r} .. {hi[b]!r}, point {pts[b, p]!r}: "
            f"f_{i} = {vals[b, p, i]!r} outside [{lo2[b, i]!r}, {hi2[b, i]!r}]"
        )
    assert np.isfinite(lo2).mean() > 0.6 and np.isfinite(vals).mean() > 0.6  # not vacuous


def _exact(x):
    """The exact rational value of a float."""
    return Fraction(float(x))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_reported_henon_corner_miss_is_a_point_outside_the_box(dtype):
    """The reported one-ulp miss (0.3 x at the corner x = hi above the enclosure's upper
    end) comes from a test point lo + 1 * (hi - lo), which rounds above hi: outside the box.
    At the corner itself nothing is lost (the engine's box map: tests/test_boxmaps.py)."""
    f = jax.jit(henon)
    # the reported bounds as printed, and nearby upper bounds where the artefact shows
    for x_hi in (1.42133556, {np.float64: 1.4213355558405998, np.float32: 1.4213355}[dtype]):
        lo = np.array([[-4.2464585, 1.83357369]], dtype)
        hi = np.array([[x_hi, 1.83357369]], dtype)
        lo2, hi2 = (np.asarray(a)[0] for a in jitted_bound(henon, 2)(lo, hi))
        at_corner = np.asarray(f(jnp.asarray(hi[0])))
        assert np.all((lo2 <= at_corner) & (at_corner <= hi2))
        exact = _exact(dtype(0.3)) * _exact(hi[0, 0])  # 0.3 x at the corner, 0.3 in the dtype
        assert _exact(lo2[1]) <= exact <= _exact(hi2[1])
        outside = lo + dtype(1.0) * (hi - lo)
        assert outside[0, 0] > hi[0, 0]  # the "corner" lo + 1 * (hi - lo) is not in the box
    assert np.asarray(f(jnp.asarray(outside[0])))[1] > hi2[1]  # hence the "miss"


def _arith(z):
    x, y = z[0], z[1]
    return jnp.stack(
        [x + 0.1, x - 3.7, x * 0.3, x / 49.0, x / 3.0, x / 0.1, x + y, x - y, x * y, x / y]
    )


_ARITH_EXACT = [
    lambda x, y, c: x + c(0.1),
    lambda x, y, c: x - c(3.7),
    lambda x, y, c: x * c(0.3),
    lambda x, y, c: x / c(49.0),
    lambda x, y, c: x / c(3.0),
    lambda x, y, c: x / c(0.1),
    lambda x, y, c: x + y,
    lambda x, y, c: x - y,
    lambda x, y, c: x * y,
    lambda x, y, c: x / y,
]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_point_boxes_hold_exact_arithmetic(dtype):
    """+ - * / by constants and by boxes at point boxes hold the exact rational value (the
    float inputs and the constants rounded to the dtype, as Fractions). One outward ulp
    after u / c missed x / 49 at ~6 % of float64 points: XLA computes u * fl(1/c)."""
    rng = np.random.default_rng(21)
    m = 1000
    mag = 10.0 ** rng.uniform(-15, 15, (m, 2)) * rng.choice([-1, 1], (m, 2))
    mag[: m // 3] = rng.uniform(-3, 3, (m // 3, 2))
    mag[::50, 0] = 0.0
    z = np.zeros((m, 10), dtype)
    z[:, :2] = mag.astype(dtype)
    lo2, hi2 = (np.asarray(a) for a in jax.jit(enclosure(_arith, 10))(z, z))

    def c(v):
        return _exact(dtype(v))

    misses = 0
    for r in range(m):
        x, y = _exact(z[r, 0]), _exact(z[r, 1])
        for k, ex in enumerate(_ARITH_EXACT):
            if k == 9 and y == 0:
                assert lo2[r, k] == -np.inf and hi2[r, k] == np.inf
                continue
            v = ex(x, y, c)
            misses += not (_exact(lo2[r, k]) <= v <= _exact(hi2[r, k]))
    assert misses == 0
    # a few ulps wide (division: DIV_ULPS + 1 outward steps each side)
    fin = z[:, 1] != 0
    width_ulps = (hi2 - lo2)[fin] / np.spacing(np.abs(lo2[fin]).astype(dtype))
    assert np.nanmax(width_ulps[np.abs(lo2[fin]) > 1e-20]) <= 12


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_division_by_a_huge_constant_whose_reciprocal_is_subnormal(dtype):
    """u / c with |c| > 1/tiny: fl(1/c) is subnormal, read as 0 (DAZ), so XLA gives 0 for
    1e308 / 1e308; the enclosure still holds the exact quotient (margin 2 tiny |u|)."""
    big = 1e308 if dtype == np.float64 else 1e38
    f = lambda z: z / big
    x = np.array([[big], [-1.7 * big], [3.0], [1e-30], [0.0]], dtype)
    lo2, hi2 = (np.asarray(a)[:, 0] for a in jax.jit(enclosure(f, 1))(x, x))
    own = np.asarray(jax.jit(jax.vmap(f))(x))[:, 0]
    for r in range(x.shape[0]):
        ex = _exact(x[r, 0]) / _exact(dtype(big))
        assert _exact(lo2[r]) <= ex <= _exact(hi2[r]) and lo2[r] <= own[r] <= hi2[r]
    assert np.all(hi2 - lo2 <= 20)  # 4 tiny |u| + a few ulps


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_flushed_subnormal_results_of_either_sign_stay_enclosed(dtype):
    """Products and quotients whose exact value is a subnormal of either sign are flushed
    to +-0 (FTZ): the outward steps move by at least the smallest normal, on both sides."""
    tiny = np.finfo(dtype).tiny
    f = lambda z: jnp.stack([z[0] * z[1], z[0] / 32.0, z[0] * 0.1])
    x = np.array([[4 * tiny, 0.0625, 0], [-4 * tiny, 0.0625, 0], [-3 * tiny, -0.3, 0]], dtype)
    lo2, hi2 = (np.asarray(a) for a in jax.jit(enclosure(f, 3))(x, x))
    for r in range(3):
        u, v = _exact(x[r, 0]), _exact(x[r, 1])
        for k, ex in enumerate([u * v, u / 32, u * _exact(dtype(0.1))]):
            assert 0 < abs(ex) < tiny  # a subnormal
            assert _exact(lo2[r, k]) <= ex <= _exact(hi2[r, k]), (r, k)
    assert np.all(hi2 - lo2 <= 8 * tiny)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_sums_and_dots_hold_exact_and_reordered_values(dtype):
    """jnp.sum and dot of 4 cancelling terms at point boxes: the enclosure (sequential sum
    widened by (k-1) u sum|x_i|; midpoint-radius dot) holds the exact value and the float
    sum in every order (24 sequential orders, 3 pairwise), XLA's own among them."""
    import itertools

    rng = np.random.default_rng(22)
    big = 1e16 if dtype == np.float64 else 1e8
    coef = np.array([1.0, -1.0, 0.7, 3.0])
    f = lambda z: jnp.stack([jnp.sum(z), jnp.dot(jnp.asarray(coef, z.dtype), z), z[2], z[3]])
    x = rng.choice([big, -big, 1.0, 0.7, -0.3, 3.3], (800, 4)).astype(dtype)
    lo2, hi2 = (np.asarray(a) for a in jax.jit(enclosure(f, 4))(x, x))
    own = np.asarray(jax.jit(jax.vmap(f))(x))
    assert np.all((lo2 <= own) & (own <= hi2))
    sums = []
    for p in itertools.permutations(range(4)):
        s = x[:, p[0]]
        for i in p[1:]:
            s = s + x[:, i]
        sums.append(s)
    for a, b, c, d in [(0, 1, 2, 3), (0, 2, 1, 3), (0, 3, 1, 2)]:
        sums.append((x[:, a] + x[:, b]) + (x[:, c] + x[:, d]))
    sums = np.stack(sums, 1)
    assert sums.dtype == dtype and np.ptp(sums, axis=1).max() > 1  # orders do differ
    assert np.all((lo2[:, :1] <= sums) & (sums <= hi2[:, :1]))
    cs = [_exact(dtype(c)) for c in coef]
    for r in range(0, 800, 4):
        xs = [_exact(t) for t in x[r]]
        assert _exact(lo2[r, 0]) <= sum(xs) <= _exact(hi2[r, 0])
        assert _exact(lo2[r, 1]) <= sum(c * t for c, t in zip(cs, xs)) <= _exact(hi2[r, 1])


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_division_by_sqrt_holds_xlas_rsqrt_values(dtype):
    """XLA computes a / sqrt(b) in f as a * rsqrt(b): rsqrt errs by at most SQRT_ULPS / 2
    ulps (re-measured against mpmath), and f's own values at point boxes are enclosed."""
    rng = np.random.default_rng(23)
    b = np.exp(rng.uniform(-40, 40, 1000)).astype(dtype)
    r = np.asarray(jax.jit(lax.rsqrt)(jnp.asarray(b)))
    worst = 0.0
    with mpmath.workprec(120):
        for x, y in zip(b, r):
            ex = 1 / mpmath.sqrt(mpmath.mpf(float(x)))
            worst = max(worst, float(abs(mpmath.mpf(float(y)) - ex)) / np.spacing(dtype(ex)))
    assert worst <= SQRT_ULPS / 2, worst
    f = lambda z: jnp.stack([z[0] / jnp.sqrt(z[1]), 3.0 / jnp.sqrt(z[1])])
    z = np.exp(rng.uniform(-20, 20, (100000, 2))).astype(dtype)
    lo2, hi2 = (np.asarray(a) for a in jax.jit(enclosure(f, 2))(z, z))
    own = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(z)))
    assert np.all((lo2 <= own) & (own <= hi2))


# ---------------------------------------------------------------------------------------
# Hand examples at a zero endpoint: division, integer powers, x**0, empty rows
# ---------------------------------------------------------------------------------------


def _at_zero(z):
    two_half = jnp.asarray(2.5, z.dtype)
    return jnp.stack([z[0] / z[1], z[2] ** 2, z[3] ** 3, z[4] ** -1, z[0] ** 0, two_half])


def test_division_and_powers_at_a_zero_endpoint():
    """Known answers. A denominator box [0, b] gives [-inf, inf], not [a/b, inf]: -0.0 is a
    point of the box (-0.0 == 0), and x / -0.0 = -inf. [-1, 0]**-1 likewise ([-inf, -1] and
    +inf at +0). Powers are exact at 0 up to rounding; x**0 is [1, 1]."""
    lo = np.array(
        [[0.0, 1.0, -2.0, 0.0, -1.0, 0.0], [1.0, 0.0, -2.0, -3.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0, 0.0, 0.0]]
    )
    hi = np.array(
        [[2.0, 4.0, 0.0, 3.0, 0.0, 0.0], [2.0, 3.0, 1.0, 0.0, 2.0, 0.0], [0.0, 2.0, 0.0, 0.0, 0.0, 0.0]]
    )
    lo2, hi2 = (np.asarray(a) for a in jitted_bound(_at_zero, 6)(lo, hi))
    tiny = np.finfo(np.float64).tiny
    ulp = np.finfo(np.float64).eps
    # [0, 2] / [1, 4] = [0, 2]; [-2, 0]^2 = [0, 4]; [0, 3]^3 = [0, 27]; [-1, 0]^-1: all
    assert -4 * tiny <= lo2[0, 0] <= 0 and 2 <= hi2[0, 0] <= 2 * (1 + 8 * ulp)
    assert lo2[0, 1] == 0 and 4 <= hi2[0, 1] <= 4 * (1 + 4 * ulp)
    assert -4 * tiny <= lo2[0, 2] <= 0 and 27 <= hi2[0, 2] <= 27 * (1 + 4 * ulp)
    assert lo2[0, 3] == -np.inf and hi2[0, 3] == np.inf
    # [1, 2] / [0, 3], [-2, 1]^2 = [0, 4], [-3, 0]^3 = [-27, 0], [0, 2]^-1
    assert lo2[1, 0] == -np.inf and hi2[1, 0] == np.inf
    assert lo2[1, 1] == 0 and 4 <= hi2[1, 1] <= 4 * (1 + 4 * ulp)
    assert -27 * (1 + 4 * ulp) <= lo2[1, 2] <= -27 and 0 <= hi2[1, 2] <= 4 * tiny
    assert lo2[1, 3] == -np.inf and hi2[1, 3] == np.inf
    # x**0 and a constant component: exactly [1, 1] and [2.5, 2.5]; point boxes at 0
    assert np.all(lo2[:, 4] == 1) and np.all(hi2[:, 4] == 1)
    assert np.all(lo2[:, 5] == 2.5) and np.all(hi2[:, 5] == 2.5)
    assert lo2[2, 0] <= 0 <= hi2[2, 0] and lo2[2, 1] <= 0 <= hi2[2, 1] <= 4 * tiny
    # f's own values at the corners, at -0.0 and inside are all enclosed (inf included)
    g = np.linspace(0, 1, 9)
    for r in range(lo.shape[0]):
        pts = np.clip(lo[r] + g[:, None] * (hi[r] - lo[r]), lo[r], hi[r])
        pts = np.concatenate([pts, [np.where(lo[r] == 0, -0.0, lo[r]), hi[r]]])
        with np.errstate(divide="ignore", invalid="ignore"):
            vals = np.asarray(_points_map(_at_zero)(jnp.asarray(pts[None])))[0]
        assert np.isneginf(vals[-2, 0]) or r != 1  # 1 / -0.0
        assert np.all((lo2[r] <= vals) & (vals <= hi2[r]) | np.isnan(vals)), r


def test_rows_with_nan_or_inverted_bounds_are_empty():
    """A row with lo > hi or a NaN bound in any coordinate is empty in every component, even
    one that does not depend on that coordinate (the constant 2.5)."""
    lo = np.array([[np.nan, 1, 0, 0, 1, 0], [1, 1, 0, 0, 1, 0], [1, 1, 0, 0, 1, 0]], float)
    hi = np.array([[1, 2, 1, 1, 2, 1], [1, 2, 1, 1, 2, np.nan], [1, 2, 1, 1, 2, -1]], float)
    lo2, hi2 = (np.asarray(a) for a in jitted_bound(_at_zero, 6)(lo, hi))
    assert np.all(np.isnan(lo2) & np.isnan(hi2))
