"""docker-compose.yml is valid and every service's entry point starts (no Docker engine here)."""
import os
import re
import shutil
import subprocess
import sys

import pytest

from tests.helpers import ROOT

COMPOSE = os.path.join(ROOT, "docker-compose.yml")


def test_compose_file_is_valid():
    if shutil.which("docker-compose") is None:
        # CI (.ci/run sets TGS_CI) must validate the file: a missing tool is a failure there.
        assert not os.environ.get("TGS_CI"), "docker-compose is missing in CI (make test installs it with apt)"
        pytest.skip("docker-compose is not installed (make test installs it with apt)")
    result = subprocess.run(["docker-compose", "-f", COMPOSE, "config", "-q"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    resolved = subprocess.run(["docker-compose", "-f", COMPOSE, "config", "--services"], capture_output=True, text=True, timeout=60)
    assert set(resolved.stdout.split()) == {"zenoh", "replay", "learner", "evaluator", "recorder", "monitor", "actor"}
    text = open(COMPOSE).read()
    assert text.count("restart: on-failure") == 1 and text.count("healthcheck:") == 5  # the anchor, and each service


def test_compose_has_the_router_and_actor_replicas():
    text = open(COMPOSE).read()
    assert "image: eclipse/zenoh" in text
    assert re.search(r"actor:[\s\S]*deploy:\s*\n\s*replicas: \d", text)


def test_every_service_command_starts():
    modules = sorted(set(re.findall(r"python -m ([\w.]+)", open(COMPOSE).read())))
    assert modules == ["actors", "evaluator", "launcher.monitor", "launcher.status", "learner", "recorder", "replay"]
    for module in modules + ["launcher", "launcher.hub", "launcher.status", "launcher.together", "reproduce", "tools.view"]:
        result = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert result.returncode == 0 and "usage" in result.stdout, (module, result.stderr[-1000:])
