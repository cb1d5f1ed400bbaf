# One-command entry points. Each target creates the virtual environment it needs from
# nothing (python3 -m venv + pip), so they work on a fresh machine.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test lint bench-accuracy bench-latency bench-train bench-simulate bench-schema \
        bench-fuzz bench-tracking bench-stream bench-real clean

$(PY):
	python3 -m venv $(VENV)

# The service extra only: the demo runs the real service, which needs no torch.
$(VENV)/.stamp-service: pyproject.toml | $(PY)
	$(PIP) install -q -e '.[service]'
	touch $@

# Everything the tests need: service + training (torch==2.13.0 CPU wheel) + dev tools.
$(VENV)/.stamp-all: pyproject.toml | $(PY)
	$(PIP) install -q -e '.[service,training,dev]'
	touch $@

demo: $(VENV)/.stamp-service
	$(VENV)/bin/dchm demo

test: $(VENV)/.stamp-all
	$(PY) -m pytest -q

lint: $(VENV)/.stamp-all
	$(VENV)/bin/ruff check dchm service training tests bench

bench-accuracy: $(VENV)/.stamp-all
	$(PY) bench/accuracy.py

bench-latency: $(VENV)/.stamp-all
	$(PY) bench/latency.py

bench-train: $(VENV)/.stamp-all
	$(PY) bench/train_bench.py

# The OpenAPI schema against the running service (schemathesis --checks all, bounded).
bench-schema: $(VENV)/.stamp-all
	$(PY) bench/schemathesis_run.py --max-examples 25

# >= 1,000 malformed requests against the running service: all 4xx, no 5xx, no connection
# to a camera host not allowed, bounded memory (issues 11 and 22).
bench-fuzz: $(VENV)/.stamp-all
	$(PY) bench/fuzz_service.py

bench-simulate: $(VENV)/.stamp-all
	$(PY) bench/bench_simulate.py

bench-tracking: $(VENV)/.stamp-all
	$(PY) bench/tracking_bench.py

bench-stream: $(VENV)/.stamp-all
	$(PY) bench/stream_latency.py

# terrace-dev, the MultiviewX sample and the synthetic bench scene through the replay path;
# SITE_MODEL=site.onnx adds the site-trained row on terrace's test split.
bench-real: $(VENV)/.stamp-all
	$(PY) bench/real_bench.py $(if $(SITE_MODEL),--site-model $(SITE_MODEL))

clean:
	rm -rf $(VENV) dchm-demo .pytest_cache
