# Two entry points for a fresh machine: `make demo` (set up + run the main job on examples/room) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
SEQ := $(VENV)/bin/seqplanes
OUT ?= out
# where `make assets` unpacks the Sweet Home 3D catalogues (outside the repository; also searched: data/assets/)
ASSETS_DIR ?= $(HOME)/.cache/seqplanes/assets
# ASSETS_PACKAGES="sweethome3d sweethome3d-furniture" adds the contributed furniture library (~120 MB)
ASSETS_PACKAGES ?= sweethome3d

.PHONY: setup demo test lint bench clean assets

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

# Furniture models and photographic textures for `seqplanes synth` (docs/synth.md): only the data files of Debian's
# packages, fetched with `apt-get download` and unpacked with `dpkg -x` (no Java runtime is installed). Never fails:
# without apt or network, synth keeps its procedural rooms and says so.
assets:
	@if ls $(ASSETS_DIR)/sweethome3d/sweethome3d.jar >/dev/null 2>&1 && { [ "$(ASSETS_PACKAGES)" = sweethome3d ] || \
	    ls $(ASSETS_DIR)/sweethome3d/furniture/*.sh3f >/dev/null 2>&1; }; then \
	  echo "assets: catalogues already in $(ASSETS_DIR)/sweethome3d"; \
	elif ! command -v apt-get >/dev/null 2>&1 || ! command -v dpkg >/dev/null 2>&1; then \
	  echo "assets: no apt-get/dpkg on this machine; synth uses procedural rooms (docs/synth.md: installing the catalogue)"; \
	else \
	  tmp=$$(mktemp -d) && cd $$tmp && \
	  if apt-get download $(ASSETS_PACKAGES) >/dev/null 2>&1 || \
	     { apt-get update >/dev/null 2>&1 && apt-get download $(ASSETS_PACKAGES) >/dev/null 2>&1; }; then \
	    for deb in *.deb; do dpkg -x $$deb root; done && mkdir -p $(ASSETS_DIR)/sweethome3d && \
	    cp -r root/usr/share/sweethome3d/. $(ASSETS_DIR)/sweethome3d/ && \
	    for c in root/usr/share/doc/*/copyright; do cp $$c $(ASSETS_DIR)/sweethome3d/copyright.$$(basename $$(dirname $$c)); done && \
	    echo "assets: $(ASSETS_PACKAGES) unpacked into $(ASSETS_DIR)/sweethome3d (GNU GPL / CC-BY 3.0, see copyright.*)"; \
	  else echo "assets: apt-get download $(ASSETS_PACKAGES) failed (no network?); synth uses procedural rooms"; fi; \
	  rm -rf $$tmp; \
	fi

demo: setup
	$(SEQ) reconstruct examples/room -o $(OUT)/scene.glb --rrd $(OUT)/scene.rrd --preview $(OUT)/scene.png

test: setup
	$(VENV)/bin/ruff check seqplanes tests benchmarks examples
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check seqplanes tests benchmarks examples

clean:
	rm -rf $(VENV) $(OUT)
