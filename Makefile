# Two entry points (README): `make study` runs the main job, `make test` the test suite.
# Each builds its own .venv from scratch on a fresh machine (Python 3.11).
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -c constraints.txt -e ".[test]"
	touch $(STAMP)

.PHONY: install study test bench bench-compare
install: $(STAMP)

# The paper's planar 2-DOF Monte Carlo study: 30 random pairs, seed 0, T = 4 s.
study: $(STAMP)
	$(VENV)/bin/ffjax study --system planar2 --n 30 --seed 0 --time 4 --out results/planar2-n30-seed0

# Two workers; a file with module fixtures stays on one worker (its xdist_group mark); after
# a run cut short (a worker crash, an internal error) every test that did not pass runs again
# (tests/run_suite.sh says how).
test: $(STAMP)
	tests/run_suite.sh $(VENV)/bin/python $(VENV)/test.log

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/solve_bench.py

# ffjax vs scipy solve_bvp vs CasADi + IPOPT on the same planar2 pairs (issue 7; CPU, about an hour).
bench-compare: $(STAMP)
	$(VENV)/bin/python -m pip install -q -c constraints.txt -e ".[bench]"
	PYTHONPATH=. $(VENV)/bin/python benchmarks/compare_bench.py --sizes 1 10 100 1000 --robust-sizes 100 1000 --competitor-pairs 100
