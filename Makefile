# Two commands do all the set-up on a fresh machine with only Python:
#   make demo   # the main job: the whole pipeline on the quick preset (CPU)
#   make test   # the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Cheaper LLVM passes shorten CPU compiles; XLA's backend optimisation level 0 would
# shorten them a little more but makes the 10-capsule step run ~50x slower.
export XLA_FLAGS ?= --xla_llvm_disable_expensive_passes=true

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,rl]'
	touch $(STAMP)

# Two jobs: independent stages run side by side, one per core (compiles use one core each).
demo: $(STAMP)
	$(PY) -m experiments.reproduce --preset quick --workdir runs/quick --jobs 2

# Two workers: XLA compiles one program per core, and compiling is most of the suite's time.
# Whole files go to one worker, so a module's compiled fixtures are built once. The notebooks
# keep the paper preset's outputs; they run here on the test preset, first and in the same
# run, so that no worker idles: xdist's default order (most tests first) would queue all
# three one-cell notebooks on one worker at the end.
test: $(STAMP)
	DLOM_JAX_PRESET=test $(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder \
	  --nbmake notebooks tests

bench: $(STAMP)
	$(PY) -m experiments.bench_sim --preset quick

clean:
	rm -rf $(VENV) runs
