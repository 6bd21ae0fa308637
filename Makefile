# Two entry points for a fresh machine: `make demo` (set up + run the main job on examples/room) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
SEQ := $(VENV)/bin/seqplanes
OUT ?= out

.PHONY: setup demo test lint bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@# open3d needs libusb-1.0 at import time; install it where it is missing and apt is available.
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then \
	  if command -v apt-get >/dev/null; then \
	    (apt-get install -y libusb-1.0-0 || (apt-get update && apt-get install -y libusb-1.0-0)); \
	  else echo "warning: libusb-1.0 missing and no apt-get; install it for open3d"; fi; fi
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	@# The CPU torch build that this machine keeps on disk; never the multi-GB CUDA build.
	$(PY) -m pip install torch==2.13.0
	$(PY) -m pip install -e '.[dev]'
	touch $@

demo: setup
	$(SEQ) reconstruct examples/room -o $(OUT)/scene.glb --rrd $(OUT)/scene.rrd --preview $(OUT)/scene.png

test: setup
	$(VENV)/bin/ruff check seqplanes tests benchmarks examples
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check seqplanes tests benchmarks examples

clean:
	rm -rf $(VENV) $(OUT)
