# The two commands of the README's quickstart, and a few more.
VENV ?= .venv
export MUJOCO_GL ?= egl

.PHONY: setup pipeline test test-fast check bench clean

setup:
	./scripts/setup.sh

pipeline: setup  ## the whole experiment on this machine (sim-siglip encoder, no router), report in runs/pipeline
	$(VENV)/bin/vlnav pipeline $(ARGS)

# One pytest worker per core, four at most (pytest-xdist): most tests wait on processes and the bus, so two
# workers on 2 cores took the suite from 32 to 22 minutes. A module (or the tests of one shared fixture) stays on
# one worker: tests/vlnav_testing.py. TEST_WORKERS=0 runs it in this process, one test at a time. The tests
# marked `alone` hold wall-clock bounds that a busy neighbour would break: they run afterwards, one at a time
# (exit status 5 is pytest's "no test selected"). --no-loadscope-reorder keeps the order tests/vlnav_testing.py
# gives (longest first): xdist's own puts the units with the most tests first, which started the long pipelines
# last and made a run 30 minutes.
TEST_WORKERS ?= auto
PYTEST = $(VENV)/bin/python -m pytest -q
PARALLEL = -n $(TEST_WORKERS) --maxprocesses 4 --dist loadgroup --no-loadscope-reorder

test: setup  ## every test, real processes and real zenoh
	$(PYTEST) $(PARALLEL) -m "not alone" $(ARGS)
	$(PYTEST) -m alone $(ARGS) || [ $$? = 5 ]

test-fast: setup  ## the edit loop: every test but those marked slow (the long end-to-end runs)
	$(PYTEST) $(PARALLEL) -m "not slow and not alone" $(ARGS)
	$(PYTEST) -m "alone and not slow" $(ARGS) || [ $$? = 5 ]

check: setup  ## lint, format and type checks (ruff, mypy strict on vlnav/common and vlnav/services), as CI runs them
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy vlnav/common vlnav/services

bench: setup  ## every benchmark; JSON and Markdown in runs/bench
	$(VENV)/bin/vlnav bench $(ARGS)

clean:
	rm -rf runs .pytest_cache .hypothesis
