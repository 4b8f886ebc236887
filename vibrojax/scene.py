"""Scenes: a small declarative description of a study, run on the simplest model that holds it
(issue 10, part 3).

A scene names the bodies and contacts that matter, the parameters, and one analysis. The
package picks the simplest of its three models that contains everything the scene names,
says which it picked and why, and refuses, with a ValueError naming the offending item, a
scene that names an unknown body, contact, option, parameter or analysis option, a
parameter of a body or contact the scene does not name, or an analysis the picked model
cannot do.

Vocabulary
----------

=========================  ================================================================
item                       meaning
=========================  ================================================================
body ``oscillator``        the piezoelectric oscillator whose tip (the plunger) vibrates as
                           u0 cos Ωt (seed Eq. 1); option ``oscillator = "fixed"`` (held at
                           a stand-off d, an immovable support) or ``"free"`` (mass M = μm,
                           falling under g and the preload, seed Eqs. 8-9)
body ``free_mass``         the ball of mass m between plunger and stem (seed Eq. 5)
body ``stem``              the drill stem; option ``stem = "rigid"`` (the seed's deflector,
                           restitution α2, Eqs. 16-17) or ``"elastic"`` (a rod carrying
                           longitudinal waves, `vibrojax.models.rod`)
body ``rock``              the rock under the stem's bit (bilinear force-penetration law)
contact
``oscillator-free_mass``   the plunger impact (restitution α1, Eqs. 21-25, physics.md (2))
``free_mass-stem``         the deflector impact (α2), or the ball striking the rod's top
``stem-rock``              the bit on the rock (stiffness k, unloading ratio γ)
=========================  ================================================================

Contacts may be written in either order (``free_mass-oscillator``); when the scene gives no
``contacts`` list, every contact between two named bodies is implied.

Models and what they contain (in order of increasing detail; the first that contains the
scene is picked):

=================  =========================================================  ===============
model              bodies and contacts                                        analyses
=================  =========================================================  ===============
FixedOscillator    oscillator (fixed), free_mass, stem (rigid);               time_series,
                   oscillator-free_mass, free_mass-stem                       attractor,
                                                                              basins,
                                                                              performance,
                                                                              sensitivity
FreeMassDrill      oscillator (free), free_mass, stem (rigid);                time_series,
                   oscillator-free_mass, free_mass-stem                       attractor,
                                                                              basins,
                                                                              performance,
                                                                              sensitivity
RodDrill           oscillator (free), free_mass, stem (elastic), rock;        strike,
(coupled with      all three contacts                                         time_series,
FreeMassDrill)                                                                performance
=================  =========================================================  ===============

A body named without its option is satisfied by either variant, so ``bodies =
["oscillator", "free_mass", "stem"]`` alone picks the FixedOscillator. Sensitivity needs
derivatives of the map: the free-mass map has a custom JVP (reverse mode); the fixed-
oscillator map is differentiated in forward mode through its certified root finder (its
``lax.while_loop`` has no reverse mode; the forward derivatives agree with central
differences to ~1e-6); the rod model (host loops over blows) has none, so RodDrill refuses
``sensitivity``, and ``attractor`` and ``basins`` (its state is a wave field, not a point
of a low-dimensional map).

Parameters
----------
The union of the models' fields, SI units, with the names the dataclasses use:

=================  =====================  ======================================================
parameter          belongs to             in
=================  =====================  ======================================================
u0, frequency      oscillator             all three
standoff           oscillator (fixed)     FixedOscillator
mass_ratio,        oscillator (free)      FreeMassDrill, RodDrill
preload,
pinch_rule
alpha1             oscillator-free_mass   all three
alpha2             free_mass-stem         all three (RodDrill: the rigid blows of the one-way
                                          drive and the legs the rod does not resolve)
gravity            (the scene)            all three
ball_mass          free_mass              all three (rigid models: converts the per-unit-mass
                                          rates to N and W; default 3 g, `RodDrill`'s)
length, area,      stem (elastic)         RodDrill
young, density,
n_cells
rock_stiffness,    rock                   RodDrill
unloading_ratio,
reindex
=================  =====================  ======================================================

**Decision.** A parameter refines the option of a body the scene names without one
(``mass_ratio`` with a plain ``oscillator`` picks the free oscillator; the reason says so);
it never adds a body: a parameter of a body or contact the scene does not name is refused,
and so is one that contradicts a stated option (``standoff`` with ``oscillator = "free"``).
An unknown name is refused with the list of the picked model's parameters.

Analyses
--------
``time_series`` (one orbit and a figure), ``attractor`` (covering of the relative global
attractor, seed Eqs. 37-38, its Ulam attractors and their drilling rates), ``basins`` (Ulam
basins on the full grid and their fractions), ``performance`` (an ensemble of orbits:
plunger impact rate, impulse and energy rates into the stem, or the rock, each with a 95 %
confidence interval; never a single chaotic orbit), ``sensitivity`` (the gradient of a
drilling rate under the smoothed transfer operator, `vibrojax.linear_response`), ``strike``
(one impact of the ball on the rod). Each takes the options listed in :data:`OPTIONS`;
``quick`` caps the sizes at :data:`QUICK`.

File format (TOML, or the same nesting as a dict)::

    [scene]
    name = "fixed_oscillator"            # optional
    bodies = ["oscillator", "free_mass", "stem"]
    contacts = ["oscillator-free_mass", "free_mass-stem"]   # optional
    oscillator = "fixed"
    [parameters]
    u0 = 10e-6
    standoff = 100e-6
    [analysis]
    kind = "attractor"
    depth = 14

``python -m vibrojax scene FILE [--out DIR] [--quick]`` runs one; it writes ``results.json``
and a PNG into the output folder.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

__all__ = [
    "ANALYSES",
    "BODIES",
    "CONTACTS",
    "MODELS",
    "OPTIONS",
    "PARAMETERS",
    "QUICK",
    "ModelSpec",
    "Scene",
    "Window",
    "bouncing_part",
    "build_models",
    "ensemble_rates",
    "ensemble_window",
    "fixed_orbit",
    "load_scene",
    "pick_model",
    "pooled_rate",
    "rod_orbit",
    "rod_rates",
    "run_scene",
    "seed_like_fixed",
    "to_json",
    "uniform_fixed",
]

BODIES = ("oscillator", "free_mass", "stem", "rock")
#: Options of a body: its variants.
BODY_OPTIONS = {"oscillator": ("fixed", "free"), "stem": ("rigid", "elastic")}
CONTACTS = ("oscillator-free_mass", "free_mass-stem", "stem-rock")
ANALYSES = ("time_series", "attractor", "basins", "performance", "sensitivity", "strike")

#: parameter: (owner, variant): the body or contact it belongs to (None: the scene itself) and
#: the variant of that body it needs (None: any).
PARAMETERS: dict[str, tuple[str | None, str | None]] = {
    "u0": ("oscillator", None),
    "frequency": ("oscillator", None),
    "standoff": ("oscillator", "fixed"),
    "mass_ratio": ("oscillator", "free"),
    "preload": ("oscillator", "free"),
    "pinch_rule": ("oscillator", "free"),
    "alpha1": ("oscillator-free_mass", None),
    "alpha2": ("free_mass-stem", None),
    "gravity": (None, None),
    "ball_mass": ("free_mass", None),
    "length": ("stem", "elastic"),
    "area": ("stem", "elastic"),
    "young": ("stem", "elastic"),
    "density": ("stem", "elastic"),
    "n_cells": ("stem", "elastic"),
    "rock_stiffness": ("rock", None),
    "unloading_ratio": ("rock", None),
    "reindex": ("rock", None),
}
_INT_PARAMS = ("n_cells",)
_BOOL_PARAMS = ("reindex",)
_STR_PARAMS = ("pinch_rule",)
#: The ball mass (kg) a rigid model's per-unit-mass rates are multiplied by: RodDrill's default.
DEFAULT_BALL_MASS = 3e-3


class ModelSpec(NamedTuple):
    """What one model contains and can do."""

    name: str  #: the model class's name
    bodies: Mapping[str, str | None]  #: body -> its variant (None: the body has none)
    contacts: frozenset  #: the contacts it resolves
    parameters: tuple  #: the scene parameters it accepts
    analyses: tuple  #: the analyses it supports


_FO_PARAMS = ("u0", "frequency", "standoff", "alpha1", "alpha2", "gravity", "ball_mass")
_FM_PARAMS = ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity",
              "pinch_rule", "ball_mass")
_ROD_PARAMS = ("length", "area", "young", "density", "ball_mass", "rock_stiffness",
               "unloading_ratio", "n_cells", "reindex")
MODELS = (
    ModelSpec("FixedOscillator",
              types.MappingProxyType({"oscillator": "fixed", "free_mass": None, "stem": "rigid"}),
              frozenset(CONTACTS[:2]), _FO_PARAMS,
              ("time_series", "attractor", "basins", "performance", "sensitivity")),
    ModelSpec("FreeMassDrill",
              types.MappingProxyType({"oscillator": "free", "free_mass": None, "stem": "rigid"}),
              frozenset(CONTACTS[:2]), _FM_PARAMS,
              ("time_series", "attractor", "basins", "performance", "sensitivity")),
    ModelSpec("RodDrill",
              types.MappingProxyType({"oscillator": "free", "free_mass": None,
                                      "stem": "elastic", "rock": None}),
              frozenset(CONTACTS), tuple(dict.fromkeys(_FM_PARAMS + _ROD_PARAMS)),
              ("strike", "time_series", "performance")),
)
_SPEC = {m.name: m for m in MODELS}
#: Why a model refuses an analysis (for the message).
_REFUSAL = {
    ("RodDrill", "attractor"): "the rod's state is a wave field, not a point of a "
                               "low-dimensional impact map",
    ("RodDrill", "basins"): "the rod's state is a wave field, not a point of a "
                            "low-dimensional impact map",
    ("RodDrill", "sensitivity"): "the rod model runs host loops over blows and is not "
                                 "differentiable",
}
#: The bodies each analysis needs the scene to name.
NEEDS = {"time_series": ("oscillator", "free_mass"), "attractor": ("oscillator", "free_mass"),
         "basins": ("oscillator", "free_mass"), "performance": ("oscillator", "free_mass"),
         "sensitivity": ("oscillator", "free_mass"), "strike": ("free_mass", "stem", "rock")}

#: Options of each analysis (name: what it is). Defaults depend on the model (`_defaults`).
OPTIONS: dict[str, dict[str, str]] = {
    "time_series": {"t_end": "simulated time (s)",
                    "max_steps": "at most this many map steps",
                    "z0": "initial state just after a ball-plunger contact (SI): (phi, ydot) "
                          "for FixedOscillator, (phi, x, xdot, ydot) otherwise",
                    "coupling": "RodDrill: 'one_way' (the rigid orbit's blows drive the rod) "
                                "or 'two_way' (the rod decides every single-bounce rebound)"},
    "attractor": {"depth": "bisection depth", "points": "Monte Carlo test points per box",
                  "max_escape": "attractors: closed classes leaking at most this per step",
                  "lower": "lower bounds of the non-phase coordinates (SI)",
                  "upper": "upper bounds of the non-phase coordinates (SI)",
                  "seed": "test-point seed"},
    "basins": {"depth": "bisection depth of the full grid", "points": "test points per box",
               "max_escape": "as for attractor", "lower": "as for attractor",
               "upper": "as for attractor", "seed": "test-point seed"},
    "performance": {"orbits": "ensemble size", "steps": "map steps per orbit (after discard)",
                    "discard": "map steps dropped first (rigid models)",
                    "regime": "rigid models: 'bouncing' (each orbit's window ends before the "
                              "ball first comes to rest) or 'all'",
                    "initial": "rigid models: 'seed_like' (the seed's kind of state, random "
                               "phase, height, small speeds) or 'uniform' (FixedOscillator: "
                               "uniform on its grid)",
                    "coupling": "RodDrill: 'both', 'one_way' or 'two_way'",
                    "seed": "seed of the initial states"},
    "sensitivity": {"depth": "bisection depth of the covering", "points": "test points per box",
                    "max_escape": "as for attractor", "lower": "as for attractor",
                    "upper": "as for attractor", "seed": "test-point seed",
                    "smoothing": "kick standard deviation in box widths",
                    "observable": "'energy_rate', 'impulse_rate' or 'impact_rate'",
                    "wrt": "the parameters to differentiate with respect to",
                    "attractor": "'largest' (most boxes) or an index into the attractors",
                    "halo": "boxes added around the attractor, in box widths (default 2)",
                    "check": "also central differences of the average (2 runs per parameter)",
                    "fd_step": "relative step of those differences",
                    "parameter_smoothing": "relative std of the parameter noise of the "
                                           "randomized gradient (FreeMassDrill default 0.05; "
                                           "0: the pathwise gradient, FixedOscillator's "
                                           "default)"},
    "strike": {"v0": "impact speed (m/s)", "duration": "simulated time (s); default 40 L/c"},
}
#: Sizes ``quick`` caps an analysis at (per option; the smaller of this and the scene's).
QUICK = {"depth": 10, "points": 8, "orbits": 16, "steps": 100, "discard": 100,
         "max_steps": 2000, "t_end": 0.02}
_QUICK_BY_MODEL = {("RodDrill", "orbits"): 2, ("RodDrill", "steps"): 20,
                   ("FreeMassDrill", "depth"): 8, ("RodDrill", "t_end"): 0.01}
OBSERVABLE_NAMES = ("energy_rate", "impulse_rate", "impact_rate")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene (frozen). Build it with :func:`load_scene`."""

    name: str  #: a label (the file's stem by default)
    bodies: tuple  #: the named bodies
    contacts: tuple  #: the named contacts (canonical order)
    options: Mapping[str, str]  #: body options as given (``oscillator``, ``stem``)
    parameters: Mapping[str, Any]  #: the parameters as given (SI)
    analysis: str  #: the analysis to run
    settings: Mapping[str, Any]  #: the analysis options as given
    model: str  #: the picked model's name
    reason: str  #: why it was picked
    source: str | None = None  #: the file it came from


