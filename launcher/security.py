"""python -m launcher.security: the secure profile's secrets and Zenoh configs for one run.

    python -m launcher.security --out runs/RUN/secrets --run RUN [--host NAME ...]
                                [--connect tls/HOST:7447] [--listen tls/[::]:7447] [--mount DIR]

Writes, into a directory only its owner can read (files 0600):

- ``ca.pem``: a certificate authority made for this run (its key is not kept: rotating
  means generating a new directory), and ``router.pem`` / ``router.key`` signed by it for
  the names in ``--host`` (localhost and 127.0.0.1 always);
- ``passwords.txt``: one random password per role, the router's ``user:password``
  dictionary;
- ``router.json5``: the router's Zenoh config (the embedded hub's, or ``zenohd -c``'s):
  TLS only, user/password authentication, and access control that denies by default and
  allows each role exactly what it does on the bus (``PERMISSIONS`` below);
- ``<role>.json5`` for each role: a client config with the router's endpoint, the CA to
  check it against (inline), and that role's user and password: the one file a service
  needs, here or on another machine (``--zenoh-config``).

Nothing secret is printed. Sessions in client mode send everything through the router,
so the router's access control sees every message: a role can only publish, subscribe,
query and answer on the keys listed for it.
"""
from __future__ import annotations

import argparse
import base64
import datetime
import ipaddress
import json
import os
import secrets
import sys

ROLES = ("launcher", "replay", "learner", "evaluator", "recorder", "actor")

# What each role does on the bus: "NAME[/REST]" is the key ``Keys(run).NAME`` (common/bus.py)
# followed by REST, e.g. "stats/replay/*" is ``Keys(run).stats + "/replay/*"``.
# publish: put; subscribe: receive puts; answer: a queryable; ask: query one; token: hold
# a liveliness token; watch: see tokens. "episode_logs/..." go through Zenoh advanced
# publishers, whose caches and presence live under "<key>/@adv/..." (ADVANCED below).
PERMISSIONS: dict[str, dict[str, list[str]]] = {
    "launcher": {  # the operator: starts and stops the run, watches it
        "publish": ["control", "stats/launcher/*"],
        "subscribe": ["control", "stats/**", "evaluation", "episodes/**", "flow"],
        "ask": ["config"],
        "watch": ["alive/**"],
    },
    "replay": {
        "publish": ["flow", "stats/replay/*"],
        "subscribe": ["transitions/*", "priorities", "control"],
        "answer": ["sample", "config"],
        "token": ["alive/replay/*"],
        "watch": ["alive/replay/*"],  # its container's healthcheck
    },
    "learner": {
        "publish": ["weights", "priorities", "stats/learner/*"],
        "subscribe": ["control", "flow"],  # flow: the environment-step clock of the lr schedule
        "answer": ["weights_latest"],
        "ask": ["sample", "config"],
        "token": ["alive/learner/*"],
        "watch": ["alive/learner/*"],  # its container's healthcheck
    },
    "evaluator": {
        "publish": ["evaluation", "control", "episodes/evaluator/*", "episode_logs/evaluator/*", "stats/evaluator/*"],
        "subscribe": ["weights", "flow", "control"],
        "ask": ["weights_latest", "config"],
        "token": ["alive/evaluator/*"],
        "watch": ["alive/evaluator/*"],  # its container's healthcheck
        "advanced_publish": ["episode_logs/evaluator/*"],
    },
    "recorder": {
        "publish": ["stats/recorder/*"],
        "subscribe": ["episode_logs/**", "control"],
        "ask": ["config"],
        "token": ["alive/recorder/*"],
        "watch": ["alive/recorder/*"],  # its container's healthcheck
        "advanced_subscribe": ["episode_logs/**"],
    },
    "actor": {
        "publish": ["transitions/*", "episodes/actor/*", "episode_logs/actor/*", "stats/actor/*"],
        "subscribe": ["weights", "flow", "control"],
        "ask": ["weights_latest", "config"],
        "token": ["alive/actor/*"],
        "watch": ["alive/actor/*"],  # its container's healthcheck
        "advanced_publish": ["episode_logs/actor/*"],
    },
}

