# Sourced by scripts/run, scripts/test, scripts/bench: create .venv at the repo root if missing.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import vibrojax, pytest, xdist, mpmath" >/dev/null 2>&1; then
    echo "[vibrojax] setting up $VENV (first run only)" >&2
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -e "$ROOT[test]"
fi
export PATH="$VENV/bin:$PATH"
export JAX_ENABLE_X64="${JAX_ENABLE_X64:-1}"
cd "$ROOT"
