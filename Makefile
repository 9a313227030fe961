# Two set-up commands on a fresh machine: `make demo` and `make test`.
# Each creates the virtualenv it needs; nothing is installed by hand.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast bench fixtures clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	# printcore is a second, independent host peer; its own pins are too old, so no deps.
	$(PY) -m pip install -q --no-deps 'printrun>=2.0'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m sublayer.daemon.demo

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not e2e"

bench: $(STAMP)
	$(PY) bench/run_all.py

fixtures:
	$(PYTHON) fixtures/make_fixtures.py

clean:
	rm -rf $(VENV) out artifacts
