"""Rigorous interval enclosures of jittable point maps, by interpreting their jaxpr.

For a point map ``f: R^n -> R^n`` written with ``jax.numpy`` and a box
``X = [lo, hi]`` (componentwise), :func:`enclosure` returns a function ``bound`` with

    f(x) in [lo2, hi2]   for every x in X where f(x) is defined (not NaN),

computed by *natural interval extension*: ``f`` is traced once to a jaxpr and every
primitive of the jaxpr is replaced by an interval rule that maps boxes of its operands to
a box containing all its values. This is the outer box image that a covering which never
loses the set needs (design.md: boxes stage; the set-oriented engine of Sec. 3.2 of the
seed, Eqs. (36)-(38), keeps every box hit by the *image* of the collection, and test points
(footnote 1) can miss part of that image; an enclosure cannot).

What is enclosed
----------------
The *exact real value* of the expression the jaxpr spells out, with its floating-point
constants taken as exact numbers. Rounding to nearest is monotone, so the floating-point
value that ``f`` itself computes at a point of the box is enclosed too (the allowances
below are sized for that as well, including XLA's rewrites of ``f`` listed there, with one
exception, ``exp(a) * exp(b)``).
Each rule is exact for its primitive on its own, so a component in which every variable
occurs once (``1 - 1.4 x^2 + y``, both Hénon components) gets its exact range up to
rounding, and its width ratio to the range tends to 1 as the box shrinks. When a variable
occurs several times (the Leslie map) the enclosure is wider than the range already at
first order in the box width w (the dependency effect): the ratio tends to a constant
>= 1 fixed by the signs of the partial derivatives, not to 1. (A mean-value form
f(c) + J(X)(X - c), intersected with this one, would give ratio -> 1; not implemented.)

Rounding (how rigour is obtained)
---------------------------------
* IEEE ``+ - *`` are correctly rounded: after each one the lower bound is moved one ulp
  down and the upper bound one ulp up (``jnp.nextafter``), which encloses the exact result.
* Quotients are widened by ``DIV_ULPS = 2`` ulps (and one more step) and square roots by
  ``SQRT_ULPS = 4``, because XLA's algebraic simplifier rewrites them, in the bounds'
  program as in ``f``'s. It turns ``u / c`` by a constant (a literal, or a bound XLA folds
  to one) into ``u * r``, ``r = fl(1/c)``: two roundings, ``fl(u r) = (u / c)(1 + d1)(1 + d2)``
  with ``|d1|, |d2| <= eps/2``, an error ``<= eps |u / c| (1 + eps/4)``, below 2 ulps of
  the result (an ulp is at least ``eps |q| / 2``). One outward ulp missed the exact ``x / 49``
  at ~6 % of float64 points. Where ``|c| > 1 / tiny``, ``r`` is subnormal and read as 0
  (DAZ): ``1e308 / 1e308`` gives 0, so quotients are also widened by ``2 tiny |u|``
  (``u * r`` errs by less than ``tiny |u|``). ``a / sqrt(b)`` becomes ``a * rsqrt(b)`` in
  ``f``; XLA:CPU's ``rsqrt`` errs by up to 1.6 ulps (float32; 1.0 in float64), so ``f``'s
  value is off from ``a / sqrt(b)`` by up to ``(2 * 1.6 + 1) eps/2`` relative, which the
  ``sqrt`` allowance (at least twice rsqrt's measured error, as for the transcendental
  functions below; tests/test_interval.py re-measures it) and the quotient's cover. Other
  rewrites seen with jax 0.10 (``(x c1) c2 -> x fl(c1 c2)``, ``(x + c1) + c2``,
  ``sqrt(x x) -> |x|``, ``log(exp(x)) -> x``) move ``f``'s own value by about an ulp or
  not at all; ``exp(a) exp(b) -> exp(a + b)`` moves it by up to ``|a + b| eps/2``
  relative, which no allowance here covers: such an ``f``'s own values may lie outside
  the enclosure, its exact values do not.
* XLA:CPU flushes subnormal results to zero and reads subnormal operands
  as zero (FTZ/DAZ, seen with jax 0.10), so every outward step also moves
  by at least the smallest normal number, and no bound is ever left as a subnormal of the
  unsafe sign (a negative subnormal lower bound read as 0 would be too high).
* ``exp expm1 log sin cos tanh logistic`` are not correctly rounded in XLA. Their bounds
  are widened by ``TRANSCENDENTAL_ULPS[name]`` ulps of the result. That is rigorous *on
  the assumption* that XLA's implementation errs by at most half that many ulps (half, so
  that both the exact value and ``f``'s own rounded value at interior points are enclosed).
  The allowances are at least twice the worst error measured on XLA:CPU (jax 0.10) against
  high-precision references, which the tests re-measure; another backend needs re-checking.
  ``log1p`` is left out on purpose: XLA:CPU's float64 ``log1p`` errs by up to ~129 ulps for
  x in [1 - sqrt(2), -0.414]; write ``log(1 + x)``.
* ``integer_pow`` is evaluated by the same chain of multiplications XLA uses, each rounded
  outward; ``reduce_sum`` adds sequentially with outward rounding and then widens by the
  a-priori bound (k-1) u sum|x_i| that holds for any summation order (Higham, *Accuracy
  and Stability of Numerical Algorithms*, Ch. 4), so XLA's own order is covered too;
  ``dot_general`` uses midpoint-radius arithmetic with the analogous bound (Ch. 3). On
  accelerators where ``f``'s own float32 matmuls run at reduced precision (TF32), ``f``'s
  values may lie outside; the exact values do not.

Empty results and partial domains
---------------------------------
``sqrt`` and ``log`` of a box reaching below 0 are enclosed on the part inside their
domain; a box entirely outside gives NaN bounds, read as the empty set (``f`` is NaN at
every point there), and NaN propagates through every later rule. ``div`` by a box that
contains 0 gives ``[-inf, inf]``, also when 0 is an endpoint: ``-0.0`` is a point of
``[0, b]`` (``-0.0 == 0``) and ``x / -0.0 = -inf``, so ``[a/b, inf]`` would not hold
it. Rows of ``lo, hi`` with some ``lo > hi`` (or a NaN) give NaN.

Supported primitives
--------------------
See ``SUPPORTED_PRIMITIVES``: arithmetic ``add sub neg mul div integer_pow square sqrt
max min abs reduce_sum dot_general``, transcendental ``exp expm1 log sin cos tanh logistic``, the
structural and monotone ones that act on lower and upper bounds separately
(``broadcast_in_dim reshape squeeze expand_dims slice dynamic_slice dynamic_update_slice
gather concatenate stack split pad rev transpose copy select_n`` with a constant predicate,
``reduce_max reduce_min clamp floor ceil round sign convert_element_type``), and calls
(``jit``/``pjit``, ``closed_call``, ``core_call``, ``custom_jvp_call``, ``custom_vjp_call``,
``remat``) whose sub-jaxprs are interpreted recursively. Integer and boolean values never
depend on the input (only comparisons, which are refused, could make them) and are
evaluated as they are; so are index computations. Any other primitive fed by an interval
raises ``ValueError`` naming it: in particular comparisons, ``select_n`` on an
input-dependent predicate (``jnp.where``), ``cond``, ``while`` and ``scan``: a map with
branches cannot be bounded by evaluating its jaxpr on intervals.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

__all__ = [
    "SUPPORTED_PRIMITIVES",
    "TRANSCENDENTAL_ULPS",
    "Interval",
    "enclosure",
    "eval_jaxpr_interval",
]

# Widening of the transcendental primitives, in ulps of the result. Each is at least twice
# the largest error of XLA:CPU's implementation measured against long-double and mpmath
# references over both float64 and float32 (largest seen: exp 1.6, log 1.2, sin/cos 0.56,
# logistic 2.3, tanh 6.6, expm1 5.4 ulps); tests/test_interval.py re-measures them.
TRANSCENDENTAL_ULPS: dict[str, int] = {
    "exp": 8,
    "log": 8,
    "sin": 8,
    "cos": 8,
    "logistic": 8,
    "tanh": 16,
    "expm1": 16,
}
# Widening of quotients and square roots, in ulps (see "Rounding" in the module docstring):
# XLA computes u / c as u * fl(1/c), off from u / c by up to eps |u / c| < 2 ulps, and
# a / sqrt(b) as a * rsqrt(b); XLA:CPU's rsqrt errs by up to 1.6 ulps (float32, measured).
DIV_ULPS = 2
SQRT_ULPS = 4


class Interval(NamedTuple):
    """A box ``[lo, hi]`` (componentwise) of real numbers; NaN bounds mean empty."""

    lo: jax.Array  # lower bounds
    hi: jax.Array  # upper bounds, same shape and dtype as lo


# ---------------------------------------------------------------------------------------
# Outward rounding
# ---------------------------------------------------------------------------------------


def _tiny(x: jax.Array) -> float:
    return float(jnp.finfo(x.dtype).tiny)


def _down(x: jax.Array) -> jax.Array:
    """A float <= every real that rounds to ``x`` (one ulp, and >= the smallest normal)."""
    return jnp.minimum(jnp.nextafter(x, jnp.asarray(-jnp.inf, x.dtype)), x - _tiny(x))


def _up(x: jax.Array) -> jax.Array:
    """A float >= every real that rounds to ``x`` (one ulp, and >= the smallest normal)."""
    return jnp.maximum(jnp.nextafter(x, jnp.asarray(jnp.inf, x.dtype)), x + _tiny(x))


def _spacing(x: jax.Array) -> jax.Array:
    a = jnp.abs(x)
    return jnp.nextafter(a, jnp.asarray(jnp.inf, x.dtype)) - a


def _widen_down(x: jax.Array, ulps: int) -> jax.Array:
    """``x`` moved down by at least ``ulps`` ulps of ``x`` (and one more rounding step)."""
    return _down(jnp.where(jnp.isfinite(x), x - ulps * _spacing(x), x))


def _widen_up(x: jax.Array, ulps: int) -> jax.Array:
    """``x`` moved up by at least ``ulps`` ulps of ``x`` (and one more rounding step)."""
    return _up(jnp.where(jnp.isfinite(x), x + ulps * _spacing(x), x))


def _bits_dtype(dtype: Any) -> Any:
    return {2: jnp.int16, 4: jnp.int32, 8: jnp.int64}[jnp.dtype(dtype).itemsize]


def _subnormal(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(x is a negative subnormal, x is a positive subnormal), from the bits (DAZ-proof)."""
    info = jnp.finfo(x.dtype)
    bits = lax.bitcast_convert_type(x, _bits_dtype(x.dtype))
    nmant = int(info.nmant)
    nexp = 8 * jnp.dtype(x.dtype).itemsize - 1 - nmant
    exp_field = (bits >> nmant) & ((1 << nexp) - 1)
    mant = bits & ((1 << nmant) - 1)
    sub = (exp_field == 0) & (mant != 0)
    return sub & (bits < 0), sub & (bits >= 0)


