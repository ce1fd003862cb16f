# Two commands on a fresh machine: `make demo` and `make test`.
# Both create .venv/ first (through `make setup`) when it is missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DATA ?= ../shared/data

.PHONY: setup demo test lint bench-shrec16 bench-speed bench-scaling bench-faust bench-pose bench-tracking clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@bash scripts/ensure_system_libs.sh
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	$(PY) -c "import open3d, scanmatch"
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m data_tools.demo

# The linter runs first: code that does not pass it does not pass the tests. Two pytest workers,
# one test file each (a file's fixtures are built once): most tests run on one core, and CI has two.
test: lint
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: $(STAMP)
	$(VENV)/bin/ruff check scanmatch data_tools tests

bench-shrec16: $(STAMP)
	$(VENV)/bin/scanmatch bench shrec16-partial --data $(DATA)/shrec16_partial --out out/bench_shrec16

bench-speed: $(STAMP)
	$(VENV)/bin/scanmatch bench speed --data $(DATA)/shrec16_partial --out out/bench_speed

bench-scaling: $(STAMP)
	$(VENV)/bin/scanmatch bench scaling --data $(DATA)/shrec16_partial --out out/bench_scaling

bench-faust: $(STAMP)
	$(PY) -m data_tools.faust_scans --data $(DATA)/faust_r --out out/faust_inputs
	$(VENV)/bin/scanmatch bench faust-scans --data out/faust_inputs --out out/bench_faust

bench-pose: $(STAMP)
	$(PY) -m data_tools.pose_scans --out out/pose_scans
	$(VENV)/bin/scanmatch bench faust-scans --data out/pose_scans --out out/bench_pose

bench-tracking: $(STAMP)
	$(PY) -m data_tools.sequence crane --data $(DATA)/vlasic_crane --out out/crane_scans
	$(VENV)/bin/scanmatch bench tracking --data out/crane_scans --out out/bench_tracking

clean:
	rm -rf $(VENV) out
