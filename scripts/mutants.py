"""Mutation check of the vibrojax test suite (issue 9, "The guard").

Each `Mutant` is a deliberate fault: one exact substring ``old`` of a package file
replaced by ``new``. For every mutant the harness copies the repository (the files git
lists as tracked or untracked-not-ignored, so never .venv or results/) into a scratch
directory, applies the patch there and runs the part of the suite that should catch it,

    python -m pytest -x -q -p no:cacheprovider -p _mutants_guard <selection>

in that directory, with PYTHONPATH set to it. The venv holds vibrojax as an editable
install of the working tree, so the harness first checks that ``import vibrojax`` in the
scratch copy loads the copy, and the plugin ``_mutants_guard`` (written into the copy)
repeats that check in every pytest process and stops it with exit status 99 otherwise,
which aborts the run. Runs share an XLA compilation cache (``--no-cache`` to switch it
off): programs a patch did not change are compiled once.

Verdicts: KILLED (pytest exit 1: a test failed), SURVIVED (exit 0: a gap in the
suite), ERROR (exit 2/3/4: interrupted or a collection/usage error; a weak kill: the
mutants are meant to import and run), NO-TESTS (exit 5), TIMEOUT, and STALE: ``old``
does not occur exactly once in the current file, so the source changed under the
mutant and the mutant must be updated (nothing is run for it; ``--check`` checks only
this, in a second).

Before the mutants a baseline runs the union of the selections on the unmutated copy
(split over the ``-j`` workers); it must pass, or every mutant would look killed. The
table (name, file, verdict, seconds, first failing test) is printed and written to
results/mutants/mutants.md and mutants.json. Exit status 0 only when every selected
mutant is KILLED.

Adding a mutant: a semantic fault on a line of physics or algorithm (not on a name that
may be renamed), which still imports and runs; the smallest selection that kills it;
run ``scripts/mutants -k <name>``. A mutant that survives is a gap in the tests: keep it,
record what test would kill it in ``gap``, and fix the tests.

Not a test module: nothing under tests/ imports it, and pytest does not collect it.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results" / "mutants"
#: exit status of the runner when vibrojax is not imported from the scratch copy
WRONG_IMPORT = 99
#: pytest plugin written into every scratch copy (``-p _mutants_guard``): before any test
#: runs it checks that ``vibrojax`` is imported from that copy, not from the editable
#: install of the working tree, and stops the run with WRONG_IMPORT otherwise
GUARD_NAME = "_mutants_guard"
GUARD = f'''"""Written by scripts/mutants into its scratch copy; not part of the repository."""
import os

import pytest


def pytest_configure(config):
    import vibrojax

    where = os.path.realpath(vibrojax.__file__)
    here = os.path.realpath(os.path.dirname(__file__))
    if not where.startswith(here + os.sep):
        pytest.exit(f"vibrojax imported from {{where}}, not from {{here}}",
                    returncode={WRONG_IMPORT})
'''


@dataclasses.dataclass(frozen=True)
class Mutant:
    """One deliberate fault: replace ``old`` (exactly once in ``file``) by ``new``."""

    name: str  # short id, selectable with -k
    breaks: str  # what the fault breaks, one line
    file: str  # path relative to the repository root
    old: str  # exact substring of the current file, occurring exactly once
    new: str  # its replacement
    tests: tuple[str, ...]  # pytest selection that should kill it (files or node ids)
    gap: str = ""  # a known gap in the suite (the mutant survives): what test would kill it


FM = "vibrojax/models/free_mass.py"
LEG_IDENTITY = "tests/test_map.py::test_momentum_identity_on_resting_and_stack_legs"
IDENTITY = ("tests/test_measures.py::"
            "test_impulse_rate_is_the_momentum_identity_with_its_boundary_term")
MUTANTS: tuple[Mutant, ...] = (
    # --- the list ---------------------------------------------------------------
    Mutant("a1-ignored-at-plunger",
           "plunger impact elastic: restitution α1 ignored (Eqs. 24-25, physics.md (2))",
           FM, "rplus = -k.a1 * gin", "rplus = -gin",
           ("tests/test_map.py::test_restitution_and_momentum_at_plunger_impacts",)),
    Mutant("a2-ignored-at-deflector",
           "deflector rebound elastic: restitution α2 ignored in the ball's rebound (Eq. 16)",
           FM, "w = k.a2 * vin", "w = vin",
           ("tests/test_vs_reference.py::test_random_states_match_reference",)),
    Mutant("taylor-shift-sign",
           "sign of the sin φ (sin h − h) term flipped in the exact Taylor shift of the gap",
           "vibrojax/events.py", "amp * (cphi * omc + sphi * smx)",
           "amp * (cphi * omc - sphi * smx)",
           ("tests/test_events.py::test_taylor_shift_matches_direct",)),
    Mutant("box-key-edge-off-by-one",
           "a point just below the upper edge gets cell index 2^k (one past the last cell)",
           "vibrojax/boxes.py", "jnp.minimum(q, c - 1)", "jnp.minimum(q, c)",
           ("tests/test_boxes.py::test_point_just_below_upper_edge_is_inside",)),
    Mutant("subdivide-child-bit",
           "subdivision sets the new bit one place too high (children outside their parent)",
           "vibrojax/boxes.py", "base | (np.int64(1) << p)", "base | (np.int64(1) << (p + 1))",
           ("tests/test_boxes.py::test_subdivide_children_tile_parents",)),
    Mutant("escape-dropped-from-rows",
           "sub-stochastic matrix normalised over the kept mass: escaped points vanish",
           "vibrojax/transfer.py", "sp.diags(1.0 / self.n_points) @ self.counts",
           "sp.diags(1.0 / np.maximum(self.kept, 1)) @ self.counts",
           ("tests/test_transfer.py::test_tent_map_escape_rate",)),
    Mutant("carry-release-phase",
           "carried ball released where A cos φ falls through F_A/M, not where it rises",
           FM, "jnp.mod(TWO_PI - acos - ph, TWO_PI)", "jnp.mod(acos - ph, TWO_PI)",
           ("tests/test_extremes.py::test_chatter_and_sticking_carry_release",)),
    Mutant("stack-release-phase",
           "stack contact released where A cos φ falls through ε + a, not where it rises",
           FM, "ph_r = TWO_PI - jnp.arccos(jnp.clip(cth, -1.0, 1.0))",
           "ph_r = jnp.arccos(jnp.clip(cth, -1.0, 1.0))",
           ("tests/test_pinch_rule.py::test_pinch_states_match_reference",)),
    Mutant("pinch-separates-early",
           "sequential pinch stops (\"separated\") after the first plunger sub-impact",
           FM, "| ~(approach_p | approach_d)", "| ~approach_d",
           ("tests/test_extremes.py::test_pinch_outcomes_match_reference",)),
    Mutant("pinch-closure-off",
           "Zeno closure of a separating sequential pinch never applies (chatter left open)",
           FM, "kap_s, v_f, q_f) <= STICK_TIME", "kap_s, v_f, q_f) <= 0.0",
           (("tests/test_pinch_rule.py::"
            "test_closure_matches_reference_on_both_sides_of_the_threshold"),)),
    # --- later capabilities --------------------------------------------------------------
    Mutant("pinch-float32-rescale-removed",
           "pinch sub-impacts not rescaled by frexp/ldexp: float32 plastic pinches underflow",
           FM, "jnp.frexp(big)[1], 0)", "0 * jnp.frexp(big)[1], 0)",
           ("tests/test_pinch_rule.py::test_pinch_decision_does_not_depend_on_underflow",)),
    Mutant("simultaneous-pinch-sign",
           "simultaneous rule: tip rebounds with +α1 relative velocity (wrong sign)",
           FM, "q = v - a1 * g", "q = v + a1 * g",
           ("tests/test_pinch_rule.py::test_closed_forms_rest_and_carried",)),
    Mutant("rest-support-impulse-dropped",
           "deflector support impulse mg·dt of the resting ball not counted (momentum identity)",
           FM, "k.eps_g * h, 0.0)", "0.0 * h, 0.0)",
           (LEG_IDENTITY, IDENTITY)),
    Mutant("stack-impulse-term-dropped",
           "stack-contact impulse loses the oscillator's momentum change −μA(sin φ_r − sin φ)",
           FM, "imp_stack = (eg + mu * (eg + a)) * dstack - mu * A * (s_l - sph)",
           "imp_stack = (eg + mu * (eg + a)) * dstack",
           (LEG_IDENTITY, IDENTITY)),
    Mutant("deflector-energy-law",
           "energy per deflector impact ½(1−α2)v² instead of ½(1−α2²)v²",
           FM, "0.5 * (1.0 - k.a2 * k.a2) * vin * vin", "0.5 * (1.0 - k.a2) * vin * vin",
           ("tests/test_measures.py::test_blows_match_the_bounce_sequence_of_free_flight",)),
    Mutant("outer-padding-dropped",
           "Outer('corners') no longer pads the corner images by one box width (CMGDB)",
           "vibrojax/boxes.py", 'default = 1.0 if self.bound == "corners"',
           'default = 0.0 if self.bound == "corners"',
           ("tests/test_boxmaps.py::test_padded_corners_pad_by_one_box",)),
    Mutant("interval-rounded-inward",
           "interval lower bounds rounded one ulp up (inward) instead of down",
           "vibrojax/interval.py",
           "return jnp.minimum(jnp.nextafter(x, jnp.asarray(-jnp.inf, x.dtype)), x - _tiny(x))",
           "return jnp.nextafter(x, jnp.asarray(jnp.inf, x.dtype))",
           ("tests/test_interval.py::test_contains_map_values",)),
    Mutant("attractor-max-escape-ignored",
           "attractors(): every recurrent class is a candidate, whatever mass it loses",
           "vibrojax/transfer.py",
           "for a in _members(label, recurrent & ~full & (bound >= 1.0 - max_escape)):\n"
           "        lam, v = perron(Q[a][:, a])\n        if 1.0 - lam <= max_escape:",
           "for a in _members(label, recurrent & ~full):\n"
           "        lam, v = perron(Q[a][:, a])\n        if True:",
           ("tests/test_boxmaps.py::test_leak_and_feed_rules_on_hand_built_graphs",)),
    Mutant("invariant-measure-unnormalised",
           "Perron vector scaled to max 1 instead of sum 1 (measures not probabilities)",
           "vibrojax/transfer.py", "v = v / v.sum()", "v = v / v.max()",
           ("tests/test_transfer.py::test_logistic_invariant_density_converges",)),
    Mutant("basin-assignment-off",
           "absorption: each attractor's boxes are credited to the next attractor",
           "vibrojax/transfer.py", "member[ia] = a\n", "member[ia] = (a + 1) % len(idx)\n",
           ("tests/test_transfer.py::test_two_attractors_and_basins",)),
    Mutant("morse-hasse-edge-dropped",
           "transitive reduction drops every edge from a set that reaches any other set",
           "vibrojax/morse.py", "keep[j] = ~(reach[a[j]] & reach[:, b[j]].T).any(axis=1)",
           "keep[j] = ~(reach[a[j]] | reach[:, b[j]].T).any(axis=1)",
           ("tests/test_morse.py::test_hand_built_graph",)),
    Mutant("morse-bfs-first-set-dropped",
           "per-set searches skip the first Morse set they meet (an edge dropped)",
           "vibrojax/morse.py", "found = set_of_cls[order[1:]]", "found = set_of_cls[order[2:]]",
           ("tests/test_morse.py::test_deep_dag_switches_to_searches",)),
    Mutant("blow-threshold-count",
           "blows above the fracture threshold counted with floor instead of ceil (one short)",
           "vibrojax/measures.py", "k_thr = jnp.where(eth > 0, jnp.ceil(x), jnp.inf)",
           "k_thr = jnp.where(eth > 0, jnp.floor(x), jnp.inf)",
           ("tests/test_measures.py::test_threshold_counting_against_enumeration",)),
    Mutant("sweep-phase-wrap",
           "orbit classification compares phases without wrapping them modulo 2π",
           "vibrojax/sweep.py", "d[..., 0] = (d[..., 0] + math.pi) % TWO_PI - math.pi",
           "d[..., 0] = d[..., 0]",
           (("tests/test_sweep.py::"
            "test_classify_orbits_finds_periods_regimes_and_wraps_the_phase"),)),
    Mutant("checkpoint-resume-ignored",
           "a checkpointed covering starts again from the domain instead of the saved boxes",
           "vibrojax/io.py", "start=first if resumed is None else resumed", "start=first",
           ("tests/test_setoriented.py::test_resume_from_checkpoint_gives_identical_boxes",)),
    Mutant("process-blocks-overlap",
           "a process's share of the work reaches one item into the next process's",
           "vibrojax/distributed.py", "return slice(r * n // p, (r + 1) * n // p)",
           "return slice(r * n // p, (r + 1) * n // p + 1)",
           ("tests/test_distributed.py::test_blocks_tile_the_items_in_process_order",)),
    Mutant("implicit-root-slope",
           "the implicit function theorem's root derivative uses the slope without the "
           "cosine's term (ds = −ġ/g′ with g′ wrong)",
           "vibrojax/events.py", "slope = c1 + 2.0 * c2 * s + amp * jnp.sin(phi + s)",
           "slope = c1 + 2.0 * c2 * s",
           ("tests/test_gradients.py::test_jvp_matches_central_differences[seed]",)),
    Mutant("replay-rest-impulse",
           "the replayed Zeno rest forgets the ball's initial momentum in the deflector impulse",
           FM, "jnp.where(is_k, eg * s - jnp.where(from_flight, st.Vy, 0.0), 0.0)",
           "jnp.where(is_k, eg * s, 0.0)",
           ("tests/test_gradients.py::test_derivative_of_the_momentum_identity",)),
    Mutant("stationary-adjoint-projection",
           "the stationary distribution's adjoint drops the projection (P w) that keeps Σπ = 1",
           "vibrojax/response.py", "pi[rows] * (w[cols] - Pw[rows]) / s[rows]",
           "pi[rows] * w[cols] / s[rows]",
           ("tests/test_response.py",)),
    Mutant("randomized-antithetic-sum",
           "the randomized gradient adds the two ghost images' weights instead of differencing",
           "vibrojax/response.py", "(wbar[:, K:2 * K] - wbar[:, 2 * K:])[..., None]",
           "(wbar[:, K:2 * K] + wbar[:, 2 * K:])[..., None]",
           ("tests/test_response.py::test_randomized_gradient_agrees_with_the_closed_form_on_a_smooth_map",)),
    Mutant("lane-retry-constants",
           "per-lane models: the retry tiers run the gathered lanes with lane 0's constants",
           "vibrojax/models/free_mass.py",
           "return jax.tree_util.tree_map(lambda a: a[idx] if jnp.ndim(a) else a, k)",
           "return jax.tree_util.tree_map(lambda a: a[idx * 0] if jnp.ndim(a) else a, k)",
           ("tests/test_lane_models.py",)),
    Mutant("sweep-branch-match",
           "attractor matching along a sweep keeps only pairs farther than max_distance",
           "vibrojax/sweep.py", "if cost[r, c] <= max_distance:", "if cost[r, c] > max_distance:",
           ("tests/test_sweep.py::test_match_attractors_follows_branches",)),
    Mutant("certified-step-lipschitz",
           "root finder's curvature bound drops the cosine's A: steps may skip a first root",
           "vibrojax/events.py", "lip = 2.0 * jnp.abs(c2) + amp", "lip = 2.0 * jnp.abs(c2)",
           ("tests/test_events.py::test_never_skips_a_root_random_gaps",)),
    Mutant("first-root-linear-denominator",
           "first_positive_root's linear case (e2 = 0) divides by e1 instead of −e1: a "
           "negative step",
           "vibrojax/events.py", "jnp.where(e1 < 0, -e1, 1.0)", "jnp.where(e1 < 0, e1, 1.0)",
           ("tests/test_events.py::test_first_positive_root_is_the_branchwise_quotient",)),
    Mutant("ulam-momentum-residual-sign",
           "drilling_rates: the Ulam momentum residual E[P_out] − E[P_in] taken with its sign "
           "flipped",
           "vibrojax/drill_analysis.py", '(mean["momentum_out"] - mean["momentum_in"]) / tau',
           '(mean["momentum_in"] - mean["momentum_out"]) / tau',
           (("tests/test_drill_setoriented.py::"
            "test_invariant_measure_gives_the_momentum_identity"),)),
    Mutant("lifetime-interval-upper",
           "censored exponential fit: upper rate bound with 2d instead of 2d + 2 degrees of "
           "freedom",
           "vibrojax/transient.py", "stats.chi2.ppf(1 - a / 2, 2 * d + 2) / (2 * S)",
           "stats.chi2.ppf(1 - a / 2, 2 * d) / (2 * S)",
           ("tests/test_transient.py::test_censored_exponential_limits",)),
    Mutant("lyapunov-qr-reset",
           "Benettin's iteration re-factors J alone each step, dropping the carried frame Q",
           "vibrojax/classify.py", "Q, R = jnp.linalg.qr(J @ Q)", "Q, R = jnp.linalg.qr(J)",
           (("tests/test_classify.py::"
            "test_henon_lyapunov_spectrum_published_value_and_determinant_invariant"),)),
)



def _mutant_sets() -> tuple[Mutant, ...]:
    """The mutants of ``scripts/mutant_sets/*.py``, one file a module under test: each
    defines ``MUTANTS``, a list of dicts with the fields of :class:`Mutant`."""
    out = []
    for path in sorted((Path(__file__).resolve().parent / "mutant_sets").glob("*.py")):
        defs = runpy.run_path(str(path))["MUTANTS"]
        out += [Mutant(**{**d, "tests": tuple(d["tests"])}) for d in defs]
    return tuple(out)


MUTANTS += _mutant_sets()
_names = [m.name for m in MUTANTS]
assert len(set(_names)) == len(_names), "mutant names must be unique"

# ------------------------------------------------------------------------------ harness
def repo_files(root: Path) -> list[str]:
    """Tracked and untracked-not-ignored files (``git ls-files -co --exclude-standard``)."""
    out = subprocess.run(["git", "ls-files", "-z", "-co", "--exclude-standard"], cwd=root,
                         check=True, capture_output=True).stdout
    names = sorted({n for n in out.decode().split("\0") if n})
    skip = (".venv/", "results/")
    return [n for n in names if not n.startswith(skip) and os.path.lexists(root / n)]


def copy_tree(src: Path, dst: Path, files: list[str]) -> None:
    for name in files:
        target = dst / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src / name, target, follow_symlinks=False)


def occurrences(m: Mutant, root: Path) -> int:
    path = root / m.file
    return path.read_text().count(m.old) if path.is_file() else 0


def apply(m: Mutant, root: Path) -> None:
    path = root / m.file
    text = path.read_text()
    if text.count(m.old) != 1:
        raise RuntimeError(f"{m.name}: patch text not unique in {m.file}")
    path.write_text(text.replace(m.old, m.new))


def environment(scratch: Path, cache: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(scratch) + (os.pathsep + env["PYTHONPATH"]
                                        if env.get("PYTHONPATH") else "")
    env.setdefault("JAX_ENABLE_X64", "1")
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # parallel runs on one GPU
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.pop("PYTEST_ADDOPTS", None)
    if cache is not None:  # XLA programs the patch did not change compile once per run
        env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    return env


@dataclasses.dataclass
class Outcome:
    name: str
    file: str
    verdict: str
    seconds: float
    first_failure: str
    returncode: int | None
    tail: str
    gap: str = ""  # the mutant's known gap, if any


VERDICTS = {0: "SURVIVED", 1: "KILLED", 2: "ERROR", 3: "ERROR", 4: "ERROR", 5: "NO-TESTS"}


def first_failure(output: str) -> str:
    """The first FAILED/ERROR node of pytest's short summary (or of its progress)."""
    for line in output.splitlines():
        match = re.match(r"(FAILED|ERROR) (\S+)", line)
        if match:
            return f"{match.group(2)}" + (" (error)" if match.group(1) == "ERROR" else "")
    return ""


def run_pytest(scratch: Path, tests: tuple[str, ...], timeout: float, cache: Path | None
               ) -> tuple[int | None, str, float]:
    """Run the selection in ``scratch``; (exit status or None on timeout, output, seconds)."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
           "-p", GUARD_NAME, *tests]
    t0 = time.perf_counter()
    with subprocess.Popen(cmd, cwd=scratch, env=environment(scratch, cache),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          start_new_session=True) as proc:
        try:
            out, _ = proc.communicate(timeout=timeout)
            rc: int | None = proc.returncode
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the runner's own process group
            out, _ = proc.communicate()
            rc = None
    return rc, out, time.perf_counter() - t0


def run_mutant(m: Mutant, base: Path, work: Path, timeout: float, cache: Path | None
               ) -> Outcome:
    """Copy ``base``, apply the mutant, run its selection; the verdict."""
    scratch = Path(tempfile.mkdtemp(prefix=f"{m.name}-", dir=work))
    try:
        shutil.copytree(base, scratch, symlinks=True, dirs_exist_ok=True)
        apply(m, scratch)
        rc, out, sec = run_pytest(scratch, m.tests, timeout, cache)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    if rc == WRONG_IMPORT:
        verdict = "WRONG-IMPORT"
    else:
        verdict = "TIMEOUT" if rc is None else VERDICTS.get(rc, f"EXIT {rc}")
    return Outcome(m.name, m.file, verdict, sec, first_failure(out), rc, out[-3000:], m.gap)


def union(selections: list[tuple[str, ...]]) -> list[str]:
    """The selections' union, in order; node ids of files selected whole are dropped."""
    items = list(dict.fromkeys(t for sel in selections for t in sel))
    whole = {t for t in items if "::" not in t}
    return [t for t in items if "::" not in t or t.split("::")[0] not in whole]


def table(rows: list[Outcome]) -> str:
    head = "| mutant | file | verdict | seconds | first failing test |\n|---|---|---|---:|---|\n"
    body = "".join(f"| {r.name} | {r.file} | {r.verdict}"
                   + (" (known gap)" if r.gap and r.verdict == "SURVIVED" else "")
                   + f" | {r.seconds:.1f} | {r.first_failure or '-'} |\n" for r in rows)
    return head + body


def write_results(rows: list[Outcome], mutants: list[Mutant], meta: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    by_name = {m.name: m for m in mutants}
    legend = "".join(f"- **{m.name}** ({m.file}): {m.breaks}; selection `{' '.join(m.tests)}`"
                     + (f". KNOWN GAP: {m.gap}" if m.gap else "") + "\n" for m in mutants)
    killed = sum(r.verdict == "KILLED" for r in rows)
    md = (f"# Mutation check\n\n{killed} of {len(rows)} mutants killed; wall time "
          f"{meta['wall_s']:.0f} s with -j {meta['jobs']} (baseline {meta['baseline_s']:.0f} s)."
          f"\n\nCommand: `{meta['command']}`\n\n{table(rows)}\n## Mutants\n\n{legend}")
    (RESULTS / "mutants.md").write_text(md)
    data = {**meta, "mutants": [
        {**dataclasses.asdict(r), "breaks": by_name[r.name].breaks,
         "tests": list(by_name[r.name].tests)} for r in rows]}
    (RESULTS / "mutants.json").write_text(json.dumps(data, indent=1) + "\n")


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-j", "--jobs", type=int, default=1, help="mutants run at once (default 1)")
    ap.add_argument("-k", dest="keys", action="append", default=[],
                    help="run only mutants whose name contains this substring (repeatable)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--check", action="store_true",
                    help="only check that every patch still applies (the STALE check)")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="seconds per pytest run (default 600; the baseline gets twice that)")
    ap.add_argument("--no-cache", action="store_true",
                    help="no XLA compilation cache shared by the runs")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error("-j must be >= 1")
    args.mutants = [m for m in MUTANTS if not args.keys or any(k in m.name for k in args.keys)]
    if not args.mutants:
        ap.error(f"no mutant matches {args.keys}")
    return args


def stale_in(mutants: list[Mutant], root: Path) -> list[Mutant]:
    """The mutants whose patch text does not occur exactly once under ``root`` (reported)."""
    stale = [m for m in mutants if occurrences(m, root) != 1]
    for m in stale:
        print(f"[mutants] STALE {m.name}: its patch text occurs {occurrences(m, root)} times "
              f"in {m.file} (must be exactly once): the source changed, update the mutant",
              file=sys.stderr)
    return stale


def prepare(work: Path, cache: Path | None) -> Path | None:
    """The unmutated scratch copy, checked to be what ``import vibrojax`` loads there."""
    base = work / "base"
    base.mkdir()
    copy_tree(ROOT, base, repo_files(ROOT))
    (base / f"{GUARD_NAME}.py").write_text(GUARD)
    probe = subprocess.run(
        [sys.executable, "-c", "import vibrojax; print(vibrojax.__file__)"], cwd=base,
        env=environment(base, cache), capture_output=True, text=True, timeout=300,
        check=False)
    where = Path(probe.stdout.strip() or "?").resolve()
    if probe.returncode != 0 or base.resolve() not in where.parents:
        print(f"[mutants] abort: vibrojax imports from {where}, not from the scratch copy "
              f"{base}\n{probe.stderr[-2000:]}", file=sys.stderr)
        return None
    print(f"[mutants] scratch copy {base}: vibrojax imports from it", flush=True)
    return base


def run_all(live: list[Mutant], base: Path, work: Path, args: argparse.Namespace,
            cache: Path | None) -> tuple[dict[str, Outcome], float] | None:
    """Baseline, then the mutants; None (after a message) when the run must abort."""
    if not live:
        return {}, 0.0
    selection = union([m.tests for m in live])
    parts = [tuple(selection[i::args.jobs]) for i in range(min(args.jobs, len(selection)))]
    print(f"[mutants] baseline: {len(selection)} selections on the unmutated copy "
          f"({len(parts)} runs)", flush=True)
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(max_workers=len(parts)) as pool:
        runs = list(pool.map(lambda p: run_pytest(base, p, args.timeout * 2, cache), parts))
    baseline_s = time.perf_counter() - t0
    for rc, out, _ in runs:
        if rc != 0:
            print(out[-6000:], file=sys.stderr)
            print(f"[mutants] abort: the baseline does not pass (exit {rc}; {WRONG_IMPORT}: "
                  f"vibrojax not imported from the copy): every mutant would look killed",
                  file=sys.stderr)
            return None
    print(f"[mutants] baseline passed in {baseline_s:.0f} s; {len(live)} mutants, "
          f"-j {args.jobs}", flush=True)
    done: dict[str, Outcome] = {}
    with cf.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        # the map's mutants (slowest: they compile the drill map) first, for better packing
        order = sorted(live, key=lambda m: m.file != FM)
        futures = [pool.submit(run_mutant, m, base, work, args.timeout, cache) for m in order]
        for fut in cf.as_completed(futures):
            r = fut.result()
            done[r.name] = r
            print(f"[mutants] {r.verdict:9s} {r.name} ({r.seconds:.0f} s) {r.first_failure}",
                  flush=True)
            if r.verdict == "WRONG-IMPORT":
                for other in futures:
                    other.cancel()
                print(f"[mutants] abort: {r.name} did not import vibrojax from its copy\n"
                      f"{r.tail[-1500:]}", file=sys.stderr)
                return None
            if r.verdict not in {"KILLED", "SURVIVED"}:
                print(r.tail[-1500:], flush=True)
    return done, baseline_s


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    mutants = args.mutants
    if args.list:
        for m in mutants:
            print(f"{m.name:32s} {m.file}\n    breaks: {m.breaks}\n    tests:  "
                  f"{' '.join(m.tests)}" + (f"\n    KNOWN GAP: {m.gap}" if m.gap else ""))
        print(f"{len(mutants)} mutants")
        return 0
    if args.check:
        stale = stale_in(mutants, ROOT)
        print(f"[mutants] {len(mutants) - len(stale)} of {len(mutants)} patches apply")
        return 1 if stale else 0
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vibrojax-mutants-") as tmp:
        work = Path(tmp)
        cache = None if args.no_cache else work / "xla-cache"
        base = prepare(work, cache)
        if base is None:
            return 2
        stale = stale_in(mutants, base)  # on the copy: the files the mutants will patch
        result = run_all([m for m in mutants if m not in stale], base, work, args, cache)
    if result is None:
        return 2
    done, baseline_s = result
    rows = [done.get(m.name) or Outcome(m.name, m.file, "STALE", 0.0, "", None, "", m.gap)
            for m in mutants]
    wall = time.perf_counter() - t_start
    command = " ".join(["scripts/mutants", *(sys.argv[1:] if argv is None else argv)])
    killed = sum(r.verdict == "KILLED" for r in rows)
    meta = {"command": command, "jobs": args.jobs, "wall_s": wall, "baseline_s": baseline_s,
            "killed": killed, "total": len(rows)}
    write_results(rows, mutants, meta)
    print("\n" + table(rows))
    print(f"{killed} of {len(rows)} mutants killed in {wall:.0f} s "
          f"(results/mutants/mutants.md, .json)")
    for r in rows:
        if r.verdict != "KILLED":
            print(f"NOT KILLED: {r.name} ({r.verdict})" + (f": {r.gap}" if r.gap else ""))
    return 0 if killed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
