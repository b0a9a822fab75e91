"""The compose test: `docker compose up` for real, on this machine and in CI (`make compose-test`).

    python tests/compose/run.py [--keep-images]

1. A Docker engine: the running one, else `dockerd --bridge=none --iptables=false` started
   here (as root; `apt-get install docker.io` if it is missing). Skipped, with a message
   saying why, only where no engine can be had.
2. An image built offline: a Debian bookworm base made with debootstrap (Python 3.11) and
   `docker import`ed (no registry is reachable here), `make wheelhouse` on the host, then
   `docker-compose build` with BASE set to that base.
3. Three runs of docker-compose.yml with tests/compose/docker-compose.test.yml (host
   networking, loopback only, the project's hub in place of the official router):
   a. a short training with 2 actors whose learner process is killed mid-run: `up
      --abort-on-container-exit --exit-code-from monitor` must end by itself with exit 0,
      the learner restarted inside its container, and checkpoints, evaluations and
      episode logs (MCAP and Rerun) in the bind-mounted runs directory, readable;
   b. the same `up` again: returns 0 at once, saying the run is over;
   c. a new run with `--scale actor=4`, stopped halfway with `docker-compose stop` (what
      Ctrl-C does): four actors with distinct ids, and a final learner checkpoint;
   d. the secure variant (docker-compose.secure.yml with its secrets): trains and ends by
      itself with exit 0 over TLS, passwords and access control, each actor service under
      an identity of its own (actor-0, actor-1).
4. Removes the containers, networks, volumes and images it created, the wheelhouse if it
   made it, and stops the engine if it started it.

Test traffic stays on loopback: the engine gets no bridge, every container uses the host's
network and connects to tcp/127.0.0.1:PORT.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from tools.net import free_port  # noqa: E402  (after the path is set)
TEST_FILE = os.path.join("tests", "compose", "docker-compose.test.yml")
TEST_SECURE_FILE = os.path.join("tests", "compose", "docker-compose.test-secure.yml")
MIRROR = "http://deb.debian.org/debian"
STARTED = time.monotonic()


class Skip(Exception):
    pass


def say(line: str) -> None:
    print(f"[compose-test {time.monotonic() - STARTED:5.0f} s] {line}", flush=True)


def sh(*argv, timeout=600, check=True, env=None, quiet=False, **kw) -> subprocess.CompletedProcess:
    result = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT, **kw)
    if check and result.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({result.returncode}):\n{(result.stdout + result.stderr)[-4000:]}")
    return result


def apt_install(*packages) -> bool:
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return False
    for attempt in ("install", "update"):
        if attempt == "update":
            sh("apt-get", "update", "-qq", check=False, timeout=300)
        if sh("apt-get", "install", "-y", "-qq", *packages, check=False, timeout=600).returncode == 0:
            return True
    return False


class Engine:
    """The Docker engine: the one running, or one started here (stopped again at the end)."""

    def __init__(self):
        self.proc = None
        self.had_bridge = os.path.exists("/sys/class/net/docker0")

    def ensure(self) -> None:
        if shutil.which("docker") and sh("docker", "info", check=False, timeout=30).returncode == 0:
            say("using the running Docker engine")
            return
        if shutil.which("dockerd") is None and not apt_install("docker.io"):
            raise Skip("no Docker engine here and none can be installed (needs root and apt-get)")
        if os.geteuid() != 0:
            raise Skip("the Docker engine is not running and starting one needs root")
        log = open(os.path.join(tempfile.gettempdir(), "compose-test-dockerd.log"), "w")
        # No bridge, no iptables: this machine allows test traffic on loopback only.
        self.proc = subprocess.Popen(["dockerd", "--bridge=none", "--iptables=false", "--ip6tables=false"],
                                     stdout=log, stderr=subprocess.STDOUT)
        for _ in range(60):
            if sh("docker", "info", check=False, timeout=30).returncode == 0:
                say(f"started dockerd (pid {self.proc.pid}) with no bridge")
                return
            time.sleep(1)
        raise RuntimeError(f"dockerd did not answer within 60 s; see {log.name}")

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
            say("stopped the dockerd started here")
        if not self.had_bridge and os.path.exists("/sys/class/net/docker0"):
            sh("ip", "link", "delete", "docker0", check=False)


def compose_tool() -> list[str]:
    if shutil.which("docker-compose") or apt_install("docker-compose"):
        return ["docker-compose"]
    if sh("docker", "compose", "version", check=False).returncode == 0:
        return ["docker", "compose"]
    raise Skip("neither docker-compose nor the docker compose plugin is available")


def base_image(tag: str) -> None:
    """A Debian bookworm with Python 3.11, from Debian's mirror (no registry needed)."""
    if shutil.which("debootstrap") is None and not apt_install("debootstrap"):
        raise Skip("debootstrap is missing and cannot be installed")
    root = tempfile.mkdtemp(prefix="compose-test-rootfs-")
    try:
        sh("debootstrap", "--variant=minbase", "--include=python3,python3-venv", "bookworm", root, MIRROR, timeout=900)
        tar = subprocess.Popen(["tar", "-C", root, "-c", "."], stdout=subprocess.PIPE)
        sh("docker", "import", "-", tag, stdin=tar.stdout, timeout=300)
        tar.wait()
    finally:
        shutil.rmtree(root, ignore_errors=True)


