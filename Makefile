# Two commands for a newcomer: `make demo` and `make test`. Each builds its own virtual environment.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
OPENPI_VENV ?= .venv-openpi
LEROBOT_VENV ?= .venv-lerobot
FLEET_VENV ?= .venv-fleet
# A side venv that also sees the test venv's packages (torch, the project, numpy): one line in a .pth file
PURELIB = -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'
see_test_venv = echo "import site; site.addsitedir('$$($(PY) $(PURELIB))')" > "$$($(1)/bin/python $(PURELIB))/oasis-test-venv.pth"

.PHONY: help venv demo lint test clean

help:
	@echo "make demo   start the server and the mock robot together"
	@echo "make test   install everything and run the test suite"
	@echo "make lint   ruff: lint and format check (configured in pyproject.toml)"

# Exact versions: requirements-torch.txt (which the server image installs too), then requirements-test.txt;
# pyproject.toml declares ranges (bring your own CUDA build of torch).
$(VENV)/.installed: pyproject.toml client/pyproject.toml requirements-torch.txt requirements-test.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -r requirements-torch.txt
	$(PIP) install -q -r requirements-test.txt
	$(PIP) install -q -e ./client -e .
	touch $@

venv: $(VENV)/.installed

# Stock openpi-client pins numpy<2, so it lives in a venv of its own; the tests run it as a subprocess.
$(OPENPI_VENV)/.installed:
	$(PYTHON) -m venv $(OPENPI_VENV)
	$(OPENPI_VENV)/bin/python -m pip install -q openpi-client==0.1.2 typing_extensions
	touch $@

# The real lerobot package, to load our recordings as LeRobot does. It pins torch<2.8 and pulls in training stacks we
# do not need, so it is installed without its dependencies beside the test venv (whose torch, numpy and pyarrow it
# sees through a .pth file), with the few more that loading a dataset imports.
$(LEROBOT_VENV)/.installed: $(VENV)/.installed
	$(PYTHON) -m venv $(LEROBOT_VENV)
	$(call see_test_venv,$(LEROBOT_VENV))
	$(LEROBOT_VENV)/bin/python -m pip install -q --no-deps lerobot==0.4.0 accelerate==1.16.0 av==18.1.1
	$(LEROBOT_VENV)/bin/python -m pip install -q datasets==4.1.1 huggingface-hub==0.35.3 jsonlines==4.0.0 \
		draccus==0.10.0 deepdiff==9.3.0 termcolor==3.4.0 einops==0.8.2
	touch $@

# Ray Serve for oasis-fleet (the project's [fleet] extra, pinned): a side venv, so the test venv keeps its own
# packages (Ray brings uvloop, which uvicorn would pick up).
$(FLEET_VENV)/.installed: $(VENV)/.installed
	$(PYTHON) -m venv $(FLEET_VENV)
	$(call see_test_venv,$(FLEET_VENV))
	$(FLEET_VENV)/bin/python -m pip install -q "ray[serve]==2.61.0"
	touch $@

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: $(VENV)/.installed $(OPENPI_VENV)/.installed $(LEROBOT_VENV)/.installed $(FLEET_VENV)/.installed
	OASIS_OPENPI_PYTHON=$(OPENPI_VENV)/bin/python OASIS_LEROBOT_PYTHON=$(LEROBOT_VENV)/bin/python \
		OASIS_FLEET_PYTHON=$(FLEET_VENV)/bin/python $(PY) -m pytest -q

# The server (with Rerun's web viewer) and the mock robot on loopback; settings in scripts/demo.sh's header.
demo: $(VENV)/.installed
	@VENV=$(VENV) bash scripts/demo.sh

clean:
	rm -rf $(VENV) $(OPENPI_VENV) $(LEROBOT_VENV) $(FLEET_VENV) .pytest_cache
