#!/usr/bin/env bash
# Create .venv at the repository root (if missing) and install jaxdem with its
# pinned dependencies. Idempotent: a second run only checks the install.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.jaxdem-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip 2>&1 | grep -v "is ignored" || true
    .venv/bin/python -m pip install --quiet -e ".[test]" 2>&1 | grep -v "is ignored" || true
    .venv/bin/python -c "import jaxdem, jax_md, optax, h5py, trimesh" 
    touch "$stamp"
fi
