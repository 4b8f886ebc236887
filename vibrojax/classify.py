"""Attractor classification: periodic orbits, Lyapunov exponents, and attractors from
closed classes that do not depend on where the box boundaries fall.

A *map* here is a jittable point map ``f(z) -> z`` of one state of shape ``(n,)``
(the engine's point maps; for the drill :func:`drill_point_map`). Coordinates listed in
``periodic_dims`` are periodic with the given ``period_lengths`` (default 2π): the
drill's phase φ = Ωt mod 2π (physics.md, "the excitation phase must be carried
modulo 2π"; seed Eq. 27 with φ in place of t).

Periodic orbits (:func:`periodic_orbit`)
    Newton's method on ``F(z) = wrap(f^k(z) − z)`` (``wrap`` maps the periodic
    coordinates into (−L/2, L/2]), with the Jacobian ``D f^k − I`` from ``jax.jacfwd``
    of the k-fold composition (or central differences, ``jacobian="fd"``). The
    monodromy matrix is ``M = D f^k(z*) = Df(z_{k−1}) ⋯ Df(z_0)``; its eigenvalues are
    the Floquet multipliers, and the orbit is stable when all ``|λ| < 1``.

Lyapunov exponents (:func:`lyapunov_spectrum`)
    The QR (Benettin) method: ``Q_{j+1} R_{j+1} = Df(z_j) Q_j`` with exact Jacobians,
    ``λ_i = (1/N) Σ_j log |R_j,ii|``, as one jitted ``lax.scan``. Since
    ``Π_i |R_j,ii| = |det Df(z_j)|`` for a full spectrum, ``Σ λ_i`` is the orbit mean of
    ``log |det Df|`` (for the Hénon map exactly ``log b``).

Attractors from closed classes (:func:`merge_touching`, :func:`classify_attractors`)
    **Rule.** Closed classes of the Ulam box graph (``vibrojax.attractors``) whose
    *closed* boxes intersect (share a face, an edge or a corner; the box grid's periodic
    coordinates wrap) are one attractor. Reason: an attractor lying on a box boundary
    is covered by the boxes on both sides, and test points on each side may map back
    to their own side, so one attractor can give up to ``2^n`` closed classes; they all
    touch it, hence each other. The rule can only merge sets less than one box width
    apart, which that resolution cannot tell apart anyway; so the count is the same
    whichever way the grid is shifted against the attractors (tested on
    ``x + c sin 2πx``, whose stable fixed points ±1/2 lie on dyadic box boundaries).

    **Kinds** (with a point map ``f``): orbits are launched from admissible test points
    of the class's most visited boxes (``probes``), run ``transient`` steps, and their
    last ``window`` states are looked at.

    - ``"periodic"``: a probe's tail is periodic (:func:`find_period`), Newton refines
      it to a converged periodic orbit that is stable (all |multipliers| < 1; where
      the Jacobian is not finite, as at the drill's stack releases, the probe's tail
      having converged onto it stands in), and the orbit lies in the closure of the
      class's boxes (a fixed point on a box boundary belongs to both sides).
      ``period`` is its k.
    - ``"artefact"``: the probes' tails leave the class's neighbourhood (its boxes and
      those touching them; fraction inside below ``min_inside``), or the class is a
      single box without a verified periodic orbit in it. The drill's covering has such
      classes (``experiments/attractor.py`` calls them chatter boxes): at depth 12 with
      32 Monte Carlo points per box there are four single-box closed classes, each with
      **one** admissible test point (the box meets the admissible set
      ``ẏ ≤ ẋ + u0Ω sin φ`` only in a corner); the point is a chatter state (flight
      0.2–1.3 µs, the next plunger impact a fraction of a microsecond later), so its
      image stays in the box, but its orbit leaves the box after 2–5 chatter steps
      (then bouncing, and finally the hopping cycle). One sampled point mapping into its
      own box is all that makes them closed.
    - ``"chaotic"``: not periodic, tails inside, and the probes' largest Lyapunov
      exponent is positive with 95 % confidence (t interval over the probes).
    - ``"unresolved"``: anything else (no ``f`` given, a quasi-periodic motion, slow
      convergence).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats
from jax import lax

from vibrojax.boxes import (
    BoxSet,
    MonteCarlo,
    PointStrategy,
    as_strategy,
    device_key_dtype,
    neighbours,
)
from vibrojax.boxes import touching_groups as box_touching_groups
from vibrojax.models.free_mass import FreeMassDrill, Status, impact_map
from vibrojax.setoriented import Map, map_test_points
from vibrojax.transfer import TransferOperator, invariant_measure

__all__ = [
    "ABSORBING",
    "KINDS",
    "AttractorClass",
    "DrillLyapunov",
    "DrillPeriodicOrbit",
    "DrillPointMap",
    "Lyapunov",
    "PeriodicOrbit",
    "classify_attractors",
    "drill_lyapunov",
    "drill_periodic_orbit",
    "drill_point_map",
    "drill_scale",
    "find_period",
    "iterate",
    "lyapunov_exponent",
    "lyapunov_spectrum",
    "mean_confidence_interval",
    "merge_touching",
    "periodic_orbit",
    "touching_groups",
    "wrap",
]

#: Kinds of attractor reported by :func:`classify_attractors`.
KINDS = ("periodic", "chaotic", "artefact", "unresolved")
#: Drill statuses after which the bouncing is over (plastic landing) or the map stopped.
ABSORBING = (int(Status.LANDED), int(Status.STUCK), int(Status.BUDGET), int(Status.INVALID))


# --------------------------------------------------------------------------- helpers


def _periods(n: int, periodic_dims: Sequence[int], period_lengths: Sequence[float] | None):
    """Per coordinate the period ``L_i`` (0 where not periodic), as a numpy array."""
    dims = [int(d) for d in periodic_dims]
    if any(not -n <= d < n for d in dims) or len({d % n for d in dims}) != len(dims):
        raise ValueError(f"periodic_dims {tuple(periodic_dims)} must be distinct dims of {n}")
    if period_lengths is None:
        lengths = [2.0 * math.pi] * len(dims)
    else:
        lengths = [float(v) for v in np.atleast_1d(period_lengths)]
        if len(lengths) != len(dims):
            raise ValueError(f"{len(lengths)} period_lengths for {len(dims)} periodic_dims")
    if not all(math.isfinite(v) and v > 0 for v in lengths):
        raise ValueError(f"period_lengths must be positive and finite, got {lengths}")
    L = np.zeros(n)
    for d, v in zip(dims, lengths, strict=True):
        L[d % n] = v
    return L


def wrap(d: jax.Array, periods: np.ndarray) -> jax.Array:
    """Differences ``d (..., n)`` with coordinate ``i`` taken mod ``periods[i]`` into
    ``(−L_i/2, L_i/2]`` where ``periods[i] > 0`` (unchanged where it is 0); jittable."""
    L = np.asarray(periods, dtype=np.float64)
    if not np.any(L > 0):
        return d
    safe = np.where(L > 0, L, 1.0)
    return jnp.where(L > 0, d - safe * jnp.ceil(d / safe - 0.5), d)


def _scale(n: int, scale: Sequence[float] | None) -> np.ndarray:
    s = np.ones(n) if scale is None else np.asarray(scale, dtype=np.float64).reshape(-1)
    if s.shape != (n,) or not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"scale must be {n} positive finite numbers, got {scale!r}")
    return s


def _state(z0: Any, name: str, batch: bool = False) -> np.ndarray:
    z = np.asarray(z0, dtype=np.float64)
    if z.ndim not in ((1, 2) if batch else (1,)) or z.shape[-1] == 0:
        raise ValueError(f"{name}: z0 must have shape (n,){' or (B, n)' if batch else ''}, "
                         f"got {z.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError(f"{name}: z0 must be finite")
    return z


def _positive_int(name: str, v: Any, minimum: int = 1) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


def _check_jacobian(jacobian: str) -> str:
    if jacobian not in ("ad", "fd"):
        raise ValueError(f"jacobian must be 'ad' (jax.jacfwd) or 'fd' (central differences), "
                         f"got {jacobian!r}")
    return jacobian


def iterate(f: Map | Callable, z: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """``(f^k(z), [z, f(z), …, f^{k−1}(z)])`` by ``lax.scan``; jittable and differentiable."""

    def body(x, _):
        return f(x), x

    return lax.scan(body, z, None, length=k)


# Internally a map is a *step* ``z -> (f(z), aux)``: ``aux`` carries per-step data (the
# drill's status and flight time) out of the same trace, so that one compiled function
# gives the image, its Jacobian and the data. A plain map has ``aux = ()``.
Step = Callable[[jax.Array], tuple[jax.Array, Any]]


@functools.lru_cache(maxsize=64)
def _plain_cached(f: Map | Callable) -> Step:
    def step(z):
        return f(z), ()

    return step


def _plain(f: Map | Callable) -> Step:
    """The step of a point map: the same object for the same ``f`` (so that the jitted
    kernels, which take it as a static argument, compile once per map); a map from
    :func:`drill_point_map` brings its own step."""
    if isinstance(f, DrillPointMap):
        return f.step
    try:
        return _plain_cached(f)
    except TypeError:  # an unhashable callable
        return lambda z: (f(z), ())


def _kfold(step: Step, k: int) -> Step:
    """``z -> (f^k(z), (states z_0..z_{k−1}, aux of each step))``."""

    def fk(z):
        def body(x, _):
            y, aux = step(x)
            return y, (x, aux)

        return lax.scan(body, z, None, length=k)

    return fk


def _jacobian(step: Step, jacobian: str, h: np.ndarray, periods: np.ndarray) -> Callable:
    """``z -> (Df(z), (f(z), aux))``: ``jax.jacfwd`` with the image and aux from the primal
    pass (so ``f`` is traced once), or central differences with steps ``h`` (output
    differences wrapped in the periodic coordinates; aux from the unperturbed lane)."""
    if jacobian == "ad":
        def both(z):
            y, aux = step(z)
            return y, (y, aux)

        return jax.jacfwd(both, has_aux=True)
    E = np.diag(h)
    n = h.size

    def fd(z):
        y, aux = jax.vmap(step)(jnp.concatenate([z[None], z + E, z - E]))
        D = wrap(y[1 : n + 1] - y[n + 1 :], periods) / (2.0 * h)[:, None]
        return D.T, (y[0], jax.tree_util.tree_map(lambda a: a[0], aux))

    return fd


@functools.partial(jax.jit, static_argnames=("step", "k", "jacobian", "h", "periods"))
def _newton_data(x, *, step: Step, k: int, jacobian: str, h: tuple, periods: tuple):
    """``(wrap(f^k(x) − x), D f^k(x), orbit states, per-step aux)`` for Newton's method."""
    L = np.asarray(periods)
    M, (y, (states, aux)) = _jacobian(_kfold(step, k), jacobian, np.asarray(h), L)(x)
    return wrap(y - x, L), M, states, aux


