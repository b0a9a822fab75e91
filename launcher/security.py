"""python -m launcher.security: the secure profile's secrets and Zenoh configs for one run.

    python -m launcher.security --out runs/RUN/secrets --run RUN [--host NAME ...]
                                [--connect tls/HOST:7447] [--listen tls/[::]:7447] [--mount DIR]

Writes, into a directory only its owner can read (files 0600):

- ``ca.pem``: a certificate authority made for this run (its key is not kept: rotating
  means generating a new directory), and ``router.pem`` / ``router.key`` signed by it for
  the names in ``--host`` (localhost and 127.0.0.1 always);
- ``passwords.txt``: one random password per user, the router's ``user:password``
  dictionary: one user per role, and one per actor id given (``--actors N``, ``--actor ID``);
- ``router.json5``: the router's Zenoh config (the embedded hub's, or ``zenohd -c``'s):
  TLS only, user/password authentication, and access control that denies by default and
  allows each role exactly what it does on the bus (the roster's permissions, common/roles.py);
- ``<role>.json5`` for each role: a client config with the router's endpoint, the CA to
  check it against (inline), and that role's user and password: the one file a service
  needs, here or on another machine (``--zenoh-config``);
- ``<id>.json5`` for each actor id given: that one actor's own identity, which the router
  lets publish under its own id only (``transitions/<id>``, ``stats/actor/<id>``, ...). The
  shared ``actor.json5`` (any actor id: for replicas whose ids are known only once they start,
  such as ``--scale``d compose containers) is written when no actor id is given, or with
  ``--shared-actor``.

Nothing secret is printed. Sessions in client mode send everything through the router,
so the router's access control sees every message: a role can only publish, subscribe,
query and answer on the keys listed for it, and an actor with an identity of its own only
under its own id.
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

from common.roles import NAMES as ROLES, ROSTER  # launcher, replay, learner, evaluator, recorder, actor

# What each role does on the bus: the roster's (common/roles.py, where the notation is said).
PERMISSIONS: dict[str, dict[str, list[str]]] = {role.name: role.permissions for role in ROSTER}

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
# advanced subscriber watches those tokens and queries the caches. An episode log's source
# also answers for its predecessors' spool under "@spool" (common/episode_spool.py), with
# replies on its own key; the recorder asks there.
ADVANCED = {
    "advanced_publish": [("answer", "/@adv/**"), ("answer", "/@spool"), ("answer", ""), ("token", "/@adv/**")],
    "advanced_subscribe": [("ask", "/@adv/**"), ("ask", "/@spool"), ("ask", ""), ("watch", "/@adv/**")],
}


def _key(keys, name: str) -> str:
    attribute, slash, rest = name.partition("/")
    return getattr(keys, attribute) + slash + rest


def users(actors=(), shared_actor: bool = True) -> dict[str, tuple[str, str]]:
    """Every user of a profile: username -> (role, id its "{id}" rules stand for). One per
    role (the shared actor's only with ``shared_actor``), then one per actor id."""
    out = {role: (role, "*") for role in ROLES if role != "actor" or shared_actor}
    for ident in actors:
        check_actor_id(ident)
        if ident in out:
            raise ValueError(f"actor id {ident!r} is given twice")
        out[ident] = ("actor", ident)
    return out


def check_actor_id(ident: str) -> None:
    """An id an actor can have an identity of its own under: a valid sender id
    (``common.bus.check_sender``), and not the name of a role or of the router's file."""
    from common.bus import check_sender
    from common.wire import WireError

    try:
        check_sender("actor", ident)
    except WireError as error:
        raise ValueError(f"actor id {ident!r} cannot be a user: {error}") from None
    if ident in (*ROLES, "router", "ca"):
        raise ValueError(f"actor id {ident!r} is the name of a role or of a profile file")
    if ":" in ident or any(c.isspace() for c in ident):
        raise ValueError(f"actor id {ident!r} cannot be a user name (no ':' or white space: passwords.txt is user:password)")


def access_control(run: str, actors=(), shared_actor: bool = True) -> dict:
    """Zenoh's ``access_control`` section: deny by default, then one rule per user and
    permission kind, for that user only (``users``: a role's, or one actor's, whose rules
    name its own id)."""
    from common.bus import ACCEPT_PENDING, ACCEPT_TIMEOUT_MS, Keys

    keys = Keys(run)
    rules, subjects, policies = [], [], []
    for user, (role, ident) in users(actors, shared_actor).items():
        kinds: dict[str, list[str]] = {}
        for kind, names in PERMISSIONS[role].items():
            names = [name.replace("{id}", ident) for name in names]
            if kind in ADVANCED:
                for base_kind, suffix in ADVANCED[kind]:
                    kinds.setdefault(base_kind, []).extend(k + suffix for k in names)
            else:
                kinds.setdefault(kind, []).extend(names)
        ids = []
        for kind, keys_of_kind in kinds.items():
            for message, flow in MESSAGES[kind]:
                rule_id = f"{user}:{kind}-{message}-{flow}"  # (no user name holds a ':')
                rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                              "key_exprs": [_key(keys, k) for k in keys_of_kind]})
                ids.append(rule_id)
        rule_id = f"{user}:declarations"
        rules.append({"id": rule_id, "messages": [m for m, _ in DECLARATIONS], "flows": ["egress"], "permission": "allow",
                      "key_exprs": [f"{keys.prefix}/**", f"{keys.prefix}/**/@adv/**", f"{keys.prefix}/**/@spool"]})
        ids.append(rule_id)
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": ids, "subjects": [user]})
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


