# Two commands on a fresh machine: `make demo` and `make test`.
# Both create .venv/ first (through `make setup`) when it is missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench-shrec16 bench-scaling clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@bash scripts/ensure_system_libs.sh
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -c "import open3d, scanmatch" 
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m scanmatch.demo

test: $(STAMP)
	$(PY) -m pytest -q

bench-shrec16: $(STAMP)
	$(VENV)/bin/scanmatch bench shrec16-partial --data ../shared/data/shrec16_partial --out out/bench_shrec16

bench-scaling: $(STAMP)
	$(VENV)/bin/scanmatch bench scaling --out out/bench_scaling

clean:
	rm -rf $(VENV) out