def mean_confidence_interval(values: Any, level: float = 0.95) -> tuple[float, float]:
    """Mean of independent estimates and the half-width of its Student-t confidence
    interval at ``level`` (NaN half-width for fewer than two finite values)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    t = float(scipy.stats.t.ppf(0.5 + level / 2.0, v.size - 1))
    return float(v.mean()), t * float(v.std(ddof=1)) / math.sqrt(v.size)


# --------------------------------------------------------------------------- periodic orbits


class PeriodicOrbit(NamedTuple):
    """A periodic orbit of a map found by Newton's method (:func:`periodic_orbit`)."""

    state: np.ndarray  #: (n,) the converged point z* (first point of ``orbit``)
    period: int  #: k, the number of map steps
    residual: float  #: max_i |wrap(f^k(z*) − z*)_i| / scale_i
    converged: bool  #: residual ≤ tol
    monodromy: np.ndarray  #: (n, n) M = D f^k(z*)
    multipliers: np.ndarray  #: (n,) eigenvalues of M (complex), by decreasing modulus
    stable: bool  #: converged and all |multipliers| < 1
    orbit: np.ndarray  #: (k, n) z*, f(z*), …, f^{k−1}(z*)
    iterations: int  #: Newton steps taken


def _newton(step: Step, z0: Any, period: int, periodic_dims, period_lengths, tol, max_iter,
            scale, jacobian, fd_step, name: str) -> tuple[PeriodicOrbit, Any]:
    """Newton's method of :func:`periodic_orbit` on a step; also returns the per-step aux
    along the final orbit."""
    z = _state(z0, name)
    n = z.size
    k = _positive_int("period", period)
    max_iter = _positive_int("max_iter", max_iter, 0)
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    periods = _periods(n, periodic_dims, period_lengths)
    s = _scale(n, scale)
    opts = {"step": step, "k": k, "jacobian": _check_jacobian(jacobian),
            "h": tuple((fd_step * s).tolist()), "periods": tuple(periods.tolist())}

    def evaluate(x):
        F, M, states, aux = _newton_data(jnp.asarray(x), **opts)
        F, M = np.asarray(F, dtype=np.float64), np.asarray(M, dtype=np.float64)
        r = float(np.max(np.abs(F) / s)) if np.all(np.isfinite(F)) else math.inf
        return F, M, r, (states, aux)

    F, M, res, extra = evaluate(z)
    it = 0
    while res > tol and it < max_iter:
        Ms = M * s[None, :] / s[:, None]
        try:
            dz = s * np.linalg.solve(Ms - np.eye(n), -F / s)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dz)):
            break
        t, accepted = 1.0, None
        for _ in range(9):
            trial = evaluate(z + t * dz)
            if trial[2] < res:
                accepted = trial
                break
            t *= 0.5
        it += 1
        if accepted is None:  # stalled: the residual is at the map's rounding level
            break
        z = z + t * dz
        F, M, res, extra = accepted
    if np.all(np.isfinite(M)):
        lam = np.linalg.eigvals(M)
        lam = lam[np.argsort(-np.abs(lam), kind="stable")]
    else:
        lam = np.full(n, np.nan + 0j)
    converged = bool(res <= tol)
    stable = bool(converged and np.all(np.abs(lam) < 1.0))
    orbit = np.asarray(extra[0], dtype=np.float64)
    return PeriodicOrbit(z, k, res, converged, M, lam, stable, orbit, it), extra[1]


