# Two commands do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip --disable-pip-version-check -q

.PHONY: demo test test-fast bench lint venv clean docs gallery

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

$(VENV)/.installed-core: $(VENV)/bin/python pyproject.toml
	$(PIP) install -e .
	touch $@

# The browser tests (tests/test_browser.py) drive Debian's chromium with Playwright
# (the `test` extra); Playwright's own browser download is not used.
# The notebook extra lets tests/test_notebooks.py execute notebooks/*.ipynb in a kernel of this venv.
# The docs extra lets tests/test_docs.py build the documentation with warnings as errors.
$(VENV)/.installed-test: $(VENV)/.installed-core
	$(PIP) install -e '.[test,notebooks,docs]'
	@command -v /usr/bin/chromium >/dev/null || { \
	  echo "installing Debian's chromium for the browser tests"; \
	  if [ "$$(id -u)" -eq 0 ]; then SUDO=; elif command -v sudo >/dev/null; then SUDO=sudo; \
	  else echo "error: installing chromium needs root or sudo (apt-get install chromium)" >&2; exit 1; fi; \
	  $$SUDO apt-get update -qq && $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed-test
	$(PIP) install -e '.[dev,bench]'
	touch $@

venv: $(VENV)/.installed-core

demo: $(VENV)/.installed-core
	@mkdir -p out
	MPLBACKEND=Agg $(PY) -m hybrid_impedance demo --out out

# Two workers: the suite is CPU-bound simulation (CI has 2 cores).
test: $(VENV)/.installed-test
	MPLBACKEND=Agg $(PY) -m pytest -q -n 2

test-fast: $(VENV)/.installed-test
	MPLBACKEND=Agg $(PY) -m pytest -q -m "not slow"

# Benchmarks (benchmarks/README.md): pytest-benchmark writes out/bench.json, then the report prints
# the medians, the ratios to the Pinocchio floor and PASS/FAIL against the targets (never fails on
# timing). BENCH_ARGS adds pytest options, e.g. BENCH_ARGS='-k panda' or '--benchmark-max-time=2'.
# The default timer is the thread's CPU time: on a shared machine wall time also counts the
# milliseconds other processes hold the core (BENCH_TIMER=time.perf_counter for wall time).
BENCH_ARGS ?=
BENCH_TIMER ?= time.thread_time
$(VENV)/.installed-bench: $(VENV)/.installed-core
	$(PIP) install -e '.[bench]'
	touch $@

bench: $(VENV)/.installed-bench
	@mkdir -p out
	$(PY) -m pytest benchmarks -q --benchmark-json=out/bench.json --benchmark-sort=name \
	  --benchmark-timer=$(BENCH_TIMER) --benchmark-columns=min,median,iqr,rounds $(BENCH_ARGS)
	$(PY) -m benchmarks.report out/bench.json

# Documentation (docs/): Sphinx + MyST, HTML in out/docs; warnings are errors, as in tests/test_docs.py.
# `make gallery` reruns every scenario once and redraws docs/_static/gallery/ (a few minutes); the build
# warns about a registered scenario without a figure there.
$(VENV)/.installed-docs: $(VENV)/.installed-core
	$(PIP) install -e '.[docs]'
	touch $@

docs: $(VENV)/.installed-docs
	MPLBACKEND=Agg $(PY) -m sphinx -W --keep-going -q -b html docs out/docs
	@echo "open out/docs/index.html"

gallery: $(VENV)/.installed-core
	MPLBACKEND=Agg $(PY) docs/gallery.py

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check src tests benchmarks docs
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) out .pytest_cache
