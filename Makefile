# scenefix: two commands. Both create .venv on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# torch is pinned here (a CPU build lies on local disk); pyproject keeps a range in its [train] extra.
# The vehicles need neither torch nor matplotlib: pip install . (a Raspberry Pi), or .[train,report] to develop.
TORCH_PIN := torch==2.13.0

.PHONY: demo test lint install clean bench

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip >/dev/null
	$(BIN)/python -m pip install "$(TORCH_PIN)"
	$(BIN)/python -m pip install -e ".[test,train,report,city]"
	@# an older .venv holds opencv-python-headless too: it and the contrib build share the cv2 folder
	if $(BIN)/python -m pip show -q opencv-python-headless >/dev/null 2>&1; then \
	  $(BIN)/python -m pip uninstall -y -q opencv-python-headless && \
	  $(BIN)/python -m pip install -q --force-reinstall --no-deps opencv-contrib-python-headless; fi
	@# optional: the RealSense extra lets the tests play the real D435 recording (needs libusb-1.0-0)
	-$(BIN)/python -m pip install -e ".[test,train,report,city,realsense]" || echo "note: pyrealsense2 unavailable, its tests will skip"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/scenefix-sitl demo

# the suite on the machine's CPUs (logical cores, at most 4 workers), one test file per worker at a time (a module's
# fixtures, e.g. a firmware run, then run once); plain `pytest` runs it serially
test: $(STAMP)
	$(BIN)/python -m pytest -q -n logical --maxprocesses 4 --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