def _safe(x: Interval) -> Interval:
    """Replace a negative subnormal lower (positive subnormal upper) bound by -tiny (tiny).

    Under DAZ such a bound would be read as 0, on the wrong side of the set.
    """
    neg_lo, _ = _subnormal(x.lo)
    _, pos_hi = _subnormal(x.hi)
    t = _tiny(x.lo)
    return Interval(jnp.where(neg_lo, -t, x.lo), jnp.where(pos_hi, t, x.hi))


# ---------------------------------------------------------------------------------------
# Interval rules (each returns an Interval enclosing the primitive's values). An empty
# operand (a NaN bound) gives NaN bounds: every rule lets NaN through (no where() that
# tests a NaN bound picks a non-NaN branch), as tests/test_interval.py checks.
# ---------------------------------------------------------------------------------------


def _is_point(x: Interval) -> bool:
    """A constant: built with the same array as both bounds (decided at trace time)."""
    return x.lo is x.hi


def _candidates(x: Interval) -> list[jax.Array]:
    return [x.lo] if _is_point(x) else [x.lo, x.hi]


def _min(xs: Sequence[jax.Array]) -> jax.Array:
    out = xs[0]
    for v in xs[1:]:
        out = jnp.minimum(out, v)
    return out


def _max(xs: Sequence[jax.Array]) -> jax.Array:
    out = xs[0]
    for v in xs[1:]:
        out = jnp.maximum(out, v)
    return out


