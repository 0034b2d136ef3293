# `make demo` and `make test` work on a fresh clone: they create .venv and install the project into it.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench verify tables clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

demo: $(STAMP)
	$(PY) tools/demo.py

bench: $(STAMP)
	$(PY) tools/bench_step.py

verify: $(STAMP)
	$(PY) tools/verify_offline.py

tables: $(STAMP)
	$(PY) tools/reproduce_tables.py --json out/tables.json --md out/tables.md --plots out/plots

clean:
	rm -rf $(VENV) .pytest_cache
