# Two commands set everything up on a fresh machine (Python >= 3.10, make, network to PyPI):
#   make demo   - creates .venv, installs, runs the main job on a shipped scene -> out/<scene>/
#   make test   - creates .venv, installs with the test extra, runs the default test suite
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
DEMO_SCENE ?= scenes/drumloop.toml
DEMO_FRAMES ?= 150

.PHONY: demo test test-slow bench bench-quick stress clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/sandbox run $(DEMO_SCENE) --frames $(DEMO_FRAMES) --force --out out/$(basename $(notdir $(DEMO_SCENE))) --video out/$(basename $(notdir $(DEMO_SCENE))).mp4

test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2

test-slow: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 -m slow

# The benchmark suite: scaling 1k-1M, run time against error, stress; regenerates
# docs/benchmarks_suite.md and its plots (about an hour on the 2-core VM; the peers need the `bench`
# extra, installed here).  bench-quick: a shape check (< 2 min).
bench: $(VENV)/.installed
	$(PY) -m pip install -q -e '.[test,bench]'
	$(VENV)/bin/sandbox bench --suite --parts scaling,sweep,stress,paper,peers --out out/bench_suite --docs docs

bench-quick: $(VENV)/.installed
	$(VENV)/bin/sandbox bench --suite --quick --out out/bench_quick

stress: $(VENV)/.installed
	$(VENV)/bin/sandbox stress --json out/stress.json

clean:
	rm -rf $(VENV) out .pytest_cache