def _add(a: Interval, b: Interval) -> Interval:
    return Interval(_down(a.lo + b.lo), _up(a.hi + b.hi))


def _sub(a: Interval, b: Interval) -> Interval:
    return Interval(_down(a.lo - b.hi), _up(a.hi - b.lo))


def _neg(a: Interval) -> Interval:
    return Interval(-a.hi, -a.lo)


def _mul(a: Interval, b: Interval) -> Interval:
    """Min and max of the endpoint products; 0 * inf counts as 0 (extended reals)."""
    prods = []
    for u in _candidates(a):
        for v in _candidates(b):
            p = u * v
            zero_inf = jnp.isnan(p) & ~jnp.isnan(u) & ~jnp.isnan(v)  # NaN operands stay
            prods.append(jnp.where(zero_inf, jnp.zeros_like(p), p))
    return Interval(_down(_min(prods)), _up(_max(prods)))


def _div(a: Interval, b: Interval) -> Interval:
    """Endpoint quotients, widened by ``DIV_ULPS`` ulps and ``2 tiny |u|`` (see the module
    docstring: XLA computes ``u / c`` as ``u * fl(1/c)``); ``[-inf, inf]`` when the
    denominator box contains 0 (``x / 0`` is ``+-inf`` by the sign of the zero)."""
    pairs = [(u, v) for u in _candidates(a) for v in _candidates(b)]
    qs = [u / v for u, v in pairs]
    both_inf = [jnp.isinf(u) & jnp.isinf(v) for u, v in pairs]  # inf/inf: anything
    inf = jnp.asarray(jnp.inf, qs[0].dtype)
    # fl(1/c) below the smallest normal is read as 0 (DAZ): u * fl(1/c) errs by < tiny |u|
    flush = [jnp.where(jnp.isinf(u), 0.0, 2 * _tiny(u) * jnp.abs(u)) for u, _ in pairs]
    lo = _min([jnp.where(i, -inf, q - m) for q, i, m in zip(qs, both_inf, flush)])
    hi = _max([jnp.where(i, inf, q + m) for q, i, m in zip(qs, both_inf, flush)])
    lo, hi = _widen_down(lo, DIV_ULPS), _widen_up(hi, DIV_ULPS)
    zero_in = (b.lo <= 0) & (b.hi >= 0) & ~(jnp.isnan(a.lo) | jnp.isnan(a.hi))
    return Interval(jnp.where(zero_in, -inf, lo), jnp.where(zero_in, inf, hi))