def periodic_orbit(
    f: Map | Callable,
    z0: Any,
    period: int,
    *,
    periodic_dims: Sequence[int] = (),
    period_lengths: Sequence[float] | None = None,
    tol: float = 1e-12,
    max_iter: int = 50,
    scale: Sequence[float] | None = None,
    jacobian: str = "ad",
    fd_step: float = 1e-6,
) -> PeriodicOrbit:
    """A period-``k`` orbit of ``f`` near ``z0`` by Newton's method.

    Solves ``F(z) = wrap(f^k(z) − z) = 0`` with steps ``(M − I) Δz = −F``, ``M = D f^k(z)``
    (``jax.jacfwd`` of the k-fold composition, or central differences with steps
    ``fd_step · scale`` for ``jacobian="fd"``), solved in the scaled coordinates
    ``z / scale``; a step that does not lower the residual is halved (up to 8 times).
    Stops at ``residual ≤ tol`` (``residual = max_i |F_i| / scale_i``), after
    ``max_iter`` steps, or when the residual stalls at the map's rounding level. The loop
    runs in Python on concrete values; residual, Jacobian and orbit come from one jitted
    function (compiled once per ``f`` object, period and options).

    Floquet multipliers: the eigenvalues of ``M`` at the converged point; ``stable``
    when all have modulus below 1.
    """
    return _newton(_plain(f), z0, period, periodic_dims, period_lengths, tol, max_iter,
                   scale, jacobian, fd_step, "periodic_orbit")[0]


def find_period(
    orbit_states: Any,
    max_period: int,
    tol: float = 1e-8,
    periodic_dims: Sequence[int] = (),
    *,
    period_lengths: Sequence[float] | None = None,
    scale: Sequence[float] | None = None,
    window: int | None = None,
) -> int | None:
    """The smallest ``k ≤ max_period`` with ``z_{j+k} ≈ z_j`` over the end of an orbit.

    ``orbit_states``: ``(N, n)`` consecutive states. The test is
    ``max_i |wrap(z_{j+k} − z_j)_i| / scale_i ≤ tol`` for every ``j`` of the last
    ``window`` states (default ``max(2 max_period, 8)``, at most what the orbit holds);
    returns None if no such ``k``. Use it to seed :func:`periodic_orbit` from the tail of
    a long orbit.
    """
    Z = np.asarray(orbit_states, dtype=np.float64)
    if Z.ndim != 2 or Z.shape[1] == 0:
        raise ValueError(f"orbit_states must have shape (N, n), got {Z.shape}")
    max_period = _positive_int("max_period", max_period)
    w = max(2 * max_period, 8) if window is None else _positive_int("window", window)
    if Z.shape[0] < max_period + 1:
        raise ValueError(f"need more than max_period = {max_period} states, got {Z.shape[0]}")
    periods = _periods(Z.shape[1], periodic_dims, period_lengths)
    s = _scale(Z.shape[1], scale)
    for k in range(1, max_period + 1):
        m = min(w, Z.shape[0] - k)
        d = np.asarray(wrap(Z[-m:] - Z[-m - k : Z.shape[0] - k], periods))
        err = np.abs(d) / s
        if np.all(np.isfinite(err)) and float(err.max()) <= tol:
            return k
    return None


