"""The core's real fp32 FMA peak on one thread: bench/fma_peak.c (twelve independent FMA chains on
registers, no memory) built with the machine's gcc for the widest vectors the CPU has.

    .venv/bin/python -m bench.fma_peak [--small] [--repeats 200]

On a shared machine a run is time-sliced with other work: the figure is the best of many short
runs (about 1 ms each), which is the rate the core gives when this thread has it. Prints the
figure and, last, one JSON object.
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from higoc.kernels import cpu_kind
from higoc.kernels.native import cpu_flags

SOURCE = Path(__file__).resolve().parent / "fma_peak.c"


@functools.cache
def _loop() -> tuple[Any, str]:
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler")
    isa = "avx512f" if "avx512f" in cpu_flags() else "avx2"
    flags = ["-mavx512f", "-mfma", "-DHIGOC_AVX512"] if isa == "avx512f" else ["-mavx2", "-mfma"]
    out = Path(tempfile.mkdtemp(prefix="higoc-fma-")) / "fma_peak.so"
    subprocess.run([cc, "-O2", "-shared", "-fPIC", *flags, "-o", str(out), str(SOURCE)], check=True)
    lib = ctypes.CDLL(str(out))
    lib.higoc_fma_loop.restype = ctypes.c_double
    lib.higoc_fma_loop.argtypes = [ctypes.c_long, ctypes.c_void_p]
    return lib.higoc_fma_loop, isa


def fma_peak_gflops(repeats: int = 200, iterations: int = 200_000) -> float:
    """The best rate of ``repeats`` register-only FMA runs, GFLOP/s (fp32, one thread)."""
    loop, _ = _loop()
    sink = ctypes.c_float()
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        flops = loop(iterations, ctypes.byref(sink))
        best = max(best, flops / (time.perf_counter() - t0) / 1e9)
    return best


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="fewer repeats (a smoke test of the script)")
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args(argv)
    repeats = 10 if args.small else args.repeats
    peak = fma_peak_gflops(repeats)
    _, isa = _loop()
    print(f"fp32 FMA peak, one thread, {isa}: {peak:.1f} GFLOP/s (best of {repeats})")
    out = {"cpu_kind": cpu_kind(), "isa": isa, "fma_peak_gflops": round(peak, 1), "repeats": repeats}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