def _max_rule(a: Interval, b: Interval) -> Interval:
    return Interval(jnp.maximum(a.lo, b.lo), jnp.maximum(a.hi, b.hi))


def _min_rule(a: Interval, b: Interval) -> Interval:
    return Interval(jnp.minimum(a.lo, b.lo), jnp.minimum(a.hi, b.hi))


def _abs(a: Interval) -> Interval:
    zero_in = (a.lo <= 0) & (a.hi >= 0)
    al, ah = jnp.abs(a.lo), jnp.abs(a.hi)
    return Interval(
        jnp.where(zero_in, jnp.zeros_like(al), jnp.minimum(al, ah)), jnp.maximum(al, ah)
    )


def _pow_chain(x: jax.Array, y: int, rnd: Callable[[jax.Array], jax.Array]) -> jax.Array:
    """``x**y`` (y >= 1) by the multiplications of ``lax.integer_pow``, each rounded by rnd."""
    acc = None
    while y > 0:
        if y & 1:
            acc = x if acc is None else rnd(acc * x)
        y >>= 1
        if y > 0:
            x = rnd(x * x)
    return acc


def _integer_pow(a: Interval, *, y: int) -> Interval:
    """``x**y``: exact for even y (``[0, max^y]`` when the box contains 0), monotone for odd."""
    if y == 0:
        one = jnp.ones_like(a.lo)
        return Interval(one, one)
    if y < 0:
        p = _integer_pow(a, y=-y)
        one = jnp.ones((), a.lo.dtype)
        return _div(Interval(one, one), p)
    if y == 1:
        return a
    if y % 2 == 0:
        al, ah = jnp.abs(a.lo), jnp.abs(a.hi)
        zero_in = (a.lo <= 0) & (a.hi >= 0)
        mig = jnp.where(zero_in, jnp.zeros_like(al), jnp.minimum(al, ah))
        lo = jnp.maximum(_pow_chain(mig, y, _down), 0)
        return Interval(lo, _pow_chain(jnp.maximum(al, ah), y, _up))
    lo = jnp.where(a.lo >= 0, _pow_chain(a.lo, y, _down), -_pow_chain(-a.lo, y, _up))
    hi = jnp.where(a.hi >= 0, _pow_chain(a.hi, y, _up), -_pow_chain(-a.hi, y, _down))
    return Interval(lo, hi)


def _square(a: Interval) -> Interval:
    return _integer_pow(a, y=2)


def _empty_below(x: Interval, out: Interval, bound: float) -> Interval:
    """NaN (empty) where the whole box lies below the domain bound."""
    nan = jnp.asarray(jnp.nan, out.lo.dtype)
    gone = x.hi < bound
    return Interval(jnp.where(gone, nan, out.lo), jnp.where(gone, nan, out.hi))


def _sqrt(a: Interval) -> Interval:
    """Increasing on [0, inf): ``SQRT_ULPS`` ulps outward (for f's rsqrt), clipped at 0."""
    lo = jnp.maximum(_widen_down(jnp.sqrt(jnp.maximum(a.lo, 0)), SQRT_ULPS), 0)
    return _empty_below(a, Interval(lo, _widen_up(jnp.sqrt(a.hi), SQRT_ULPS)), 0.0)


def _monotone(name: str, fn: Callable, dom_lo: float | None, rng: tuple[float, float]):
    """Rule for an increasing transcendental ``fn`` with range ``rng``, domain from dom_lo."""
    ulps = TRANSCENDENTAL_ULPS[name]

    def rule(a: Interval) -> Interval:
        lo_in = a.lo if dom_lo is None else jnp.maximum(a.lo, dom_lo)
        lo = jnp.clip(_widen_down(fn(lo_in), ulps), rng[0], rng[1])
        hi = jnp.clip(_widen_up(fn(a.hi), ulps), rng[0], rng[1])
        out = Interval(lo, hi)
        return out if dom_lo is None else _empty_below(a, out, dom_lo)

    return rule