# ------------------------------------------------------------------------------- loading


def _canonical_contact(c: Any) -> str:
    if not isinstance(c, str):
        raise ValueError(f"scene: contact {c!r} is not a string; known contacts: {CONTACTS}")
    parts = c.split("-")
    if len(parts) == 2:
        for known in CONTACTS:
            a, b = known.split("-")
            if set(parts) == {a, b}:
                return known
    raise ValueError(f"scene: unknown contact {c!r}; known contacts: {', '.join(CONTACTS)}")


def _toml():
    """The TOML reader: ``tomllib`` (Python >= 3.11) or its backport ``tomli``."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            raise ValueError("scene: reading TOML on Python 3.10 needs the package 'tomli' "
                             "(or pass the scene as a dict)") from None
    return tomllib


def _as_tables(src: Any) -> tuple[dict, str | None, str]:
    if isinstance(src, Scene):
        raise TypeError("already a Scene")
    if isinstance(src, (str, Path)):
        path = Path(src)
        if not path.is_file():
            raise ValueError(f"scene: no such file: {path}")
        toml = _toml()
        try:
            data = toml.loads(path.read_text())
        except toml.TOMLDecodeError as e:
            raise ValueError(f"scene: {path} is not valid TOML: {e}") from None
        return data, str(path), path.stem
    if isinstance(src, Mapping):
        return dict(src), None, "scene"
    raise ValueError(f"scene: expected a TOML path or a dict, got {type(src).__name__}")


def _check_keys(table: Mapping, allowed, what: str) -> None:
    for k in table:
        if k not in allowed:
            raise ValueError(f"scene: unknown {what} {k!r}; allowed: {', '.join(allowed)}")


def _parameter_value(name: str, v: Any) -> Any:
    if name in _BOOL_PARAMS:
        if not isinstance(v, bool):
            raise ValueError(f"scene: parameter {name} = {v!r} must be true or false")
        return v
    if name in _STR_PARAMS:
        if not isinstance(v, str):
            raise ValueError(f"scene: parameter {name} = {v!r} must be a string")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"scene: parameter {name} = {v!r} must be a number")
    if name in _INT_PARAMS:
        if int(v) != v:
            raise ValueError(f"scene: parameter {name} = {v!r} must be an integer")
        return int(v)
    return float(v)


def _contains(spec: ModelSpec, variants: Mapping[str, str | None], contacts) -> bool:
    for body, var in variants.items():
        if body not in spec.bodies:
            return False
        if var is not None and spec.bodies[body] != var:
            return False
    return set(contacts) <= spec.contacts


def _describe(variants: Mapping[str, str | None], contacts) -> str:
    b = ", ".join(f"{k} ({v})" if v else k for k, v in variants.items())
    return f"{b}; contacts {', '.join(contacts)}" if contacts else b


def _pick(bodies: tuple, options: Mapping[str, str], contacts: tuple,
          parameters: Mapping[str, Any]) -> tuple[ModelSpec, str]:
    """The simplest model containing the scene, and the reason (see the module docstring)."""
    variants: dict[str, str | None] = {b: options.get(b) for b in bodies}
    implied: dict[str, tuple[str, str]] = {}  # body -> (variant, parameter)
    for name in parameters:
        if name not in PARAMETERS:
            continue  # refused after the pick, with the picked model's list
        owner, need = PARAMETERS[name]
        if owner is None:
            continue
        if owner in CONTACTS:
            if owner not in contacts:
                raise ValueError(f"scene: parameter {name!r} belongs to the contact {owner!r}, "
                                 f"which the scene does not name (contacts: "
                                 f"{', '.join(contacts) or 'none'})")
            continue
        if owner not in bodies:
            raise ValueError(f"scene: parameter {name!r} belongs to the body {owner!r}, which "
                             f"the scene does not name (bodies: {', '.join(bodies)})")
        if need is None:
            continue
        stated = options.get(owner)
        if stated is not None and stated != need:
            raise ValueError(f"scene: parameter {name!r} needs {owner} = {need!r}, but the "
                             f"scene says {owner} = {stated!r}")
        if owner in implied and implied[owner][0] != need:
            other = implied[owner][1]
            raise ValueError(f"scene: parameters {other!r} and {name!r} need different "
                             f"{owner}s ({implied[owner][0]!r} and {need!r})")
        implied.setdefault(owner, (need, name))
        variants[owner] = need
    for spec in MODELS:
        if _contains(spec, variants, contacts):
            why = f"the simplest that contains {_describe(variants, contacts)}"
            refined = [f"{p} needs {b} = {v!r}" for b, (v, p) in implied.items()
                       if options.get(b) is None]
            if refined:
                why += "; " + ", ".join(refined)
            return spec, why
    have = "; ".join(f"{m.name}: {_describe(m.bodies, sorted(m.contacts))}" for m in MODELS)
    raise ValueError(f"scene: no model contains {_describe(variants, contacts)} (the models "
                     f"contain {have})")


def load_scene(src: Any) -> Scene:
    """Read and validate a scene: a TOML file's path, a dict of the same nesting, or a Scene.

    Checks every name (bodies, contacts, options, parameters, analysis and its options),
    picks the model (:func:`pick_model`) and checks that it supports the analysis; any
    failure is a ValueError naming the offending item.
    """
    if isinstance(src, Scene):
        return src
    data, source, stem = _as_tables(src)
    _check_keys(data, ("scene", "parameters", "analysis"), "table")
    sc = data.get("scene")
    if not isinstance(sc, Mapping):
        raise ValueError("scene: missing the [scene] table (bodies, contacts, options)")
    _check_keys(sc, ("name", "description", "bodies", "contacts", *BODY_OPTIONS), "scene key")
    bodies = sc.get("bodies")
    if not isinstance(bodies, list) or not bodies:
        raise ValueError("scene: 'bodies' must be a non-empty list of body names; known "
                         f"bodies: {', '.join(BODIES)}")
    for b in bodies:
        if b not in BODIES:
            raise ValueError(f"scene: unknown body {b!r}; known bodies: {', '.join(BODIES)}")
    bodies_t = tuple(b for b in BODIES if b in bodies)
    options = {}
    for body, allowed in BODY_OPTIONS.items():
        if body in sc:
            v = sc[body]
            if v not in allowed:
                raise ValueError(f"scene: unknown option {body} = {v!r}; allowed: "
                                 f"{', '.join(repr(a) for a in allowed)}")
            if body not in bodies_t:
                raise ValueError(f"scene: option {body} = {v!r} for the body {body!r}, which "
                                 "the scene does not name")
            options[body] = v
    if "contacts" in sc:
        if not isinstance(sc["contacts"], list):
            raise ValueError("scene: 'contacts' must be a list of contact names")
        given = [_canonical_contact(c) for c in sc["contacts"]]
        for c in given:
            for b in c.split("-"):
                if b not in bodies_t:
                    raise ValueError(f"scene: contact {c!r} joins the body {b!r}, which the "
                                     "scene does not name")
        contacts = tuple(c for c in CONTACTS if c in given)
    else:
        contacts = tuple(c for c in CONTACTS if all(b in bodies_t for b in c.split("-")))
    params_in = data.get("parameters", {})
    if not isinstance(params_in, Mapping):
        raise ValueError("scene: [parameters] must be a table")
    spec, reason = _pick(bodies_t, options, contacts, params_in)
    unknown = [k for k in params_in if k not in spec.parameters]
    if unknown:
        raise ValueError(f"scene: unknown parameter {unknown[0]!r} for {spec.name}; allowed: "
                         f"{', '.join(spec.parameters)}")
    params = {k: _parameter_value(k, v) for k, v in params_in.items()}
    an = data.get("analysis")
    if not isinstance(an, Mapping) or "kind" not in an:
        raise ValueError(f"scene: missing the [analysis] table with kind = one of "
                         f"{', '.join(ANALYSES)}")
    kind = an["kind"]
    if kind not in ANALYSES:
        raise ValueError(f"scene: unknown analysis {kind!r}; known analyses: "
                         f"{', '.join(ANALYSES)}")
    if kind not in spec.analyses:
        why = _REFUSAL.get((spec.name, kind), f"{spec.name} has no {kind!r} analysis")
        raise ValueError(f"scene: analysis {kind!r} is not supported by {spec.name} ({why}); "
                         f"{spec.name} supports {', '.join(spec.analyses)}")
    for b in NEEDS[kind]:
        if b not in bodies_t:
            raise ValueError(f"scene: analysis {kind!r} needs the body {b!r}, which the scene "
                             "does not name")
    settings = {k: v for k, v in an.items() if k != "kind"}
    _check_keys(settings, tuple(OPTIONS[kind]), f"option of analysis {kind!r}")
    _check_settings(spec.name, kind, settings)
    name = sc.get("name", stem)
    return Scene(name=str(name), bodies=bodies_t, contacts=contacts,
                 options=types.MappingProxyType(options),
                 parameters=types.MappingProxyType(params), analysis=kind,
                 settings=types.MappingProxyType(settings), model=spec.name, reason=reason,
                 source=source)


def _check_settings(model: str, kind: str, s: Mapping[str, Any]) -> None:
    """ValueError naming an analysis option whose value is not allowed."""
    def num(k, lo=None, integer=False):
        v = s.get(k)
        if v is None:
            return
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (not integer or int(v) == v) and (lo is None or v >= lo)
        if not ok:
            kind_ = "an integer" if integer else "a finite number"
            raise ValueError(f"scene: analysis option {k} = {v!r} must be {kind_}"
                             + (f" >= {lo}" if lo is not None else ""))

    for k in ("depth", "points", "orbits", "steps", "max_steps"):
        num(k, 1, True)
    for k in ("discard", "seed", "halo"):
        num(k, 0, True)
    num("parameter_smoothing", 0.0)
    for k in ("t_end", "v0", "duration", "smoothing", "fd_step"):
        num(k, 0.0)
        if k in s and not s[k] > 0:
            raise ValueError(f"scene: analysis option {k} = {s[k]!r} must be > 0")
    num("max_escape", 0.0)
    if "max_escape" in s and not s["max_escape"] < 1:
        raise ValueError(f"scene: analysis option max_escape = {s['max_escape']!r} must be < 1")
    choices = {"coupling": ("one_way", "two_way") + (("both",) if kind == "performance" else ()),
               "regime": ("bouncing", "all"), "initial": ("seed_like", "uniform"),
               "observable": OBSERVABLE_NAMES}
    for k, allowed in choices.items():
        if k in s and s[k] not in allowed:
            raise ValueError(f"scene: analysis option {k} = {s[k]!r}; allowed: "
                             f"{', '.join(repr(a) for a in allowed)}")
    if "coupling" in s and model != "RodDrill":
        raise ValueError(f"scene: analysis option 'coupling' applies to RodDrill, not {model}")
    for k in ("regime", "initial", "discard"):
        if k in s and model == "RodDrill":
            raise ValueError(f"scene: analysis option {k!r} applies to the rigid models, not "
                             "RodDrill")
    if s.get("initial") == "uniform" and model != "FixedOscillator":
        raise ValueError("scene: analysis option initial = 'uniform' applies to "
                         "FixedOscillator (its grid holds every attractor)")
    dim = 1 if model == "FixedOscillator" else 3
    for k in ("lower", "upper"):
        if k in s:
            v = s[k]
            if not (isinstance(v, list) and len(v) == dim
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise ValueError(f"scene: analysis option {k} must be a list of {dim} numbers "
                                 f"for {model}, got {v!r}")
    if "z0" in s:
        n = 2 if model == "FixedOscillator" else 4
        v = s["z0"]
        if not (isinstance(v, list) and len(v) == n
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise ValueError(f"scene: analysis option z0 must be a list of {n} numbers for "
                             f"{model}, got {v!r}")
    if "wrt" in s:
        v = s["wrt"]
        allowed = _differentiable(model)
        if not isinstance(v, list) or not v:
            raise ValueError("scene: analysis option wrt must be a non-empty list of "
                             f"parameters; allowed: {', '.join(allowed)}")
        for p in v:
            if p not in allowed:
                raise ValueError(f"scene: analysis option wrt names {p!r}, not a "
                                 f"differentiable parameter of {model}; allowed: "
                                 f"{', '.join(allowed)}")
    if "attractor" in s:
        v = s["attractor"]
        if not (v == "largest" or (isinstance(v, int) and not isinstance(v, bool) and v >= 0)):
            raise ValueError(f"scene: analysis option attractor = {v!r} must be 'largest' or "
                             "an index >= 0")
    if "check" in s and not isinstance(s["check"], bool):
        raise ValueError(f"scene: analysis option check = {s['check']!r} must be true/false")


def _differentiable(model: str) -> tuple:
    if model == "FixedOscillator":
        return ("u0", "frequency", "standoff", "alpha1", "alpha2", "gravity")
    return ("u0", "frequency", "mass_ratio", "alpha1", "alpha2", "preload", "gravity")


def pick_model(scene: Any) -> tuple[type, str]:
    """(model class, reason): the simplest model that contains what the scene names.

    ``scene``: a :class:`Scene` or anything :func:`load_scene` reads. The classes are
    `vibrojax.FixedOscillator`, `vibrojax.FreeMassDrill`, `vibrojax.RodDrill` (the last run
    coupled with a FreeMassDrill of the scene's oscillator parameters).
    """
    from .models import FixedOscillator, FreeMassDrill, RodDrill

    sc = load_scene(scene)
    cls = {"FixedOscillator": FixedOscillator, "FreeMassDrill": FreeMassDrill,
           "RodDrill": RodDrill}[sc.model]
    return cls, sc.reason


def build_models(scene: Any) -> dict[str, Any]:
    """The scene's model objects with its parameters (the rest at the models' defaults).

    Returns ``{"model": ..., "ball_mass": m}``; for RodDrill also ``"drill"``, the
    FreeMassDrill that drives the rod. A parameter outside its model's range raises the
    model's own ValueError (it names the field)."""
    from .models import FixedOscillator, FreeMassDrill, RodDrill

    sc = load_scene(scene)
    p = dict(sc.parameters)
    m = p.pop("ball_mass", DEFAULT_BALL_MASS)
    if sc.model == "FixedOscillator":
        return {"model": FixedOscillator(**p), "ball_mass": m}
    fm = {k: v for k, v in p.items() if k in _FM_PARAMS}
    if sc.model == "FreeMassDrill":
        return {"model": FreeMassDrill(**fm), "ball_mass": m}
    rod = {k: v for k, v in p.items() if k in _ROD_PARAMS}
    rod.setdefault("n_cells", 200)
    return {"model": RodDrill(ball_mass=m, **rod), "drill": FreeMassDrill(**fm), "ball_mass": m}


