"""House rules that the code must keep: no import cycle in the package, no module using
another's private names, importing the package changes no global JAX setting."""

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "vibrojax"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(module imported, names taken from it, line) for every import in the file, at any
    depth (imports inside functions count: a lazy import only hides a cycle)."""
    here = _module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.append((base, [a.name for a in node.names], node.lineno))
    return found


def _package_graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for target, names, _ in _imports(path):
            # ``from vibrojax import drill_analysis`` imports a module; ``from .x import y``
            # imports from module x
            for cand in [f"{target}.{n}" for n in names] + [target]:
                if cand in modules and cand != name:
                    graph[name].add(cand)
                    break
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the directed graph (as a path of module names), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                return stack[stack.index(v):] + [v]
            if v not in state and (c := visit(v)):
                return c
        state[u] = 2
        stack.pop()
        return None

    for u in sorted(graph):
        if u not in state and (c := visit(u)):
            return c
    return None


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_the_package_has_no_import_cycle():
    graph = _package_graph()
    # the graph is read right: the engine imports the box module, io the engine
    assert "vibrojax.boxes" in graph["vibrojax.setoriented"]
    assert "vibrojax.setoriented" in graph["vibrojax.io"]
    assert "vibrojax.io" not in graph["vibrojax.setoriented"]  # algorithms do no file I/O
    assert _cycle({m: d - {"vibrojax"} for m, d in graph.items() if m != "vibrojax"}) is None


def test_no_module_imports_another_modules_private_names():
    files = list(PACKAGE.rglob("*.py")) + list((ROOT / "experiments").glob("*.py"))
    files += list((ROOT / "benchmarks").glob("*.py"))
    offences = [
        f"{p.relative_to(ROOT)}:{line} takes {n} from {mod}"
        for p in files
        for mod, names, line in _imports(p)
        for n in names
        if n.startswith("_") and not n.startswith("__")
    ]
    assert offences == []


def test_importing_the_package_leaves_float64_off():
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    code = "import jax, vibrojax, vibrojax.io, vibrojax.cli; print(jax.config.jax_enable_x64)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"


def test_the_version_is_written_once():
    import vibrojax
    from vibrojax.version import __version__

    text = (ROOT / "pyproject.toml").read_text()
    assert 'dynamic = ["version"]' in text and "vibrojax.version.__version__" in text
    assert vibrojax.__version__ == __version__
    hits = [p for p in PACKAGE.rglob("*.py") if f'"{__version__}"' in p.read_text()]
    assert hits == [PACKAGE / "version.py"]