# --------------------------------------------------------------------------- Lyapunov


class Lyapunov(NamedTuple):
    """Lyapunov exponents per map step by the QR method (:func:`lyapunov_spectrum`).

    With a batch of initial states every field gains that leading batch axis.
    """

    exponents: np.ndarray  #: (m,) λ_1 ≥ … ≥ λ_m (mean of log|R_ii|; order as computed)
    stderr: np.ndarray  #: (m,) standard error from batch means over ``blocks`` blocks
    logs: np.ndarray  #: (N, m) log |R_j,ii| of every recorded step j
    states: np.ndarray  #: (N, n) the recorded states z_j (after the discarded steps)
    final: np.ndarray  #: (n,) the state after the last step

    @property
    def largest(self):
        """λ_1 (array over the batch for a batch of initial states)."""
        return self.exponents[..., 0]


@functools.partial(jax.jit, static_argnames=(
    "step", "n", "discard", "m", "jacobian", "h", "periods", "s", "batched"))
def _qr(z0, *, step: Step, n: int, discard: int, m: int, jacobian: str, h: tuple,
        periods: tuple, s: tuple, batched: bool):
    """Benettin's QR iteration: ``(logs (n, m), states (n, d), final, aux per step)``."""
    d = len(s)
    sc = np.asarray(s)
    jac = _jacobian(step, jacobian, np.asarray(h), np.asarray(periods))

    def body(carry, _):
        z, Q = carry
        J, (zn, aux) = jac(z)
        J = J * (sc[None, :] / sc[:, None])  # the Jacobian in the coordinates z / s
        Q, R = jnp.linalg.qr(J @ Q)
        # R's diagonal is 0 where Df is singular: log 0 = -inf (a superstable direction)
        return (zn, Q), (jnp.log(jnp.abs(jnp.diagonal(R))), z, aux)

    def run(z):
        Q = jnp.eye(d, dtype=z.dtype)[:, :m]
        if discard:  # static: no second copy of the map when nothing is discarded
            (z, Q), _ = lax.scan(body, (z, Q), None, length=discard)
        (z, _), (logs, states, aux) = lax.scan(body, (z, Q), None, length=n)
        return logs, states, z, aux

    return jax.vmap(run)(z0) if batched else run(z0)