# ------------------------------------------------------------------------------- statistics


def _mean_ci(x) -> dict:
    """Mean of per-orbit values with a 95 % Student-t interval."""
    from scipy import stats

    x = np.asarray([v for v in np.ravel(x) if np.isfinite(v)], np.float64)
    if x.size == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    m = float(x.mean())
    if x.size < 2:
        return {"mean": m, "ci95": [None, None], "n": int(x.size)}
    h = float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return {"mean": m, "ci95": [m - h, m + h], "n": int(x.size)}


def pooled_rate(q, T) -> dict:
    """Pooled rate Σq/ΣT over orbits with T > 0 and its 95 % interval (delta method, each orbit
    one sample, as `vibrojax.measures.pool`)."""
    q, T = np.asarray(q, np.float64), np.asarray(T, np.float64)
    keep = T > 0
    q, T = q[keep], T[keep]
    n = int(T.size)
    if n == 0:
        return {"value": None, "ci95": [None, None], "orbits": 0}
    R = float(q.sum() / T.sum())
    if n < 2:
        return {"value": R, "ci95": [None, None], "orbits": n}
    var = float(((q - R * T) ** 2).sum() / (n - 1) * n / T.sum() ** 2)
    h = 1.96 * math.sqrt(var)
    return {"value": R, "ci95": [R - h, R + h], "orbits": n}


