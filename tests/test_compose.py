"""docker-compose.yml and its variants are valid and every service's entry point starts.

The compose run itself, with a Docker engine, is tests/compose/run.py (`make compose-test`)."""
import os
import re
import shutil
import subprocess
import sys

import pytest
import yaml

from tests.helpers import ROOT

COMPOSE = os.path.join(ROOT, "docker-compose.yml")
OVERRIDE = os.path.join(ROOT, "docker-compose.override.yml")
SECURE = os.path.join(ROOT, "docker-compose.secure.yml")
GPU = os.path.join(ROOT, "docker-compose.gpu.yml")
TEST_OVERRIDE = os.path.join(ROOT, "tests", "compose", "docker-compose.test.yml")
TEST_SECURE = os.path.join(ROOT, "tests", "compose", "docker-compose.test-secure.yml")


def test_compose_file_is_valid():
    if shutil.which("docker-compose") is None:
        # CI (.ci/run sets TGS_CI) must validate the file: a missing tool is a failure there.
        assert not os.environ.get("TGS_CI"), "docker-compose is missing in CI (make test installs it with apt)"
        pytest.skip("docker-compose is not installed (make test installs it with apt)")
    variants = [[COMPOSE], [COMPOSE, OVERRIDE], [COMPOSE, OVERRIDE, SECURE],
                [COMPOSE, SECURE, TEST_OVERRIDE, TEST_SECURE], [COMPOSE, OVERRIDE, GPU]]
    for files in variants:
        flags = [a for f in files for a in ("-f", f)]
        env = dict(os.environ, TGS_IMAGE="x", TGS_PORT="1")
        result = subprocess.run(["docker-compose", *flags, "config", "-q"], capture_output=True, text=True, timeout=60, env=env)
        assert result.returncode == 0, (files, result.stderr)
        resolved = subprocess.run(["docker-compose", *flags, "config", "--services"], capture_output=True, text=True,
                                  timeout=60, env=env)
        roles = {"zenoh", "replay", "learner", "evaluator", "recorder", "monitor", "actor"}
        if SECURE in files:  # one actor service per identity; the scaled `actor` only under a profile
            roles |= {"actor-0", "actor-1"}
            text = subprocess.run(["docker-compose", *flags, "config"], capture_output=True, text=True, timeout=60,
                                  env=env).stdout
            assert re.search(r"\n  actor:\n(    .*\n)*    profiles:\n    - shared-actor\n", text), text
            for k in (0, 1):
                assert f"/actor-{k}.json5:/secrets/actor.json5:ro" in text and f"TGS_ACTOR: actor-{k}" in text
        assert set(resolved.stdout.split()) == roles
    # The router's port is published on loopback only, unless TGS_BIND says otherwise; no REST API.
    published = subprocess.run(["docker-compose", "-f", COMPOSE, "-f", OVERRIDE, "config"], capture_output=True,
                               text=True, timeout=60).stdout
    assert "- 127.0.0.1:7447:7447" in published and "8000" not in published
    # The GPU variant: the learner (alone) asks for a GPU and says --device cuda; the image's
    # torch comes from the index given at build time.
    gpu = yaml.safe_load(subprocess.run(
        ["docker-compose", "-f", COMPOSE, "-f", OVERRIDE, "-f", GPU, "config"], capture_output=True, text=True,
        timeout=60, env=dict(os.environ, TGS_TORCH_INDEX="https://example.invalid/cu")).stdout)["services"]
    asks_gpu = {name for name, s in gpu.items() if "devices" in s.get("deploy", {}).get("resources", {}).get("reservations", {})}
    base_learner = yaml.safe_load(open(COMPOSE))["services"]["learner"]["command"]
    assert asks_gpu == {"learner"} and gpu["learner"]["command"] == base_learner.replace(" $$TGS_ARGS", " --device cuda $$TGS_ARGS")
    assert {s["build"]["args"]["TORCH_INDEX"] for s in gpu.values() if "build" in s} == {"https://example.invalid/cu"}
    text = open(COMPOSE).read()
    # Supervision lives in each container (launcher.keep), so that --abort-on-container-exit ends the stack.
    assert text.count('restart: "no"') == 1 and text.count("python -m launcher.keep --") == 5


def test_compose_has_the_router_and_actor_replicas():
    text = open(COMPOSE).read()
    assert "image: eclipse/zenoh" in text
    assert re.search(r"actor:[\s\S]*deploy:\s*\n\s*replicas: \d", text)


def test_compose_runs_each_role_of_the_roster_as_the_roster_says():
    """One service per role the launcher supervises (common/roles.py), named after it, running
    its module under launcher.keep, its healthcheck asking for its own token; plus the router
    and the monitor, and nothing else."""
    from common import roles

    services = yaml.safe_load(open(COMPOSE))["services"]
    assert sorted(services) == sorted([*roles.SUPERVISED, "zenoh", "monitor"])
    for name in roles.SUPERVISED:
        role = roles.BY_NAME[name]
        assert f"python -m launcher.keep -- {role.module} " in services[name]["command"], name
        assert services[name]["environment"]["TGS_ALIVE"] == (role.only if role.single else "actor/container"), name


@pytest.mark.live
def test_every_service_command_starts():
    from common import roles

    modules = sorted(set(re.findall(r"python -m ([\w.]+)", open(COMPOSE).read())))
    assert modules == ["launcher.keep", "launcher.monitor", "launcher.status"]
    kept = sorted(set(re.findall(r"python -m launcher.keep -- ([\w.]+)", open(COMPOSE).read())))
    assert kept == sorted(roles.BY_NAME[name].module for name in roles.SUPERVISED)
    for module in modules + kept + ["launcher", "launcher.hub", "launcher.together", "launcher.security", "reproduce", "tools.view"]:
        result = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert result.returncode == 0 and "usage" in result.stdout, (module, result.stderr[-1000:])
