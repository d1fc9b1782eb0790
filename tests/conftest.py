"""Session-wide test environment: headless, loopback-only, files under a temp dir."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
# gymnasium-robotics writes a maze XML into the temp dir on every gym.make
os.environ.setdefault("TMPDIR", tempfile.mkdtemp(prefix="higoc-tests-"))