def _wilson(k: int, n: int, z: float = 1.96) -> list:
    """95 % Wilson score interval of a binomial fraction k/n."""
    if n == 0:
        return [None, None]
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return [mid - half, mid + half]


def to_json(v):
    """JSON-safe values: non-finite floats as null, numpy values as Python ones."""
    if isinstance(v, Mapping):
        return {str(k): to_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_json(x) for x in v]
    if isinstance(v, np.ndarray):
        return to_json(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    return v


# ------------------------------------------------------------------------------- ensembles


class Window(NamedTuple):
    """Per-orbit sums over the averaging window of an ensemble (rigid models; SI, per unit
    ball mass). The window of an orbit starts after ``discard`` steps and ends after
    ``steps`` more, or before the step that stops it (the ball comes to rest, in the
    bouncing regime; a failed or absorbing step)."""

    time: np.ndarray  #: (n,) window duration (s)
    steps: np.ndarray  #: (n,) map steps (ball-plunger contacts) in it
    impulse: np.ndarray  #: (n,) deflector impulse (m/s)
    energy: np.ndarray  #: (n,) deflector energy (J/kg)
    hits: np.ndarray  #: (n,) explicit deflector impacts
    plunger_impulse: np.ndarray  #: (n,) plunger impulse on the ball (FixedOscillator; else 0)
    rested: np.ndarray  #: (n,) the ball came to rest (the orbit stopped there)
    failed: np.ndarray  #: (n,) a step ended BUDGET or INVALID (the orbit stopped there)
    momentum_residual: np.ndarray  #: (n,) momentum balance over the window, relative
    seconds: float  #: wall time of the loop


def _fixed_step(model, regime: str):
    from .models import fixed_oscillator as fo
    from .models.free_mass import Status

    del regime  # the ball's rest is for ever: both regimes stop there

    def step(z):
        zn, info = fo.impact_map(model, z)
        st = np.asarray(info.status)
        q = {"time": info.flight_time, "impulse": info.deflector_impulse,
             "energy": info.deflector_energy, "hits": info.deflector_hits,
             "plunger_impulse": info.plunger_impulse}
        q = {k: np.asarray(v, np.float64) for k, v in q.items()}
        return (np.asarray(zn, np.float64), q, st == int(Status.STUCK),
                np.isin(st, [int(Status.BUDGET), int(Status.INVALID)]))
    return step


def _free_step(model, regime: str):
    from .models.free_mass import Status, impact_map

    rest_codes = [int(Status.STUCK)]
    if regime == "bouncing":
        rest_codes += [int(Status.PINCH), int(Status.LANDED)]

    def step(z):
        zn, info = impact_map(model, z)
        st = np.asarray(info.status)
        q = {"time": info.flight_time, "impulse": info.deflector_impulse,
             "energy": info.deflector_energy, "hits": info.deflector_hits}
        q = {k: np.asarray(v, np.float64) for k, v in q.items()}
        q["plunger_impulse"] = np.zeros_like(q["time"])
        rest = np.isin(st, rest_codes)
        if regime == "bouncing":
            rest |= np.isfinite(np.asarray(info.rest_time))
            rest |= np.isfinite(np.asarray(info.pinch_time))
        return (np.asarray(zn, np.float64), q, rest,
                np.isin(st, [int(Status.BUDGET), int(Status.INVALID)]))
    return step


def _momentum(model, z: np.ndarray) -> np.ndarray:
    """The momentum of physics.md's identity per unit ball mass: ẏ + μẋ (free oscillator),
    ẏ (fixed oscillator)."""
    if z.shape[-1] == 2:
        return z[:, 1]
    return z[:, 3] + float(model.mass_ratio) * z[:, 2]


def _momentum_rate(model, z: np.ndarray) -> float:
    """The constant force per unit ball mass in the momentum balance: (1 + μ)g + μF_A/M
    (physics.md, "An exact identity"); g for the fixed oscillator, whose plunger impulse is
    counted separately."""
    if z.shape[-1] == 2:
        return float(model.gravity)
    mu = float(model.mass_ratio)
    return (1 + mu) * float(model.gravity) + mu * float(model.preload)


def ensemble_window(model, z0, steps: int, discard: int = 0, regime: str = "bouncing"
                    ) -> Window:
    """Iterate a rigid model's batched impact map from the states ``z0`` (n, 2 or 4) and sum
    the drilling quantities over each orbit's window (see :class:`Window`).

    The momentum residual of an orbit is ``Σ impulses − F T − [P]`` over its window, relative
    to ``Σ impulses``, with ``P`` and ``F`` of physics.md's identity (free oscillator:
    P = ẏ + μẋ, F = (1 + μ)g + μF_A/M; fixed oscillator: the ball alone, P = ẏ, F = g, the
    plunger's impulse added to the deflector's). It is zero to rounding for a correct map.
    """
    from .models import FixedOscillator

    z = np.array(z0, np.float64)
    fixed = isinstance(model, FixedOscillator)
    step = (_fixed_step if fixed else _free_step)(model, regime)
    n = len(z)
    sums = {k: np.zeros(n) for k in ("time", "steps", "impulse", "energy", "hits",
                                     "plunger_impulse")}
    active = np.ones(n, bool)
    rested = np.zeros(n, bool)
    failed = np.zeros(n, bool)
    p_start = _momentum(model, z)
    t0 = time.perf_counter()
    for i in range(discard + steps):
        if i == discard:
            p_start = _momentum(model, z)
        zn, q, rest, fail = step(z)
        stop = rest | fail
        take = active & ~stop
        if i >= discard:
            for k in ("time", "impulse", "energy", "hits", "plunger_impulse"):
                sums[k] += np.where(take, q[k], 0.0)
            sums["steps"] += take
        rested |= active & rest & ~fail
        failed |= active & fail
        active &= ~stop
        z = np.where(active[:, None], zn, z)
        if not active.any():
            break
    seconds = time.perf_counter() - t0
    force = _momentum_rate(model, z)
    total = sums["impulse"] + sums["plunger_impulse"]
    resid = total - force * sums["time"] - (_momentum(model, z) - p_start)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(sums["time"] > 0, np.abs(resid) / np.maximum(np.abs(total), 1e-300),
                       np.nan)
    return Window(sums["time"], sums["steps"], sums["impulse"], sums["energy"], sums["hits"],
                  sums["plunger_impulse"], rested, failed, rel, seconds)


def ensemble_rates(w: Window, ball_mass: float) -> dict:
    """The ensemble's drilling rates with 95 % intervals (ratio of sums over orbits):
    plunger impacts per second, deflector impulse rate (N per kg of ball and N), energy
    rate (W/kg and W), deflector impacts per second; plus the window's bookkeeping."""
    out = {
        "impact_rate_per_s": pooled_rate(w.steps, w.time),
        "impulse_rate_N_per_kg": pooled_rate(w.impulse, w.time),
        "energy_rate_W_per_kg": pooled_rate(w.energy, w.time),
        "deflector_hit_rate_per_s": pooled_rate(w.hits, w.time),
    }
    for key, per_kg in (("impulse_rate_N", "impulse_rate_N_per_kg"),
                        ("energy_rate_W", "energy_rate_W_per_kg")):
        r = out[per_kg]
        out[key] = {"value": None if r["value"] is None else r["value"] * ball_mass,
                    "ci95": [None if c is None else c * ball_mass for c in r["ci95"]],
                    "orbits": r["orbits"]}
    if np.any(w.plunger_impulse != 0):
        out["plunger_impulse_rate_N_per_kg"] = pooled_rate(w.plunger_impulse, w.time)
    n = len(w.time)
    k = int(w.rested.sum())
    out["orbits"] = n
    out["rested_fraction"] = {"value": k / n, "ci95": _wilson(k, n)}
    out["failed_orbits"] = int(w.failed.sum())
    out["mean_window_s"] = float(w.time.mean())
    out["mean_window_steps"] = float(w.steps.mean())
    res = w.momentum_residual[np.isfinite(w.momentum_residual)]
    out["momentum_residual_max"] = float(res.max()) if res.size else None
    out["loop_seconds"] = w.seconds
    return out


def seed_like_fixed(model, n: int, seed: int = 0, speed: float = 0.01) -> np.ndarray:
    """``n`` states (φ, ẏ⁺) of the fixed oscillator of the seed's kind: φ uniform in [0, π]
    (the tip moving up), ẏ⁺ uniform in ±``speed``, capped at the tip's velocity u0Ω sin φ
    (valid post-contact states). The analogue of `vibrojax.transient.seed_like_states`."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, math.pi, n)
    v = rng.uniform(-speed, speed, n)
    return np.stack([ph, np.minimum(v, float(model.u0) * float(model.omega) * np.sin(ph))], -1)


def uniform_fixed(model, grid, n: int, seed: int = 0) -> np.ndarray:
    """``n`` states drawn uniformly from the admissible part (ẏ ≤ u0Ω sin φ) of ``grid``."""
    rng = np.random.default_rng(seed)
    w = float(model.u0) * float(model.omega)
    out = np.zeros((0, 2))
    while len(out) < n:
        z = rng.uniform(grid.lower, grid.upper, (2 * n + 16, 2))
        out = np.concatenate([out, z[z[:, 1] <= w * np.sin(z[:, 0])]])
    return out[:n]


# ------------------------------------------------------------------------------- running


def _defaults(model: str, kind: str) -> dict[str, Any]:
    fixed = model == "FixedOscillator"
    rod = model == "RodDrill"
    if kind == "time_series":
        return {"t_end": 0.02 if rod else 0.055, "max_steps": 200_000,
                "z0": [0.0, -1e-3] if fixed else [0.0, 1e-3, 0.0, -1e-3],
                **({"coupling": "two_way"} if rod else {})}
    if kind in ("attractor", "basins", "sensitivity"):
        d = {"depth": (14 if fixed else 12) if kind != "sensitivity" else (14 if fixed else 10),
             "points": 16, "max_escape": 0.0 if fixed else 0.01, "seed": 0}
        if kind == "sensitivity":
            d.update(smoothing=0.5, observable="energy_rate",
                     wrt=list(_differentiable(model)[:5] if fixed else
                              ("u0", "frequency", "alpha1", "alpha2")),
                     attractor="largest", halo=2, check=False, fd_step=1e-4,
                     # the drill's map jumps at grazing: its pathwise gradient is wrong
                     # (vibrojax.response, "Maps that jump"); the period-1 motion of the
                     # fixed oscillator stays clear of grazing
                     parameter_smoothing=0.0 if fixed else 0.05)
        return d
    if kind == "performance":
        if rod:
            return {"orbits": 8, "steps": 200, "coupling": "both", "seed": 1}
        return {"orbits": 256 if fixed else 64, "steps": 2000, "discard": 0,
                "regime": "bouncing", "initial": "seed_like", "seed": 1}
    if kind == "strike":
        return {"v0": 1.0, "duration": None}
    raise KeyError(kind)


def _settings(sc: Scene, quick: bool) -> dict[str, Any]:
    s = {**_defaults(sc.model, sc.analysis), **sc.settings}
    if quick:
        for k, cap in QUICK.items():
            cap = _QUICK_BY_MODEL.get((sc.model, k), cap)
            if s.get(k) is not None:
                s[k] = min(s[k], cap)
        if sc.analysis == "sensitivity":
            s["wrt"] = list(s["wrt"])[:2]
    return s


def run_scene(scene: Any, out_dir: str | Path, *, quick: bool = False,
              verbose: bool = True) -> dict:
    """Run a scene: pick the model (printed: ``model: <name> (<reason>)``), run the analysis,
    write ``results.json`` and ``<analysis>.png`` under ``out_dir``, return the results.

    ``quick`` caps the sizes at :data:`QUICK` (tests, smoke runs; a sensitivity then
    differentiates with respect to the first two of ``wrt`` only). Results are float64: the
    function enables ``jax_enable_x64`` if it is not on.
    """

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")
    sc = load_scene(scene)
    if verbose:
        print(f"model: {sc.model} ({sc.reason})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = _settings(sc, quick)
    built = build_models(sc)
    t0 = time.perf_counter()
    runner = _RUNNERS[(sc.model, sc.analysis)]
    png = out / f"{sc.analysis}.png"
    results = runner(built, s, png)
    res = {
        "scene": sc.name, "source": sc.source, "model": sc.model, "reason": sc.reason,
        "bodies": list(sc.bodies), "contacts": list(sc.contacts), "options": dict(sc.options),
        "analysis": sc.analysis, "settings": s, "quick": quick,
        "parameters": built["model"].to_dict(),
        **({"drill": built["drill"].to_dict()} if "drill" in built else {}),
        "ball_mass_kg": built["ball_mass"], "results": results,
        "seconds": time.perf_counter() - t0,
        "files": [str(out / "results.json")] + ([str(png)] if png.exists() else []),
    }
    res = to_json(res)
    (out / "results.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


# --------------------------------------------------------------------------- grids and maps


def _grid(model, s: Mapping[str, Any]):
    from . import drill_analysis as da
    from .boxes import BoxGrid
    from .models import FixedOscillator
    from .models import fixed_oscillator as fo

    if isinstance(model, FixedOscillator):
        g = fo.default_grid(model)
        lo = s.get("lower", [g.lower[1]])
        hi = s.get("upper", [g.upper[1]])
        return BoxGrid([0.0, *lo], [2 * math.pi, *hi], periodic=[True, False])
    return da.drill_grid(s.get("lower"), s.get("upper"))


@functools.lru_cache(maxsize=16)
def _box_map(model, absorb_landing: bool = False):
    """The model's batched box map, one per (equal) model: scenes of one model in a process
    share its compiled kernels."""
    from . import drill_analysis as da
    from .models import FixedOscillator
    from .models import fixed_oscillator as fo

    if isinstance(model, FixedOscillator):
        return fo.box_map(model)
    return da.box_map(model, absorb_landing=absorb_landing)


def _rates_under(T, mu) -> dict:
    """Per-time rates of a box measure: E[q]/E[flight time] (physics.md)."""
    tau = T.mean("flight_time", mu)
    out = {"mean_flight_time_s": tau, "impact_rate_per_s": 1.0 / tau,
           "impulse_rate_N_per_kg": T.mean("deflector_impulse", mu) / tau,
           "energy_rate_W_per_kg": T.mean("deflector_energy", mu) / tau,
           "deflector_hit_rate_per_s": T.mean("deflector_hits", mu) / tau}
    if "momentum_in" in T.observables:
        out["momentum_in_out_rate"] = (T.mean("momentum_out", mu)
                                       - T.mean("momentum_in", mu)) / tau
    return out


def _labels(model) -> list[str]:
    from . import drill_analysis as da
    from .models import FixedOscillator

    if isinstance(model, FixedOscillator):
        return ["phase φ (rad)", "ẏ⁺ (m/s)"]
    return list(da.LABELS)


# ------------------------------------------------------------------------------ analyses


def _attractor(built, s, png):
    import matplotlib.pyplot as plt

    from . import plot as vplot
    from .setoriented import relative_attractor
    from .transfer import attractors, invariant_measure, transition_matrix

    model = built["model"]
    grid = _grid(model, s)
    f = _box_map(model)
    from .boxes import MonteCarlo

    pts = MonteCarlo(int(s["points"]), seed=int(s["seed"]))
    t = time.perf_counter()
    cover = relative_attractor(f, grid, int(s["depth"]), pts, progress=False)
    t_cover = time.perf_counter() - t
    T = transition_matrix(f, cover, pts, progress=False)
    atts = attractors(T, float(s["max_escape"]))
    rows, mu_all = [], np.zeros(len(cover))
    for a in atts:
        mu = invariant_measure(T, a)
        mu_all += mu
        r = {"boxes": len(a), **_rates_under(T, mu)}
        # chatter at the tip: steps of under 1 % of a period that never reach the stem
        r["chatter"] = bool(r["deflector_hit_rate_per_s"] == 0
                            and r["mean_flight_time_s"] < 0.01 / float(model.frequency))
        rows.append(r)
    dims = (0, 1) if grid.ndim == 2 else (3, 2)
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.8))
    labels = _labels(model)
    vplot.projection_2d(cover, dims, labels=labels, ax=axs[0],
                        title=f"covering, depth {cover.depth}: {len(cover)} boxes")
    if atts:
        vplot.projection_2d(cover, dims, weights=mu_all, labels=labels, ax=axs[1],
                            title=f"invariant measures of {len(atts)} attractor(s)",
                            colorbar_label="density")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return {"grid": grid.to_dict(), "boxes": len(cover), "volume_fraction":
            len(cover) / 2 ** int(s["depth"]), "covering_seconds": t_cover,
            "attractors": rows, "test_points_per_box": int(s["points"])}


def _basins(built, s, png):
    from . import plot as vplot
    from .boxes import BoxSet, MonteCarlo
    from .transfer import attractors, basins, invariant_measure, transition_matrix

    model = built["model"]
    grid = _grid(model, s)
    f = _box_map(model)
    full = BoxSet.full(grid, int(s["depth"]))
    pts = MonteCarlo(int(s["points"]), seed=int(s["seed"]))
    T = transition_matrix(f, full, pts, progress=False)
    atts = attractors(T, float(s["max_escape"]))
    prob = basins(T, atts) if atts else np.zeros((len(full), 0))
    # fractions over the boxes whose centre is an admissible state
    ok = np.asarray(f.admissible(np.asarray(full.centers())))
    w = ok / max(ok.sum(), 1)
    frac = prob.T @ w if atts else np.zeros(0)
    rows = []
    for a, fr in zip(atts, frac, strict=True):
        mu = invariant_measure(T, a)
        r = {"boxes": len(a), "basin_fraction": float(fr), **_rates_under(T, mu)}
        r["chatter"] = bool(r["deflector_hit_rate_per_s"] == 0
                            and r["mean_flight_time_s"] < 0.01 / float(model.frequency))
        rows.append(r)
    vplot.basin_figure(full, prob, frac, (0, 1) if grid.ndim == 2 else (3, 2), _labels(model),
                       png)
    escape = float(1.0 - frac.sum())
    return {"grid": grid.to_dict(), "boxes": len(full), "admissible_boxes": int(ok.sum()),
            "attractors": rows, "fractions": [float(x) for x in frac],
            "escape_fraction": escape,
            "escape_means": "the ball comes to rest on the deflector for ever (STUCK), or the "
                            "orbit leaves the grid" if grid.ndim == 2 else
                            "the orbit leaves the grid Q, or a step is unresolved"}


def _performance_rigid(built, s, png):
    import matplotlib.pyplot as plt

    from .models import FixedOscillator
    from .transient import seed_like_states

    model = built["model"]
    n = int(s["orbits"])
    if isinstance(model, FixedOscillator):
        z0 = (uniform_fixed(model, _grid(model, {}), n, int(s["seed"]))
              if s["initial"] == "uniform" else seed_like_fixed(model, n, int(s["seed"])))
    else:
        z0 = seed_like_states(n, seed=int(s["seed"]), model=model)
    w = ensemble_window(model, z0, int(s["steps"]), int(s["discard"]), s["regime"])
    rates = ensemble_rates(w, built["ball_mass"])
    fig, axs = plt.subplots(1, 3, figsize=(13, 4))
    keep = w.time > 0
    for ax, (q, lab) in zip(axs, ((w.steps, "plunger impacts per s"),
                                  (w.impulse, "impulse rate (N/kg)"),
                                  (w.energy, "energy rate (W/kg)")), strict=True):
        ax.hist(q[keep] / w.time[keep], bins=min(30, max(5, int(keep.sum()) // 4)), color="C0")
        key = {"plunger impacts per s": "impact_rate_per_s",
               "impulse rate (N/kg)": "impulse_rate_N_per_kg",
               "energy rate (W/kg)": "energy_rate_W_per_kg"}[lab]
        r = rates[key]
        if r["value"] is not None:
            ax.axvline(r["value"], color="k", lw=1.2, label="pooled")
            if r["ci95"][0] is not None:
                ax.axvspan(*r["ci95"], color="k", alpha=0.15, label="95 % CI")
        ax.set_xlabel(lab)
        ax.set_ylabel("orbits")
        ax.legend(fontsize=7)
    fig.suptitle(f"{type(model).__name__}: {n} orbits, window {s['regime']}, "
                 f"{int(s['steps'])} steps after {int(s['discard'])}", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return rates


def bouncing_part(orbit):
    """The orbit up to the step in which the ball first comes to rest (a rest, a pinch or a
    landing), as in experiments/rod_drill.py: the hopping regime is not made of blows."""

    from .models.free_mass import Status
    from .simulate import Orbit

    info = orbit.info
    rest = (np.isfinite(np.asarray(info.rest_time)) | np.isfinite(np.asarray(info.pinch_time))
            | np.isin(np.asarray(info.status), [int(Status.PINCH), int(Status.LANDED)]))
    k = int(np.argmax(rest)) if rest.any() else len(orbit)
    k = max(k, 1)
    return Orbit(orbit.times[:k + 1], orbit.states[:k + 1],
                 jax.tree_util.tree_map(lambda x: np.asarray(x)[:k], info), orbit.model)


def rod_orbit(drill, rod, z, steps: int, coupling: str) -> dict:
    """One orbit of the rod coupled to the free-mass drill from z, while the ball bounces
    (up to its first rest): window time, plunger contacts, blows, rock energy (J) and rock
    impulse (N s), the blows' ½mD², and the wall time. ``coupling``: "one_way" (the rigid
    orbit's deflector impacts drive the rod as exponential pulses of the rigid impulse,
    `vibrojax.rod.rigid_pulse_decay`) or "two_way" (`vibrojax.rod.coupled_simulate`)."""
    from .models import rod as R
    from .models.free_mass import Status
    from .simulate import simulate

    m, a2 = float(rod.ball_mass), float(drill.alpha2)
    t = time.perf_counter()
    if coupling == "one_way":
        orbit = bouncing_part(simulate(drill, z, n=steps))
        imp = R.deflector_impacts(orbit)
        T = float(orbit.times[-1] - orbit.times[0])
        if len(imp.times) == 0 or T <= 0:
            return {"time": T, "steps": len(orbit), "blows": 0, "rock_energy": 0.0,
                    "rock_impulse": 0.0, "ball_energy": 0.0, "seconds": time.perf_counter() - t}
        d = R.drive(rod, imp.times - orbit.times[0], m * (1 + a2) * imp.speeds, duration=T,
                    decay=R.rigid_pulse_decay(rod, a2))
        return {"time": T, "steps": len(orbit), "blows": len(imp.times),
                "rock_energy": float(np.sum(d.pulse_rock)), "rock_impulse": d.rock_impulse,
                "ball_energy": float(np.sum(0.5 * m * imp.speeds**2)),
                "input_energy": d.input_energy, "seconds": time.perf_counter() - t}
    c = R.coupled_simulate(drill, rod, z, steps, stop_at=(Status.PINCH, Status.LANDED))
    k = len(c.status)
    if k and c.status[-1] in (int(Status.PINCH), int(Status.LANDED)):
        k -= 1  # the step in which the ball comes to rest is not a blow
    tw = c.two_way[:k]
    return {"time": float(c.times[k] - c.times[0]), "steps": k, "blows": int(tw.sum()),
            "rock_energy": float(np.nansum(c.rock_energy[:k])),
            "rock_impulse": float(c.state.rock_impulse),
            "ball_energy": float(np.nansum(c.ball_energy[:k][tw])),
            "restitution": float(np.mean(c.restitution[:k][tw])) if tw.any() else math.nan,
            "seconds": time.perf_counter() - t}


def rod_rates(rows: list[dict]) -> dict:
    """Ensemble rates of `rod_orbit` rows, ratio of sums with 95 % intervals: plunger impacts
    per second, blows per second, rock power (W), rock impulse rate (N), and the energy into
    the rock per blow over the blows' ½mD²; the sequential cost in map steps per second."""
    T = np.array([r["time"] for r in rows])

    def col(k):
        return np.array([r.get(k, math.nan) for r in rows], np.float64)

    out = {"impact_rate_per_s": pooled_rate(col("steps"), T),
           "blow_rate_per_s": pooled_rate(col("blows"), T),
           "rock_power_W": pooled_rate(col("rock_energy"), T),
           "rock_impulse_rate_N": pooled_rate(col("rock_impulse"), T),
           "rock_fraction_per_blow": pooled_rate(col("rock_energy"), col("ball_energy")),
           "orbits": len(rows), "mean_window_s": float(T.mean()),
           "steps_per_s_sequential": float(col("steps").sum() / col("seconds").sum())}
    if "restitution" in rows[0]:
        out["restitution"] = _mean_ci(col("restitution"))
    return out


