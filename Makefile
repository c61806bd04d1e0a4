# Set-up and everyday commands. Each target works on a fresh machine on its own.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
# The CPU build of torch: a plain `torch` requirement can pull a multi-GB CUDA build.
TORCH  ?= torch==2.13.0

# The lock: the exact versions of every other package (`make lock` writes it from .venv).
LOCK   ?= constraints.txt

# `make drift`: the newest releases (no lock) in their own venv. torch stays at TORCH unless
# DRIFT_TORCH=torch (PyPI's newest Linux torch is the CUDA build, several GB).
DRIFT_VENV  ?= .venv-drift
DRIFT_TORCH ?= $(TORCH)
DRIFT_ARGS  ?=

.PHONY: venv lock demo test test-slow bench lint docs drift clean

$(VENV)/.installed: pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -c $(LOCK) -e ".[test]"
	touch $@

# The optional tool sets on top of the test install: $(VENV)/.installed-docs, -lint.
$(VENV)/.installed-%: $(VENV)/.installed pyproject.toml $(LOCK)
	$(PY) -m pip install -q -c $(LOCK) -e ".[test,$*]"
	touch $@

lock: $(VENV)/.installed-docs $(VENV)/.installed-lint  ## write constraints.txt from .venv (after a deliberate upgrade)
	{ sed -n '1,3p' $(LOCK); $(PY) -m pip freeze | grep -v '^-e \|^torch==' | LC_ALL=C sort -f; } > $(LOCK).new
	mv $(LOCK).new $(LOCK)

venv: $(VENV)/.installed

demo: venv  ## the main job: A-OPS end to end on a dm-control cartpole swingup policy zoo (built and cached on first run)
	OPENBLAS_NUM_THREADS=1 $(PY) -m torchrl_aops.integrations.main_job

test: venv  ## the test suite without the long end-to-end tests: two workers, then the `serial` ones alone
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(PY) -m pytest -n 2 --dist worksteal -m "not serial and not slow" --durations=20; \
	status=$$?; \
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -m "serial and not slow" --durations=10 || status=1; \
	exit $$status

test-slow: venv  ## the long end-to-end tests (`slow`: installs, examples, kills, Ray faults); .ci/run runs them too
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(PY) -m pytest -n 2 --dist worksteal -m "slow and not serial" --durations=10; \
	status=$$?; \
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -m "slow and serial" --durations=10 || status=1; \
	exit $$status

drift: venv  ## the newest releases (no lock) in .venv-drift: what moved, and the main job's digits beside the locked ones (docs/reproducibility.md)
	test -x $(DRIFT_VENV)/bin/python || $(PYTHON) -m venv $(DRIFT_VENV)
	$(DRIFT_VENV)/bin/python -m pip install -q --upgrade pip
	printf '%s\n' "$(DRIFT_TORCH)" > $(DRIFT_VENV)/torch-constraint.txt
	$(DRIFT_VENV)/bin/python -m pip install -q --upgrade --upgrade-strategy eager \
		-c $(DRIFT_VENV)/torch-constraint.txt "$(DRIFT_TORCH)" -e ".[envs,cli,plot]"
	$(PY) benchmarks/drift.py --locked $(PY) --newest $(DRIFT_VENV)/bin/python $(DRIFT_ARGS)

bench: venv  ## the paper's cartpole_swingup experiment on the released data (~6 min)
	$(PY) benchmarks/paper_cartpole.py

lint: $(VENV)/.installed-lint  ## ruff check, ruff format --check, mypy (the whole package, integrations included)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

docs: $(VENV)/.installed-docs  ## the API reference and notes into site/, warnings as errors (no internet needed)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

clean:
	rm -rf $(VENV) $(DRIFT_VENV) .pytest_cache .mypy_cache site
