# HILQ: `make study` runs the default study, `make test` the test suite. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: study demo test test-slow test-studies lint bench lock browser

# pip's own output (this machine's index warnings among it) goes to $(VENV)/install.log; its
# last lines are shown if the install fails.
$(STAMP): pyproject.toml requirements.lock
	@echo "make: setting up $(VENV) from requirements.lock (pip's output: $(VENV)/install.log)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@# Exact versions from the lock; torch==2.13.0 resolves to the CPU build on this machine kind.
	@{ $(PY) -m pip install -q --upgrade "pip>=24" && \
	  $(PY) -m pip install -q -c requirements.lock -e ".[test,dev,plots]"; \
	} > $(VENV)/install.log 2>&1 || { tail -n 40 $(VENV)/install.log; exit 1; }
	@touch $(STAMP)

study: $(STAMP)
	$(VENV)/bin/hilq run tune_configs/local.yaml

demo: $(STAMP)
	$(VENV)/bin/hilq demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The console's browser test drives Debian's Chromium and ChromeDriver (browser builds that
# other installers download do not run here); installed once, when missing.
browser:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || { \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q chromium chromium-driver || \
	  { $$SUDO apt-get update -q && $$SUDO apt-get install -y -q chromium chromium-driver; }; }

test: lint browser
	$(PY) -m pytest

test-slow: $(STAMP)
	$(PY) -m pytest -m slow

# The end-to-end studies: the session's smoke study and every test that reads it, and the
# studies of their own (signals, a 3-node cluster, plugins, the MiniGrid envs, shifts). CI runs
# them after `make test`, which stays a few minutes (its end-to-end check: a minimal study).
test-studies: $(STAMP)
	$(PY) -m pytest -m study

bench: $(STAMP)
	$(PY) benchmarks/bench_env.py
	$(PY) benchmarks/bench_estimators.py
	$(PY) benchmarks/bench_eval.py
	$(PY) benchmarks/bench_dtype.py
	$(PY) benchmarks/bench_train.py

lock: $(STAMP)
	{ sed -n '1,3p' requirements.lock; $(VENV)/bin/pip freeze --exclude-editable | sed 's/+cpu$$//'; } > requirements.lock.new
	mv requirements.lock.new requirements.lock
