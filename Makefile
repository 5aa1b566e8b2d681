# zipmvs_ros — the two README commands: `make test` and `make demo`.
# GPU/Jetson users pick their torch, e.g. `make test TORCH_SPEC="torch==2.5.0"` or
# TORCH_SPEC= (empty) to keep a torch that is already installed in the venv.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.zipmvs-installed
DEMO_OUT ?= out/demo
PYTEST_ARGS ?=

# Every rclpy process started from here stays on this machine, on its own domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( ($$$$ % 90) + 5 )))
# Idle OpenMP threads sleep instead of spinning, so the node, replay and tests share the cores.
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: install test demo bench check-aarch64 clean

install: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml requirements/ros-wheels.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	if [ -n "$(TORCH_SPEC)" ]; then $(PY) -m pip install --quiet "$(TORCH_SPEC)"; fi
	$(PY) -m pip install --quiet -r requirements/ros-wheels.txt
	$(PY) -m pip install --quiet -e ".[train,test,onnx,distributed]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS) test

demo: $(STAMP)
	$(VENV)/bin/zipmvs-demo --out $(DEMO_OUT)

bench: $(STAMP)
	$(VENV)/bin/zipmvs-bench --sizes 512x640 --views 5 --repeat 5

# The fused CPU kernels built and tested on aarch64 under qemu (an arm64 Debian root outside the
# repository, reused; needs root, and minutes to tens of minutes emulated): not part of `make test`.
check-aarch64:
	tools/check_aarch64.sh

clean:
	rm -rf $(VENV) build *.egg-info out