def _hits(a: jax.Array, b: jax.Array, phase: float) -> jax.Array:
    """Whether ``phase + 2 pi k`` lies in [a, b] for some integer k, erring towards yes.

    t = (x - phase) / (2 pi) is computed with relative error below ~3 eps plus eps
    absolute; the margin 16 eps (|t| + 1) covers it, so an extremum is never missed.
    """
    eps = float(jnp.finfo(a.dtype).eps)
    two_pi = 2.0 * np.pi
    ta = (a - phase) / two_pi
    tb = (b - phase) / two_pi
    k = jnp.ceil(ta - 16 * eps * (jnp.abs(ta) + 1))
    return k <= tb + 16 * eps * (jnp.abs(tb) + 1)


def _periodic(name: str, fn: Callable, max_at: float, min_at: float):
    """sin / cos: endpoint values, replaced by +-1 where the box reaches an extremum."""
    ulps = TRANSCENDENTAL_ULPS[name]

    def rule(a: Interval) -> Interval:
        fa, fb = fn(a.lo), fn(a.hi)
        lo = _widen_down(jnp.minimum(fa, fb), ulps)
        hi = _widen_up(jnp.maximum(fa, fb), ulps)
        lo = jnp.where(_hits(a.lo, a.hi, min_at), -1.0, jnp.maximum(lo, -1.0))
        hi = jnp.where(_hits(a.lo, a.hi, max_at), 1.0, jnp.minimum(hi, 1.0))
        return Interval(lo.astype(a.lo.dtype), hi.astype(a.lo.dtype))

    return rule


def _reduce_sum(a: Interval, *, axes: Sequence[int]) -> Interval:
    """Sequential outward-rounded sum, widened by (k-1) u sum|x_i| + k tiny for any order."""
    axes = tuple(int(ax) for ax in axes)
    lo = jnp.moveaxis(a.lo, axes, tuple(range(len(axes))))
    hi = jnp.moveaxis(a.hi, axes, tuple(range(len(axes))))
    k = int(np.prod(lo.shape[: len(axes)], dtype=np.int64))
    rest = lo.shape[len(axes) :]
    lo = lo.reshape((k, *rest))
    hi = hi.reshape((k, *rest))
    if k == 0:
        z = jnp.zeros(rest, a.lo.dtype)
        return Interval(z, z)
    if k <= 16:
        s_lo, s_hi = lo[0], hi[0]
        for i in range(1, k):
            s_lo, s_hi = _down(s_lo + lo[i]), _up(s_hi + hi[i])
    else:

        def body(i, s):
            return _down(s[0] + lo[i]), _up(s[1] + hi[i])

        s_lo, s_hi = lax.fori_loop(1, k, body, (lo[0], hi[0]))
    if k > 2:  # one addition rounds once in any order; more may be reordered by XLA
        eps = float(jnp.finfo(lo.dtype).eps)
        mag = jnp.sum(jnp.maximum(jnp.abs(lo), jnp.abs(hi)), axis=0)
        margin = _up(k * eps * mag + k * _tiny(lo))
        s_lo, s_hi = _down(s_lo - margin), _up(s_hi + margin)
    return Interval(s_lo, s_hi)


def _mid_rad(x: Interval) -> tuple[jax.Array, jax.Array | None]:
    """Midpoint m (a float in the box) and radius r >= max(hi - m, m - lo); None for points."""
    if _is_point(x):
        return x.lo, None
    lo, hi = x.lo, x.hi
    m = jnp.where(
        jnp.isfinite(lo) & jnp.isfinite(hi),
        0.5 * lo + 0.5 * hi,
        jnp.where(jnp.isfinite(lo), lo, jnp.where(jnp.isfinite(hi), hi, jnp.zeros_like(lo))),
    )
    m = jnp.clip(m, lo, hi)
    return m, _up(jnp.maximum(hi - m, m - lo))


