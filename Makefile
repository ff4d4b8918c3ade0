# README's two commands: `make demo` (the paper's formation) and `make test` (the test suite).
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: venv demo test test-all lint bench mosquitto containers clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[fleet,dev]'
	touch $(STAMP)

venv: $(STAMP)

# Mosquitto is the broker the integration tests start on a free loopback port.
mosquitto:
	@command -v mosquitto >/dev/null 2>&1 || { \
	  echo "installing mosquitto (Debian package)"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto) \
	  || { echo "error: mosquitto is needed by the tests; install it (apt-get install mosquitto)"; exit 1; }; }

# podman (with runc) and mmdebstrap build and run the container image in the tests (no
# container registry needed: the base image is made from Debian packages); openssl makes the
# TLS tests' CA. Installed when missing; off CI a failed install only skips those tests.
CONTAINER_TOOLS := podman runc mmdebstrap openssl
containers:
	@missing=""; for t in $(CONTAINER_TOOLS); do command -v $$t >/dev/null 2>&1 || \
	  [ -x /usr/sbin/$$t ] || missing="$$missing $$t"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing$$missing (Debian packages)"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing) \
	  || { if [ -n "$$CI" ]; then echo "error: cannot install$$missing"; exit 1; fi; \
	       echo "warning: cannot install$$missing: the container tests will be skipped"; }; fi

demo: $(STAMP)
	$(VENV)/bin/fleet run configs/paper10.yaml --controller both --out out/demo

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
test: $(STAMP) mosquitto containers
	@$(PY) -m pytest -m "not slow"; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests"; exit 1; fi; exit $$rc

test-all: $(STAMP) mosquitto containers
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check formation companion sitl_shim fleet tests benchmarks tools
	$(VENV)/bin/mypy
	$(VENV)/bin/mypy benchmarks
	$(VENV)/bin/hadolint docker/Dockerfile

bench: $(STAMP)
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache
