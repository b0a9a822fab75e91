# Two commands for a newcomer: `make run` (train) and `make test` (the test suite).
# Both create or update the local virtual environment by themselves.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: run test test-fast venv bench targets frames view status reproduce evaluate compose-tool web-tool k8s-tool compose-test mesh-test compose-secrets wheelhouse clean

$(STAMP): requirements.txt requirements-test.txt requirements.lock
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt -r requirements-test.txt -c requirements.lock
	@touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(PY) -m launcher $(ARGS)

# docker-compose (Debian's 1.29) only validates docker-compose.yml; it needs no daemon.
compose-tool:
	@command -v docker-compose >/dev/null 2>&1 || \
	  (command -v apt-get >/dev/null 2>&1 && { apt-get install -y -qq docker-compose >/dev/null 2>&1 || \
	   { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq docker-compose >/dev/null 2>&1; }; }) || \
	  echo "note: docker-compose could not be installed; the compose validation test will be skipped"

# A Kubernetes client (Debian's kubernetes-client), for the manifests' offline check
# (tests/test_kubernetes.py renders deploy/k8s with `kubectl kustomize`; no cluster is needed).
k8s-tool:
	@command -v kubectl >/dev/null 2>&1 || \
	  (command -v apt-get >/dev/null 2>&1 && { apt-get install -y -qq kubernetes-client >/dev/null 2>&1 || \
	   { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq kubernetes-client >/dev/null 2>&1; }; }) || \
	  echo "note: kubectl could not be installed; the Kubernetes manifests' test will be skipped"

# Headless Chromium, for the live view's screenshot test (tests/test_web.py).
web-tool:
	@command -v chromium >/dev/null 2>&1 || \
	  (command -v apt-get >/dev/null 2>&1 && { apt-get install -y -qq --no-install-recommends chromium fonts-liberation >/dev/null 2>&1 || \
	   { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq --no-install-recommends chromium fonts-liberation >/dev/null 2>&1; }; }) || \
	  echo "note: chromium could not be installed; the live view's screenshot test will be skipped"

test: $(STAMP) compose-tool web-tool k8s-tool
	$(PY) -m pytest -q tests $(ARGS)

# The inner loop: the suite without its live runs (marked `live`: about two of its minutes
# out of seven here); `make test` runs everything, and is what CI runs.
test-fast: $(STAMP) compose-tool web-tool k8s-tool
	$(PY) -m pytest -q tests -m "not live" $(ARGS)

# `docker compose up` for real: an offline-built image, three compose runs (tests/compose/run.py).
compose-test: $(STAMP) compose-tool
	$(PY) tests/compose/run.py $(ARGS)

# One run over three network namespaces joined by a mesh of routers (tests/mesh/run.py; root;
# ARGS=--secure: the same over the secure profile's edge routers).
mesh-test: $(STAMP)
	$(PY) tests/mesh/run.py $(ARGS)

# The secure compose variant's secrets (docker-compose.secure.yml), owner-only, for the image's
# user (tgs; as root they are given to the id the built image gives it: build the image first).
compose-secrets: $(STAMP)
	$(PY) -m launcher.security --out secrets --run $(or $(TGS_RUN),compose) --host zenoh --listen tls/0.0.0.0:7447 \
	  --connect tls/zenoh:7447 --mount /secrets --actors $(or $(ACTORS),2) $(if $(filter 0,$(shell id -u)),--owner-of-image $(or $(TGS_IMAGE),target-stacking:latest))

# Every pinned wheel into wheels/, for an image built without a registry (see Dockerfile).
wheelhouse: $(STAMP)
	$(PY) -m pip download --quiet --disable-pip-version-check -d wheels -r requirements.txt -c requirements.lock

targets: $(STAMP)
	$(PY) -m tools.draw_targets --out docs/targets.png

frames: $(STAMP)
	$(PY) -m tools.builder_frames --out docs/builder.png

# The short benchmarks in turn (a few minutes); figures go to docs/BENCHMARKS.md by hand.
# Long ones, run by hand: bench.soak (20+ min), bench.recovery, bench.run_speed --baseline C.
bench: $(STAMP)
	$(PY) -m bench.env_speed
	$(PY) -m bench.replay_ingest
	$(PY) -m bench.actor_publish
	$(PY) -m bench.learner_update
	$(PY) -m bench.pooling_cost
	$(PY) -m bench.ceiling
	$(PY) -m bench.learner_speed
	$(PY) -m bench.episode_logs
	$(PY) -m bench.replay_snapshot

status: $(STAMP)
	$(PY) -m launcher.status $(ARGS)

view: $(STAMP)
	$(PY) -m tools.view $(RUN) $(if $(EPISODE),--episode $(EPISODE)) $(ARGS)

# A saved agent (best.pt, final.pt, a checkpoint, or a run directory) on any target sets.
evaluate: $(STAMP)
	@test -n "$(AGENT)" || { echo 'usage: make evaluate AGENT=runs/<run>[/best.pt] [ARGS="--targets random-2-heldout"]'; exit 2; }
	$(PY) -m evaluator.evaluate $(AGENT) $(ARGS)

reproduce: $(STAMP)
	$(PY) -m reproduce --profile $(or $(PROFILE),quick) $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