def _dot_general(a: Interval, b: Interval, *, dimension_numbers: Any) -> Interval:
    """Midpoint-radius product (Rump 1999): ``A.B in C +- rad`` with C = fl(Am.Bm) and

        rad = (|Am|.Br + Ar.|Bm| + Ar.Br + gamma |Am|.|Bm|)(1 + 2 gamma) + 4 k tiny,

    gamma = (k + 1) eps >= 2 gamma_k bounding the rounding of any k-term dot product in any
    order (Higham, Ch. 3), plus flushed underflows. Exact up to rounding for a constant matrix
    times a box (the radius is |A| r), up to 1.5 times wider than the range when both are boxes.
    Dots run at ``Precision.HIGHEST``.
    """
    (lc, _), _ = dimension_numbers
    k = int(np.prod([a.lo.shape[i] for i in lc], dtype=np.int64))
    dt = jnp.result_type(a.lo.dtype, b.lo.dtype)

    def dot(u: jax.Array, v: jax.Array) -> jax.Array:
        u, v = u.astype(dt), v.astype(dt)
        hi_prec = lax.Precision.HIGHEST
        return lax.dot_general(u, v, dimension_numbers, hi_prec, preferred_element_type=dt)

    def empty_flag(x: Interval) -> jax.Array:
        return jnp.where(jnp.isnan(x.lo) | jnp.isnan(x.hi), jnp.nan, 0.0).astype(dt)

    am, ar = _mid_rad(a)
    bm, br = _mid_rad(b)
    c = dot(am, bm)
    terms = [dot(jnp.abs(am), br)] if br is not None else []
    if ar is not None:
        terms += [dot(ar, jnp.abs(bm))] + ([dot(ar, br)] if br is not None else [])
    eps = float(jnp.finfo(dt).eps)
    gamma = (k + 1) * eps
    r = gamma * dot(jnp.abs(am), jnp.abs(bm))
    for t in terms:
        r = r + t
    rad = _up(r * (1 + 2 * gamma) + 4 * k * _tiny(c))
    lo, hi = _down(c - rad), _up(c + rad)
    # NaN here is either an empty operand (kept) or inf - inf / 0 * inf (made [-inf, inf])
    empty = jnp.zeros(c.shape, bool)
    if not _is_point(a):
        empty = empty | jnp.isnan(dot(empty_flag(a), jnp.ones_like(b.lo)))
    if not _is_point(b):
        empty = empty | jnp.isnan(dot(jnp.ones_like(a.lo), empty_flag(b)))
    inf = jnp.asarray(jnp.inf, dt)
    lo = jnp.where(jnp.isnan(lo) & ~empty, -inf, lo)
    hi = jnp.where(jnp.isnan(hi) & ~empty, inf, hi)
    return Interval(lo, hi)


_RULES: dict[str, Callable[..., Interval]] = {
    "add": _add,
    "sub": _sub,
    "neg": _neg,
    "mul": _mul,
    "div": _div,
    "max": _max_rule,
    "min": _min_rule,
    "abs": _abs,
    "integer_pow": _integer_pow,
    "square": _square,
    "sqrt": _sqrt,
    "reduce_sum": _reduce_sum,
    "dot_general": _dot_general,
    "exp": _monotone("exp", jnp.exp, None, (0.0, np.inf)),
    "expm1": _monotone("expm1", jnp.expm1, None, (-1.0, np.inf)),
    "log": _monotone("log", jnp.log, 0.0, (-np.inf, np.inf)),
    "tanh": _monotone("tanh", jnp.tanh, None, (-1.0, 1.0)),
    "logistic": _monotone("logistic", jax.nn.sigmoid, None, (0.0, 1.0)),
    "sin": _periodic("sin", jnp.sin, 0.5 * np.pi, -0.5 * np.pi),
    "cos": _periodic("cos", jnp.cos, 0.0, np.pi),
}

# The parameters each rule reads (others, e.g. accuracy or out_sharding, do not matter).
_RULE_PARAMS = {
    "integer_pow": ("y",),
    "reduce_sum": ("axes",),
    "dot_general": ("dimension_numbers",),
}

# Primitives that commute with taking lower / upper bounds elementwise: they move, copy or
# select entries, or are nondecreasing in every float operand. Integer operands (indices,
# constant predicates) are passed to both evaluations unchanged.
_STRUCTURAL = frozenset(
    {
        "broadcast_in_dim",
        "reshape",
        "squeeze",
        "expand_dims",
        "slice",
        "dynamic_slice",
        "dynamic_update_slice",
        "gather",
        "concatenate",
        "stack",
        "split",
        "pad",
        "rev",
        "transpose",
        "copy",
        "copy_p",
        "select_n",
        "reduce_max",
        "reduce_min",
        "clamp",
        "floor",
        "ceil",
        "round",
        "sign",
    }
)

# Call-like primitives: (parameter holding the sub-jaxpr).
_CALLS = {
    "pjit": "jaxpr",
    "jit": "jaxpr",
    "closed_call": "call_jaxpr",
    "core_call": "call_jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
    "custom_vjp_call_jaxpr": "fun_jaxpr",
    "remat": "jaxpr",
    "remat2": "jaxpr",
    "checkpoint": "jaxpr",
}

SUPPORTED_PRIMITIVES: frozenset[str] = (
    frozenset(_RULES) | _STRUCTURAL | frozenset(_CALLS) | {"convert_element_type"}
)

