"""Shared test helpers: the problem zoo (the maps, grids and initial state the tests share,
each defined once) and the comparison of the fast map with the mpmath reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import reference as R

import vibrojax as vj
from vibrojax import Status
from vibrojax.sweep import initial_states

# ------------------------------------------------------------------------- problem zoo

#: The classic Hénon parameters (a, b) (Hénon 1976).
HENON_A, HENON_B = 1.4, 0.3
#: The box grid the tests cover the Hénon attractor on (`vibrojax.maps.henon_grid` is wider).
HENON_GRID = vj.BoxGrid([-1.5, -0.4], [1.5, 0.4])
#: The unit interval [0, 1) as a one-dimensional box grid.
UNIT = vj.BoxGrid([0.0], [1.0])
#: The seed's initial state (φ, x, ẋ⁺, ẏ⁺): x0 = 1 mm, ẏ0 = −1 mm/s (seed Sec. 3).
SEED_Z0 = (0.0, 1e-3, 0.0, -1e-3)


def henon(z, a=HENON_A, b=HENON_B):
    """The Hénon map (x, y) ↦ (1 − a x² + y, b x) of one state ``z`` (2,), in jax.numpy."""
    return jnp.stack([1.0 - a * z[0] ** 2 + z[1], b * z[0]])


def henon_with(a, b):
    """The Hénon point map with parameters (a, b): :func:`henon` with them bound."""
    return lambda z: henon(z, a, b)


def henon_rows(z, a=HENON_A, b=HENON_B):
    """The Hénon map on a batch ``z`` (B, 2) at once (the engine calls it without vmap)."""
    return jnp.stack([1.0 - a * z[:, 0] ** 2 + z[:, 1], b * z[:, 0]], axis=-1)


#: The batched Hénon map as the engine's map type.
henon_batched = vj.Map(henon_rows, batched=True)


def henon_np(z, a=HENON_A, b=HENON_B):
    """The Hénon map in numpy (independent of jax) on states along the last axis (..., 2)."""
    z = np.asarray(z)
    return np.stack([1.0 - a * z[..., 0] ** 2 + z[..., 1], b * z[..., 0]], axis=-1)


def henon_orbit(n, transient=1000, z0=(0.1, 0.1), a=HENON_A, b=HENON_B):
    """``n`` Hénon states after ``transient`` steps from ``z0`` (2,) or (k, 2), iterated with
    :func:`henon_np`: shape (n, 2), or (n, k, 2) for k starts (step-major)."""
    z = np.array(z0, dtype=np.float64)
    out = np.empty((n, *z.shape))
    for i in range(transient + n):
        z = henon_np(z, a, b)
        if i >= transient:
            out[i - transient] = z
    return out


def logistic(x):
    """The logistic map x ↦ 4x(1 − x), onto [0, 1], invariant density 1/(π√(x(1 − x)))."""
    return 4.0 * x * (1.0 - x)


def tent(x):
    """The open tent map x ↦ 3 min(x, 1 − x): the middle third leaves [0, 1] each step."""
    return 3.0 * jnp.minimum(x, 1.0 - x)


# ------------------------------------------------------------- the map vs the reference


def compare_to_reference(model, states, rtol_t=1e-10):
    """Run the map on ``states`` and the reference on each; return (statuses, mismatches).

    Tolerances: the impact time to ``rtol_t`` of the flight time, plus the floor set
    by the input itself: a float64 state fixes the gap only to ~eps·|x|, which moves
    the contact by that over the closing speed. The next state is compared with the
    same time tolerance carried through (phase error × the rates of change).
    """
    params = model.to_dict()
    omega = 2 * math.pi * params["frequency"]
    u0om = params["u0"] * omega
    ell = params["u0"] + (params["gravity"] + abs(params["preload"])) / omega**2
    eps = np.finfo(np.float64).eps
    zn, info = vj.impact_map(model, jnp.asarray(states))
    zn = np.asarray(zn)
    st = np.asarray(info.status)
    bad = []
    for i, z in enumerate(states):
        ref = R.reference_step(tuple(float(v) for v in z), **params)
        name = Status(int(st[i])).name
        if name != ref["status"]:
            bad.append((i, "status", name, ref["status"], ref["events"]))
            continue
        if name == "INVALID":
            continue
        T, Tr = float(info.flight_time[i]), ref["flight_time"]
        speed = max(float(info.impact_speed[i]), 1e-9 * ell * omega)
        floor = 1e-14 + 8 * eps * (ell + abs(z[1])) * omega / speed  # rad
        dt_tol = rtol_t * Tr * omega + floor  # rad
        if abs(T - Tr) * omega > dt_tol:
            bad.append((i, "time", T, Tr, ref["events"]))
            continue
        zr = np.array(ref["z"])
        dphi = (zn[i, 0] - zr[0] + np.pi) % (2 * np.pi) - np.pi
        rates = np.array([u0om / omega + abs(zr[2]) / omega, u0om + 20.0, u0om + 20.0])
        tol = 1e-9 * (np.abs(zr[1:]) + np.array([1e-3, 1.0, 1.0])) + 2 * dt_tol * rates
        if abs(dphi) > 1e-9 + dt_tol or np.any(np.abs(zn[i, 1:] - zr[1:]) > tol):
            bad.append((i, "state", zn[i], zr, ref["events"]))
            continue
        for key in ("deflector_impulse", "deflector_energy"):
            a, b = float(getattr(info, key)[i]), ref[key]
            if abs(a - b) > (1e-9 + 4 * dt_tol) * (abs(b) + 1.0):
                bad.append((i, key, a, b, ref["events"]))
        # the reference counts free-flight bounces only (not pinch sub-impacts)
        no_tail = "Z" not in ref["events"] and not np.isfinite(float(info.rest_time[i]))
        no_tail = no_tail and "K" not in ref["events"]
        if no_tail and int(info.deflector_hits[i]) != ref["deflector_hits"]:
            bad.append((i, "hits", int(info.deflector_hits[i]), ref["deflector_hits"],
                        ref["events"]))
    return st, bad


# ------------------------------------------------------------------------ output files


def png_size(path):
    """(width, height) of a PNG file, after checking its signature and IHDR header chunk."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", f"{path}: not a PNG"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def orbit_states(model, n, steps, keep=20, seed=0):
    """The last ``keep`` states of ``n`` orbits of ``steps`` impacts (at mu = 200 the ball
    has come to rest by 1500: pinches and landings)."""
    f = jax.jit(vj.impact_map)
    z = jnp.asarray(initial_states(model, n, seed=seed))
    out = []
    for i in range(steps):
        z, _ = f(model, z)
        if i >= steps - keep:
            out.append(np.asarray(z))
    return np.concatenate(out)
