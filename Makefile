# slscan: `make demo` sets up and runs the whole pipeline on a simulated archive;
# `make test` runs the tests. Both start from nothing but Python 3.11 and make.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
DEMO_SCENE ?= data/scenes/vessel.yaml
DEMO_ARCHIVE ?= data/sim-vessel

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed

# open3d's wheel links against libusb-1.0, and the report is checked in Debian's chromium:
# install the Debian packages when they are missing
$(VENV)/.installed: pyproject.toml
	@pkgs=""; \
	ldconfig -p | grep -q 'libusb-1.0.so.0' || pkgs="$$pkgs libusb-1.0-0"; \
	command -v chromium >/dev/null || pkgs="$$pkgs chromium"; \
	if [ -n "$$pkgs" ]; then \
	  echo "installing Debian packages:$$pkgs"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $$pkgs; \
	fi
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $@

$(DEMO_ARCHIVE)/rig.yaml: | setup
	$(BIN)/slscan simulate --scene $(DEMO_SCENE) --out $(DEMO_ARCHIVE)

demo: setup $(DEMO_ARCHIVE)/rig.yaml
	$(BIN)/slscan validate $(DEMO_ARCHIVE)
	$(BIN)/slscan run $(DEMO_ARCHIVE) --results results
	$(BIN)/python -m slscan.report.browser results/$(notdir $(DEMO_ARCHIVE))/report/index.html results/$(notdir $(DEMO_ARCHIVE))/report_screenshot.png

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	for b in bench/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf results .snakemake bench/out
