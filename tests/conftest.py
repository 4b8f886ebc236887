"""Shared pytest configuration.

* ``--runslow`` also runs the tests marked ``slow`` (the long studies).
* Compiled programs are kept across test modules and shared through a per-run XLA
  compilation cache, so a program that several modules (or subprocesses) use is compiled
  once per run; see :func:`_bound_memory_maps` for why the in-memory caches are still
  dropped now and then.
"""

import gc
import os
import shutil
import tempfile

import jax
import pytest

# Scientific results are float64; float32 tests ask for it explicitly.
jax.config.update("jax_enable_x64", True)

# A compilation cache for this run only: a fresh machine has none, so neither does a test
# run. The process that creates the directory (the pytest controller) removes it at the
# end; xdist workers and the subprocesses that tests start inherit it through the
# environment. A cache the caller set up (scripts/mutants shares one over its runs) is
# used as it is and left in place.
_CACHE_VAR = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = not os.environ.get(_CACHE_VAR)
if _OWN_CACHE:
    os.environ[_CACHE_VAR] = tempfile.mkdtemp(prefix="vibrojax-test-xla-")
# Programs that compile in under 0.1 s are cheaper to compile again than to store.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_VAR])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

#: Drop the in-memory compiled programs when the process holds more memory mappings than
#: this (Linux's default limit, vm.max_map_count, is 65 530).
MAX_MAPPINGS = 30_000


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--runslow", action="store_true", default=False, help="also run tests marked slow"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def pytest_unconfigure(config: pytest.Config) -> None:
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the controller, not a worker
        shutil.rmtree(os.environ[_CACHE_VAR], ignore_errors=True)


def _mappings() -> int:
    """Memory mappings of this process (0 where /proc is not available)."""
    try:
        with open("/proc/self/maps", "rb") as fh:
            return sum(1 for _ in fh)
    except OSError:
        return 0


@pytest.fixture(autouse=True, scope="module")
def _bound_memory_maps():
    """Drop the compiled programs after a module when the mapping count is high.

    Every XLA executable keeps memory mappings (about 1200 for the drill's impact map);
    one process holding the whole suite's kernels passes Linux's vm.max_map_count and
    LLVM then dies in the middle of a compile (a segfault or abort, not a Python error).
    Clearing only past :data:`MAX_MAPPINGS` keeps the count bounded while programs that
    later modules share stay compiled; what is cleared reloads from the run's
    compilation cache instead of compiling again."""
    yield
    if _mappings() > MAX_MAPPINGS:
        jax.clear_caches()
        gc.collect()