def image_user_id(image: str, user: str = "tgs") -> int:
    """The user id that ``user`` has inside the Docker image ``image`` (asked of the image
    itself, never assumed): who must own a compose run's secrets to read them."""
    import subprocess

    try:
        result = subprocess.run(["docker", "run", "--rm", "--network", "none", "--entrypoint", "id", image, "-u", user],
                                capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as error:
        raise ValueError(f"cannot ask the image {image!r} for its user {user!r}: {error}") from None
    if result.returncode != 0 or not result.stdout.strip().isdigit():
        raise ValueError(f"cannot ask the image {image!r} for its user {user!r} (build it first: docker compose "
                         f"build): {(result.stderr or result.stdout).strip()[-300:]}")
    return int(result.stdout)


def generate(out: str, run: str, hosts: list[str] = (), connect: str = "tls/127.0.0.1:7447",
             listen: str = "tls/127.0.0.1:7447", mount: str | None = None, owner: int | None = None,
             actors=(), shared_actor: bool | None = None) -> str:
    """Write the secure profile for ``run`` into ``out`` (see the module docstring); returns
    ``out``. ``mount``: where the services will see this directory (a container's mount
    point), if not at ``out`` itself; ``owner``: the user id to own the files (for compose,
    the image's user: ``image_user_id``); ``actors``: ids that get an identity of their own
    (``<id>.json5``); ``shared_actor``: also the shared ``actor.json5`` (default: only when
    no actor id is given). Refuses to overwrite a directory that has secrets."""
    from common.bus import ACCEPT_PENDING, ACCEPT_TIMEOUT_MS, Keys

    Keys(run)  # the run name is valid
    actors = list(actors)
    shared_actor = not actors if shared_actor is None else shared_actor
    accounts = users(actors, shared_actor)  # the actor ids are valid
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
    passwords = {user: secrets.token_urlsafe(24) for user in accounts}
    _write_private(os.path.join(out, "passwords.txt"), "".join(f"{r}:{p}\n" for r, p in passwords.items()))
    router = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "transport": {
            "link": {"tls": {"listen_certificate": f"{seen}/router.pem", "listen_private_key": f"{seen}/router.key",
                             "root_ca_certificate": f"{seen}/ca.pem"}},
            "auth": {"usrpwd": {"dictionary_file": f"{seen}/passwords.txt"}},
            # As common/bus.py sets for the project's own hub: for zenohd, which reads only this file.
            "shared_memory": {"enabled": False},
            "unicast": {"accept_pending": ACCEPT_PENDING, "accept_timeout": ACCEPT_TIMEOUT_MS},
        },
        "access_control": access_control(run, actors, shared_actor),
        "plugins_loading": {"enabled": False},  # zenohd: no REST API, no storages
    }
    _write_private(os.path.join(out, "router.json5"), json.dumps(router, indent=1))
    for user, password in passwords.items():
        client = {
            "mode": "client",
            "connect": {"endpoints": [connect]},
            # The CA inline: a role's file is all another machine needs to join.
            "transport": {"link": {"tls": {"root_ca_certificate_base64": base64.b64encode(ca).decode()}},
                          "auth": {"usrpwd": {"user": user, "password": password}}},
        }
        _write_private(os.path.join(out, f"{user}.json5"), json.dumps(client, indent=1))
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
    owner = parser.add_mutually_exclusive_group()
    owner.add_argument("--owner", type=int, default=None, help="user id to own the files")
    owner.add_argument("--owner-of-image", default=None, metavar="IMAGE",
                       help="the files owned by the image's user tgs, its id asked of IMAGE (compose, run as root)")
    parser.add_argument("--actors", type=int, default=0, metavar="N",
                        help="an identity of its own for each of actor-0 ... actor-N-1 (the launcher's actor ids)")
    parser.add_argument("--actor", action="append", default=[], metavar="ID",
                        help="an identity of its own for the actor with this --id (repeatable): <ID>.json5")
    parser.add_argument("--shared-actor", action="store_true",
                        help="also the shared actor identity, actor.json5, for actors of any id (compose replicas); "
                             "written anyway when no actor id is given")
    args = parser.parse_args(argv)
    actors = [f"actor-{i}" for i in range(args.actors)] + args.actor
    try:
        owner_id = image_user_id(args.owner_of_image) if args.owner_of_image else args.owner
        generate(args.out, args.run, args.host, args.connect, args.listen, args.mount, owner_id, actors,
                 True if args.shared_actor else None)
    except (ValueError, FileExistsError, PermissionError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    files = [f"{user}.json5" for user in users(actors, args.shared_actor or not actors)]
    print(f"wrote the secure profile for run {args.run} to {args.out} (owner-only): router.json5 for the router, "
          f"{', '.join(files)} for the services (--zenoh-config)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
