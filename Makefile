# pservo: the two set-up commands are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install test test-fast demo bench clean

install: $(STAMP)

# One virtual environment for everything; re-made when the dependencies change.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -m pservo.devices.sim.aot   # the sim kernel ahead of time (start-up); on failure numba is used
	$(PY) -m compileall -q pservo     # byte code now: also where PYTHONDONTWRITEBYTECODE is set
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# the edit-test tier: everything but child processes, wall-clock pacing, CAN processes and slow tests
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not subprocess and not realtime and not can_process"

demo: $(STAMP)
	$(VENV)/bin/pservo --seed 7 demo   # the seed of the README's numbers

bench: $(STAMP)
	@for f in bench/*.py; do echo "== $$f"; $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) runs build dist .pytest_cache pservo/devices/sim/_kernel_aot*