def _performance_rod(built, s, png):
    import matplotlib.pyplot as plt

    from .transient import seed_like_states

    drill, rod = built["drill"], built["model"]
    starts = seed_like_states(int(s["orbits"]), seed=int(s["seed"]), model=drill)
    sides = ("one_way", "two_way") if s["coupling"] == "both" else (s["coupling"],)
    res = {}
    for side in sides:
        rows = [rod_orbit(drill, rod, z, int(s["steps"]), side) for z in starts]
        res[side] = rod_rates(rows)
        res[side]["per_orbit"] = rows
    keys = ("impact_rate_per_s", "blow_rate_per_s", "rock_power_W", "rock_impulse_rate_N")
    fig, axs = plt.subplots(1, 4, figsize=(14, 3.8))
    for ax, k in zip(axs, keys, strict=True):
        for i, side in enumerate(sides):
            r = res[side][k]
            v = r["value"] if r["value"] is not None else np.nan
            err = [[v - r["ci95"][0]], [r["ci95"][1] - v]] if r["ci95"][0] is not None else None
            ax.bar(i, v, yerr=err, capsize=4, color=f"C{i}", label=side.replace("_", "-"))
        ax.set_xticks(range(len(sides)), [x.replace("_", "-") for x in sides])
        ax.set_title(k.replace("_", " "), fontsize=9)
    fig.suptitle(f"RodDrill coupled to FreeMassDrill: {int(s['orbits'])} orbits while the ball "
                 "bounces (95 % CI)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return res


@functools.partial(jax.jit, static_argnames=("chunk",))
def _fixed_chunk(model, z, chunk: int):
    """``chunk`` steps of the fixed oscillator's map from one state z (2,), stacked."""

    from .models.fixed_oscillator import impact_map

    def body(z, _):
        zn, info = impact_map(model, z[None], budget=24)  # as vibrojax.simulate
        zn, info = zn[0], jax.tree_util.tree_map(lambda x: x[0], info)
        return zn, (zn, info)

    return jax.lax.scan(body, z, None, length=chunk)


def fixed_orbit(model, z0, t_end: float, max_steps: int, chunk: int = 256):
    """An orbit of the fixed-stand-off oscillator from z0 = (φ, ẏ⁺) at t = 0 (the analogue of
    `vibrojax.simulate`): contact times (s), states (n + 1, 2) and the steps'
    `FixedImpactInfo` (numpy), up to the first contact at or after ``t_end``, ``max_steps``
    steps, or a terminal step (STUCK: the ball rests for ever, its time is the rest time;
    BUDGET, INVALID), which is the last."""
    import jax.numpy as jnp

    from .models.free_mass import Status

    z = jnp.asarray(np.asarray(z0, np.float64))
    times, states, infos = [np.zeros(1)], [np.asarray(z)[None]], []
    t, done = 0.0, 0
    terminal = [int(Status.STUCK), int(Status.BUDGET), int(Status.INVALID)]
    while done < max_steps and t < t_end:
        zc, (zs, info) = _fixed_chunk(model, z, chunk)
        info = jax.tree_util.tree_map(np.asarray, info)
        st = info.status
        dt = np.where(st == int(Status.STUCK), info.rest_time, info.flight_time)
        dt = np.where(np.isin(st, terminal[1:]), 0.0, dt)
        tt = t + np.cumsum(dt)
        stop = len(st)
        term = np.nonzero(np.isin(st, terminal))[0]
        if len(term):
            stop = term[0] + 1
        over = np.nonzero(tt >= t_end)[0]
        if len(over):
            stop = min(stop, over[0] + 1)
        stop = min(stop, max_steps - done)
        times.append(tt[:stop])
        states.append(np.asarray(zs)[:stop])
        infos.append(jax.tree_util.tree_map(lambda x, k=stop: x[:k], info))
        t = float(tt[stop - 1])
        done += stop
        if stop < len(st):
            break
        z = zc
    info = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *infos)
    return np.concatenate(times), np.concatenate(states).astype(np.float64), info


