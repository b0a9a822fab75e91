"""The installable package: a wheel built from this tree, installed into a venv of its own, run
from a directory outside the repository.

Offline and quick (~15 s): the wheel is built without build isolation (this venv's pinned
setuptools), and the new venv has no pip and no dependencies of its own: a .pth file hands it
this venv's site-packages, so the dependencies resolve as installed here while the project's own
code can only come from the wheel.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# What the launcher starts, each as `python -m <module>` (launcher/__main__.py, launcher/hub.py).
SERVICES = ("launcher.hub", "replay", "learner", "evaluator", "recorder", "actors")


def run(argv, cwd, timeout=120, **kwargs) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # nothing of the checkout on the path
    result = subprocess.run(argv, cwd=cwd, env=dict(env, PIP_DISABLE_PIP_VERSION_CHECK="1"), capture_output=True,
                            text=True, timeout=timeout, **kwargs)
    assert result.returncode == 0, f"{argv}:\n{result.stdout}\n{result.stderr}"
    return result


def source_tree(dest) -> str:
    """What the wheel is built from, copied (the build writes build/ and *.egg-info beside it):
    the project files and the code pyproject.toml names, less bytecode."""
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        setuptools = tomllib.load(f)["tool"]["setuptools"]
    for name in ("pyproject.toml", "README.md", "requirements.txt", "requirements-test.txt",
                 *(m + ".py" for m in setuptools["py-modules"])):
        shutil.copy(os.path.join(ROOT, name), dest)
    for package in setuptools["packages"]:
        shutil.copytree(os.path.join(ROOT, package), os.path.join(dest, package),
                        ignore=shutil.ignore_patterns("__pycache__"))
    return str(dest)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(the venv's python, a working directory outside the repository)."""
    tmp = tmp_path_factory.mktemp("package")
    (tmp / "src").mkdir()
    source = source_tree(tmp / "src")
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", str(tmp / "dist"), source], cwd=tmp)
    (wheel,) = (tmp / "dist").glob("target_stacking-*.whl")
    venv = tmp / "venv"
    run([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=tmp)
    python = str(venv / "bin" / "python")
    purelib = run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp).stdout.strip()
    # addsitedir, not a bare path: the dependencies' own .pth files (setuptools') run too
    deps = sysconfig.get_paths()["purelib"]
    with open(os.path.join(purelib, "_dependencies.pth"), "w") as f:
        f.write(f"import site; site.addsitedir({deps!r})\n")
    # pip of this venv, installing into the other (pip >= 22.3)
    run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "-q", str(wheel)],
        cwd=tmp)
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    return python, str(elsewhere)


@pytest.mark.timeout(180)
def test_tgs_is_installed_with_its_commands(installed):
    python, cwd = installed
    tgs = os.path.join(os.path.dirname(python), "tgs")
    listing = run([tgs, "--help"], cwd).stdout
    for command in ("run", "evaluate", "view", "status", "reproduce"):
        assert f"\n  {command} " in listing, listing
    assert run([tgs, "run", "--help"], cwd).stdout.startswith("usage: tgs run ")
    assert run([tgs, "evaluate", "--help"], cwd).stdout.startswith("usage: tgs evaluate ")
    unknown = subprocess.run([tgs, "train"], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert unknown.returncode == 2 and "unknown command 'train'" in unknown.stderr


@pytest.mark.timeout(180)
def test_the_services_and_the_environments_come_from_the_installed_package(installed):
    python, cwd = installed
    program = (
        "import importlib.util, os, sys\n"
        "import gymnasium as gym\n"
        "env = gym.make('target_stacking:TargetStacking-v0', target_set='paper-3')\n"
        "obs, info = env.reset(seed=0)\n"
        "assert obs['observation'].shape == (64, 64) and env.unwrapped.reward_mode == 'sparse'\n"
        "gym.make('target_stacking:GoalGridWorld-v0', size=7).reset(seed=0)\n"
        "gym.make('TargetStacking-v0')  # registered by the first make's import\n"
        f"for module in {SERVICES!r}:\n"
        "    origin = importlib.util.find_spec(module + ('' if '.' in module else '.__main__')).origin\n"
        "    assert origin.startswith(sys.prefix + os.sep), (module, origin)\n"
        "print('ok')\n"
    )
    assert run([python, "-c", program], cwd).stdout.strip().endswith("ok")
