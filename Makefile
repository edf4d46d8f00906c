# The README's two commands: `make demo` (the main job on the tiny preset) and `make test`.
# Both are idempotent and install what they need: a .venv (torch==2.13.0 first, then the package with
# its dev extras: pytest, ruff and the ray extra for the grid test) and a Vulkan device for SAPIEN
# (scripts/ensure_vulkan.sh). Every package is installed at the version constraints.txt pins (`make lock`
# rewrites it from the .venv), so that every fresh machine trains with the same libraries (the grid's runs span
# machines). The stamp is older than pyproject.toml or constraints.txt after an edit there, so the next `make`
# reinstalls.
PY := .venv/bin/python
PIP := .venv/bin/pip
STAMP := .venv/.cnav-installed

.PHONY: setup demo test lint bench lock clean-data

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || python3 -m venv .venv
	@$(PIP) install -q --upgrade pip >/dev/null 2>&1 || true
	@$(PIP) install -q torch==2.13.0
	@$(PIP) install -q -e '.[dev]' -c constraints.txt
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

# pin what the .venv holds now (after a deliberate upgrade); the local label (+cpu) is dropped, so the pin
# matches the wheel that `pip install torch==2.13.0` finds
lock: setup
	@{ echo "# pip constraints: the exact versions make setup installs (make lock regenerates this file)"; \
	  $(PIP) freeze --exclude-editable | sed 's/+[a-z0-9.]*$$//'; } > constraints.txt

bench: setup
	$(PY) scripts/bench_env.py --json
