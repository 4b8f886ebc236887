"""Certified first-root location for gap functions of the form

    g(σ) = c0 + c1 σ + c2 σ² − A cos(φ + σ),                         (*)

which is what every contact condition of the free-mass drill reduces to
(Eqs. (13), (20), (31) of the seed: "a parabola against a cosine").

The root finder never evaluates (*) directly. It walks forward from a point
where it knows g0 = g(σ) ≥ 0 and g1 = g'(σ), and every step h is a *lower bound
on the distance to the first zero of g* taken from a function that bounds g from
below on [σ, σ + h]:

* global quadratic:  g(σ+t) ≥ g0 + g1 t − L t²/2,   L = 2|c2| + A ≥ |g''|;
* envelope:          g(σ+t) ≥ Q(t) − A, Q the quadratic part of (*) at σ;
* cubic at contact:  g(σ+t) ≥ t (g1 + g2 t/2 − A t²/6)       (g0 ≥ 0, g1 ≥ 0);
* quartic at contact: g(σ+t) ≥ t² (g2/2 + g3 t/6 − A t²/24)   (g0, g1 ≥ 0, g2 ≥ 0),

using |g'''|, |g''''| ≤ A. The step is the largest of these bounds, so (in exact
arithmetic) an iterate can never pass a zero of g: the first root is never
skipped, however the gap oscillates. Near a simple root the quadratic bound is a
Newton step taken from below, so convergence there is quadratic; near a tangency
(grazing) it degrades to linear, which the fixed budget reports.

The point is then moved by the exact Taylor shift (no cancellation for small h):

    g(σ+h)  = g0 + g1 h + c2 h² + A [cos φ (1 − cos h) + sin φ (sin h − h)]
    g'(σ+h) = g1 + 2 c2 h + A [cos φ sin h − sin φ (1 − cos h)]

with (cos φ, sin φ) carried along by rotation.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "contact_step",
    "first_positive_root",
    "implicit_root",
    "materialize",
    "parabola_cosine",
    "safe_step",
    "shift_trig",
    "sin_minus_x",
    "taylor_shift",
    "trig",
]


def first_positive_root(e0, e1, e2):
    """First t > 0 with e0 + e1 t + e2 t² = 0, given e0 ≥ 0; +inf if none.

    Computed in the cancellation-free form (the one of the two quadratic-formula
    variants that adds quantities of equal sign). Returns 0 when e0 = 0 and the
    polynomial decreases at 0 (e1 < 0, or e1 = 0 and e2 < 0).
    """
    inf = jnp.asarray(jnp.inf, dtype=jnp.result_type(e0))
    disc = e1 * e1 - 4.0 * e2 * e0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    # e2 < 0: one positive root (e0 > 0), stable form depending on sign(e1).
    r_neg = jnp.where(e1 >= 0, (e1 + sq) / jnp.where(e2 < 0, -2.0 * e2, 1.0),
                      2.0 * e0 / jnp.where(sq - e1 > 0, sq - e1, 1.0))
    r_neg = jnp.where((e1 < 0) & (sq - e1 <= 0), 0.0, r_neg)
    # e2 > 0: real positive roots only if e1 < 0 and disc ≥ 0; the smaller one.
    r_pos = jnp.where((e1 < 0) & (disc >= 0), 2.0 * e0 / jnp.where(sq - e1 > 0, sq - e1, 1.0), inf)
    # e2 = 0: linear.
    r_lin = jnp.where(e1 < 0, e0 / jnp.where(e1 < 0, -e1, 1.0), inf)
    r = jnp.where(e2 < 0, r_neg, jnp.where(e2 > 0, r_pos, r_lin))
    return jnp.maximum(r, 0.0)


def safe_step(g0, g1, c2, amp, cphi, sphi):
    """Certified step from the global-quadratic and envelope bounds (see module doc).

    No zero of g lies in (σ, σ + h) for the returned h (in exact arithmetic). The
    result is 0 only at a contact that is closing (g0 = 0 and the gap decreases).
    """
    g0p = jnp.maximum(g0, 0.0)
    lip = 2.0 * jnp.abs(c2) + amp
    h_quad = first_positive_root(g0p, g1, -0.5 * lip)
    e0 = g0 + amp * (cphi - 1.0)
    e1 = g1 - amp * sphi
    h_env = jnp.where(e0 > 0, first_positive_root(jnp.maximum(e0, 0.0), e1, c2), 0.0)
    return jnp.maximum(h_quad, h_env)


def contact_step(g0, g1, c2, amp, cphi, sphi, kappa_tol):
    """`safe_step` plus the cubic and quartic bounds that leave a contact (g0 ≈ 0).

    Used for the first step of a leg, where the gap starts at a (trivial) zero:
    chatter (small g1 with small negative g2) and release states (g1 = g2 = 0,
    g3 > 0; gk the k-th derivative) need them to take a nonzero step.
    ``kappa_tol`` is the rounding level below which a negative g2 at a contact
    with zero slope is taken as zero (release states: docs/contact_rules.md).
    """
    g2 = 2.0 * c2 + amp * cphi
    g3 = -amp * sphi
    h_cub = jnp.where(g1 > 0, first_positive_root(jnp.maximum(g1, 0.0), 0.5 * g2, -amp / 6.0), 0.0)
    g2c = jnp.where((g2 < 0) & (g2 > -kappa_tol), 0.0, g2)
    h_qua = jnp.where((g1 >= 0) & (g2c >= 0),
                      first_positive_root(0.5 * jnp.maximum(g2c, 0.0), g3 / 6.0, -amp / 24.0), 0.0)
    return jnp.maximum(safe_step(g0, g1, c2, amp, cphi, sphi), jnp.maximum(h_cub, h_qua))


# π/2 in three parts for the Cody–Waite reduction x = q·π/2 + r: the first two carry few
# enough bits that q·part is exact for |q| < 2^20 (float64) or 2^12 (float32), so r has
# the relative accuracy of the format up to |x| ≈ 1.6e6 (6.4e3 in float32); beyond, its
# error stays below ulp(x), the rounding x itself carries. tests/test_events.py checks the
# parts against π/2 in 300-bit arithmetic.
_PIO2_PARTS = {
    8: (float.fromhex("0x1.921fb54400000p+0"), float.fromhex("0x1.0b4611a600000p-34"),
        float.fromhex("0x1.3198a2e037073p-69")),
    4: (float.fromhex("0x1.9200000000000p+0"), float.fromhex("0x1.fb40000000000p-12"),
        float.fromhex("0x1.4442d20000000p-24")),
}
# Taylor coefficients on |r| ≤ π/4: sin r = r Σ s_k r^2k, 1 − cos r = r² Σ c_k r^2k;
# the first omitted terms are below 1e-19 (float64, 9 terms) and 3e-9 (float32, 5 terms)
# relative.
_SIN = tuple((-1) ** j / math.factorial(2 * j + 1) for j in range(9))
_OMC = tuple((-1) ** j / math.factorial(2 * j + 2) for j in range(9))


def _horner(x, coefs):
    acc = coefs[-1]
    for c in coefs[-2::-1]:
        acc = c + x * acc
    return acc


def trig(x):
    """(sin x, cos x, 1 − cos x), each to a few ulp and without cancellation, in
    vectorizable arithmetic (no library calls; the map's loop evaluates them for every
    lane and step, and XLA's float64 sin/cos on CPU are scalar library calls, ~12× the
    cost of this).

    Cody–Waite reduction x = q·π/2 + r, |r| ≤ π/4, Taylor polynomials of sin r and
    1 − cos r, and the quadrant's identities: for q ≡ 0, 1, 2, 3 (mod 4),
    sin x = s, c, −s, −c and cos x = c, −s, −c, s (s = sin r, c = cos r), where
    1 − cos x = 1 − c, 1 + s, 2 − (1 − c), 1 − s never subtracts nearly equal numbers.
    """
    x = jnp.asarray(x)
    wide = jnp.finfo(x.dtype).bits > 32
    p1, p2, p3 = _PIO2_PARTS[8 if wide else 4]
    n = 9 if wide else 5
    q = jnp.round(x * (2.0 / math.pi))
    r = ((x - q * p1) - q * p2) - q * p3
    r2 = r * r
    s = r + r * r2 * _horner(r2, _SIN[1:n])
    omc = r2 * _horner(r2, _OMC[:n])
    c = 1.0 - omc
    quad = q - 4.0 * jnp.floor(0.25 * q)  # q mod 4, exact
    odd = (quad == 1.0) | (quad == 3.0)
    upper = quad >= 2.0  # second half-turn: both signs flip
    sin_x = jnp.where(odd, c, s)
    cos_x = jnp.where(odd, -s, c)
    sin_x = jnp.where(upper, -sin_x, sin_x)
    cos_x = jnp.where(upper, -cos_x, cos_x)
    omc_x = jnp.where(quad == 0.0, omc, jnp.where(quad == 1.0, 1.0 + s,
                                                  jnp.where(quad == 2.0, 2.0 - omc, 1.0 - s)))
    return sin_x, cos_x, omc_x


def sin_minus_x(h, sin_h=None):
    """sin(h) − h without cancellation (Taylor series for |h| < 0.25); ``sin_h`` may
    carry sin h when the caller has it."""
    h2 = h * h
    series = -h * h2 / 6.0 * (1.0 - h2 / 20.0 * (1.0 - h2 / 42.0 * (1.0 - h2 / 72.0 * (1.0 - h2 / 110.0))))
    sin_h = trig(h)[0] if sin_h is None else sin_h
    return jnp.where(jnp.abs(h) < 0.25, series, sin_h - h)


def shift_trig(h):
    """(sin h, 1 − cos h, sin h − h), each without cancellation (`trig`)."""
    sh, _, omc = trig(h)
    return sh, omc, sin_minus_x(h, sh)


def taylor_shift(g0, g1, c2, amp, cphi, sphi, h, trig=None):
    """Move the point by h: returns (g(σ+h), g'(σ+h), cos(φ+h), sin(φ+h)).

    ``trig`` may carry a precomputed `shift_trig(h)`.
    """
    sh, omc, smx = shift_trig(h) if trig is None else trig
    g0n = g0 + h * (g1 + c2 * h) + amp * (cphi * omc + sphi * smx)
    dsin = cphi * sh - sphi * omc  # sin(φ+h) − sin φ
    g1n = g1 + 2.0 * c2 * h + amp * dsin
    cn = cphi - (cphi * omc + sphi * sh)
    sn = sphi + dsin
    return g0n, g1n, cn, sn


def materialize(fn, args, one):
    """fn(*args), computed once into buffers.

    XLA's CPU fusion recomputes an elementwise producer inside every consumer
    fusion, and `lax.optimization_barrier` is expanded away before fusion on CPU.
    A conditional whose predicate (``one > 0``, ``one`` a traced int equal to 1) is
    unknown to the compiler keeps its branch's results in their own buffers, so an
    expensive value that feeds many loop-carried outputs (a step, its sines) is
    evaluated once. (A one-trip while loop does the same, but copies its operands into
    the loop's state and its initial zeros into the result buffers, where the branch
    reads its operands in place: the map's flight loop runs ~20 % faster.)

    Under ``jax.vmap`` a conditional with a mapped predicate becomes a select of both
    branches, which the compiler fuses again; a custom batching rule keeps the stage
    (one conditional over the vmapped ``fn``, its predicate reduced over the mapped
    axis), at every level of nested vmaps. Forward-mode differentiable (as a while loop
    is), not reverse.
    """
    args = tuple(args)
    # (custom_vmap functions take no tracers from outside: the ones ``fn`` closes over,
    # the model's constants, become arguments)
    fn, consts = jax.closure_convert(fn, *args)
    return _stage(fn, one, args, tuple(consts))


def _stage(fn, one, args, consts):
    """`materialize` of ``fn(*args, *consts)``, ``fn`` closing over no tracers."""
    def zeros(*a):
        return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *a))

    @jax.custom_batching.custom_vmap
    def stage(one, args, consts):
        return lax.cond(one > 0, fn, zeros, *args, *consts)

    @stage.def_vmap
    def _batched(axis_size, in_batched, one, args, consts):
        one_mapped, args_mapped, consts_mapped = in_batched
        one = jnp.min(one) if one_mapped else one  # 1 in every lane
        mapped = tuple(args_mapped) + tuple(consts_mapped)
        if not any(jax.tree_util.tree_leaves(mapped)):
            out = _stage(fn, one, args, consts)
            return out, jax.tree_util.tree_map(lambda _: False, out)
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, mapped)
        out = _stage(jax.vmap(fn, in_axes=axes), one, tuple(args) + tuple(consts), ())
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return stage(one, args, consts)


def parabola_cosine(s, c0, c1, c2, amp, phi):
    """The gap function (*) in absolute form: c0 + c1 s + c2 s² − amp cos(φ + s)."""
    return c0 + s * (c1 + c2 * s) - amp * jnp.cos(phi + s)


@jax.custom_jvp
def implicit_root(s, c0, c1, c2, amp, phi):
    """A root s of ``parabola_cosine(·, c0, c1, c2, amp, phi)``, found by the certified
    march, as a differentiable function of the coefficients.

    The value is ``s`` itself (the march's root; no tangent flows through ``s``). The
    derivative is the implicit function theorem's, ds = −(∂g/∂(c, amp, φ) · d(c, amp, φ))
    / g'(s), not a derivative of the iterations; it grows like 1/g'(s) towards a tangency
    (grazing: g'(s) → 0) and is ±inf or NaN at an exact one. The tangent rule is linear
    in the coefficients' tangents, so reverse mode (jax.grad) works through it.
    Callers give lanes without a root benign coefficients (e.g. c1 = −1, the rest 0) so
    that 1/g'(s) stays finite there.
    """
    return s


@implicit_root.defjvp
def _implicit_root_jvp(primals, tangents):
    s, _c0, c1, c2, amp, phi = primals
    _, dc0, dc1, dc2, damp, dphi = tangents
    slope = c1 + 2.0 * c2 * s + amp * jnp.sin(phi + s)
    g_dot = dc0 + s * (dc1 + dc2 * s) - damp * jnp.cos(phi + s) + amp * jnp.sin(phi + s) * dphi
    return s, -g_dot / slope
