# The two commands of README.md: `make demo` (main job on bundled defaults) and `make test`.
# Both create the virtual environment and install the pinned dependencies first when needed.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The real `ros2` CLI, built from the Jazzy sources; third-party, so it stays in ../shared.
ROS2CLI_WHEELS := $(wildcard ../shared/wheels/ros2cli/*.whl)

.PHONY: demo test lint

$(STAMP): requirements.txt requirements-dev.txt setup.py setup.cfg $(ROS2CLI_WHEELS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements-dev.txt
	$(if $(ROS2CLI_WHEELS),$(BIN)/python -m pip install -q --no-deps $(ROS2CLI_WHEELS))
	$(BIN)/python -m pip install -q --no-deps -e .
	touch $@

demo: $(STAMP)
	$(BIN)/demo --out out/demo

lint: $(STAMP)
	$(BIN)/ruff check pcpnet_ros test launch setup.py
	$(BIN)/ruff format --check pcpnet_ros test launch setup.py
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q -ra -n 2 --dist loadfile