def read_mcap(path: str) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def check_run_dir(run_dir: str, final_epoch: int) -> dict:
    import torch

    evaluations = [json.loads(line) for line in open(os.path.join(run_dir, "evaluations.jsonl"))]
    assert evaluations and evaluations[-1]["epoch"] == final_epoch, evaluations
    checkpoints = sorted(glob.glob(os.path.join(run_dir, "checkpoints", "*.pt")))
    assert checkpoints, "no learner checkpoint"
    for path in (checkpoints[-1], os.path.join(run_dir, "best.pt")):
        torch.load(path, weights_only=True)
    mcaps = glob.glob(os.path.join(run_dir, "episodes", "**", "*.mcap"), recursive=True)
    rrds = glob.glob(os.path.join(run_dir, "episodes", "**", "*.rrd"), recursive=True)
    assert mcaps and rrds, (mcaps[:3], rrds[:3])
    messages = sum(read_mcap(p) for p in mcaps)
    assert messages > 0
    return {"epochs": len(evaluations), "checkpoints": len(checkpoints), "mcap_files": len(mcaps),
            "mcap_messages": messages, "rrd_files": len(rrds)}


def container(project: str, service: str) -> str:
    """The name of a service's (first) container, found by compose's labels: compose v1 and
    v2 name containers differently (project_service_1, project-service-1)."""
    names = sh("docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={project}",
               "--filter", f"label=com.docker.compose.service={service}", "--format", "{{.Names}}").stdout.split()
    if not names:
        raise AssertionError(f"no container of service {service!r} in project {project!r}")
    return sorted(names)[0]