# (Zenoh ACL message, flow at the router) for each kind of permission. Ingress is what a
# role's session sends to the router, egress what the router sends on to it.
MESSAGES = {
    "publish": [("put", "ingress")],
    "subscribe": [("declare_subscriber", "ingress"), ("put", "egress")],
    "answer": [("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress")],
    "ask": [("query", "ingress"), ("reply", "egress")],
    "token": [("liveliness_token", "ingress")],
    "watch": [("declare_liveliness_subscriber", "ingress"), ("liveliness_query", "ingress"),
              ("liveliness_token", "egress")],
}
# Every role may learn which keys others subscribe to and answer on (the router forwards
# those declarations; a client publishes only where it knows of a subscriber). That tells
# it names of keys, never data.
DECLARATIONS = [("declare_subscriber", "egress"), ("declare_queryable", "egress")]

# An advanced publisher answers history queries from a cache (queried under "@adv", the
# replies carry the samples' own keys) and announces itself with a liveliness token; an
# advanced subscriber watches those tokens and queries the caches.
ADVANCED = {
    "advanced_publish": [("answer", "/@adv/**"), ("answer", ""), ("token", "/@adv/**")],
    "advanced_subscribe": [("ask", "/@adv/**"), ("ask", ""), ("watch", "/@adv/**")],
}


def _key(keys, name: str) -> str:
    attribute, slash, rest = name.partition("/")
    return getattr(keys, attribute) + slash + rest


def access_control(run: str) -> dict:
    """Zenoh's ``access_control`` section: deny by default, then one rule per role and
    permission kind, for that role's user only."""
    from common.bus import Keys

    keys = Keys(run)
    rules, subjects, policies = [], [], []
    for role, granted in PERMISSIONS.items():
        kinds: dict[str, list[str]] = {}
        for kind, names in granted.items():
            if kind in ADVANCED:
                for base_kind, suffix in ADVANCED[kind]:
                    kinds.setdefault(base_kind, []).extend(k + suffix for k in names)
            else:
                kinds.setdefault(kind, []).extend(names)
        ids = []
        for kind, keys_of_kind in kinds.items():
            for message, flow in MESSAGES[kind]:
                rule_id = f"{role}-{kind}-{message}-{flow}"
                rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                              "key_exprs": [_key(keys, k) for k in keys_of_kind]})
                ids.append(rule_id)
        rule_id = f"{role}-declarations"
        rules.append({"id": rule_id, "messages": [m for m, _ in DECLARATIONS], "flows": ["egress"], "permission": "allow",
                      "key_exprs": [f"{keys.prefix}/**", f"{keys.prefix}/**/@adv/**"]})
        ids.append(rule_id)
        subjects.append({"id": role, "usernames": [role]})
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _certificates(hosts: list[str]) -> tuple[bytes, bytes, bytes]:
    """A CA certificate, and a router certificate and key it signed for ``hosts`` (PEM)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    valid = dict(not_before=now - datetime.timedelta(minutes=5), not_after=now + datetime.timedelta(days=365))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "target-stacking run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number())
          .not_valid_before(valid["not_before"]).not_valid_after(valid["not_after"])
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    names = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = (x509.CertificateBuilder()
              .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])]))
              .issuer_name(ca_name).public_key(router_key.public_key()).serial_number(x509.random_serial_number())
              .not_valid_before(valid["not_before"]).not_valid_after(valid["not_after"])
              .add_extension(x509.SubjectAlternativeName(names), critical=False)
              .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
              .sign(ca_key, hashes.SHA256()))
    pem = serialization.Encoding.PEM
    return (ca.public_bytes(pem), router.public_bytes(pem),
            router_key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


def _write_private(path: str, data: bytes | str) -> None:
    """Create ``path`` readable by its owner only, from the first byte on."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    os.chmod(path, 0o600)  # O_CREAT's mode does not apply to a file that was already there