def _lyapunov(step: Step, z0, n, m, discard, periodic_dims, period_lengths, jacobian,
              fd_step, scale, blocks, name) -> tuple[Lyapunov, Any]:
    z = _state(z0, name, batch=True)
    n_dim = z.shape[-1]
    n = _positive_int("n", n)
    discard = _positive_int("discard", discard, 0)
    m = n_dim if m is None else _positive_int("m", m)
    if m > n_dim:
        raise ValueError(f"m = {m} exponents asked of a {n_dim}-dimensional map")
    blocks = min(_positive_int("blocks", blocks), n)
    s = _scale(n_dim, scale)
    periods = _periods(n_dim, periodic_dims, period_lengths)
    logs, states, final, aux = _qr(
        jnp.asarray(z), step=step, n=n, discard=discard, m=m,
        jacobian=_check_jacobian(jacobian), h=tuple((fd_step * s).tolist()),
        periods=tuple(periods.tolist()), s=tuple(s.tolist()), batched=z.ndim == 2)
    logs, states, final = (np.asarray(a, dtype=np.float64) for a in (logs, states, final))
    exps = logs.mean(axis=-2)
    use = (n // blocks) * blocks
    bm = logs[..., :use, :].reshape(logs.shape[:-2] + (blocks, use // blocks, m)).mean(axis=-2)
    if blocks > 1:
        with np.errstate(invalid="ignore"):
            err = bm.std(axis=-2, ddof=1) / math.sqrt(blocks)
    else:
        err = np.full_like(exps, np.nan)
    return Lyapunov(exps, err, logs, states, final), aux


def lyapunov_spectrum(
    f: Map | Callable,
    z0: Any,
    n: int,
    *,
    m: int | None = None,
    discard: int = 100,
    periodic_dims: Sequence[int] = (),
    period_lengths: Sequence[float] | None = None,
    jacobian: str = "ad",
    fd_step: float = 1e-6,
    scale: Sequence[float] | None = None,
    blocks: int = 10,
) -> Lyapunov:
    """The ``m`` largest Lyapunov exponents (default all) of ``f`` along the orbit of z0.

    QR (Benettin) method: ``Q_0`` = the first ``m`` unit vectors; per step
    ``Q_{j+1} R_{j+1} = J_j Q_j`` with ``J_j = Df(z_j)`` (``jax.jacfwd``, or central
    differences with steps ``fd_step · scale``, periodic output coordinates wrapped) in
    the coordinates ``z / scale``; ``λ_i = (1/n) Σ_j log |R_j,ii|`` over ``n`` steps
    after ``discard`` steps (which also align ``Q``). One jitted ``lax.scan``; a batch
    ``z0 (B, n)`` is vmapped. ``stderr``: batch means over ``blocks`` blocks (an
    estimate for one orbit; for chaotic maps prefer an ensemble of initial states and
    :func:`mean_confidence_interval`).
    """
    return _lyapunov(_plain(f), z0, n, m, discard, periodic_dims, period_lengths, jacobian,
                     fd_step, scale, blocks, "lyapunov_spectrum")[0]


def lyapunov_exponent(f: Map | Callable, z0: Any, n: int, *, discard: int = 100,
                      periodic_dims: Sequence[int] = (), **kw: Any) -> Lyapunov:
    """The largest Lyapunov exponent per map step (:func:`lyapunov_spectrum` with ``m = 1``;
    read ``.largest``); keyword arguments as there."""
    return lyapunov_spectrum(f, z0, n, m=1, discard=discard, periodic_dims=periodic_dims, **kw)


# --------------------------------------------------------------------------- the drill


def drill_scale(model: FreeMassDrill) -> np.ndarray:
    """Units ``(1, ℓ, ℓΩ, ℓΩ)`` of the drill's state ``(φ, x, ẋ, ẏ)``: the map's own
    dimensionless variables (docs/contact_rules.md, "Units")."""
    ell, _, vel = (float(v) for v in model.scales())
    return np.array([1.0, ell, vel, vel])


def _drill_step_uncached(model: FreeMassDrill, budget: int, retry: tuple | None) -> Step:
    opts: dict[str, Any] = {"budget": int(budget)}
    if retry is not None:
        opts["retry"] = tuple(retry)

    def step(z):
        zn, info = impact_map(model, z[None], **opts)
        status = info.status[0]
        bad = (status == Status.BUDGET) | (status == Status.INVALID)
        return jnp.where(bad, jnp.nan, zn[0]), (status, info.flight_time[0],
                                                info.deflector_hits[0])

    return step


_drill_step_cached = functools.lru_cache(maxsize=16)(_drill_step_uncached)


def _drill_step(model: FreeMassDrill, budget: int = 8, retry: tuple | None = None) -> Step:
    """The drill's step ``z -> (image, (status, flight time, deflector hits))``; one object
    per (model, budget, retry), so that the jitted kernels are compiled once for them."""
    try:
        return _drill_step_cached(model, int(budget), retry)
    except TypeError:  # a model holding arrays (traced parameters) is not hashable
        return _drill_step_uncached(model, int(budget), retry)


@dataclasses.dataclass(frozen=True)
class DrillPointMap(Map):
    """The drill's point map (:func:`drill_point_map`) with its step and model.

    ``step``: ``z -> (image, (status, flight time, deflector hits))``, the same trace as
    the image, used by the orbit diagnostics; ``model``: the drill it maps.
    """

    step: Callable | None = None
    model: FreeMassDrill | None = dataclasses.field(default=None, compare=False)


def drill_point_map(model: FreeMassDrill, *, budget: int = 8, retry: tuple | None = None
                    ) -> DrillPointMap:
    """The impact map (Eq. 27, phase form) as a point map ``(4,) -> (4,)`` in SI units.

    ``z -> impact_map(model, z[None])[0][0]``, with NaN where the step is BUDGET or
    INVALID (as in ``drill_analysis.box_map``). Differentiable with ``jax.jacfwd``
    (through the root finder's iterations, see :func:`drill_periodic_orbit`). A
    :class:`DrillPointMap` with ``admissible`` (the post-contact states,
    ``drill_analysis.admissible``), ``step`` and ``model``; the phase (dimension 0) is
    periodic and :func:`drill_scale` gives the state scale.
    """
    from vibrojax.drill_analysis import admissible

    step = _drill_step(model, budget, retry)

    def f(z):
        return step(z)[0]

    return DrillPointMap(f, admissible=admissible(model), step=step, model=model)


class DrillPeriodicOrbit(NamedTuple):
    """A periodic orbit of the drill's impact map with its impact sequence."""

    state: np.ndarray  #: (4,) z* = (φ, x, ẋ⁺, ẏ⁺), SI, φ in [0, 2π)
    period: int  #: k map steps (ball–plunger contacts)
    residual: float  #: max |wrap(f^k(z*) − z*)| in units (1, ℓ, ℓΩ, ℓΩ)
    converged: bool  #: residual ≤ tol
    monodromy: np.ndarray  #: (4, 4) D f^k(z*) in SI units
    multipliers: np.ndarray  #: (4,) Floquet multipliers, by decreasing modulus
    stable: bool  #: converged and all |multipliers| < 1
    orbit: np.ndarray  #: (k, 4) the states along the orbit
    iterations: int  #: Newton steps
    statuses: np.ndarray  #: (k,) `Status` code of each step
    deflector_hits: np.ndarray  #: (k,) explicitly resolved deflector impacts of each step
    flight_times: np.ndarray  #: (k,) duration of each step (s)
    period_time: float  #: Σ flight_times (s); 0 for a stalled squeeze (see the docstring)


def drill_periodic_orbit(
    model: FreeMassDrill,
    z0: Any,
    period: int,
    *,
    tol: float = 1e-10,
    max_iter: int = 50,
    jacobian: str = "ad",
    fd_step: float = 1e-6,
    budget: int = 8,
) -> DrillPeriodicOrbit:
    """A period-``k`` orbit of the drill's impact map near ``z0`` (SI state), with the
    status, deflector hits and flight time of each of its steps.

    :func:`periodic_orbit` on the impact map with the phase periodic (2π) and the scale
    ``(1, ℓ, ℓΩ, ℓΩ)``; ``tol`` applies in those units. ``jacobian="ad"`` differentiates
    through the root finder's iterations: near a simple root its safe step is a Newton
    step from below, whose derivative converges with the iterate; on bouncing states
    the result agrees with Richardson-extrapolated central differences to the latter's
    own accuracy (~1e-9 relative, tests/test_classify.py). ``"fd"`` uses central
    differences. A GRAZING step is not differentiable and Newton may fail there.

    Check ``period_time``: squeeze sequences (the plunger pressing the ball onto the
    deflector, PINCH steps of vanishing flight time) accumulate on states that the map
    sends to themselves in zero time, which Newton converges to as well.
    """
    po, (status, flight, hits) = _newton(
        _drill_step(model, budget), z0, period, (0,), None, tol, max_iter, drill_scale(model),
        jacobian, fd_step, "drill_periodic_orbit")
    z = po.state.copy()
    z[0] = float(np.mod(z[0], 2.0 * math.pi))
    orbit = po.orbit.copy()
    orbit[:, 0] = np.mod(orbit[:, 0], 2.0 * math.pi)
    ft = np.asarray(flight, dtype=np.float64)
    return DrillPeriodicOrbit(z, po.period, po.residual, po.converged, po.monodromy,
                              po.multipliers, po.stable, orbit, po.iterations,
                              np.asarray(status), np.asarray(hits), ft, float(ft.sum()))


class DrillLyapunov(NamedTuple):
    """Largest Lyapunov exponents of the drill's bouncing (:func:`drill_lyapunov`).

    With a batch of initial states every field gains that leading batch axis.
    """

    per_step: np.ndarray  #: (m,) Σ log|R_ii| / steps over the bouncing steps
    per_second: np.ndarray  #: (m,) Σ log|R_ii| / Σ flight time over the same steps (1/s)
    steps: np.ndarray  #: number of steps used (those before the first absorbing status)
    mean_flight_time: np.ndarray  #: mean flight time over those steps (s)
    nonfinite: np.ndarray  #: the count stopped at a non-finite Jacobian (see drill_lyapunov)
    logs: np.ndarray  #: (N, m) log |R_j,ii| of every step (also after absorption)
    statuses: np.ndarray  #: (N,) status of every step
    flight_times: np.ndarray  #: (N,) flight time of every step (s)
    states: np.ndarray  #: (N, 4) the states z_j


def drill_lyapunov(
    model: FreeMassDrill,
    z0: Any,
    n: int,
    *,
    m: int = 1,
    discard: int = 0,
    jacobian: str = "ad",
    fd_step: float = 1e-6,
    budget: int = 8,
) -> DrillLyapunov:
    """Lyapunov exponents of the drill's impact map per step and per second of motion.

    QR method (:func:`lyapunov_spectrum`) on the impact map in the units
    ``(1, ℓ, ℓΩ, ℓΩ)``; ``z0`` one state ``(4,)`` or a batch ``(B, 4)``. The chaotic
    bouncing of the seed's example is a transient (physics.md, "What this does to the
    long run"), so only the steps before the first absorbing status (:data:`ABSORBING`:
    a plastic landing, STUCK, BUDGET, INVALID) count; after a landing the Jacobian has
    rank at most one. Per unit time the exponent is ``Σ_j log|R_j,11| / Σ_j T_j`` (T_j
    the flight times; physics.md: a per-time quantity is the ratio of the per-impact
    mean to the mean flight time).

    The count also stops at a step whose Jacobian is not finite (``nonfinite``):
    ``jax.jacfwd`` of the impact map gives NaN at some states with zero relative velocity
    (a release after CARRIED, a stack release), where the root finder's first step takes
    a square root at zero; central differences do not help there, as half of the
    perturbations are not valid states.
    """
    ly, (st, ft, _) = _lyapunov(_drill_step(model, budget), z0, n, m, discard, (0,), None,
                                jacobian, fd_step, drill_scale(model), 1, "drill_lyapunov")
    st = np.asarray(st)
    ft = np.asarray(ft, dtype=np.float64)
    finite = np.all(np.isfinite(ly.logs), axis=-1)
    alive = np.cumprod(~np.isin(st, ABSORBING) & finite, axis=-1).astype(bool)
    logs = np.where(alive[..., None], ly.logs, 0.0)
    steps = alive.sum(axis=-1)
    total = logs.sum(axis=-2)
    time_ = np.where(alive, ft, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_step = total / steps[..., None]
        per_second = total / time_[..., None]
        mean_ft = time_ / steps
    stopped = np.take_along_axis(~finite, np.minimum(steps, n - 1)[..., None], -1)[..., 0]
    return DrillLyapunov(per_step, per_second, steps, mean_ft, stopped & (steps < n), ly.logs,
                         st, ft, ly.states)


# --------------------------------------------------------------------------- merging


def _periodic_flags(boxes: BoxSet, periodic_dims: Sequence[int] | None) -> np.ndarray:
    n = boxes.grid.ndim
    if periodic_dims is None:
        return np.asarray(boxes.grid.periodic, dtype=bool)
    return _periods(n, periodic_dims, None) > 0


def touching_groups(boxes: BoxSet, atts: Sequence[Any],
                    periodic_dims: Sequence[int] | None = None) -> list[list[int]]:
    """Groups of indices into ``atts`` whose box unions touch, transitively (connected
    components of the "some box of a touches some box of b" graph).

    Two boxes of one depth touch when their closures intersect: their multi-indices
    differ by at most one in every coordinate, the periodic coordinates of the grid
    (``boxes.grid.periodic``, or ``periodic_dims`` if given) taken cyclically. Groups are
    ordered by their first member.
    """
    if not isinstance(boxes, BoxSet):
        raise ValueError(f"boxes must be a BoxSet, got {type(boxes).__name__}")
    return box_touching_groups(boxes, atts, _periodic_flags(boxes, periodic_dims))


def merge_touching(boxes: BoxSet, atts: Sequence[Any],
                   periodic_dims: Sequence[int] | None = None) -> list[np.ndarray]:
    """Attractors from closed classes by the rule of the module docstring: classes whose
    boxes touch (:func:`touching_groups`) are one attractor. Returns the merged sorted
    index arrays into ``boxes``, ordered by their first box. Unions of closed classes
    are closed, so the result can go to ``vibrojax.basins`` and ``invariant_measure``."""
    groups = touching_groups(boxes, atts, periodic_dims)
    merged = [np.unique(np.concatenate([np.asarray(atts[a], dtype=np.int64) for a in g]))
              for g in groups]
    return sorted(merged, key=lambda a: int(a[0]))


def _dilate(boxes: BoxSet, idx: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    """Boolean mask over ``boxes``: ``idx`` and every box touching one of them."""
    mask = np.zeros(len(boxes), dtype=bool)
    mask[idx] = True
    for _, pos in neighbours(boxes, idx, periodic):
        mask[pos] = True
    return mask


def _in_closure(boxes: BoxSet, mask: np.ndarray, z: np.ndarray, rel: float = 1e-9):
    """Whether each point of ``z (m, n)`` lies in the closure of a box of ``mask`` (its own
    box, or a box whose boundary is within ``rel`` box widths of it: a fixed point on a
    box boundary belongs to the boxes on both sides)."""
    grid, n = boxes.grid, boxes.grid.ndim
    offs = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=n)))
    pts = z[:, None, :] + offs[None] * (rel * grid.width(boxes.depth))
    pos = boxes.index_of(np.asarray(grid.key(jnp.asarray(pts.reshape(-1, n)), boxes.depth)))
    return ((pos >= 0) & mask[np.maximum(pos, 0)]).reshape(pts.shape[:2]).any(axis=1)


# --------------------------------------------------------------------------- classification


class AttractorClass(NamedTuple):
    """One attractor found by :func:`classify_attractors`."""

    kind: str  #: one of :data:`KINDS`
    period: int  #: k for a periodic attractor, else 0
    state: np.ndarray  #: (n,) representative state (a periodic point, or a probe's last state
    #: inside the class, or the centre of the class's most visited box)
    boxes: np.ndarray  #: indices into ``T.boxes`` (the merged closed classes)
    members: tuple  #: indices into the ``atts`` given of the closed classes merged here
    basin_fraction: float  #: volume fraction of the collection attracted (NaN without prob)
    inside_fraction: float  #: probe tail states within one box of the class (NaN without f)
    lyapunov: float  #: mean largest Lyapunov exponent of the probes per step (NaN if not run)
    lyapunov_ci: float  #: 95 % half-width of that mean over the probes
    orbit: PeriodicOrbit | None  #: the verified periodic orbit, if any
    test_points: int  #: admissible test points behind the class's transitions


def _probe_points(f: Map | Callable, T: TransferOperator, idx: np.ndarray, mu: np.ndarray,
                  probes: int, points: PointStrategy) -> np.ndarray:
    """Up to ``probes`` admissible test points of the class's most visited boxes, taken
    round-robin over the boxes (the engine's own test points)."""
    order = idx[np.argsort(-mu[idx], kind="stable")][:probes]
    boxes = T.boxes
    g, d, dt = boxes.grid, boxes.depth, device_key_dtype()
    x, ok = map_test_points(f, g, points, jnp.asarray(boxes.keys[order], dt),
                            jnp.asarray(g.shifts(d), dt), jnp.asarray(g.cells(d), dt),
                            jnp.asarray(g.width(d)), jnp.asarray(d, dt))
    x = np.asarray(x, dtype=np.float64)
    ok = np.ones(x.shape[:2], bool) if ok is None else np.array(ok, dtype=bool)
    ok &= np.all(np.isfinite(x), axis=-1)
    # round robin: point j of every box before point j + 1 of any
    cols, rows = np.nonzero(ok.T)
    return x[rows, cols][:probes]


def classify_attractors(
    T: TransferOperator,
    atts: Sequence[Any],
    f: Map | None = None,
    *,
    prob: np.ndarray | None = None,
    merge: bool = True,
    periodic_dims: Sequence[int] | None = None,
    scale: Sequence[float] | None = None,
    probes: int = 8,
    transient: int = 500,
    window: int = 64,
    max_period: int = 32,
    period_tol: float = 1e-8,
    newton_tol: float = 1e-10,
    lyapunov_steps: int = 500,
    min_inside: float = 0.5,
    points: int | PointStrategy | None = None,
) -> list[AttractorClass]:
    """Attractors from the closed classes ``atts`` of ``T`` (``vibrojax.attractors``):
    artefacts set aside, the rest merged by the touching rule and classified (module
    docstring).

    Order: every closed class is probed on its own first, and those found to be
    artefacts are reported as they are and take no part in the merging (a spurious box
    next to two attractors must not join them); the remaining classes are merged
    (:func:`touching_groups`, with ``merge``) and a merged group is probed again as a
    whole. Without ``f`` nothing is probed: classes are merged and reported
    ``"unresolved"``.

    Args:
        T: the transfer operator; atts: its closed classes (index arrays into ``T.boxes``).
        f: a point map ``(n,) -> (n,)`` (e.g. :func:`drill_point_map`), needed for the
            kinds; its ``admissible`` attribute, if any, restricts the probe points.
        prob: ``vibrojax.basins(T, atts)`` for the *given* ``atts``: basin fractions of
            merged attractors are the volume means of the summed columns.
        periodic_dims: default the grid's periodic coordinates (period: the grid's extent).
        scale: per-coordinate scale of the period and Newton tolerances (default: the
            grid's extent ``upper − lower``; e.g. :func:`drill_scale` for the drill).
        probes, transient, window, max_period, period_tol, newton_tol, lyapunov_steps,
            min_inside: the probing described in the module docstring.
        points: test-point strategy of the probes (default ``T.points``, else 32 Monte
            Carlo points).

    Returns one :class:`AttractorClass` per attractor or artefact, ordered by first box.
    """
    if not isinstance(T, TransferOperator):
        raise ValueError(f"T must be a TransferOperator, got {type(T).__name__}")
    boxes = T.boxes
    grid = boxes.grid
    n = grid.ndim
    probes = _positive_int("probes", probes)
    transient = _positive_int("transient", transient, 0)
    window = _positive_int("window", window, 2)
    max_period = _positive_int("max_period", max_period)
    lyapunov_steps = _positive_int("lyapunov_steps", lyapunov_steps)
    if window <= max_period:
        raise ValueError(f"window = {window} must exceed max_period = {max_period}")
    if not 0.0 <= min_inside <= 1.0:
        raise ValueError(f"min_inside must be in [0, 1], got {min_inside}")
    touching_groups(boxes, atts, periodic_dims)  # validates atts (non-empty, disjoint)
    periodic = _periodic_flags(boxes, periodic_dims)
    extent = grid.upper - grid.lower
    pdims = tuple(int(i) for i in np.flatnonzero(periodic))
    plen = tuple(float(extent[i]) for i in pdims)
    s = extent.copy() if scale is None else _scale(n, scale)
    if prob is not None:
        prob = np.asarray(prob, dtype=np.float64)
        if prob.shape != (len(boxes), len(atts)):
            raise ValueError(f"prob has shape {prob.shape}, expected ({len(boxes)}, "
                             f"{len(atts)}): basins(T, atts) of the given atts")
    pts = as_strategy(points if points is not None else (T.points or MonteCarlo(32)))
    run = None
    if f is not None:
        def orbit_tail(z):
            z, _ = iterate(f, z, transient)
            return iterate(f, z, window)

        run = jax.jit(jax.vmap(orbit_tail))

    def probe(idx: np.ndarray, mu: np.ndarray) -> tuple:
        """(kind, period, orbit, state or None, inside, lyapunov, ci) of the class idx."""
        z0 = _probe_points(f, T, idx, mu, probes, pts)
        if z0.shape[0] == 0:
            return "artefact", 0, None, None, 0.0, math.nan, math.nan
        end, tails = (np.asarray(a, np.float64) for a in run(jnp.asarray(z0)))
        tails = np.concatenate([tails, end[:, None]], axis=1)
        near = _dilate(boxes, idx, periodic)

        def inside_mask(z):
            pos = boxes.index_of(np.asarray(grid.key(jnp.asarray(z.reshape(-1, n)),
                                                     boxes.depth)))
            return ((pos >= 0) & near[np.maximum(pos, 0)]).reshape(z.shape[:-1])

        own = np.zeros(len(boxes), dtype=bool)
        own[idx] = True
        per_probe = inside_mask(tails)
        inside = float(per_probe.mean())
        found: dict[int, PeriodicOrbit] = {}
        for i in np.flatnonzero(per_probe[:, -1]):
            k = find_period(tails[i], max_period, period_tol, pdims, period_lengths=plen,
                            scale=s, window=window - max_period)
            if k is None or k in found:
                continue
            po = periodic_orbit(f, tails[i, -1], k, periodic_dims=pdims, period_lengths=plen,
                                tol=newton_tol, scale=s)
            # stable by its multipliers; where the Jacobian is not finite (the drill's
            # release states) the probe's tail having converged onto it stands in
            finite = bool(np.all(np.isfinite(po.multipliers)))
            if po.converged and (po.stable or not finite) and bool(np.all(_in_closure(
                    boxes, own, po.orbit))):
                found[k] = po
        if found:
            k = min(found)
            return "periodic", k, found[k], found[k].state, inside, math.nan, math.nan
        if inside < min_inside or idx.size == 1:
            return "artefact", 0, None, None, inside, math.nan, math.nan
        ok = per_probe[:, -1]
        ly = lyapunov_exponent(f, tails[ok, -1], lyapunov_steps, discard=0,
                               periodic_dims=pdims, period_lengths=plen, scale=s)
        lam, ci = mean_confidence_interval(ly.largest)
        chaotic = math.isfinite(ci) and lam - ci > 0
        return ("chaotic" if chaotic else "unresolved"), 0, None, tails[ok][0, -1], inside, \
            lam, ci

    def _class_measure(idx: np.ndarray) -> np.ndarray:
        try:
            with warnings.catch_warnings():  # a leaking class: its quasi-stationary measure
                warnings.simplefilter("ignore", RuntimeWarning)
                return invariant_measure(T, idx)
        except (RuntimeError, ValueError):
            mu = np.zeros(len(boxes))
            mu[idx] = 1.0 / idx.size
            return mu

    def result(group: list[int], found: tuple | None) -> AttractorClass:
        idx = np.unique(np.concatenate([np.asarray(atts[a], dtype=np.int64) for a in group]))
        mu = _class_measure(idx)
        if found is None:
            found = probe(idx, mu) if run is not None else (
                "unresolved", 0, None, None, math.nan, math.nan, math.nan)
        kind, period, orbit, state, inside, lam, ci = found
        if state is None:
            state = boxes.centers()[idx[int(np.argmax(mu[idx]))]]
        frac = float(prob[:, group].sum(axis=1).mean()) if prob is not None else math.nan
        return AttractorClass(kind, period, np.asarray(state, dtype=np.float64), idx,
                              tuple(group), frac, inside, lam, ci, orbit,
                              int(T.n_points[idx].sum()))

    # 1. every closed class on its own: artefacts are set aside before merging
    probed: dict[int, tuple] = {}
    out = []
    for a in range(len(atts)):
        if run is None:
            continue
        idx = np.unique(np.asarray(atts[a], dtype=np.int64))
        probed[a] = probe(idx, _class_measure(idx))
        if probed[a][0] == "artefact":
            out.append(result([a], probed[a]))
    # 2. merge the others; 3. probe a merged group again as a whole
    ids = [a for a in range(len(atts)) if run is None or probed[a][0] != "artefact"]
    groups = touching_groups(boxes, [atts[a] for a in ids], periodic_dims) if merge else [
        [i] for i in range(len(ids))]
    for g in groups:
        members = [ids[i] for i in g]
        out.append(result(members, probed.get(members[0]) if len(members) == 1 else None))
    return sorted(out, key=lambda c: int(c.boxes[0]))
