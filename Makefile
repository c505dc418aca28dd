# The two commands of the README: `make demo` and `make test`. Both set up everything first.
SHELL := /bin/bash
export DEPTHAI_PROTOCOL := usb
export DEPTHAI_TELEMETRY := 0
VENV := .venv
STAMP := $(VENV)/.setup-stamp

.PHONY: setup demo test bench-quick

$(STAMP): pyproject.toml constraints.txt deploy/apt-packages.txt deploy/setup-dev.sh
	bash deploy/setup-dev.sh
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/gazetable demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -p no:cacheprovider tests

bench-quick: $(STAMP)
	for b in bench/*.py; do echo "== $$b"; $(VENV)/bin/python $$b --quick | tail -1; done
