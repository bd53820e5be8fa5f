# Two entry points: `make demo` runs the whole pipeline on the built-in synthetic scene,
# `make test` runs the test suite (what .ci/run calls). Both create or refresh the virtual
# environment first. `make test-fast` is the unit tier: no training, no rendered scenes.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint test-slow bench-speed bench-accuracy bench-graph bench-scale gpu-check clean-venv

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/transcamp demo --out runs/demo

# one pytest-xdist worker per core; loadscope keeps a module on one worker, so its module fixtures
# are built once (README, "Tests", has the timings)
test: lint
	$(PY) -m pytest -q -n auto --dist loadscope

# the unit tier (README, "Tests"): geometry, readers, layers, losses, metrics and files; a module
# belongs here when it trains nothing and renders no scene
FAST_TESTS := tests/datasets tests/model tests/graph/test_features.py tests/graph/test_viewgraph.py \
    tests/refine/test_refine.py tests/refine/test_triangulate.py tests/training/test_ema.py \
    tests/training/test_sampler.py tests/test_cli_errors.py tests/test_convert.py tests/test_formats.py \
    tests/test_digests.py tests/test_io.py tests/test_loss.py tests/test_messages.py tests/test_metrics.py tests/test_posefile.py \
    tests/test_poses.py tests/test_score.py tests/test_structure.py tests/test_windows.py

test-fast: lint
	$(PY) -m pytest -q -n auto --dist loadscope $(FAST_TESTS)

lint: $(STAMP)
	$(VENV)/bin/ruff check transcamp tests scripts

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench-speed: $(STAMP)
	$(VENV)/bin/transcamp bench speed --out runs/bench/speed.json

bench-scale: $(STAMP)
	$(VENV)/bin/transcamp bench scale --frames 1000,2000,4000 --out runs/bench/scale

# on a machine with a CUDA GPU (docs/usage.md, "GPU check"): one JSON, under 5 minutes
gpu-check: $(STAMP)
	$(PY) scripts/gpu_check.py --out runs/gpu_check.json

bench-graph: $(STAMP)
	$(VENV)/bin/transcamp bench graph --out runs/bench/graph.json

# the command of BENCHMARKS.md
bench-accuracy: $(STAMP)
	$(VENV)/bin/transcamp bench accuracy --captures fox,kitti_seq1,roof,bird \
	    --variants transcamp,no-mpnn,graph,temporal,posenet,retrieval,transcamp+refine,retrieval+refine,auto \
	    --seed 0,1,2 --out runs/bench/accuracy \
	    --steps 1200 --set loss.rho=l1 --set graph.two_view=true --set fox:graph.skip=3 \
	    --set kitti_seq1:graph.skip=4 --set roof:graph.skip=7 --set bird:graph.skip=7 --test-skip 1

clean-venv:
	rm -rf $(VENV)
