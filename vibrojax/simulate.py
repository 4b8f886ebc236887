"""Orbits of the impact map and the continuous motion between impacts.

`simulate` iterates the map (jitted `lax.scan` in chunks) and keeps absolute
impact times in float64 outside the map, which itself only sees the phase
φ = Ωt mod 2π (so its accuracy does not decay with t). `reconstruct` evaluates
x(t), y(t), u(t) between impacts from the closed forms: Eq. (9) for the
oscillator, Eqs. (7) and (19) with the deflector bounces for the ball, plus the
carry and stack phases of docs/contact_rules.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .models.free_mass import FreeMassDrill, ImpactInfo, Status, impact_map

__all__ = ["Orbit", "phase_of_time", "reconstruct", "simulate"]

TERMINAL = (int(Status.STUCK), int(Status.BUDGET), int(Status.INVALID))


def phase_of_time(model: FreeMassDrill, t) -> np.ndarray:
    """φ = Ωt mod 2π, accurate for large t (t split into whole periods and a rest)."""
    t = np.asarray(t, dtype=np.float64)
    period = 1.0 / float(model.frequency)
    frac = np.mod(t, period)  # exact remainder in float64
    return np.mod(2.0 * np.pi * frac / period, 2.0 * np.pi)


@dataclasses.dataclass
class Orbit:
    """An orbit of the impact map.

    Attributes:
        times: (n+1,) absolute times of the ball–plunger contact states (s).
        states: (n+1, 4) states (φ, x, ẋ⁺, ẏ⁺) at those times.
        info: `ImpactInfo` of numpy arrays of shape (n,): what happened on each leg.
        model: the parameters.
    """

    times: np.ndarray
    states: np.ndarray
    info: ImpactInfo
    model: FreeMassDrill

    def __len__(self) -> int:
        return len(self.times) - 1

    @property
    def status(self) -> np.ndarray:
        return np.asarray(self.info.status)

    def deflector_impulse_rate(self) -> float:
        """Mean impulse per unit time delivered to the deflector (m/s², per unit ball mass)."""
        return float(np.sum(self.info.deflector_impulse) / (self.times[-1] - self.times[0]))

    def momentum_balance(self) -> tuple[float, float]:
        """(Σ deflector impulses, (1+μ)gT + μ(F_A/M)T + [ẏ + μẋ]) — equal by physics.md."""
        m = self.model
        T = self.times[-1] - self.times[0]
        mu = float(m.mass_ratio)
        z0, z1 = self.states[0], self.states[-1]
        rhs = ((1 + mu) * float(m.gravity) + mu * float(m.preload)) * T \
            + (z1[3] + mu * z1[2]) - (z0[3] + mu * z0[2])
        return float(np.sum(self.info.deflector_impulse)), float(rhs)


@functools.partial(jax.jit, static_argnames=("chunk", "budget"))
def _run_chunk(model: FreeMassDrill, z, chunk: int, budget: int):
    """``chunk`` map steps from z (one lane), stacked."""
    def body(z, _):
        zn, info = impact_map(model, z[None], budget=budget)
        zn, info = zn[0], jax.tree_util.tree_map(lambda x: x[0], info)
        return zn, (zn, info)
    return jax.lax.scan(body, z, None, length=chunk)


def simulate(model: FreeMassDrill, z0, t0: float = 0.0, n: int | None = None,
             t_end: float | None = None, *, chunk: int = 1024, budget: int = 24,
             max_steps: int = 10_000_000, progress: bool = False) -> Orbit:
    """Iterate the impact map from z0 = (φ, x, ẋ⁺, ẏ⁺) at absolute time t0.

    Stops after ``n`` steps or at the first contact at or after ``t_end`` (at least
    one of the two is required), or at a terminal status (STUCK, BUDGET, INVALID),
    which is then the last entry of ``info``. ``z0[0]`` may be None-like: pass
    ``phase_of_time(model, t0)`` to start in phase with the excitation.
    """
    if n is None and t_end is None:
        raise ValueError("simulate: give n (number of impacts) or t_end (s)")
    if n is not None and n < 0:
        raise ValueError(f"simulate: n must be >= 0, got {n}")
    if t_end is not None and not t_end >= t0:
        raise ValueError(f"simulate: t_end = {t_end} must be >= t0 = {t0}")
    z0 = np.asarray(z0, dtype=np.float64)
    if z0.shape != (4,):
        raise ValueError(f"simulate: z0 must have shape (4,), got {z0.shape}")
    limit = min(n if n is not None else max_steps, max_steps)
    dtype = jnp.result_type(float)
    z = jnp.asarray(z0, dtype)
    states, infos, times = [z0[None]], [], [np.array([t0])]
    t_last, done = t0, 0
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=limit if t_end is None else t_end - t0, unit="step" if t_end is None else "s")
    while done < limit:
        zc, (zs, info) = _run_chunk(model, z, chunk, budget)
        zs = np.asarray(zs, np.float64)
        info = jax.tree_util.tree_map(np.asarray, info)
        dt = np.asarray(info.flight_time, np.float64)
        tt = t_last + np.cumsum(dt)
        stop = len(dt)
        term = np.nonzero(np.isin(info.status, TERMINAL))[0]
        if len(term):
            stop = min(stop, term[0] + 1)
        if t_end is not None:
            over = np.nonzero(tt >= t_end)[0]
            if len(over):
                stop = min(stop, over[0] + 1)
        stop = min(stop, limit - done)
        states.append(zs[:stop])
        infos.append(jax.tree_util.tree_map(lambda x, k=stop: x[:k], info))
        times.append(tt[:stop])
        if bar is not None:
            bar.update(stop if t_end is None else float(tt[stop - 1] - t_last))
        t_last = float(tt[stop - 1])
        done += stop
        z = zc if stop == len(dt) else jnp.asarray(zs[stop - 1], dtype)
        if stop < len(dt) or (t_end is not None and t_last >= t_end):
            break
    if bar is not None:
        bar.close()
    info = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *infos)
    st = np.asarray(info.status)
    if len(st) and st[-1] in (int(Status.BUDGET), int(Status.INVALID)):
        warnings.warn(f"simulate stopped at step {len(st)}: status {Status(int(st[-1])).name}")
    return Orbit(np.concatenate(times), np.concatenate(states), info, model)


def reconstruct(orbit: Orbit, t) -> dict:
    """x(t), y(t), u(t) (m) at absolute times t (within the orbit) from the closed forms.

    Returns a dict with arrays "t", "x" (oscillator centre), "y" (ball), "u"
    (plunger tip) and "leg" (index of the leg each time falls in).
    """
    m = orbit.model
    t = np.asarray(t, np.float64)
    u0, om = float(m.u0), float(m.omega)
    g, a, mu, a2 = float(m.gravity), float(m.preload), float(m.mass_ratio), float(m.alpha2)
    times, Z, info = orbit.times, orbit.states, orbit.info
    if len(orbit) == 0:
        raise ValueError("reconstruct: the orbit has no legs")
    if np.any(t < times[0]) or np.any(t > times[-1]):
        raise ValueError("reconstruct: times outside the orbit")
    leg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(orbit) - 1)
    tau = t - times[leg]
    ph, x0, xd0, yd0 = (Z[leg, i] for i in range(4))
    ubar = u0 * np.cos(ph + om * tau)
    carry_t = np.asarray(info.carry_time)[leg]
    pinch_t = np.asarray(info.pinch_time)[leg]
    rest_t = np.asarray(info.rest_time)[leg]

    # Oscillator: Eq. (9), or the carry phase, then the stack phase after a pinch.
    x_free = x0 + xd0 * tau - 0.5 * (g + a) * tau**2
    p0 = xd0 + u0 * om * np.sin(ph)
    pc = (yd0 + mu * p0) / (1 + mu)
    vxc = pc - u0 * om * np.sin(ph)
    cc = -g - a * mu / (1 + mu)
    x_carry = x0 + vxc * tau + 0.5 * cc * tau**2 + u0 * (
        np.cos(ph + om * tau) - np.cos(ph) + om * tau * np.sin(ph)) / (1 + mu)
    in_carry = (carry_t > 0) & (tau <= carry_t)
    stacked = tau >= pinch_t
    x = np.where(in_carry, x_carry, np.where(stacked, ubar, x_free))

    # Ball: parabola to the deflector (Eq. 28), bounces with speeds α2^k·D, rest.
    y0 = x0 - u0 * np.cos(ph)
    D = np.sqrt(yd0**2 + 2 * g * np.maximum(y0, 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        tw = np.where(yd0 > 0, (yd0 + D) / g, 2 * np.maximum(y0, 0) / np.where(D - yd0 > 0, D - yd0, 1))
        w1 = a2 * D
        s = tau - tw
        if a2 < 1:
            frac = 1 - s * g * (1 - a2) / np.where(w1 > 0, 2 * w1, 1)
            k = np.where((w1 > 0) & (frac > 0) & (a2 > 0),
                         np.floor(np.log(np.where(frac > 0, frac, 1)) / math.log(max(a2, 1e-300))), 0)
            tk = 2 * w1 * (1 - a2**k) / (g * (1 - a2))
        else:
            k = np.floor(s * g / np.where(w1 > 0, 2 * w1, 1))
            tk = k * 2 * w1 / g
        wk = w1 * a2**k
        sk = s - tk
        y_b = wk * sk - 0.5 * g * sk**2
    y_fl = y0 + yd0 * tau - 0.5 * g * tau**2
    y = np.where(tau < tw, y_fl, np.where(tau >= rest_t, 0.0, np.maximum(y_b, 0.0)))
    y = np.where(in_carry, x_carry - ubar, np.where(stacked, 0.0, y))
    return {"t": t, "x": x, "y": y, "u": x - ubar, "leg": leg}
