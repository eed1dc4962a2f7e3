# Set-up and entry points. Each target creates .venv on first use and installs the dependencies
# of pyproject.toml once; a second run finds the stamp and installs nothing.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-unit lint bench bench-train install clean

install: $(STAMP)

$(STAMP): pyproject.toml tools/requirements.py
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PYTHON) tools/requirements.py dev > $(VENV)/requirements.txt
	$(PY) -m pip install --disable-pip-version-check --quiet -r $(VENV)/requirements.txt
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m platform.submit examples/quickstart.yaml

lint: $(STAMP)
	$(PY) -m ruff check .

# Two pytest-xdist workers: a serial run leaves one of the two cores idle most of the time (Ray
# start-ups, waits). A test file runs on one worker (its module fixtures, such as a Ray cluster, start
# once), except files marked `independent`, whose long tests are spread (tests/conftest.py).
# TEST_WORKERS=0 runs in one process.
TEST_WORKERS ?= 2

test: $(STAMP) lint
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup --durations=25

test-unit: $(STAMP)
	$(PY) -m pytest tests/unit

bench: $(STAMP)
	$(PY) -m benchmarks.sim_throughput --json
	$(PY) -m benchmarks.logging --json
	$(PY) -m benchmarks.scheduling --json
	$(PY) -m benchmarks.replay_report --json
	$(PY) -m benchmarks.ingest --json

bench-train: $(STAMP)
	$(PY) -m benchmarks.train_to_lap --track split_s --json

clean:
	rm -rf $(VENV)