def actor_sources(run_dir: str) -> set[str]:
    return {os.path.basename(p) for p in glob.glob(os.path.join(run_dir, "episodes", "actor-*"))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keep-images", action="store_true", help="leave the base and test images (faster reruns)")
    args = parser.parse_args(argv)
    engine = Engine()
    tag = f"{os.getpid()}"
    base, image, project = f"tgs-compose-test-base:{tag}", f"tgs-compose-test:{tag}", f"tgstest{tag}"
    runs = tempfile.mkdtemp(prefix="compose-test-runs-")
    made_wheels = not glob.glob(os.path.join(ROOT, "wheels", "*.whl"))
    compose = None
    dangling_before = set()
    try:
        engine.ensure()
        dangling_before = set(sh("docker", "images", "-q", "--filter", "dangling=true").stdout.split())
        compose = [*compose_tool(), "-p", project, "-f", "docker-compose.yml", "-f", TEST_FILE]
        os.chmod(runs, 0o777)  # the image's user (uid 1000) writes the run's files here
        port = free_port()
        env = dict(os.environ, TGS_IMAGE=image, TGS_BASE_IMAGE=base, TGS_PORT=str(port),
                   TGS_CONNECT=f"tcp/127.0.0.1:{port}", TGS_RUNS=runs)
        say("building the base image from Debian packages (debootstrap)")
        base_image(base)
        if made_wheels:
            say("making the wheelhouse (make wheelhouse)")
            sh("make", "wheelhouse", timeout=900)
        say("building the image (docker-compose build)")
        sh(*compose, "build", "replay", env=env, timeout=1200)  # one image serves every service

        up = [*compose, "up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "monitor"]
        def run_args(total: int, epoch: int) -> str:
            return f"--task stacking-2 --total-steps {total} --epoch-steps {epoch} --test-steps 300 --min-replay 500"

        # Three epochs; after the first one the learner is killed, with ~10 s of training left
        # at the ~2,500 steps/s of a default run here.
        env_a = dict(env, TGS_RUN="first", TGS_ARGS=run_args(48000, 16000))
        say("run a: training with 2 actors; the learner's process is killed mid-run")
        log_a = open(os.path.join(runs, "up-a.log"), "w")
        proc = subprocess.Popen(up, cwd=ROOT, env=env_a, stdout=log_a, stderr=subprocess.STDOUT)
        killed = False
        deadline = time.monotonic() + 420
        while proc.poll() is None and time.monotonic() < deadline:
            if not killed and os.path.exists(os.path.join(runs, "first", "evaluations.jsonl")):  # epoch 1 is in
                result = sh("docker", "exec", container(project, "learner"), "python", "-c",
                            "import psutil; [c.kill() for c in psutil.Process(1).children()]", check=False)
                killed = result.returncode == 0
                say("killed the learner's process inside its container" if killed else f"kill failed: {result.stderr}")
            time.sleep(1)
        if proc.poll() is None:
            proc.kill()
            raise AssertionError(f"run a did not end within 420 s; see {log_a.name}")
        log_a.close()
        output = open(log_a.name).read()
        assert proc.returncode == 0, f"run a: `up` returned {proc.returncode}:\n{output[-4000:]}"
        assert killed and "keep: learner killed by signal 9; restarting it" in output, output[-4000:]
        found = check_run_dir(os.path.join(runs, "first"), final_epoch=3)
        assert len(actor_sources(os.path.join(runs, "first"))) == 2
        say(f"run a ended by itself, exit 0, learner restarted in its container: {found}")

        say("run b: the same `up` again")
        started = time.monotonic()
        again = sh(*up, env=env_a, check=False, timeout=180)
        assert again.returncode == 0 and "is already over" in again.stdout + again.stderr, again.stdout[-3000:]
        say(f"run b returned 0 in {time.monotonic() - started:.0f} s: the run is over, it says so")

        say("run c: a new run with --scale actor=4, stopped halfway (docker-compose stop, as Ctrl-C)")
        env_c = dict(env, TGS_RUN="second", TGS_ARGS=run_args(400000, 16000))
        log_c = open(os.path.join(runs, "up-c.log"), "w")
        proc = subprocess.Popen([*up, "--scale", "actor=4"], cwd=ROOT, env=env_c, stdout=log_c, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300
        # Stopped once all four actors have logged episodes and the first test epoch is in, so
        # the learner has trained: a stop before its container has even started (seen in CI,
        # where `up` was slower to recreate it) leaves it nothing to checkpoint.
        def training() -> bool:
            return (len(actor_sources(os.path.join(runs, "second"))) == 4
                    and os.path.exists(os.path.join(runs, "second", "evaluations.jsonl")))
        while not training() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(1)
        sources = actor_sources(os.path.join(runs, "second"))
        sh(*compose, "stop", env=env_c, timeout=180)
        proc.wait(timeout=120)
        log_c.close()
        output = open(log_c.name).read()
        assert len(sources) == 4, (sources, output[-3000:])
        # From the container's own log: `up` stops streaming logs once it starts aborting.
        learner = sh("docker", "logs", container(project, "learner"), check=False)
        learner_log = learner.stdout + learner.stderr
        if not ("learner INFO stopped after" in learner_log and "checkpoint" in learner_log):
            containers = sh("docker", "ps", "-a", "--format", "{{.Names}} {{.Status}}", check=False).stdout
            raise AssertionError(f"run c: the learner did not log its final checkpoint; `docker logs` returned "
                                 f"{learner.returncode}:\n{learner_log[-3000:]}\ncontainers:\n{containers}\n"
                                 f"up's log:\n{output[-3000:]}")
        assert glob.glob(os.path.join(runs, "second", "checkpoints", "*.pt"))
        say(f"run c: 4 actors with distinct ids (and so seeds) {sorted(sources)}, stopped cleanly with a final checkpoint")

        say("run d: the secure variant (docker-compose.secure.yml): TLS, a password per role, access control")
        from launcher.security import generate, image_user_id

        secrets = os.path.join(runs, "secrets")
        generate(secrets, "third", connect=f"tls/127.0.0.1:{port}", listen=f"tls/127.0.0.1:{port}", mount="/secrets",
                 owner=image_user_id(image) if os.geteuid() == 0 else None, actors=["actor-0", "actor-1"])
        secure = [*compose[:-2], "-f", "docker-compose.secure.yml", "-f", TEST_FILE, "-f", TEST_SECURE_FILE]
        env_d = dict(env, TGS_RUN="third", TGS_ARGS=run_args(6000, 2000),
                     TGS_SECRETS=secrets, TGS_SECURE_CONNECT=f"tls/127.0.0.1:{port}")
        result = sh(*secure, "up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "monitor",
                    env=env_d, check=False, timeout=420)
        output = result.stdout + result.stderr
        assert result.returncode == 0, f"run d: `up` returned {result.returncode}:\n{output[-4000:]}"
        found = check_run_dir(os.path.join(runs, "third"), final_epoch=3)
        # One identity per actor service: each logged under its own credential's id.
        assert actor_sources(os.path.join(runs, "third")) == {"actor-0", "actor-1"}
        passwords = open(os.path.join(secrets, "passwords.txt")).read().split()
        assert not any(p.split(":", 1)[1] in output for p in passwords), "a password was printed"
        say(f"run d ended by itself, exit 0, over TLS with access control: {found}")
        say(f"passed in {time.monotonic() - STARTED:.0f} s")
        return 0
    except Skip as why:
        if os.environ.get("TGS_CI"):  # CI must run compose, not pass without it
            say(f"FAILED under TGS_CI, which needs the compose test to run: {why}")
            return 1
        say(f"SKIPPED: {why}")
        return 0
    finally:
        if compose is not None:
            sh(*compose, "down", "--volumes", "--remove-orphans", check=False, timeout=300,
               env=dict(os.environ, TGS_IMAGE=image, TGS_PORT="0", TGS_RUNS=runs))
            if not args.keep_images:
                for name in (image, base):
                    sh("docker", "rmi", "-f", name, check=False, timeout=300)
                # The build's own intermediate images (its install stage), not anyone else's.
                dangling = set(sh("docker", "images", "-q", "--filter", "dangling=true", check=False).stdout.split())
                if dangling - dangling_before:
                    sh("docker", "rmi", "-f", *sorted(dangling - dangling_before), check=False, timeout=300)
        if made_wheels:
            for path in glob.glob(os.path.join(ROOT, "wheels", "*.whl")):
                os.remove(path)
        shutil.rmtree(runs, ignore_errors=True)
        engine.stop()


if __name__ == "__main__":
    sys.exit(main())
