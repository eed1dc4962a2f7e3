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

test: $(STAMP) lint
	$(PY) -m pytest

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
