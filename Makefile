# The two commands a fresh machine needs: `make demo` and `make test` (each sets up first).
VENV := .venv
PY := $(VENV)/bin/python
SFM := $(VENV)/bin/sfm
DEMO_WS := work/demo

.PHONY: setup demo test lint bench clean

setup: $(VENV)/.installed

# ba_loops.py: its ahead-of-time build is named after its content (sfm_cli/geometry/ba_kernels.py)
$(VENV)/.installed: pyproject.toml scripts/setup.sh sfm_cli/geometry/ba_loops.py
	scripts/setup.sh
	touch $@

demo: setup
	$(SFM) run sample_data/images -w $(DEMO_WS) --intrinsics sample_data/K.txt
	$(SFM) info -w $(DEMO_WS)

test: setup
	$(PY) -m pytest -q
	$(VENV)/bin/ruff check sfm_cli tests scripts

lint: setup
	$(VENV)/bin/ruff check sfm_cli tests scripts

bench: setup
	$(PY) scripts/bench.py --repeat 3

clean:
	rm -rf work