_BRANCHES = frozenset(
    {"gt", "lt", "ge", "le", "eq", "ne", "select_n", "cond", "while", "scan", "is_finite"}
    | {"argmax", "argmin", "sort", "nextafter", "and", "or", "not"}
)


def _unsupported(name: str) -> ValueError:
    why = (
        " A map with branches (comparisons, jnp.where, lax.cond, while loops) cannot be "
        "bounded by evaluating its jaxpr on intervals."
        if name in _BRANCHES
        else ""
    )
    return ValueError(
        f"interval enclosure: primitive {name!r} is not supported on input-dependent "
        f"values.{why} Supported: {', '.join(sorted(SUPPORTED_PRIMITIVES))}."
    )


# ---------------------------------------------------------------------------------------
# The interpreter
# ---------------------------------------------------------------------------------------


def _is_float(dtype: Any) -> bool:
    return jnp.issubdtype(dtype, jnp.floating)


def _constant(val: Any, dtype: Any = None) -> Any:
    """A literal or closed-over constant: floats become point intervals, others stay."""
    arr = jnp.asarray(val, dtype=dtype)
    if not _is_float(arr.dtype):
        return arr
    if not isinstance(arr, jax.core.Tracer):
        host = np.asarray(arr)
        tiny = np.finfo(host.dtype).tiny
        if np.any((host != 0) & (np.abs(host) < tiny)):  # subnormal: DAZ reads it as 0
            return Interval(_down(arr), _up(arr))
    return Interval(arr, arr)


def _convert(x: Any, *, new_dtype: Any, **params: Any) -> Any:
    """convert_element_type: monotone; rounded outward unless exact (widening, or checked)."""
    new_dtype = jnp.dtype(new_dtype)
    if not isinstance(x, Interval):
        out = lax.convert_element_type(x, new_dtype)
        if not _is_float(new_dtype):
            return out
        if not isinstance(x, jax.core.Tracer) and np.array_equal(
            np.asarray(out).astype(np.asarray(x).dtype), np.asarray(x)
        ):
            return Interval(out, out)
        return Interval(_down(out), _up(out))
    if not _is_float(new_dtype):
        raise ValueError(
            "interval enclosure: primitive 'convert_element_type' to "
            f"{new_dtype} of an input-dependent value (a floor/branch) is not supported."
        )
    lo = lax.convert_element_type(x.lo, new_dtype)
    hi = lax.convert_element_type(x.hi, new_dtype)
    if new_dtype.itemsize >= jnp.dtype(x.lo.dtype).itemsize:
        return Interval(lo, hi)  # widening float conversion: exact
    return Interval(_down(lo), _up(hi))


def _sub_jaxpr(eqn: Any) -> tuple[Any, Sequence[Any]]:
    sub = eqn.params[_CALLS[eqn.primitive.name]]
    if isinstance(sub, jcore.ClosedJaxpr):
        return sub.jaxpr, sub.consts
    return sub, ()


def _bind(eqn: Any, args: Sequence[Any]) -> list[Any]:
    out = eqn.primitive.bind(*args, **eqn.params)
    return list(out) if eqn.primitive.multiple_results else [out]


def _apply(eqn: Any, ins: list[Any]) -> list[Any]:
    name = eqn.primitive.name
    if name in _CALLS:
        jaxpr, consts = _sub_jaxpr(eqn)
        return _eval(jaxpr, consts, ins)
    if name == "convert_element_type":
        return [_convert(ins[0], **eqn.params)]
    if not any(isinstance(x, Interval) for x in ins):
        # Independent of the input (integers, indices, iota): evaluate as it stands.
        return [_constant(o) if _is_float(o.dtype) else o for o in _bind(eqn, ins)]
    if name in _STRUCTURAL:
        if all(not isinstance(x, Interval) or _is_point(x) for x in ins):  # constants
            outs = _bind(eqn, [x.lo if isinstance(x, Interval) else x for x in ins])
            return [Interval(o, o) for o in outs]
        los = _bind(eqn, [x.lo if isinstance(x, Interval) else x for x in ins])
        his = _bind(eqn, [x.hi if isinstance(x, Interval) else x for x in ins])
        return [Interval(lo, hi) for lo, hi in zip(los, his)]
    rule = _RULES.get(name)
    if rule is None and all(not isinstance(x, Interval) or _is_point(x) for x in ins):
        # e.g. a comparison of constants: independent of the input, evaluate as it stands
        outs = _bind(eqn, [x.lo if isinstance(x, Interval) else x for x in ins])
        return [Interval(o, o) if _is_float(o.dtype) else o for o in outs]
    if rule is None or any(not isinstance(x, Interval) for x in ins):
        raise _unsupported(name)
    same = name == "mul" and isinstance(eqn.invars[0], jcore.Var) and eqn.invars[0] is eqn.invars[1]
    params = {k: eqn.params[k] for k in _RULE_PARAMS.get(name, ())}
    out = _square(ins[0]) if same else rule(*ins, **params)
    dtype = eqn.outvars[0].aval.dtype
    out = Interval(out.lo.astype(dtype), out.hi.astype(dtype))
    return [out]


