"""Shared test helpers: comparison of the fast map with the mpmath reference."""

import math

import jax.numpy as jnp
import numpy as np
import reference as R

import vibrojax as vj
from vibrojax import Status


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
