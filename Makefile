# The two set-up commands (README): `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install the project into it on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint venv clean-venv lock

# the versions come from requirements.lock (those RESULTS.md was made with); `make lock` updates it
$(STAMP): pyproject.toml requirements.lock
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --no-cache-dir --upgrade pip
	$(PY) -m pip install --quiet --no-cache-dir -c requirements.lock -e '.[dev]'
	touch $(STAMP)

# re-resolve every dependency at the newest versions the index has and pin them (then re-run the
# experiments behind RESULTS.md); `$(PY) deploy/lock.py` alone pins what this venv has
lock: $(STAMP)
	$(PY) deploy/lock.py --upgrade

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/aba demo

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean-venv:
	rm -rf $(VENV)
