"""The Kubernetes manifests (deploy/k8s), checked offline: rendered by `kubectl kustomize` (no
cluster), then read for what a cluster would only tell at run time: every reference (ConfigMap,
Secret, volume claim, volume, port) names an object that is there; every selector picks the
pods it is for; the router admits the run's pods; each service runs the command compose runs;
in the secure overlay each container mounts its own role's credential and nobody else's."""
import os
import re
import shutil
import subprocess

import pytest
import yaml

from common import roles
from launcher.security import generate
from tests.helpers import ROOT

K8S = os.path.join(ROOT, "deploy", "k8s")
HOME_ROLES = tuple(name for name in roles.SUPERVISED if roles.BY_NAME[name].single)  # replay, learner, evaluator, recorder


def kubectl() -> str:
    found = shutil.which("kubectl")
    if found is None:
        # CI (.ci/run sets TGS_CI) must check the manifests: a missing tool is a failure there.
        assert not os.environ.get("TGS_CI"), "kubectl is missing in CI (make test installs it with apt: make k8s-tool)"
        pytest.skip("kubectl is not installed (make test installs Debian's kubernetes-client: make k8s-tool)")
    return found


def render(directory: str) -> list[dict]:
    result = subprocess.run([kubectl(), "kustomize", directory], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return [doc for doc in yaml.safe_load_all(result.stdout) if doc]


@pytest.fixture(scope="module")
def secure_dir(tmp_path_factory):
    """The secure overlay beside a copy of the base, with freshly generated secrets (kustomize
    reads files only from inside the kustomization's tree)."""
    root = tmp_path_factory.mktemp("k8s")
    shutil.copytree(K8S, root / "k8s", ignore=shutil.ignore_patterns("secrets"))
    generate(str(root / "k8s" / "secure" / "secrets"), "k8s", ["zenoh"], "tls/zenoh:7447", "tls/0.0.0.0:7447",
             mount="/secrets", shared_actor=True)
    return str(root / "k8s" / "secure")


def by_kind(objects: list[dict], kind: str) -> dict[str, dict]:
    return {o["metadata"]["name"]: o for o in objects if o["kind"] == kind}


def pod_spec(workload: dict) -> dict:
    return workload["spec"]["template"]["spec"]


def selects(selector: dict, labels: dict) -> bool:
    if any(labels.get(k) != v for k, v in selector.get("matchLabels", {}).items()):
        return False
    for expression in selector.get("matchExpressions", []):
        assert expression["operator"] == "In", expression  # the only kind these manifests use
        if labels.get(expression["key"]) not in expression["values"]:
            return False
    return True


def compose_commands() -> dict[str, str]:
    """What each compose service's ``sh -c '...'`` runs, with compose's $$ as the shell's $."""
    with open(os.path.join(ROOT, "docker-compose.yml")) as f:
        services = yaml.safe_load(f)["services"]
    lines = {name: s["command"] for name, s in services.items() if isinstance(s.get("command"), str)}
    assert all(line.startswith("sh -c '") and line.endswith("'") for line in lines.values()), lines
    return {name: line[len("sh -c '"):-1].replace("$$", "$") for name, line in lines.items()}


def shell_line(container: dict) -> str:
    command = container["command"]
    assert command[:2] == ["sh", "-c"], command
    return command[2]


def check_references(objects: list[dict]) -> None:
    namespaces = {o["metadata"].get("namespace") for o in objects if o["kind"] != "Namespace"}
    assert namespaces == {"tgs"}, namespaces  # references resolve only within one namespace
    config_maps, secrets = by_kind(objects, "ConfigMap"), by_kind(objects, "Secret")
    claims, services = by_kind(objects, "PersistentVolumeClaim"), by_kind(objects, "Service")
    workloads = {**by_kind(objects, "Deployment"), **by_kind(objects, "Job")}
    for name, workload in workloads.items():
        spec, labels = pod_spec(workload), workload["spec"]["template"]["metadata"]["labels"]
        if workload["kind"] == "Deployment":
            assert selects(workload["spec"]["selector"], labels), name
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for volume in volumes.values():
            if "secret" in volume:
                assert volume["secret"]["secretName"] in secrets, (name, volume)
            if "persistentVolumeClaim" in volume:
                assert volume["persistentVolumeClaim"]["claimName"] in claims, (name, volume)
        for container in spec["containers"]:
            for source in container.get("envFrom", []):
                assert source["configMapRef"]["name"] in config_maps, (name, source)
            for mount in container.get("volumeMounts", []):
                assert mount["name"] in volumes, (name, container["name"], mount)
    router = workloads["router"]
    ports = {p["name"] for c in pod_spec(router)["containers"] for p in c.get("ports", [])}
    service = services["zenoh"]  # the host name every TGS_CONNECT names
    assert selects({"matchLabels": service["spec"]["selector"]}, router["spec"]["template"]["metadata"]["labels"])
    assert {p["targetPort"] for p in service["spec"]["ports"]} <= ports and [p["port"] for p in service["spec"]["ports"]] == [7447]


def test_base_manifests_are_whole_and_consistent():
    objects = render(os.path.join(K8S, "base"))
    kinds = sorted(o["kind"] for o in objects)
    assert kinds == ["ConfigMap", "Deployment", "Deployment", "Job", "Namespace", "NetworkPolicy", "NetworkPolicy",
                     "PersistentVolumeClaim", "Service"], kinds
    check_references(objects)
    workloads = {**by_kind(objects, "Deployment"), **by_kind(objects, "Job")}
    home, actors = workloads["home"], workloads["actor"]
    # The home: one pod (the run directory's volume is ReadWriteOnce), each service run exactly
    # as compose runs it, supervised inside its container; it is not restarted as a whole.
    compose = compose_commands()
    containers = {c["name"]: c for c in pod_spec(home)["containers"]}
    assert sorted(containers) == sorted([*HOME_ROLES, "monitor"])
    for role in [*HOME_ROLES, "monitor"]:
        assert shell_line(containers[role]) == compose[role], role
        mounts = {m["mountPath"]: m["name"] for m in containers[role]["volumeMounts"]}
        assert mounts["/app/runs"] == "runs"
    for role in HOME_ROLES:  # readiness asks the bus for the service's own token
        probe = " ".join(containers[role]["readinessProbe"]["exec"]["command"])
        assert f"--alive {roles.BY_NAME[role].only} " in probe and "livenessProbe" not in containers[role]
    assert pod_spec(home)["restartPolicy"] == "Never" and home["spec"]["backoffLimit"] == 0
    assert pod_spec(home)["securityContext"]["runAsUser"] == 1000 and pod_spec(home)["securityContext"]["fsGroup"] == 1000
    # Actors: replicas of one Deployment, each under its pod's name; otherwise compose's command.
    (actor,) = pod_spec(actors)["containers"]
    assert shell_line(actor) == compose["actor"].replace("--id container", '--id "$POD_NAME"')
    assert {"name": "POD_NAME", "valueFrom": {"fieldRef": {"fieldPath": "metadata.name"}}} in actor["env"]
    assert actors["spec"]["replicas"] >= 1
    # The run's settings: one ConfigMap every service reads.
    (run,) = by_kind(objects, "ConfigMap").values()
    assert run["data"]["TGS_CONNECT"] == "tcp/zenoh:7447" and run["data"]["TGS_RUN"]
    # The router admits the run's own pods, on its port only; the other pods admit nobody.
    policies = by_kind(objects, "NetworkPolicy")
    pods = {name: w["spec"]["template"]["metadata"]["labels"] for name, w in workloads.items()}
    admits = [p for p in policies.values() if selects(p["spec"]["podSelector"], pods["router"])]
    assert len(admits) == 1 and admits[0]["spec"]["policyTypes"] == ["Ingress"]
    (rule,) = admits[0]["spec"]["ingress"]
    assert rule["ports"] == [{"protocol": "TCP", "port": 7447}]
    (source,) = rule["from"]
    assert set(source) == {"podSelector"} and all(selects(source["podSelector"], pods[n]) for n in ("home", "actor"))
    for name in ("home", "actor"):
        guarding = [p for p in policies.values() if selects(p["spec"]["podSelector"], pods[name])]
        assert [p["spec"]["ingress"] for p in guarding] == [[]], name


def test_secure_overlay_gives_each_container_only_its_own_credential(secure_dir):
    objects = render(secure_dir)
    check_references(objects)
    secrets = by_kind(objects, "Secret")
    workloads = {**by_kind(objects, "Deployment"), **by_kind(objects, "Job")}
    (run,) = by_kind(objects, "ConfigMap").values()
    assert run["data"]["TGS_CONNECT"] == "tls/zenoh:7447"
    # Who must hold which identity: each home role its own, the monitor the operator's, actors the shared actor one.
    expected = {("home", r): r for r in HOME_ROLES}
    expected |= {("home", "monitor"): "launcher", ("actor", "actor"): "actor"}
    seen = {}
    for name, workload in workloads.items():
        spec = pod_spec(workload)
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for container in spec["containers"]:
            mounted = [volumes[m["name"]] for m in container.get("volumeMounts", []) if "secret" in volumes[m["name"]]]
            if name == "router":
                (volume,) = mounted
                files = set(secrets[volume["secret"]["secretName"]]["data"])
                assert files == {"router.json5", "router.pem", "router.key", "ca.pem", "passwords.txt"}
                assert container["args"] == ["-c", "/secrets/router.json5"]
                continue
            (volume,) = mounted  # one credential, never two
            files = set(secrets[volume["secret"]["secretName"]]["data"])
            (file,) = files
            env = {e["name"]: e.get("value") for e in container.get("env", [])}
            assert env["TGS_ZENOH_CONFIG"] == f"/secrets/{file}"
            assert volume["secret"]["defaultMode"] == 0o440 and spec["securityContext"]["fsGroup"] == 1000
            seen[name, container["name"]] = file.removesuffix(".json5")
    assert seen == expected
    # The router's secrets (its key, every password) are mounted by the router alone.
    router_secret = next(n for n, s in secrets.items() if "router.key" in s["data"])
    holders = [name for name, w in workloads.items() for v in pod_spec(w).get("volumes", [])
               if v.get("secret", {}).get("secretName") == router_secret]
    assert holders == ["router"]


def test_secure_overlay_secrets_are_never_in_the_tree():
    """The overlay reads secrets/ (made by launcher.security), which git ignores."""
    result = subprocess.run(["git", "check-ignore", "-q", os.path.join(K8S, "secure", "secrets", "router.json5")],
                            cwd=ROOT, timeout=30)
    assert result.returncode == 0
    assert re.search(r"launcher\.security --out deploy/k8s/secure/secrets --run k8s",
                     open(os.path.join(K8S, "secure", "kustomization.yaml")).read())