def generate(out: str, run: str, hosts: list[str] = (), connect: str = "tls/127.0.0.1:7447",
             listen: str = "tls/127.0.0.1:7447", mount: str | None = None, owner: int | None = None) -> str:
    """Write the secure profile for ``run`` into ``out`` (see the module docstring); returns
    ``out``. ``mount``: where the services will see this directory (a container's mount
    point), if not at ``out`` itself; ``owner``: the user id to own the files (the image's
    user, 1000, for compose). Refuses to overwrite a directory that has secrets."""
    from common.bus import Keys

    Keys(run)  # the run name is valid
    for endpoint in (connect, listen):
        if not endpoint.startswith("tls/"):
            raise ValueError(f"endpoint {endpoint!r}: the secure profile uses TLS only (tls/HOST:PORT)")
    if os.path.exists(os.path.join(out, "router.json5")):
        raise FileExistsError(f"{out} already holds a secure profile; to rotate, generate a new directory "
                              "and point the services at it")
    os.makedirs(out, mode=0o700, exist_ok=True)
    os.chmod(out, 0o700)
    seen = os.path.abspath(mount or out)
    hosts = list(dict.fromkeys([*hosts, "localhost", "127.0.0.1"]))
    ca, router_cert, router_key = _certificates(hosts)
    _write_private(os.path.join(out, "ca.pem"), ca)
    _write_private(os.path.join(out, "router.pem"), router_cert)
    _write_private(os.path.join(out, "router.key"), router_key)
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    _write_private(os.path.join(out, "passwords.txt"), "".join(f"{r}:{p}\n" for r, p in passwords.items()))
    router = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "transport": {
            "link": {"tls": {"listen_certificate": f"{seen}/router.pem", "listen_private_key": f"{seen}/router.key",
                             "root_ca_certificate": f"{seen}/ca.pem"}},
            "auth": {"usrpwd": {"dictionary_file": f"{seen}/passwords.txt"}},
        },
        "access_control": access_control(run),
        "plugins_loading": {"enabled": False},  # zenohd: no REST API, no storages
    }
    _write_private(os.path.join(out, "router.json5"), json.dumps(router, indent=1))
    for role, password in passwords.items():
        client = {
            "mode": "client",
            "connect": {"endpoints": [connect]},
            # The CA inline: a role's file is all another machine needs to join.
            "transport": {"link": {"tls": {"root_ca_certificate_base64": base64.b64encode(ca).decode()}},
                          "auth": {"usrpwd": {"user": role, "password": password}}},
        }
        _write_private(os.path.join(out, f"{role}.json5"), json.dumps(client, indent=1))
    if owner is not None:
        for name in [".", *os.listdir(out)]:
            os.chown(os.path.join(out, name), owner, owner)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="directory to create (owner-only)")
    parser.add_argument("--run", required=True, help="the run name the access rules are for")
    parser.add_argument("--host", action="append", default=[],
                        help="a name or address the router is reached by (repeatable; localhost and 127.0.0.1 always)")
    parser.add_argument("--connect", default="tls/127.0.0.1:7447", help="the router endpoint the role configs connect to")
    parser.add_argument("--listen", default="tls/127.0.0.1:7447", help="the endpoint the router config listens on")
    parser.add_argument("--mount", default=None,
                        help="where the services and router will see this directory (e.g. a container mount point)")
    parser.add_argument("--owner", type=int, default=None, help="user id to own the files (compose: the image's, 1000)")
    args = parser.parse_args(argv)
    try:
        generate(args.out, args.run, args.host, args.connect, args.listen, args.mount, args.owner)
    except (ValueError, FileExistsError, PermissionError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote the secure profile for run {args.run} to {args.out} (owner-only): router.json5 for the router, "
          f"{', '.join(r + '.json5' for r in ROLES)} for the services (--zenoh-config)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