def _eval(jaxpr: Any, consts: Sequence[Any], args: Sequence[Any]) -> list[Any]:
    env: dict[Any, Any] = {}

    def read(v: Any) -> Any:
        if isinstance(v, jcore.Literal):
            return _constant(v.val, v.aval.dtype)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = _constant(c)
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        outs = _apply(eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def eval_jaxpr_interval(closed_jaxpr: Any, *args: Any) -> list[Any]:
    """Evaluate ``closed_jaxpr`` on intervals (float operands) and plain arrays (others).

    Returns a list with one entry per output: an :class:`Interval` for float outputs
    enclosing the output over all operand values in the given boxes, a plain array
    otherwise. Raises ``ValueError`` naming the first unsupported primitive met.
    """
    return _eval(closed_jaxpr.jaxpr, closed_jaxpr.consts, args)


def enclosure(
    f: Callable[[jax.Array], jax.Array], n: int, *, dtype: Any = None
) -> Callable[[jax.Array, jax.Array], Interval]:
    """Rigorous interval enclosure of a point map ``f: (n,) -> (n,)``.

    Returns a jittable ``bound(lo, hi)``: for boxes given by ``lo, hi`` of shape
    ``(B, n)`` (one box ``[lo_b, hi_b]`` a row, float32 or float64), an :class:`Interval`
    ``(lo2, hi2)`` of shape ``(B, n)`` with ``f(x)`` in ``[lo2_b, hi2_b]`` for every ``x``
    in box ``b`` where ``f(x)`` is not NaN. ``f`` is traced with ``jax.make_jaxpr`` once
    per input dtype (``dtype``, default the default float dtype, is traced and checked
    now, so unsupported primitives raise here); the interval interpreter runs on one box
    and is ``jax.vmap``-ed over the rows. See the module docstring for the primitives, the
    rounding, and the assumption on transcendental functions.

    Raises:
        ValueError: ``n`` is not a positive integer, ``f`` does not map ``(n,)`` floats to
            ``(n,)`` floats, or its jaxpr uses an unsupported primitive (branches, loops).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"enclosure: n must be a positive integer, got {n!r}")
    n = int(n)
    cache: dict[Any, Any] = {}

    def jaxpr_for(dt: Any) -> Any:
        dt = jnp.dtype(dt)
        if dt not in cache:
            spec = jax.ShapeDtypeStruct((n,), dt)
            closed = jax.make_jaxpr(f)(spec)
            outs = closed.out_avals
            if len(outs) != 1 or outs[0].shape != (n,) or not _is_float(outs[0].dtype):
                got = ", ".join(f"{a.dtype}{list(a.shape)}" for a in outs)
                raise ValueError(
                    f"enclosure: f must map a ({n},) array to one ({n},) float array, got {got}"
                )
            jax.eval_shape(
                lambda lo, hi: _eval(closed.jaxpr, closed.consts, [Interval(lo, hi)]), spec, spec
            )
            cache[dt] = closed
        return cache[dt]

    jaxpr_for(jnp.result_type(float) if dtype is None else dtype)

    def one_box(lo: jax.Array, hi: jax.Array) -> tuple[jax.Array, jax.Array]:
        closed = jaxpr_for(lo.dtype)
        (out,) = _eval(closed.jaxpr, closed.consts, [_safe(Interval(lo, hi))])
        return out.lo, out.hi

    def bound(lo: jax.Array, hi: jax.Array) -> Interval:
        lo, hi = jnp.asarray(lo), jnp.asarray(hi)
        if lo.ndim != 2 or lo.shape[1] != n or lo.shape != hi.shape:
            raise ValueError(
                f"enclosure: lo and hi must both have shape (B, {n}), got {lo.shape} and {hi.shape}"
            )
        if not _is_float(lo.dtype) or lo.dtype != hi.dtype:
            raise ValueError(
                f"enclosure: lo and hi must be float arrays of one dtype, got {lo.dtype} "
                f"and {hi.dtype}"
            )
        lo2, hi2 = jax.vmap(one_box)(lo, hi)
        bad = jnp.any(~(lo <= hi), axis=1, keepdims=True)  # lo > hi or NaN: empty
        nan = jnp.asarray(jnp.nan, lo2.dtype)
        return Interval(jnp.where(bad, nan, lo2), jnp.where(bad, nan, hi2))

    return bound
