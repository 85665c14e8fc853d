# Two commands on a fresh machine: `make demo` and `make test`. Both set the machine up first.
SHELL := /bin/bash
VENV  ?= .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.setup-done
TORCH_VERSION := $(shell sed -n 's/^torch==//p' requirements/runtime.txt)
# PyTorch's index for torch when no CPU wheel is at hand (a CUDA one, e.g. .../whl/cu126, for a GPU build)
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu

.PHONY: setup demo test test-fast lint bench clean

setup: $(STAMP)

# requirements.txt only includes requirements/*.txt (one file per role); a change to any of them re-runs this.
$(STAMP): requirements.txt $(wildcard requirements/*.txt) setup.py
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  echo "installing Debian's libusb-1.0-0 (open3d needs it)"; \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null || \
	  { echo "could not install libusb-1.0-0 (run as root or: sudo apt-get install libusb-1.0-0)"; exit 1; }; \
	fi
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# torch first, as its CPU build: PyPI's Linux torch is the multi-GB CUDA one. A CPU wheel the configured
	@# indexes or find-links already hold is taken as it is; else it comes from PyTorch's CPU index.
	@$(PY) -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$(TORCH_VERSION)')" 2>/dev/null || \
	  $(PY) -m pip install -q "torch==$(TORCH_VERSION)+cpu" 2>/dev/null || \
	  $(PY) -m pip install -q "torch==$(TORCH_VERSION)" --index-url $(TORCH_INDEX) --extra-index-url https://pypi.org/simple
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# The node and the demo publisher as two processes over Fast DDS (shared memory, localhost only).
DEMO_PARAMS ?= --params-file launch_configs/indoor.yaml
# With the real 3DMatch pair the target is in its (Kinect-like) camera frame: the free-space test
# gets that camera; the demo moves its sources, so only the target's range image is used.
REAL_PAIR := $(wildcard ../shared/data/real/3dmatch_demo.npz)
ifneq ($(REAL_PAIR),)
DEMO_SENSOR ?= -p sensor_model:=pinhole -p sensor_width:=640 -p sensor_height:=480 -p sensor_fx:=585.0 \
	-p sensor_fy:=585.0 -p visibility_symmetric:=false
endif
demo: setup
	@export ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-42} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST FASTDDS_BUILTIN_TRANSPORTS=SHM; \
	$(PY) -m deep_pe_ros.ros.node --ros-args $(DEMO_PARAMS) $(DEMO_SENSOR) & node=$$!; \
	$(PY) -m deep_pe_ros.ros.demo_publisher --pairs 10 --with-failure; rc=$$?; \
	kill -INT $$node; wait $$node; exit $$rc

lint: setup
	$(VENV)/bin/ruff check deep_pe_ros test launch_configs setup.py benchmarks training

test: setup
	$(VENV)/bin/ruff check deep_pe_ros test launch_configs setup.py benchmarks training
	$(VENV)/bin/pytest -q --durations=15 test

test-fast: setup
	$(VENV)/bin/pytest -q -m "not ros and not slow" test

bench: setup
	$(VENV)/bin/deep-pe bench --data datasets/test/indoor_hi datasets/test/indoor_lo datasets/test/outdoor --out benchmarks/latest

clean:
	rm -rf build install log .pytest_cache