def _time_series(built, s, png):
    import matplotlib.pyplot as plt

    from .models import FixedOscillator
    from .models.free_mass import Status

    model = built["model"]
    if isinstance(model, FixedOscillator):
        times, states, info = fixed_orbit(model, s["z0"], float(s["t_end"]),
                                          int(s["max_steps"]))
        st = np.asarray(info.status)
        tip = float(model.standoff) - float(model.u0) * np.cos(states[:, 0])
        fig, axs = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
        axs[0].plot(times * 1e3, tip * 1e6, ".", ms=2)
        axs[0].set_ylabel("contact height d − u0 cos φ (µm)")
        axs[1].plot(times * 1e3, states[:, 1], ".", ms=2)
        axs[1].set_ylabel("ẏ⁺ (m/s)")
        axs[1].set_xlabel("t (ms)")
        axs[0].set_title(f"FixedOscillator, d = {model.standoff * 1e6:.0f} µm: contacts "
                         "(a single orbit: an illustration, not a result)", fontsize=9)
        fin = np.isfinite(info.flight_time)
        T = float(times[-1])
        res = {"steps": len(st), "time_s": T,
               "status_counts": {Status(k).name: int((st == k).sum()) for k in np.unique(st)},
               "rest_time_s": float(times[-1]) if len(st) and st[-1] == Status.STUCK else None,
               "deflector_impulse": float(np.sum(info.deflector_impulse)),
               "plunger_impulse": float(np.sum(info.plunger_impulse[fin])),
               "ydot_start": float(states[0, 1]),
               "ydot_end": 0.0 if len(st) and st[-1] == Status.STUCK else float(states[-1, 1])}
        res["momentum_residual"] = (res["deflector_impulse"] + res["plunger_impulse"]
                                    - float(model.gravity) * T
                                    - (res["ydot_end"] - res["ydot_start"]))
    else:
        from .simulate import reconstruct, simulate

        orbit = simulate(model, s["z0"], t_end=float(s["t_end"]),
                         max_steps=int(s["max_steps"]))
        st = orbit.status
        tt = np.linspace(orbit.times[0], orbit.times[-1], 20000)
        r = reconstruct(orbit, tt)
        fig, axs = plt.subplots(1, 1, figsize=(10, 5))
        axs.plot(tt * 1e3, r["x"] * 1e3, lw=0.7, label="oscillator x")
        axs.plot(tt * 1e3, r["u"] * 1e3, lw=0.5, label="plunger u")
        axs.plot(tt * 1e3, r["y"] * 1e3, lw=0.7, label="ball y")
        axs.set_xlabel("t (ms)")
        axs.set_ylabel("height (mm)")
        axs.legend(fontsize=8)
        axs.set_title("FreeMassDrill (seed Fig. 4; a single orbit: an illustration, not a "
                      "result)", fontsize=9)
        lhs, rhs = orbit.momentum_balance()
        res = {"steps": len(orbit), "time_s": float(orbit.times[-1] - orbit.times[0]),
               "status_counts": {Status(k).name: int((st == k).sum()) for k in np.unique(st)},
               "deflector_impulse": lhs, "momentum_identity_rhs": rhs,
               "momentum_residual": lhs - rhs,
               "mean_oscillator_height_m": float(np.mean(r["x"]))}
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return res


