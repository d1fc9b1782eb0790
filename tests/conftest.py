"""Session-wide test environment: headless, loopback-only, files under a temp dir."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
# torch's default, a thread per core, is the slow case on a machine with other work (6x for
# `higoc run`, BENCHMARKS.md "Threads of higoc run"); set before anything imports torch, and
# inherited by the subprocesses tests start. A test that wants more calls torch.set_num_threads.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# gymnasium-robotics writes a maze XML into the temp dir on every gym.make
os.environ.setdefault("TMPDIR", tempfile.mkdtemp(prefix="higoc-tests-"))
# Minari's datasets (data.behaviour "minari", `higoc data export --minari`) under a root of the
# session's own, never the user's ~/.minari or their MINARI_DATASETS_PATH; set before Ray starts,
# so its workers (the service tests' dataset stages) read the same root
os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="higoc-minari-")
