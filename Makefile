# Two commands do all the set-up on a fresh machine:
#   make demo   runs a recipe on a small embedded default (creates .venv on first use)
#   make test   runs the test suite (creates .venv on first use)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned: an open range would pull a multi-GB CUDA build
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

.PHONY: install test test-all demo lint bench
install: $(STAMP)

# two pytest workers: the tests are single-threaded (tests/conftest.py pins torch to one thread);
# loadgroup keeps the tests of one xdist_group (the Ray tests: one Ray instance) on one worker
test: $(STAMP)
	$(PY) -m pytest -m "not slow" -n 2 --dist loadgroup

test-all: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup

demo: $(STAMP)
	$(PY) recipes/ship_steering_small.py --setting H_GPOMDP_PGPE --runs 4 --envs 10 --epochs 3 --episodes 40 --eval-episodes 10

lint: $(STAMP)
	$(PY) -m ruff check .

# the tables of docs/performance.md (benchmarks/README.md lists the others)
bench: $(STAMP)
	$(PY) benchmarks/throughput.py --repeats 3
	$(PY) benchmarks/graph_overhead.py
	$(PY) benchmarks/masked_six_blocks.py
