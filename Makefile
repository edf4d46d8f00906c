# The README's two commands: `make demo` (the main job on the tiny preset) and `make test`.
# Both are idempotent and install what they need: a .venv (torch==2.13.0 first, then the package with
# its dev extras: pytest, ruff and the ray extra for the grid test) and a Vulkan device for SAPIEN
# (scripts/ensure_vulkan.sh). The stamp is older than pyproject.toml after an edit there, so the next
# `make` reinstalls.
PY := .venv/bin/python
PIP := .venv/bin/pip
STAMP := .venv/.cnav-installed

.PHONY: setup demo test lint bench clean-data

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv .venv
	@$(PIP) install -q --upgrade pip >/dev/null 2>&1 || true
	@$(PIP) install -q torch==2.13.0
	@$(PIP) install -q -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP)
	@PYTHON=$(PY) bash scripts/ensure_vulkan.sh

demo: setup
	$(PY) scripts/demo.py

# two workers, one test file each at a time (module fixtures stay in one process; each worker has its own data
# folder, tests/conftest.py); the 15 slowest tests are printed so that the suite's time stays visible
test: setup
	$(PY) -m pytest -x -q -n 2 --dist loadfile --durations=15 tests

lint: setup
	.venv/bin/ruff check cnav_sapien agents continual scripts tests

bench: setup
	$(PY) scripts/bench_env.py --json
