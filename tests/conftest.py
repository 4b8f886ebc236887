"""Shared pytest configuration: ``--runslow`` enables tests marked ``slow``."""

import gc

import jax
import pytest

# Scientific results are float64; float32 tests ask for it explicitly.
jax.config.update("jax_enable_x64", True)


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


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop each test module's compiled kernels when the module is done.

    Every XLA executable keeps a few memory mappings; one process compiling the whole
    suite's kernels passes Linux's default vm.max_map_count (65 530) and LLVM then dies
    in the middle of a compile (a segfault or abort, not a Python error). Clearing the
    jit caches between modules keeps the count to what one module needs."""
    yield
    jax.clear_caches()
    gc.collect()