def _time_series_rod(built, s, png):
    import matplotlib.pyplot as plt

    from .models import rod as R
    from .models.free_mass import Status
    from .simulate import simulate

    drill, rod = built["drill"], built["model"]
    m, a2 = float(rod.ball_mass), float(drill.alpha2)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    if s["coupling"] == "one_way":
        orbit = bouncing_part(simulate(drill, s["z0"], t_end=float(s["t_end"]),
                                       max_steps=int(s["max_steps"])))
        imp = R.deflector_impacts(orbit)
        T = float(orbit.times[-1] - orbit.times[0])
        d = R.drive(rod, imp.times - orbit.times[0], m * (1 + a2) * imp.speeds, duration=T,
                    decay=R.rigid_pulse_decay(rod, a2))
        ax.plot(d.times * 1e3, d.top_force, lw=0.5, label="top force (N)")
        ax.plot(d.times * 1e3, d.bit_force, lw=0.5, label="rock force on the bit (N)")
        ax.set_ylabel("force (N)")
        res = {"coupling": "one_way", "time_s": T, "steps": len(orbit),
               "blows": len(imp.times), "input_energy_J": d.input_energy,
               "rock_energy_J": d.rock_energy, "rock_impulse_Ns": d.rock_impulse,
               "rod_energy_J": d.rod_energy, "discretization_J": d.discretization,
               "energy_balance_residual_J": d.input_energy - d.rock_energy - d.rod_energy
               - d.discretization, "impulse_covered": imp.covered}
    else:
        # coupled_simulate runs by steps: as many as the rigid orbit takes to reach t_end
        rigid = simulate(drill, s["z0"], t_end=float(s["t_end"]), max_steps=int(s["max_steps"]))
        c = R.coupled_simulate(drill, rod, s["z0"], len(rigid),
                               stop_at=(Status.PINCH, Status.LANDED))
        tw = c.two_way
        ax.plot(c.impact_time[tw] * 1e3, c.rock_energy[tw] / c.ball_energy[tw], ".", ms=3,
                label="rock energy / ½mD² per blow")
        ax.plot(c.impact_time[tw] * 1e3, c.restitution[tw], ".", ms=3,
                label="rebound speed ratio")
        res = {"coupling": "two_way", "time_s": float(c.times[-1] - c.times[0]),
               "steps": len(c.status), "blows": int(tw.sum()),
               "rock_energy_J": float(np.nansum(c.rock_energy)),
               "rock_impulse_Ns": float(c.state.rock_impulse),
               "restitution_mean": float(np.mean(c.restitution[tw])) if tw.any() else None,
               "late_blows": int(c.late[tw].sum()), "uncovered_impulse": c.uncovered}
    ax.set_xlabel("t (ms)")
    ax.legend(fontsize=8)
    ax.set_title(f"RodDrill, {s['coupling'].replace('_', '-')} coupling (a single orbit: an "
                 "illustration, not a result)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return res


def _strike(built, s, png):
    import matplotlib.pyplot as plt

    from .models import rod as R

    rod = built["model"]
    v0 = float(s["v0"])
    dur = float(s["duration"]) if s.get("duration") else 40 * float(rod.transit_time)
    r = R.strike(rod, v0, duration=dur)
    Z, m = float(rod.impedance), float(rod.ball_mass)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(r.times * 1e6, r.top_force / 1e3, lw=0.8, label="ball–top force")
    ax.plot(r.times * 1e6, r.bit_force / 1e3, lw=0.8, label="rock force on the bit")
    tt = np.linspace(0, 2 * float(rod.transit_time), 200)
    ax.plot(tt * 1e6, Z * v0 * np.exp(-Z * tt / m) / 1e3, "k--", lw=0.8, label="Z v0 e^(−Zt/m)")
    ax.set_xlim(0, min(dur, 6 * float(rod.transit_time)) * 1e6)
    ax.set_xlabel("t (µs)")
    ax.set_ylabel("force (kN)")
    ax.legend(fontsize=8)
    ax.set_title(f"one strike at v0 = {v0:g} m/s", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    early = r.times < 1.9 * float(rod.transit_time)
    return {"v0": v0, "duration_s": dur, "restitution": r.restitution,
            "contact_time_s": r.contact_time, "input_energy_J": r.input_energy,
            "top_work_J": r.top_work, "rock_energy_J": r.rock_energy,
            "rock_dissipated_J": r.rock_dissipated, "rock_impulse_Ns": r.rock_impulse,
            "rod_energy_J": r.rod_energy, "discretization_J": r.discretization,
            "fraction": r.fraction, "penetration_m": r.penetration,
            "energy_balance_residual_J": r.top_work - r.rod_energy - r.rock_energy
            - r.discretization,
            "peak_top_force_N": float(r.top_force.max()),
            "early_times_s": r.times[early][:50].tolist(),
            "early_top_force_N": r.top_force[early][:50].tolist(),
            "cell_time_s": float(rod.cell_time), "impedance_kg_per_s": Z}


# ----------------------------------------------------------------------------- sensitivity


@functools.lru_cache(maxsize=8)
def _response_functions(model_name: str, observable: str, base, wrt: tuple):
    """The map and observables of the sensitivity, built once per (model, wrt) so that
    `linear_response` (filter_jit on these functions) compiles once for all its calls."""
    import equinox as eqx
    import jax.numpy as jnp

    from .models.free_mass import Status

    if model_name == "FixedOscillator":
        from .models.fixed_oscillator import impact_map
        bad_codes = (int(Status.BUDGET), int(Status.INVALID), int(Status.STUCK))
    else:
        from .models.free_mass import impact_map
        bad_codes = (int(Status.BUDGET), int(Status.INVALID))

    def with_theta(theta):
        return eqx.tree_at(lambda m: tuple(getattr(m, k) for k in wrt), base,
                           tuple(theta[k] for k in wrt))

    def f(z, theta):
        zn, info = impact_map(with_theta(theta), z)
        bad = jnp.isin(info.status, jnp.asarray(bad_codes))
        return jnp.where(bad[:, None], jnp.nan, zn), (info, bad)

    def _safe(x, bad):
        return jnp.where(bad, 0.0, x)

    def flight(z, out, theta):
        info, bad = out[1]
        return jnp.where(bad, 1.0, info.flight_time)

    def num(z, out, theta):
        info, bad = out[1]
        if observable == "energy_rate":
            return _safe(info.deflector_energy, bad)
        if observable == "impulse_rate":
            return _safe(info.deflector_impulse, bad)
        return jnp.ones_like(info.flight_time)

    return f, num, flight


def _with_halo(boxes, r: int):
    """``boxes`` and every box of their grid within ``r`` box widths of one of them (in each
    coordinate), inside the domain: room for the kicked chain to follow the attractor as
    the parameters move it (a collection that does not move with θ biases the gradient)."""
    from .boxes import BoxSet

    if r == 0:
        return boxes
    grid = boxes.grid
    w = grid.width(boxes.depth)
    offs = np.stack(np.meshgrid(*[np.arange(-r, r + 1)] * grid.ndim, indexing="ij"), -1)
    pts = boxes.centers()[:, None, :] + offs.reshape(-1, grid.ndim)[None] * w
    pts = pts.reshape(-1, grid.ndim)
    per = np.asarray(grid.periodic, bool)
    lo, hi = np.asarray(grid.lower), np.asarray(grid.upper)
    pts[:, per] = lo[per] + np.mod(pts[:, per] - lo[per], (hi - lo)[per])
    inside = np.all((pts >= lo) & (pts < hi), axis=1)
    return boxes | BoxSet.from_points(grid, boxes.depth, pts[inside])


def _sensitivity(built, s, png):
    import matplotlib.pyplot as plt

    from .boxes import MonteCarlo
    from .models import FixedOscillator
    from .response import linear_response, smoothed_transition
    from .setoriented import relative_attractor
    from .transfer import attractors, transition_matrix

    model = built["model"]
    name = type(model).__name__
    grid = _grid(model, s)
    fmap = _box_map(model)
    pts = MonteCarlo(int(s["points"]), seed=int(s["seed"]))
    cover = relative_attractor(fmap, grid, int(s["depth"]), pts, progress=False)
    T = transition_matrix(fmap, cover, pts, progress=False)
    atts = attractors(T, float(s["max_escape"]))
    if not atts:
        raise ValueError(f"sensitivity: no attractor (a closed class leaking at most "
                         f"max_escape = {s['max_escape']} per step) at depth {s['depth']} with "
                         f"{s['points']} points: raise max_escape, or change depth or points")
    choice = s["attractor"]
    if choice == "largest":
        idx = int(np.argmax([len(a) for a in atts]))
    else:
        if choice >= len(atts):
            raise ValueError(f"sensitivity: attractor = {choice} but there are {len(atts)}")
        idx = int(choice)
    wrt = tuple(s["wrt"])
    f, num, per = _response_functions(name, s["observable"], model, wrt)
    theta = {k: float(getattr(model, k)) for k in wrt}
    mode = "forward" if isinstance(model, FixedOscillator) else "reverse"
    kw = {"points": pts, "smoothing": float(s["smoothing"]), "per": per, "batched": True,
          "uses_image": True, "has_aux": True, "mode": mode}
    noise = float(s["parameter_smoothing"]) or None
    boxes = _with_halo(cover.select(atts[idx]), int(s["halo"]))
    for _ in range(4):  # boxes whose kicked test points all escape (rest, leave) are dropped
        _, lost = smoothed_transition(f, theta, boxes, points=pts, smoothing=kw["smoothing"],
                                      batched=True, has_aux=True)
        if lost.max() < 1.0:
            break
        boxes = boxes.select(lost < 1.0)
    t = time.perf_counter()
    try:
        # the drill's impact_map takes a model per lane (the fixed oscillator's does not:
        # its ghost passes run under vmap)
        r = linear_response(f, theta, boxes, num, parameter_smoothing=noise,
                            lane_parameters=name == "FreeMassDrill", **kw)
    except ValueError as e:
        raise ValueError(f"sensitivity on attractor {idx} ({len(boxes)} boxes): {e}") from None
    seconds = time.perf_counter() - t
    grad = {k: float(r.grad[k]) for k in wrt}
    out = {"model_mode": mode, "estimator": "randomized" if noise else "pathwise",
           "parameter_smoothing": noise,
           "gradient_stderr": ({k: float(r.grad_stderr[k]) for k in wrt} if noise else None),
           "observable": s["observable"], "attractor": idx,
           "attractors": len(atts), "boxes": len(boxes), "mean": r.mean,
           "gradient": grad, "elasticity": {k: grad[k] * theta[k] / r.mean if r.mean else None
                                            for k in wrt},
           "escape": r.escape, "seconds": seconds, "theta": theta,
           "units": {"energy_rate": "W/kg", "impulse_rate": "N/kg",
                     "impact_rate": "1/s"}[s["observable"]]}
    if s["check"]:
        fd = {}
        for k in wrt:
            h = float(s["fd_step"]) * abs(theta[k])
            lo, hi = dict(theta), dict(theta)
            lo[k] -= h
            hi[k] += h
            mp = linear_response(f, hi, boxes, num, gradient=False, **kw).mean
            mm = linear_response(f, lo, boxes, num, gradient=False, **kw).mean
            fd[k] = (mp - mm) / (2 * h)
        out["finite_differences"] = fd
    fig, ax = plt.subplots(figsize=(7, 4))
    el = [out["elasticity"][k] or 0.0 for k in wrt]
    yerr = ([out["gradient_stderr"][k] * abs(theta[k] / r.mean) * 2 for k in wrt]
            if noise and r.mean else None)
    ax.bar(range(len(wrt)), el, yerr=yerr, color="C0",
           label="linear response" + (" (randomized, ±2 s.e.)" if noise else ""))
    if "finite_differences" in out:
        ax.plot(range(len(wrt)), [out["finite_differences"][k] * theta[k] / r.mean for k in wrt],
                "kx", ms=8, label="central differences")
    ax.set_xticks(range(len(wrt)), list(wrt))
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylabel(f"elasticity d ln({s['observable']}) / d ln θ")
    ax.set_title(f"{name}: {s['observable']} = {r.mean:.4g} {out['units']} on attractor {idx} "
                 f"({len(boxes)} boxes)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return out


_RUNNERS = {
    ("FixedOscillator", "time_series"): _time_series,
    ("FreeMassDrill", "time_series"): _time_series,
    ("RodDrill", "time_series"): _time_series_rod,
    ("FixedOscillator", "attractor"): _attractor,
    ("FreeMassDrill", "attractor"): _attractor,
    ("FixedOscillator", "basins"): _basins,
    ("FreeMassDrill", "basins"): _basins,
    ("FixedOscillator", "performance"): _performance_rigid,
    ("FreeMassDrill", "performance"): _performance_rigid,
    ("RodDrill", "performance"): _performance_rod,
    ("FixedOscillator", "sensitivity"): _sensitivity,
    ("FreeMassDrill", "sensitivity"): _sensitivity,
    ("RodDrill", "strike"): _strike,
}
