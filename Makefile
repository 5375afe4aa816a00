# Set-up and the two jobs of the README. Everything installs itself on a fresh Debian machine.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: demo test bench notebook pictures system clean

demo: $(STAMP)
	$(BIN)/binpick demo --out demo-output

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=15

# Open3D's wheel does not import without libusb-1.0; the test of `binpick view` renders its page in
# Debian's Chromium.
system:
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by Open3D)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0; \
	fi
	@if ! command -v chromium >/dev/null; then \
		echo "installing chromium (the test of binpick view renders its page in it)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq chromium; \
	fi

$(STAMP): pyproject.toml constraints.txt | system
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

bench: $(STAMP) notebook pictures
	$(BIN)/python benchmarks/run_all.py

# The notebook, executed on the default database and 30 seeded scenes, saved with its outputs; its
# main figure goes to benchmarks/results/rough_vs_refined.png (shown in the README).
notebook: $(STAMP)
	$(BIN)/python benchmarks/notebook.py

# The README's pictures of the demo's pick: the overlay and a screenshot of `binpick view` in Chromium.
pictures: $(STAMP)
	$(BIN)/python benchmarks/pictures.py

clean:
	rm -rf $(VENV) demo-output .pytest_cache
