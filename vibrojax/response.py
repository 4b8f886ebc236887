"""Linear response: gradients of stationary averages of a smoothed transfer operator.

Differentiating a long chaotic trajectory average explodes, and autodiff of a counted
Ulam matrix (:func:`vibrojax.transition_matrix`) gives zero, since box membership is
piecewise constant in the parameters. This module differentiates the stationary average of
a *smoothed* transfer operator instead: the Markov chain on boxes whose step is the map
followed by a small random kick,

    z  ->  f(z, theta) + xi,     xi a truncated Gaussian kick, scale sigma_d per dimension,

discretised on a box collection ``B_1..B_N`` with fixed, ``theta``-independent test points
``x_ik`` (``k = 1..K`` per box).

Kernel
------
With ``sigma_d = s_d h_d`` (``s`` the ``smoothing`` in box widths ``h``) the kick in dimension
``d`` has the density ``(phi(u) - phi(R)) / Z_R`` in ``u = xi_d / sigma_d``, ``|u| <= R``
(``R = truncate``, default 3; ``phi`` the standard normal density, ``Z_R = erf(R / sqrt 2) - 2 R
phi(R)``): a Gaussian lowered by its value at the cut so that the density is continuous and
vanishes at ``|u| = R``. The probability that ``y + xi`` lands in the box ``j = [lo_j,
hi_j)`` is then

    psi_j(y) = prod_d [G((hi_jd - y_d)/sigma_d) - G((lo_jd - y_d)/sigma_d)] / Z_R,
    G(u) = Phi(c) - phi(R) c,   c = clip(u, -R, R),

``Phi`` the normal cdf. Over all boxes of the (infinite, or in periodic dimensions wrapped)
grid the ``psi_j`` sum to one, and ``psi_j(y) = 0`` exactly for boxes farther than ``R
sigma_d`` from ``y``, so the window of ``2 r_d + 1`` boxes around the box containing ``y``,
``r_d = floor(R s_d) + 1``, holds all of the mass. Truncating the *noise* rather than the
window keeps ``psi`` continuous in ``y`` (a window that moves with ``y`` would drop a tail of
about ``Phi(-R)`` discontinuously); lowering the Gaussian makes it continuously
differentiable (a plainly truncated Gaussian has a density jump of ``phi(3)/phi(0) = 1.1 %``
at the cut, which puts kinks into ``P(theta)`` wherever the cut crosses a box boundary; on a
lattice of test points many cross together, and finite differences of the mean then disagree
with its derivative by a few 1e-4). The kick's standard deviation is ``0.958 sigma`` at
``R = 3``.

Mass that lands outside the domain (non-periodic dimensions) or in boxes of the grid that
are not in ``boxes`` is lost, and so is a test point whose image is not finite (a map's "no
image"). The chain is *conditioned on staying in the set*: each row is renormalised over
the kept mass,

    P_ij(theta) = sum_k psi_j(f(x_ik, theta)) / sum_k sum_{l in boxes} psi_l(f(x_ik, theta)),

and the lost fraction is reported (``escape``). A box that keeps no mass at all raises a
ValueError: the user must enlarge the collection, or the smoothing.

Stationary distribution and its derivative
------------------------------------------
``pi P = pi``, ``pi 1 = 1`` is solved as ``pi = v (I - P + 1 v)^{-1}`` with ``v`` uniform,
``v = 1^T / N``. Any ``v`` with ``v 1 = 1`` works: the operator is invertible exactly when the
chain has one closed class (``(I - P + 1 v) 1 = 1``, so a null vector ``x`` has ``x 1 = 0``,
hence ``x (I - P) = 0``, ``x`` is a multiple of ``pi`` and ``x = 0``). Differentiating
``pi (I - P) = 0`` and ``pi 1 = 1`` (so ``dpi 1 = 0``) gives (issue 8)

    dpi (I - P + 1 pi) = pi dP + (dpi 1) pi = pi dP,   dpi = pi dP (I - P + 1 pi)^{-1}.

For a cotangent ``pibar`` the reverse pass therefore needs one solve
``w = (I - P + 1 v)^{-1} pibar^T`` and then ``Pbar_ij = pi_i w_j`` on the nonzeros only.
Which rank-one term is used changes ``w`` by a multiple of ``1`` only, and that component
is killed because :func:`stationary` is the stationary distribution of the *row-normalised*
matrix: its directions ``dP`` keep the row sums (``dP 1 = 0``), and the chain rule through
the normalisation gives ``valsbar_k = pi_i (w_j - (P w)_i)`` for the entry ``k = (i, j)``.
Both solves run on the host through ``jax.pure_callback``, by GMRES with ``P`` sparse and the
rank-one term applied matrix-free (sparse LU of ``I - P + 1 e_q`` as the fallback).

The average
-----------
For observables ``a(z, theta)`` and optionally ``b`` (``per``), the box values are the
kept-mass weighted means over the test points, ``a_i = sum_k m_ik a(x_ik) / sum_k m_ik``
with ``m_ik = sum_{l in boxes} psi_l(f(x_ik))`` (the same weights as the rows of ``P``), and

    mean = (pi . a) / (pi . b)     (b = 1 without ``per``),

a per-unit-time average when ``b`` is the time a step takes (physics.md, "Under the
invariant measure of the impact map, a per-time quantity is the ratio ...").

Maps that jump
--------------
The pathwise gradient differentiates each test point's image. When the map jumps in the
parameters (an impact map near grazing: a ball that just misses the plunger is caught a
flight later), the derivative of a row of ``P`` also holds the mass that crosses the jump,
which fixed test points never see, and next to the jump the pathwise derivative grows like
``1/sqrt`` of the distance; the drill's pathwise gradients are then wrong by orders of
magnitude (README, "Derivatives"). With ``parameter_smoothing`` the chain is the one whose
every step draws its parameters from ``N(theta, diag sigma^2)``: row ``i`` of its matrix is
``E_eps sum_k psi(f(x_ik, theta + sigma eps)) / ...``, smooth in ``theta`` whatever ``f``
does. Its derivative is estimated without any derivative of ``f``: every test point gets
its own direction ``eps_ik ~ N(0, I)`` and two extra images at ``theta +- sigma eps_ik``,
entered into the chain with weight 0; the derivative ``wbar`` of the mean with respect to
such a point's weight is the first-order effect of adding it (one adjoint solve for all
points), and by Stein's identity ``E[(F(theta + sigma eps) - F(theta - sigma eps)) eps] / 2 =
sigma grad E[F(theta + sigma eps)]``, so

    grad = sum_ik (wbar_ik+ - wbar_ik-) eps_ik / (2 sigma)

is unbiased for the randomized chain's gradient, linearised at the noise-free chain. Given
the test points, the terms are independent, so ``grad_stderr = sqrt(sum terms^2)`` is a
(slightly conservative) standard error; it falls like ``1/sqrt(N K)`` and grows like
``1/sigma`` where the map jumps. Cost: three map passes and a kernel three times as long,
for every parameter at once; the two extra passes have a parameter set per state, so they
are batched calls when ``f`` accepts that (``lane_parameters``: `vibrojax.impact_map` does)
and a ``vmap`` over single states otherwise.

Cost
----
The gradient with respect to every parameter comes from one reverse pass: the map's
``jax.vjp`` at the test points (its residuals held over all chunks), the kernel's vjp, and
one adjoint sparse solve; it costs about 1.5-2 forward evaluations of the whole pipeline.
``mode="forward"`` uses one ``jax.jvp`` per parameter instead, for maps that do not support
reverse mode (``lax.while_loop``). Memory: ``N K W`` window entries, ``W = prod_d (2 r_d +
1)`` (``s_d < 1/3`` gives ``r_d = 1``: 81 entries per test point in 4-D).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from jax.flatten_util import ravel_pytree
from jax.scipy.special import ndtr
from scipy.sparse.csgraph import connected_components

from vibrojax.boxes import Adaptive, BoxSet, MonteCarlo, Outer, PointStrategy

__all__ = [
    "LinearResponse",
    "closed_classes",
    "linear_response",
    "smoothed_transition",
    "stationary",
]

#: Test points evaluated per device call.
DEFAULT_CHUNK = 2**16
#: Relative residual the stationary and adjoint solves reach with GMRES (else: sparse LU).
GMRES_RTOL = 1e-13
#: GMRES restart cycles (of 50 iterations) before falling back to sparse LU.
GMRES_MAXITER = 20
#: How the map is differentiated with respect to the parameters.
MODES = ("reverse", "forward")


class LinearResponse(NamedTuple):
    """Stationary average of a smoothed transfer operator and its parameter gradient."""

    mean: float  # (pi . a) / (pi . b), the stationary average (ratio with ``per``)
    grad: Any  # d mean / d theta, a pytree like theta (None at non-float leaves; None
    #            when not asked for)
    measure: np.ndarray  # (N,) stationary distribution pi of the smoothed chain, per box
    numerator: float  # pi . a, the stationary mean of the observable
    denominator: float  # pi . b, the stationary mean of ``per`` (1.0 without it)
    escape: float  # sum_i pi_i e_i: the fraction of mass lost per step in stationarity
    #                (e_i = 1 - kept mass of box i / K); the chain is conditioned on staying
    smoothing: np.ndarray  # (n,) kick standard deviation in box widths
    boxes: BoxSet  # the box collection the measure lives on
    grad_stderr: Any = None  # with parameter_smoothing: standard error of each grad entry
    #                          (a pytree like grad); None for the pathwise gradient
    parameter_smoothing: Any = None  # the parameter noise's standard deviations (a pytree
    #                                  like theta's float leaves), None for the pathwise one


# --------------------------------------------------------------------------- the solve


def _chain(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, n: int
           ) -> sp.csr_matrix | None:
    """The row-normalised CSR ``P``, or None when a row has no positive mass or the chain has
    other than one closed class."""
    P = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    P.sum_duplicates()
    s = np.asarray(P.sum(axis=1)).ravel()
    if not (np.all(s > 0) and np.all(np.isfinite(s))) or closed_classes(P) != 1:
        return None
    return sp.csr_matrix(sp.diags(1.0 / s) @ P)


def closed_classes(P: sp.spmatrix) -> int:
    """Number of closed (recurrent) classes of the graph of the positive entries of ``P``:
    strongly connected components that no positive entry leaves. The stationary distribution
    of a stochastic ``P`` is unique exactly when this is 1."""
    P = sp.csr_matrix(P)
    P.eliminate_zeros()
    n_comp, label = connected_components(P > 0, directed=True, connection="strong")
    r, c = (P > 0).nonzero()
    leaving = np.unique(label[r[label[r] != label[c]]])
    return int(n_comp - leaving.size)


def _solve_host(rows, cols, vals, rhs, n: int, trans: bool) -> np.ndarray:
    """``x (I - P + 1 v) = v`` (``trans``, the forward: ``x = pi``) or ``(I - P + 1 v) x = rhs``
    (the adjoint), ``v = 1^T / n``, for the row-normalised ``P`` of the COO data; NaN when
    the chain is not one closed class or the solve fails.

    GMRES with the rank-one term applied matrix-free (the transition graph of a chaotic map
    is an expander, on which sparse LU fills in badly: about 3 s at 16k boxes of the
    doubling map against milliseconds here); the spectrum of the operator is ``{1} u
    {1 - lambda : lambda != 1 an eigenvalue of P}``, so a mixing chain converges in few
    iterations. When GMRES does not reach the tolerance the system is solved by sparse LU
    of ``I - P + 1 e_q`` instead (its solution differs only by a multiple of ``1`` in the
    adjoint, which :func:`stationary`'s reverse rule removes)."""
    dt = np.asarray(vals).dtype
    P = _chain(np.asarray(rows), np.asarray(cols), np.asarray(vals, np.float64), n)
    if P is None:
        return np.full(n, np.nan, dtype=dt)
    if trans:
        PT = sp.csr_matrix(P.T)
        b = np.full(n, 1.0 / n)

        def mv(x):
            return x - PT @ x + b * x.sum()
    else:
        b = np.asarray(rhs, np.float64)

        def mv(x):
            return x - P @ x + x.mean()
    op = spla.LinearOperator((n, n), matvec=mv, dtype=np.float64)
    scale = np.linalg.norm(b)
    if scale == 0:
        return np.zeros(n, dtype=dt)
    x, _ = spla.gmres(op, b, x0=b if trans else None, rtol=GMRES_RTOL, atol=0.0,
                      restart=min(n, 50), maxiter=GMRES_MAXITER)
    if not np.linalg.norm(mv(x) - b) <= 10 * GMRES_RTOL * scale:
        q = int(np.argmax(np.asarray(P.sum(axis=0)).ravel()))
        ones = sp.csr_matrix((np.ones(n), (np.arange(n), np.full(n, q))), shape=(n, n))
        A = sp.csc_matrix(sp.identity(n, format="csr") - P + ones)
        if trans:
            b = np.zeros(n)
            b[q] = 1.0
        try:
            x = spla.splu(A, permc_spec="COLAMD").solve(b, trans="T" if trans else "N")
        except RuntimeError:  # exactly singular
            return np.full(n, np.nan, dtype=dt)
    return x.astype(dt)


def _callback_solve(rows, cols, vals, rhs, n: int, trans: bool) -> jax.Array:
    out = jax.ShapeDtypeStruct((n,), vals.dtype)
    return jax.pure_callback(partial(_solve_host, n=n, trans=trans), out, rows, cols, vals, rhs,
                             vmap_method="sequential")


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def stationary(rows: jax.Array, cols: jax.Array, vals: jax.Array, n: int) -> jax.Array:
    """Stationary distribution ``pi`` (``(n,)``, ``pi P = pi``, ``sum pi = 1``) of the sparse
    chain ``P = D^{-1} A``, ``A`` the COO matrix ``(vals, (rows, cols))`` (duplicates summed,
    zero entries allowed as padding) and ``D`` its row sums: differentiable in ``vals``.

    Forward: ``pi = v (I - P + 1 v)^{-1}`` with ``v = 1^T / n``. Reverse (``jax.custom_vjp``):
    ``w = (I - P + 1 v)^{-1} pibar^T`` and ``valsbar_k = pi_i (w_j - (P w)_i) / D_i`` for
    the entry ``k = (i, j)``, from ``dpi = pi dP (I - P + 1 pi)^{-1}`` (module docstring).
    Both are one sparse solve on the host (``jax.pure_callback``; GMRES, else sparse LU);
    ``P`` is never densified.

    Returns NaN everywhere when a row has no positive entry or the graph of ``P`` has more
    than one closed class (``I - P + 1 v`` is then singular; see :func:`closed_classes`).
    """
    return _callback_solve(rows, cols, vals, jnp.full((n,), 1.0 / n, vals.dtype), n, True)


def _stationary_fwd(rows, cols, vals, n):
    pi = stationary(rows, cols, vals, n)
    return pi, (rows, cols, vals, pi)


def _stationary_bwd(n, res, pibar):
    rows, cols, vals, pi = res
    w = _callback_solve(rows, cols, vals, pibar, n, False)
    s = jax.ops.segment_sum(vals, rows, n)
    s = jnp.where(s > 0, s, 1.0)
    Pw = jax.ops.segment_sum(vals * w[cols], rows, n) / s
    return None, None, pi[rows] * (w[cols] - Pw[rows]) / s[rows]


stationary.defvjp(_stationary_fwd, _stationary_bwd)


# --------------------------------------------------------------------------- validation


def _smoothing(smoothing: Any, n: int) -> np.ndarray:
    s = np.asarray(smoothing, dtype=np.float64)
    if s.ndim == 0:
        s = np.full(n, float(s))
    if s.shape != (n,) or not np.all(np.isfinite(s)) or not np.all(s > 0):
        raise ValueError(
            f"smoothing must be a positive finite number or {n} of them (kick standard "
            f"deviation in box widths), got {smoothing!r}"
        )
    return s


def _strategy(points: Any, seed: int) -> PointStrategy:
    if isinstance(points, (int, np.integer)) and not isinstance(points, (bool, np.bool_)):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        if points < 1:
            raise ValueError(f"points must be >= 1, got {points}")
        return MonteCarlo(int(points), int(seed))
    if isinstance(points, (Adaptive, Outer)) or not isinstance(points, PointStrategy):
        raise ValueError(
            f"points must be an int (Monte Carlo points per box) or a fixed PointStrategy "
            f"(UniformGrid, MonteCarlo, QuasiMonteCarlo, BoxFaces), got {points!r}"
        )
    return points


def _split(theta: Any) -> tuple[Any, Any]:
    """(float leaves as arrays, the rest): the parameters that are differentiated."""
    dyn, static = eqx.partition(theta, eqx.is_inexact_array_like)
    return jax.tree.map(jnp.asarray, dyn), static


class _IO(NamedTuple):
    """How ``f`` and the observables are called (static)."""

    batched: bool  # f takes (B, n) states, observables return (B,)
    uses_image: bool  # observables get f's output: observable(z, f(z, theta), theta)
    has_aux: bool  # f returns (image, aux)
    lanes: bool = False  # batched f takes parameters per state (leaves with a batch axis)


def _check_functions(f, observable, per, n, io: _IO, dyn, static) -> None:
    """ValueError unless ``f`` maps states ``(n,)`` (``(B, n)`` batched) to the same shape
    and the observables return a scalar per state."""
    fdt = jnp.result_type(float)
    shape = (2, n) if io.batched else (n,)
    z = jax.ShapeDtypeStruct(shape, fdt)
    theta = eqx.combine(dyn, static)
    kind = "a batched f" if io.batched else "f"
    try:
        out = jax.eval_shape(f, z, theta)
    except Exception as e:
        raise ValueError(f"{kind} failed on a state of shape {shape}: {e}") from e
    if io.has_aux and not (isinstance(out, tuple) and len(out) == 2):
        raise ValueError(f"{kind} with has_aux must return (image, aux), it returns {out}")
    image = out[0] if io.has_aux else out
    if getattr(image, "shape", None) != shape:
        raise ValueError(f"{kind} must map shape {shape} to {shape}, it returns {image}")
    want = shape[:-1]
    for name, g in (("observable", observable), ("per", per)):
        if g is None:
            continue
        if not callable(g):
            raise ValueError(f"{name} must be callable, got {g!r}")
        args = (z, out, theta) if io.uses_image else (z, theta)
        try:
            o = jax.eval_shape(g, *args)
        except Exception as e:
            raise ValueError(f"{name} failed on a state of shape {shape}: {e}") from e
        if getattr(o, "shape", None) != want:
            what = "one value per state, shape (2,)" if io.batched else "a scalar per state"
            raise ValueError(f"{name} must return {what}, it returns {o}")


# --------------------------------------------------------------------------- the map pass


def _values(f, observable, per, io: _IO, X, dyn, static):
    """Images ``(B, n)`` and observable values ``(B,)`` (``b = 1`` without ``per``)."""
    theta = eqx.combine(dyn, static)

    def one(z):
        out = f(z, theta)
        args = (z, out, theta) if io.uses_image else (z, theta)
        a = observable(*args)
        b = jnp.ones_like(a) if per is None else per(*args)
        return (out[0] if io.has_aux else out), a, b

    return one(X) if io.batched else jax.vmap(one)(X)


@eqx.filter_jit
def _map_primal(f, observable, per, io, X, dyn, static):
    return _values(f, observable, per, io, X, dyn, static)


@eqx.filter_jit
def _map_reverse(f, observable, per, io, X, dyn, static):
    return jax.vjp(lambda d: _values(f, observable, per, io, X, d, static), dyn)


@eqx.filter_jit
def _map_forward(f, observable, per, io, X, dyn, static):
    flat, unravel = ravel_pytree(dyn)
    g = lambda v: _values(f, observable, per, io, X, unravel(v), static)
    out = g(flat)
    tang = jax.vmap(lambda e: jax.jvp(g, (flat,), (e,))[1])(jnp.eye(flat.size, dtype=flat.dtype))
    return out, tang


def _values_per_point(f, observable, per, io: _IO, X, TH, static):
    """Like `_values` with parameters per state: ``TH`` the float leaves with a leading axis
    ``(B,)``; a batched ``f`` is called on batches of one."""

    if io.lanes:  # f takes the whole batch with its parameters
        theta = eqx.combine(TH, static)
        out = f(X, theta)
        args = (X, out, theta) if io.uses_image else (X, theta)
        a = observable(*args)
        b = jnp.ones_like(a) if per is None else per(*args)
        return (out[0] if io.has_aux else out), a, b

    def one(z, v):
        theta = eqx.combine(v, static)
        Z = z[None] if io.batched else z
        out = f(Z, theta)
        args = (Z, out, theta) if io.uses_image else (Z, theta)
        a = observable(*args)
        b = jnp.ones_like(a) if per is None else per(*args)
        image = out[0] if io.has_aux else out
        if io.batched:
            return image[0], a[0], b[0]
        return image, a, b

    return jax.vmap(one)(X, TH)


_map_per_point = eqx.filter_jit(_values_per_point)


@eqx.filter_jit
def _pull_reverse(vjp, ct):
    return vjp(ct)[0]


@jax.jit
def _pull_forward(tang, ct):
    return sum(jnp.tensordot(t, c, axes=c.ndim) for t, c in zip(tang, ct, strict=True))


# --------------------------------------------------------------------------- the kernel


class _Pattern(NamedTuple):
    """Integer data of the sparse P at the primal (no gradient), padded to bucket sizes."""

    base: np.ndarray  # (M, n) lower corner of the box containing each image (unwrapped)
    finite: np.ndarray  # (M,) whether the image is finite
    kept: np.ndarray  # (L,) flat indices into the (M, W) window entries that are in boxes
    seg: np.ndarray  # (L,) position of each kept entry among the unique (row, col) pairs
    live: np.ndarray  # (L,) 1.0 for real entries, 0.0 for padding
    rows: np.ndarray  # (nnz,) rows of the unique pairs (padding: row 0)
    cols: np.ndarray  # (nnz,) columns of the unique pairs (padding: column 0)
    nnz: int  # number of real unique pairs


def _bucket(x: int) -> int:
    """Smallest ``m 2^e >= x`` with ``8 <= m < 16`` (at most 1/8 padding, few shapes)."""
    x = max(int(x), 8)
    e = max(x.bit_length() - 4, 0)
    return -(-x >> e) << e


def _offsets(r: np.ndarray) -> np.ndarray:
    """Window offsets ``(W, n)`` in C order (dimension 0 slowest)."""
    return np.array(list(itertools.product(*[range(-int(q), int(q) + 1) for q in r])),
                    dtype=np.int64).reshape(-1, r.size)


#: Largest N * N for which `_unique_pairs` uses a bitmap (64 MiB) instead of a sort.
BITMAP_PAIRS = 2**26


def _unique_pairs(pair: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(pair, return_inverse=True)`` for keys ``row * n + col`` in ``[0, n^2)``:
    through a bitmap of the key range and a binary search when that is small (no sort of
    the ~1e7 window entries), else by sorting."""
    if n * n > BITMAP_PAIRS:
        return np.unique(pair, return_inverse=True)
    present = np.zeros(n * n, dtype=bool)
    present[pair] = True
    uniq = np.flatnonzero(present)
    return uniq, np.searchsorted(uniq, pair)


def _pattern(boxes: BoxSet, Y: np.ndarray, K: int, r: np.ndarray) -> _Pattern:
    """Window boxes of every image that are in ``boxes``, and the unique (row, col) pairs."""
    grid, depth = boxes.grid, boxes.depth
    h, cells, shifts = grid.width(depth), grid.cells(depth), grid.shifts(depth)
    M, n = Y.shape
    finite = np.all(np.isfinite(Y), axis=1)
    u = np.floor((np.where(finite[:, None], Y, grid.lower) - grid.lower) / h)
    base = grid.lower + u * h
    # wrapped cell index (periodic) or a clipped one (others: far points keep no entry)
    c = np.where(grid.periodic, np.mod(u, cells), np.clip(u, -r - 2, cells + r + 1))
    c = c.astype(np.int64)
    off = _offsets(r)
    W = off.shape[0]
    key = np.zeros((M, W), dtype=np.int64)
    ok = np.broadcast_to(finite[:, None], (M, W)).copy()
    for d in range(n):
        j = c[:, d, None] + off[None, :, d]
        if grid.periodic[d]:
            j = np.mod(j, cells[d])
        else:
            ok &= (j >= 0) & (j < cells[d])
        key += np.where(ok, j, 0) << shifts[d]
    pos = np.where(ok, boxes.index_of(key), -1)
    kept = np.flatnonzero(pos >= 0)
    N = len(boxes)
    pair = (kept // (K * W)) * N + pos.ravel()[kept]
    uniq, seg = _unique_pairs(pair, N)
    L, nnz = kept.size, uniq.size
    Lp, nnzp = _bucket(L), _bucket(nnz + 1)  # one spare segment takes the padding
    pad = Lp - L
    return _Pattern(
        base=base,
        finite=finite,
        kept=np.concatenate([kept, np.zeros(pad, np.int64)]),
        seg=np.concatenate([seg.astype(np.int64), np.full(pad, nnzp - 1, np.int64)]),
        live=np.concatenate([np.ones(L), np.zeros(pad)]),
        rows=np.concatenate([uniq // N, np.zeros(nnzp - nnz, np.int64)]),
        cols=np.concatenate([uniq % N, np.zeros(nnzp - nnz, np.int64)]),
        nnz=nnz,
    )


@partial(jax.jit, static_argnames=("r", "K", "N", "truncate"))
def _kernel(Y, a, b, wt, base, finite, kept, seg, live, rows, width, s, *, r, K, N, truncate):
    """Row-normalised values of P at the pattern's pairs, box means of a and b, and each
    box's kept mass (before normalisation, out of the weights' sum per box).

    ``wt`` ``(M,)`` weighs each test point's row (1 for the chain's own points); a point of
    weight 0 changes nothing, but the derivative with respect to its weight is the first-
    order effect of adding it (the randomized-parameter gradient uses this)."""
    M, n = Y.shape
    y = jnp.where(finite[:, None], Y, base + 0.5 * width)
    t = (y - base) / width  # position in the box, in box widths
    R = truncate
    phi_r = math.exp(-0.5 * R * R) / math.sqrt(2.0 * math.pi)
    zr = math.erf(R / math.sqrt(2.0)) - 2.0 * R * phi_r  # G(R) - G(-R)

    def G(u):  # cdf of the kick, up to a constant: Phi(c) - phi(R) c, c = clip(u, -R, R)
        c = jnp.clip(u, -R, R)
        return ndtr(c) - phi_r * c

    w = jnp.ones((M, 1), Y.dtype)
    for d in range(n):
        o = jnp.arange(-r[d], r[d] + 1, dtype=Y.dtype)
        lo = (o[None, :] - t[:, d, None]) / s[d]
        hi = lo + 1.0 / s[d]
        q = (G(hi) - G(lo)) / zr
        w = (w[:, :, None] * q[:, None, :]).reshape(M, -1)
    W = w.shape[1]
    wk = w.reshape(-1)[kept] * live
    m_raw = jax.ops.segment_sum(wk, kept // W, M)  # kept mass of each test point
    m_pt = m_raw * wt
    S = jax.ops.segment_sum(wk * wt[kept // W], seg, rows.shape[0])
    m_box = m_pt.reshape(N, K).sum(axis=1)
    safe = jnp.where(m_box > 0, m_box, 1.0)
    vals = S / safe[rows]
    a = jnp.where(m_raw > 0, a, 0.0)
    b = jnp.where(m_raw > 0, b, 0.0)
    abox = (m_pt * a).reshape(N, K).sum(axis=1) / safe
    bbox = (m_pt * b).reshape(N, K).sum(axis=1) / safe
    return vals, abox, bbox, m_box


def _tail_fn(rows, cols, vals, abox, bbox, n):
    """``(pi . a) / (pi . b)`` and ``(pi, pi . a, pi . b)``."""
    pi = stationary(rows, cols, vals, n)
    num, den = pi @ abox, pi @ bbox
    return num / den, (pi, num, den)


_tail = jax.jit(_tail_fn, static_argnames=("n",))
_tail_grad = jax.jit(jax.value_and_grad(_tail_fn, argnums=(2, 3, 4), has_aux=True),
                     static_argnames=("n",))


# --------------------------------------------------------------------------- public API


class _Setup(NamedTuple):
    strategy: PointStrategy
    s: np.ndarray
    r: np.ndarray
    X: np.ndarray
    K: int


def _setup(boxes, points, smoothing, seed, truncate) -> _Setup:
    if not isinstance(boxes, BoxSet):
        raise ValueError(f"boxes must be a BoxSet, got {type(boxes).__name__}")
    if len(boxes) == 0:
        raise ValueError("boxes is empty")
    if not (isinstance(truncate, (int, float)) and np.isfinite(truncate) and truncate > 0):
        raise ValueError(f"truncate must be a positive number (in kick stds), got {truncate!r}")
    n = boxes.grid.ndim
    s = _smoothing(smoothing, n)
    strategy = _strategy(points, seed)
    X = np.asarray(strategy(boxes), dtype=np.float64)
    r = np.floor(float(truncate) * s).astype(np.int64) + 1
    return _Setup(strategy, s, r, X, X.shape[1])


def _chunks(M: int, chunk: int) -> list[tuple[int, int]]:
    return [(i, min(i + chunk, M)) for i in range(0, M, chunk)]


def _pad_rows(x: np.ndarray, size: int) -> np.ndarray:
    return x if x.shape[0] == size else np.concatenate([x, np.repeat(x[-1:], size - len(x), 0)])


def _run_map(f, observable, per, io, X, dyn, static, chunk, mode):
    """Images and observables of all test points, chunk by chunk, with what the pull-back
    needs (vjp closures or tangents per chunk; None without a gradient)."""
    M = X.shape[0]
    size = min(chunk, M)
    outs, pulls = [], []
    args = (f, observable, per, io)
    for i, j in _chunks(M, chunk):
        Xc = jnp.asarray(_pad_rows(X[i:j], size))
        if mode is None:
            out, pull = _map_primal(*args, Xc, dyn, static), None
        elif mode == "reverse":
            out, pull = _map_reverse(*args, Xc, dyn, static)
        else:
            out, pull = _map_forward(*args, Xc, dyn, static)
        outs.append(tuple(np.asarray(o)[: j - i] for o in out))
        pulls.append((i, j, size, pull))
    Y, a, b = (np.concatenate(z) for z in zip(*outs, strict=True))
    return Y, a, b, pulls


def _pull_back(pulls, Ybar, abar, bbar, mode, dyn):
    total = None
    for i, j, size, pull in pulls:
        ct = tuple(jnp.asarray(_pad_rows_zero(c[i:j], size)) for c in (Ybar, abar, bbar))
        g = _pull_reverse(pull, ct) if mode == "reverse" else _pull_forward(pull, ct)
        total = g if total is None else jax.tree.map(jnp.add, total, g)
    if mode == "forward":
        total = ravel_pytree(dyn)[1](total)
    return total


def _run_map_per_point(f, observable, per, io, X, TH, unravel, static, chunk):
    """Images and observables of states ``X`` ``(M, n)`` at their own parameters ``TH``
    ``(M, p)`` (flat; ``unravel`` makes one pytree of them)."""
    M = X.shape[0]
    size = min(chunk, M)
    outs = []
    for i, j in _chunks(M, chunk):
        Xc, Tc = (jnp.asarray(_pad_rows(x[i:j], size)) for x in (X, TH))
        out = _map_per_point(f, observable, per, io, Xc, jax.vmap(unravel)(Tc), static)
        outs.append(tuple(np.asarray(o)[: j - i] for o in out))
    return tuple(np.concatenate(z) for z in zip(*outs, strict=True))


def _noise_scale(parameter_smoothing: Any, dyn) -> np.ndarray:
    """The parameter noise's standard deviation per flat float parameter: a number is
    relative (``s |theta|``, elementwise), a pytree like theta absolute."""
    flat = np.asarray(ravel_pytree(dyn)[0], dtype=np.float64)
    ps = parameter_smoothing
    if isinstance(ps, (int, float, np.floating, np.integer)) and not isinstance(ps, bool):
        if not (math.isfinite(ps) and ps > 0):
            raise ValueError(f"parameter_smoothing must be a positive number (relative "
                             f"standard deviation) or a pytree like theta, got {ps!r}")
        return float(ps) * np.abs(flat)
    try:
        sig_dyn, _ = _split(ps)
        sig = np.asarray(ravel_pytree(sig_dyn)[0], dtype=np.float64)
    except Exception as e:
        raise ValueError(f"parameter_smoothing must be a number or a pytree like theta: {e}"
                         ) from e
    if sig.shape != flat.shape:
        raise ValueError(f"parameter_smoothing has {sig.size} float entries, theta has "
                         f"{flat.size}: give one standard deviation per float parameter")
    if not (np.all(np.isfinite(sig)) and np.all(sig >= 0)):
        raise ValueError("parameter_smoothing: standard deviations must be finite and >= 0")
    return sig


def _randomized_response(f, observable, per, io, setup, boxes, dyn, static, sig, seed,
                         chunk, truncate):
    """The randomized-parameter gradient (``linear_response(parameter_smoothing=...)``):
    returns ``(mean, pi, num, den, m_box, grad_flat, stderr_flat)``."""
    N, K, n = setup.X.shape
    flat, unravel = ravel_pytree(dyn)
    th = np.asarray(flat, dtype=np.float64)
    p = th.size
    rng = np.random.default_rng([int(seed), 0x9A7A])
    eps = rng.standard_normal((N, K, p)) * (sig > 0)
    X = setup.X.reshape(N * K, n)
    Y0, a0, b0, _ = _run_map(f, observable, per, io, X, dyn, static, chunk, None)
    dt = np.asarray(flat).dtype
    ghosts = []
    for sign in (1.0, -1.0):
        TH = (th + sign * sig * eps).reshape(N * K, p).astype(dt)
        Yg, ag, bg = _run_map_per_point(f, observable, per, io, X, TH, unravel, static, chunk)
        bad = ~(np.isfinite(ag) & np.isfinite(bg))
        Yg = np.where(bad[:, None], np.nan, Yg)
        ghosts.append((Yg, np.where(bad, 0.0, ag), np.where(bad, 1.0, bg)))
    # box i's 3K points: its K own ones (weight 1), then the K at theta + sigma eps, then
    # the K at theta - sigma eps (weight 0: they enter through the weight's derivative)
    def stack(k):
        parts = [(Y0, a0, b0)[k]] + [g[k] for g in ghosts]
        return np.concatenate([q.reshape((N, K) + q.shape[1:]) for q in parts], axis=1
                              ).reshape((3 * N * K,) + parts[0].shape[1:])

    Y, a, b = stack(0), stack(1), stack(2)
    wt = np.concatenate([np.ones((N, K)), np.zeros((N, 2 * K))], axis=1).ravel()
    pat = _pattern(boxes, Y, 3 * K, setup.r)
    arrays, kw = _kernel_args(boxes, pat, setup.s, truncate, setup.r, 3 * K)
    Yj, aj, bj = jnp.asarray(Y), jnp.asarray(a), jnp.asarray(b)
    (vals, abox, bbox, m_box), vjp = jax.vjp(lambda w: _kernel(Yj, aj, bj, w, *arrays, **kw),
                                             jnp.asarray(wt, dtype=Yj.dtype))
    m_np = np.asarray(m_box)
    _check_chain(pat, np.asarray(vals), m_np, np.asarray(abox), np.asarray(bbox), N, K, per)
    rows, cols = jnp.asarray(pat.rows), jnp.asarray(pat.cols)
    (mean, (pi, num, den)), bars = _tail_grad(rows, cols, vals, abox, bbox, N)
    (wbar,) = vjp((bars[0], bars[1], bars[2], jnp.zeros_like(m_box)))
    wbar = np.asarray(wbar, dtype=np.float64).reshape(N, 3 * K)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = (wbar[:, K:2 * K] - wbar[:, 2 * K:])[..., None] * eps / (2.0 * sig)
        grad = np.where(sig > 0, terms.sum(axis=(0, 1)), np.nan)
        stderr = np.where(sig > 0, np.sqrt((terms ** 2).sum(axis=(0, 1))), np.nan)
    return mean, pi, num, den, m_np, unravel(jnp.asarray(grad, dt)), unravel(
        jnp.asarray(stderr, dt))


def _pad_rows_zero(x: np.ndarray, size: int) -> np.ndarray:
    if x.shape[0] == size:
        return x
    return np.concatenate([x, np.zeros((size - x.shape[0],) + x.shape[1:], x.dtype)])


def _kernel_args(boxes, pat, s, truncate, r, K):
    h = boxes.grid.width(boxes.depth)
    static = {"r": tuple(int(q) for q in r), "K": K, "N": len(boxes), "truncate": float(truncate)}
    arrays = (pat.base, pat.finite, pat.kept, pat.seg, pat.live, pat.rows, h, s)
    return tuple(jnp.asarray(x) for x in arrays), static


def _check_chain(pat: _Pattern, vals: np.ndarray, m_box: np.ndarray, a, b, n: int, K: int,
                 per) -> None:
    empty = np.flatnonzero(~(m_box > 0))
    if empty.size:
        raise ValueError(
            f"{empty.size} of {n} boxes keep no mass (all their test points' kicked images "
            f"leave the collection or are not finite; first: box {empty[0]}): enlarge the "
            f"collection or the smoothing"
        )
    P = sp.csr_matrix((vals[: pat.nnz], (pat.rows[: pat.nnz], pat.cols[: pat.nnz])), (n, n))
    k = closed_classes(P)
    if k != 1:
        raise ValueError(
            f"the smoothed chain has {k} closed classes (disjoint invariant sets in boxes), so "
            f"its stationary distribution is not unique: restrict boxes to the covering of one "
            f"attractor (vibrojax.attractors) or increase the smoothing"
        )
    for name, v in (("observable", a), ("per", b)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} is not finite at some test point whose image is kept")
    if per is not None and not (np.all(b > 0) or np.all(b < 0)):
        raise ValueError("per must have one sign on every box (it is the ratio's denominator)")


def linear_response(
    f: Callable,
    theta: Any,
    boxes: BoxSet,
    observable: Callable,
    *,
    points: int | PointStrategy = 16,
    smoothing: float | np.ndarray = 0.5,
    per: Callable | None = None,
    batched: bool = False,
    uses_image: bool = False,
    has_aux: bool = False,
    seed: int = 0,
    truncate: float = 3.0,
    gradient: bool = True,
    mode: str = "reverse",
    parameter_smoothing: Any = None,
    lane_parameters: bool = False,
    chunk: int = DEFAULT_CHUNK,
) -> LinearResponse:
    """Stationary average of ``observable`` under the smoothed transfer operator of ``f`` on
    ``boxes``, and its gradient with respect to every float leaf of ``theta``.

    Args:
        f: ``f(z, theta)``: one state ``(n,)`` to its image (vmapped), or with ``batched``
            states ``(B, n)`` to images ``(B, n)``. Non-finite images mean "no image".
        theta: parameters, any pytree (a model is one); float leaves are differentiated.
        boxes: the collection (one attractor's covering: the chain must have one closed
            class); periodic dimensions of its grid wrap the kick.
        observable: ``observable(z, theta)``, a scalar per state (``(B,)`` batched); a
            per-step quantity may evaluate the map itself, or take the image with
            ``uses_image``: then ``observable(z, f(z, theta), theta)``, the map evaluated
            once for both.
        points: test points per box: an int (``MonteCarlo(points, seed)``, deterministic
            per box) or a fixed :class:`~vibrojax.boxes.PointStrategy`.
        smoothing: kick standard deviation in box widths, a number or one per dimension.
        has_aux: ``f`` returns ``(image, aux)`` (the drill's ``impact_map`` returns its
            ``ImpactInfo``); only the image is the chain's step, ``aux`` reaches the
            observables through ``uses_image``.
        per: optional second observable like ``observable``: the result is the ratio
            ``E[observable] / E[per]`` (a per-unit-time average when ``per`` is the step's
            duration), differentiated as a ratio.
        truncate: the kick is a Gaussian truncated at this many standard deviations.
        gradient: compute ``grad`` (else it is None and the map runs once, without vjp).
        mode: ``"reverse"`` (one ``jax.vjp`` of the map, residuals held) or ``"forward"``
            (one ``jax.jvp`` per float parameter, for maps without reverse mode).
        parameter_smoothing: None (default: the pathwise gradient, through the map's
            derivative at each test point), or the standard deviation of a Gaussian noise
            on the parameters, relative (a number: ``s |theta|`` per entry) or absolute (a
            pytree like ``theta``, e.g. ``jax.tree.map(lambda x: 0.05 * x, model)``): the
            *randomized-parameter* gradient, for maps that jump in the parameters (module
            docstring, "Maps that jump"). It needs no derivative of ``f``; ``grad_stderr``
            holds its standard errors, and entries with zero noise are NaN.
        lane_parameters: with ``batched`` and ``parameter_smoothing``: ``f`` (and the
            observables) accept ``theta`` whose float leaves carry a leading axis of the
            batch, one parameter set per state (`vibrojax.impact_map` does: a model whose
            fields are arrays), so the two extra passes are batched calls; else each state
            is mapped alone under ``jax.vmap`` (for the drill's map some twenty times
            slower: every lane then pays the retry budgets).
        chunk: test points per device call.

    Returns:
        A :class:`LinearResponse`. See the module docstring for the kernel, the conditioning
        on staying in the set (``escape``) and ``dpi = pi dP (I - P + 1 pi)^{-1}``.

    Raises:
        ValueError: bad arguments or shapes; a box that keeps no mass; a chain with more
            than one closed class; non-finite observable values where the image is kept.
    """
    setup = _setup(boxes, points, smoothing, seed, truncate)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if not callable(f):
        raise ValueError(f"f must be callable, got {f!r}")
    if not callable(observable):
        raise ValueError(f"observable must be callable, got {observable!r}")
    n, N, K = boxes.grid.ndim, len(boxes), setup.K
    dyn, static = _split(theta)
    if lane_parameters and not batched:
        raise ValueError("lane_parameters needs batched=True (f maps batches of states)")
    io = _IO(bool(batched), bool(uses_image), bool(has_aux), bool(lane_parameters))
    _check_functions(f, observable, per, n, io, dyn, static)
    if parameter_smoothing is not None and gradient:
        sig = _noise_scale(parameter_smoothing, dyn)
        mean, pi, num, den, m_np, grad, stderr = _randomized_response(
            f, observable, per, io, setup, boxes, dyn, static, sig, seed, int(chunk), truncate)
        pi = np.asarray(pi)
        if not np.all(np.isfinite(pi)):
            raise ValueError("the stationary solve failed (singular or ill-conditioned chain)")
        return LinearResponse(
            mean=float(mean), grad=jax.tree.map(np.asarray, grad), measure=pi,
            numerator=float(num), denominator=float(den),
            escape=float(max(0.0, pi @ (1.0 - m_np / K))), smoothing=setup.s, boxes=boxes,
            grad_stderr=jax.tree.map(np.asarray, stderr), parameter_smoothing=jax.tree.map(
                np.asarray, ravel_pytree(dyn)[1](jnp.asarray(sig))))
    run_mode = mode if gradient else None
    X = setup.X.reshape(N * K, n)
    Y, a, b, pulls = _run_map(f, observable, per, io, X, dyn, static, int(chunk), run_mode)
    pat = _pattern(boxes, Y, K, setup.r)
    arrays, kw = _kernel_args(boxes, pat, setup.s, truncate, setup.r, K)
    ins = (jnp.asarray(Y), jnp.asarray(a), jnp.asarray(b), jnp.ones(N * K))
    if gradient:
        (vals, abox, bbox, m_box), kernel_vjp = jax.vjp(lambda *z: _kernel(*z, *arrays, **kw), *ins)
    else:
        vals, abox, bbox, m_box = _kernel(*ins, *arrays, **kw)
    vals_np, m_np = np.asarray(vals), np.asarray(m_box)
    _check_chain(pat, vals_np, m_np, np.asarray(abox), np.asarray(bbox), N, K, per)
    rows, cols = jnp.asarray(pat.rows), jnp.asarray(pat.cols)
    grad = None
    if gradient:
        (mean, (pi, num, den)), bars = _tail_grad(rows, cols, vals, abox, bbox, N)
        Ybar, abar, bbar, _ = kernel_vjp((bars[0], bars[1], bars[2], jnp.zeros_like(m_box)))
        g = _pull_back(pulls, np.asarray(Ybar), np.asarray(abar), np.asarray(bbar), mode, dyn)
        grad = jax.tree.map(np.asarray, g)
    else:
        mean, (pi, num, den) = _tail(rows, cols, vals, abox, bbox, N)
    pi = np.asarray(pi)
    if not np.all(np.isfinite(pi)):
        raise ValueError("the stationary solve failed (singular or ill-conditioned chain)")
    escape = float(max(0.0, pi @ (1.0 - m_np / K)))
    return LinearResponse(
        mean=float(mean), grad=grad, measure=pi, numerator=float(num), denominator=float(den),
        escape=escape, smoothing=setup.s, boxes=boxes,
    )


def _zero(z, theta):
    """A placeholder observable (0 per state)."""
    return jnp.zeros(z.shape[:-1], z.dtype)


def smoothed_transition(
    f: Callable,
    theta: Any,
    boxes: BoxSet,
    *,
    points: int | PointStrategy = 16,
    smoothing: float | np.ndarray = 0.5,
    batched: bool = False,
    has_aux: bool = False,
    seed: int = 0,
    truncate: float = 3.0,
    chunk: int = DEFAULT_CHUNK,
) -> tuple[sp.csr_matrix, np.ndarray]:
    """The smoothed transition matrix of :func:`linear_response` at ``theta``.

    Returns ``(P, escape)``: ``P`` the ``(N, N)`` row-stochastic CSR matrix (rows
    renormalised over the kept mass; a row that keeps nothing is zero) and ``escape``
    ``(N,)`` the fraction of each box's kicked mass lost (outside the domain, outside
    ``boxes``, or a non-finite image). Arguments as for :func:`linear_response`.
    """
    setup = _setup(boxes, points, smoothing, seed, truncate)
    if not callable(f):
        raise ValueError(f"f must be callable, got {f!r}")
    n, N, K = boxes.grid.ndim, len(boxes), setup.K
    dyn, static = _split(theta)
    io = _IO(bool(batched), False, bool(has_aux))
    _check_functions(f, None, None, n, io, dyn, static)
    X = setup.X.reshape(N * K, n)
    Y, a, b, _ = _run_map(f, _zero, None, io, X, dyn, static, int(chunk), None)
    pat = _pattern(boxes, Y, K, setup.r)
    arrays, kw = _kernel_args(boxes, pat, setup.s, truncate, setup.r, K)
    vals, _, _, m_box = _kernel(jnp.asarray(Y), jnp.asarray(a), jnp.asarray(b),
                                jnp.ones(N * K), *arrays, **kw)
    k = pat.nnz
    P = sp.csr_matrix((np.asarray(vals)[:k], (pat.rows[:k], pat.cols[:k])), shape=(N, N))
    return P, 1.0 - np.asarray(m_box) / K
