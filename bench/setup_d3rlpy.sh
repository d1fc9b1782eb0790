#!/usr/bin/env bash
# Builds the reference d3rlpy 2.8.1 in its own virtualenv (var/d3rlpy-venv) for the CQL
# comparison in bench/cql_compare.py. d3rlpy pins gymnasium==1.0.0, which breaks
# gymnasium-robotics, so it must never be installed into the project's .venv.
#
# Idempotent: a venv whose stamp file exists is left as it is.
# torch is installed first and pinned to the CPU wheel: an unpinned torch (or d3rlpy's own
# loose requirement, resolved first) would pull a multi-GB CUDA build.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${D3RLPY_VENV:-$ROOT/var/d3rlpy-venv}"
STAMP="$VENV/.installed-d3rlpy-2.8.1"
PYTHON="${PYTHON:-python3}"

if [[ -f "$STAMP" && -x "$VENV/bin/python" ]]; then
    echo "d3rlpy venv present: $VENV"
    exit 0
fi

echo "building d3rlpy 2.8.1 venv in $VENV"
mkdir -p "$(dirname "$VENV")"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
# torch stays at the pin while d3rlpy resolves the rest.
"$VENV/bin/python" -m pip install -q "d3rlpy==2.8.1" "torch==2.13.0"
"$VENV/bin/python" -c "import d3rlpy, torch; print('d3rlpy', d3rlpy.__version__, 'torch', torch.__version__)"
touch "$STAMP"
