#!/usr/bin/env bash
# Builds the reference d3rlpy 2.8.1 in its own virtualenv (var/d3rlpy-venv) for the CQL
# comparison in bench/cql_compare.py and the anchor in bench/d3rlpy_anchor.py. d3rlpy pins
# gymnasium==1.0.0, which breaks gymnasium-robotics, so it must never be installed into the
# project's .venv.
#
# Idempotent: a venv whose stamp file exists is left as it is; one built before the anchor read
# Minari datasets gets minari (and h5py) added, nothing else changed.
# torch is installed first and pinned to the CPU wheel: an unpinned torch (or d3rlpy's own
# loose requirement, resolved first) would pull a multi-GB CUDA build.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${D3RLPY_VENV:-$ROOT/var/d3rlpy-venv}"
STAMP="$VENV/.installed-d3rlpy-2.8.1"
# the anchor's datasets are Minari datasets (higoc data export --minari), read there by minari's
# own reader; minari 0.5.4 and d3rlpy 2.8.1 resolve together (gymnasium 1.0.0, numpy 2). Its HDF5
# storage imports PIL whatever the data (for JPEG frames) without declaring it: pillow too
MINARI_STAMP="$VENV/.installed-minari-0.5.4"
PYTHON="${PYTHON:-python3}"

if [[ -f "$STAMP" && -x "$VENV/bin/python" ]]; then
    echo "d3rlpy venv present: $VENV"
else
    echo "building d3rlpy 2.8.1 venv in $VENV"
    mkdir -p "$(dirname "$VENV")"
    "$PYTHON" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q "torch==2.13.0"
    # torch stays at the pin while d3rlpy resolves the rest.
    "$VENV/bin/python" -m pip install -q "d3rlpy==2.8.1" "torch==2.13.0"
    "$VENV/bin/python" -c "import d3rlpy, torch; print('d3rlpy', d3rlpy.__version__, 'torch', torch.__version__)"
    touch "$STAMP"
fi

if [[ ! -f "$MINARI_STAMP" ]]; then
    "$VENV/bin/python" -m pip install -q "minari[hdf5]==0.5.4" pillow "d3rlpy==2.8.1" "torch==2.13.0"
    "$VENV/bin/python" -c "import minari, h5py, PIL; from minari.dataset._storages.hdf5_storage import HDF5Storage; print('minari', minari.__version__, 'h5py', h5py.__version__)"
    touch "$MINARI_STAMP"
fi
