# The two set-up commands (README): `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install the project into it on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint venv clean-venv lock lerobot-env

# LeRobot's own environment (its 0.4.4 pins torch<2.11, diffusers<0.36): the LeRobot policy
# backend, its dataset export and trainer run there (services/policy/lerobot/); ~8 GB
LEROBOT_VENV  := .venv-lerobot
LEROBOT_STAMP := $(LEROBOT_VENV)/.installed
LEROBOT_LOCK  := deploy/lerobot/requirements.lock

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

$(LEROBOT_STAMP): pyproject.toml $(LEROBOT_LOCK)
	test -x $(LEROBOT_VENV)/bin/python || $(PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install --quiet --no-cache-dir --upgrade pip
	$(LEROBOT_VENV)/bin/python -m pip install --quiet --no-cache-dir -c $(LEROBOT_LOCK) lerobot==0.4.4 -e '.[data]'
	touch $(LEROBOT_STAMP)

lerobot-env: $(LEROBOT_STAMP)

demo: $(STAMP)
	$(VENV)/bin/aba demo

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean-venv:
	rm -rf $(VENV)
