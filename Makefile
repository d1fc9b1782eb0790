# Every target sets up its own virtualenv at .venv. torch is installed first, pinned to the
# CPU wheel, so that nothing else pulls a CUDA build.
VENV    := .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed

# Loopback-only Ray, no SDL window, headless MuJoCo.
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER := 0
export SDL_VIDEODRIVER := dummy
export MUJOCO_GL := egl
export PYTHONUNBUFFERED := 1

.PHONY: venv browser test typecheck lint demo serve bench bench-anchor clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# Debian's chromium for the dashboard tests (driven by Playwright through executable_path, so
# no browser is downloaded). Installed when missing and we are root; otherwise those tests skip
# (and fail under CI).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else \
	    echo "chromium is missing: sudo apt-get install chromium (the dashboard tests skip without it)" >&2; \
	  fi; }

test: venv browser typecheck lint
	$(VENV)/bin/pytest -q -ra --durations=15  # the slowest tests named, to keep the suite well under 20 minutes

typecheck: venv
	$(VENV)/bin/mypy

# the direction of imports between packages ([tool.importlinter] in pyproject.toml), and ruff
lint: venv
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

demo: venv
	$(VENV)/bin/higoc demo

serve: venv
	$(VENV)/bin/higoc serve

bench: venv
	$(PY) -m bench.run

# The external anchor (issue 21): d3rlpy 2.8.1's CQL, IQL, TD3+BC and BC, in their own venv, on
# the datasets our data stage builds, evaluated in our tasks by our protocol and seeds
# (bench/d3rlpy_anchor.py; its defaults: roundabout medium and expert, 5,000 steps, 2x128, batch
# 256, seeds 0 and 1, 20 episodes, 1 thread). More flags: make bench-anchor ANCHOR_ARGS="--ours bc,iql"
bench-anchor: venv
	bash bench/setup_d3rlpy.sh
	$(PY) -m bench.d3rlpy_anchor $(ANCHOR_ARGS)

clean-venv:
	rm -rf $(VENV)
