"""C kernels shipped as source beside this module, compiled on first use with the machine's C
compiler and loaded through ctypes.

A kernel is only used where it can run: the CPU has the instructions it needs (read from
/proc/cpuinfo), a compiler is there, the build succeeds and the kernel's init call says yes.
Anything else leaves ``load`` returning None with the reason in ``why_not``, and callers keep
their PyTorch path. ``HIGOC_NATIVE=0`` turns every kernel off (the A side of an A/B run).

The shared object lands in ``$HIGOC_NATIVE_CACHE`` (default ``~/.cache/higoc/native``), named
by a hash of the source, the headers beside it and the flags, so a changed source is rebuilt and concurrent workers
never see a half-written file (each builds to a temp name and renames it into place).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
# no -Werror here: a newer compiler's new warning must not turn a kernel off (the tests build
# with it, tests/kernels/test_amx.py)
FLAGS = [
    "-O3",
    "-std=c11",
    "-fPIC",
    "-shared",
    "-Wall",
    "-Wextra",
    "-mfma",
    "-mavx512f",
    "-mavx512bw",
    "-mavx512vl",
    "-mavx512dq",
    "-mavx512bf16",
    "-mamx-tile",
    "-mamx-bf16",
    "-fopenmp",
]
_CPU_FLAGS = {"amx": ("avx512f", "avx512bw", "avx512vl", "avx512_bf16", "amx_tile", "amx_bf16")}


@dataclass(frozen=True)
class Variant:
    """A library built from a source of another name with its own flags: the fp32 critic
    (critic_fp32.c), planner objective (planner_fp32.c) and SAC update (sac_fp32.c) for AVX2+FMA
    and, the same source at twice the vector width, AVX-512F."""

    source: str  # higoc/kernels/<source>.c
    cpu: tuple[str, ...]  # the /proc/cpuinfo flags it needs
    flags: list[str]  # the compiler's


_BASE = ["-O3", "-std=c11", "-fPIC", "-shared", "-Wall", "-Wextra", "-fopenmp"]
VARIANTS = {
    "critic_fp32_avx2": Variant("critic_fp32", ("avx2", "fma"), [*_BASE, "-mavx2", "-mfma"]),
    "critic_fp32_avx512f": Variant("critic_fp32", ("avx512f", "fma"), [*_BASE, "-mavx512f", "-mfma", "-DHIGOC_AVX512"]),
    # the planner's objective (planner_fp32.c), the same two widths
    "planner_fp32_avx2": Variant("planner_fp32", ("avx2", "fma"), [*_BASE, "-mavx2", "-mfma"]),
    "planner_fp32_avx512f": Variant(
        "planner_fp32", ("avx512f", "fma"), [*_BASE, "-mavx512f", "-mfma", "-DHIGOC_AVX512"]
    ),
    # the whole SAC update (sac_fp32.c), the same two widths
    "sac_fp32_avx2": Variant("sac_fp32", ("avx2", "fma"), [*_BASE, "-mavx2", "-mfma"]),
    "sac_fp32_avx512f": Variant("sac_fp32", ("avx512f", "fma"), [*_BASE, "-mavx512f", "-mfma", "-DHIGOC_AVX512"]),
}

_loaded: dict[str, ctypes.CDLL | None] = {}
why_not: dict[str, str] = {}


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def cache_dir() -> Path:
    env = os.environ.get("HIGOC_NATIVE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "higoc" / "native"


def build(name: str) -> Path:
    """Compile higoc/kernels/<name>.c, or a variant's source with its flags (VARIANTS), if not
    already built, and return the shared object's path. Raises RuntimeError with the
    compiler's output when the build fails."""
    variant = VARIANTS.get(name)
    source = HERE / f"{variant.source if variant else name}.c"
    flags = variant.flags if variant else FLAGS
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise RuntimeError("no C compiler (gcc or cc) on PATH")
    # the headers the sources include (vec_fp32.h) are hashed too: a changed header rebuilds
    headers = b"".join(h.read_bytes() for h in sorted(HERE.glob("*.h")))
    digest = hashlib.sha256(source.read_bytes() + headers + " ".join([cc, *flags]).encode()).hexdigest()[:16]
    out = cache_dir() / f"{name}-{digest}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        proc = subprocess.run([cc, *flags, "-o", tmp, str(source)], capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"{cc} failed on {source.name}: {proc.stderr.strip()[-2000:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def load(name: str) -> ctypes.CDLL | None:
    """The kernel library ``name`` (built if need be), or None where it cannot run here."""
    if name in _loaded:
        return _loaded[name]
    lib: ctypes.CDLL | None = None
    variant = VARIANTS.get(name)
    missing = sorted(set(variant.cpu if variant else _CPU_FLAGS.get(name, ())) - cpu_flags())
    if os.environ.get("HIGOC_NATIVE", "1") == "0":
        why_not[name] = "HIGOC_NATIVE=0"
    elif missing:
        why_not[name] = f"the CPU lacks {', '.join(missing)}"
    else:
        try:
            lib = ctypes.CDLL(str(build(name)))
            init = getattr(lib, "higoc_amx_init", None)
            if init is not None and init() != 0:
                why_not[name] = "Linux refused the AMX tile state (arch_prctl ARCH_REQ_XCOMP_PERM)"
                lib = None
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            why_not[name] = str(exc)
            lib = None
    _loaded[name] = lib
    return lib


class VectorKernel:
    """A C kernel built twice, for AVX-512F and for AVX2 (``<stem>_avx512f``, ``<stem>_avx2`` in
    VARIANTS), loaded once at the widest the CPU runs; ``bind(lib)`` declares its functions'
    signatures. AVX-512F cannot be tried on an AVX2-only machine, so it is the same C at twice
    the width."""

    def __init__(self, stem: str, bind: Callable[[ctypes.CDLL], None]) -> None:
        self.stem = stem
        self.bind = bind
        self._lib: ctypes.CDLL | None = None
        self._name: str | None = None
        self._tried = False

    def library(self) -> ctypes.CDLL | None:
        if not self._tried:
            self._tried = True
            widths = ["avx512f", "avx2"] if "avx512f" in cpu_flags() else ["avx2"]
            for name in (f"{self.stem}_{w}" for w in widths):
                lib = load(name)
                if lib is not None:
                    self.bind(lib)
                    self._lib, self._name = lib, name
                    break
        return self._lib

    def variant(self) -> str | None:
        """Which build runs here: "avx2" or "avx512f" (None where none does)."""
        self.library()
        return None if self._name is None else self._name.removeprefix(f"{self.stem}_")

    def why_not(self) -> str | None:
        """Why no build runs here (None when one does)."""
        if self.library() is not None:
            return None
        return why_not.get(f"{self.stem}_avx2", "not built")
