# make demo: set up .venv from pyproject.toml and run the main job on the bundled default cell.
# make test: set up .venv and run the test suite.
PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-record venv clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/servoplan demo

# pytest-xdist workers (default: this 2-core machine's cores), a test file per worker at a time; the slowest tests listed at the end
TEST_WORKERS ?= 2
test: $(STAMP)
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) --dist loadfile --durations=15

bench: $(STAMP)
	$(VENV)/bin/servoplan bench

# the committed record and the README table made from it: run on a quiet machine at a clean commit
bench-record: $(STAMP)
	$(VENV)/bin/servoplan bench --json docs/bench/latest.json --readme README.md

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
