"""python -m launcher.security: the secure profile's secrets and Zenoh configs for one run.

    python -m launcher.security --out runs/RUN/secrets --run RUN [--host NAME ...]
                                [--connect tls/HOST:7447] [--listen tls/[::]:7447] [--mount DIR]
                                [--actors N] [--edge NAME:ID[,ID...] ...]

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
- ``edge-<name>/`` for each ``--edge NAME:ID[,ID...]``: a router for another host, linked to
  the main one (a mesh: that host's services attach to it, their traffic among themselves
  stays there). Its ``router.json5`` listens on ``--edge-listen`` (TLS, a certificate of its
  own), authenticates to the main router as ``router-<name>``, which the main router lets do
  only what the identities behind it do; it holds those identities' passwords (the actor ids
  given, and ``launcher-<name>``, that host's launcher), checks them itself, and trusts the
  main router by the name on its certificate. Beside it, a client file per identity
  (``launcher.json5``, ``<id>.json5``). The main router's dictionary holds none of them: a
  password stolen on an edge host works only there.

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
ALL_MESSAGES = list(dict.fromkeys(message for pairs in MESSAGES.values() for message, _ in pairs))

# The main router's certificate names it so (common name); an edge router trusts the router
# it links to by that name. An edge router's own is EDGE_ROUTER_NAME.format(name).
MAIN_ROUTER_NAME = "target-stacking main router"
EDGE_ROUTER_NAME = "target-stacking edge router {}"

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


def users(actors=(), shared_actor: bool = True, edges: dict[str, list[str]] | None = None) -> dict[str, tuple[str, str]]:
    """Every identity of a profile, on whichever router it connects to: username -> (role,
    id its "{id}" rules stand for). One per role (the shared actor's only with
    ``shared_actor``), then one per actor id, then each edge router's members (``edges``:
    name -> the actor ids and role names that run behind it) and its host's launcher,
    ``launcher-<name>``. A role named in an edge has its identity there, not at the main router."""
    edges = edges or {}
    moved = {member for members in edges.values() for member in members if member in ROLES}
    out = {role: (role, "*") for role in ROLES if (role != "actor" or shared_actor) and role not in moved}
    for ident in [*actors, *(m for members in edges.values() for m in members if m not in ROLES)]:
        check_actor_id(ident)
        if ident in out:
            raise ValueError(f"actor id {ident!r} is given twice")
        out[ident] = ("actor", ident)
    for name, members in edges.items():
        check_edge_name(name)
        for role in (m for m in members if m in ROLES):
            if role in ("launcher", "actor"):
                raise ValueError(f"edge {name!r}: {role!r} cannot be moved behind an edge router (an edge has a launcher "
                                 f"of its own, launcher-{name}; name its actors by id)")
            if role in out:
                raise ValueError(f"edge {name!r}: the {role} role is behind another edge router too")
            out[role] = (role, "*")
        out[f"launcher-{name}"] = ("launcher", "*")
    return out


def check_edge_name(name: str) -> None:
    if not name or len(name) > 32 or not all(c.isascii() and (c.isalnum() or c == "-") for c in name):
        raise ValueError(f"edge router name {name!r}: 1-32 letters, digits or '-'")


def parse_edge(text: str) -> tuple[str, list[str]]:
    """``NAME:MEMBER[,MEMBER...]`` (``--edge``) as (name, members)."""
    name, colon, rest = text.partition(":")
    members = [m for m in rest.split(",") if m]
    if not colon or not members:
        raise ValueError(f"--edge {text!r}: give NAME:MEMBER[,MEMBER...], the actor ids (and roles) behind that router")
    check_edge_name(name)
    if len(set(members)) != len(members):
        raise ValueError(f"--edge {text!r}: a member is named twice")
    return name, members


def check_actor_id(ident: str) -> None:
    """An id an actor can have an identity of its own under: a valid sender id
    (``common.bus.check_sender``), and not the name of a role or of the router's file."""
    from common.bus import check_sender
    from common.wire import WireError

    try:
        check_sender("actor", ident)
    except WireError as error:
        raise ValueError(f"actor id {ident!r} cannot be a user: {error}") from None
    if ident in (*ROLES, "router", "ca") or ident.startswith(("router-", "launcher-")):
        raise ValueError(f"actor id {ident!r} is the name of a role or of a profile file, or of an edge router's users")
    if ":" in ident or any(c.isspace() for c in ident):
        raise ValueError(f"actor id {ident!r} cannot be a user name (no ':' or white space: passwords.txt is user:password)")


def _kinds_of(grants: list[tuple[str, str]]) -> dict[str, list[str]]:
    """Permission kind -> key names, merged over (role, id) grants, "{id}" filled in and the
    advanced publisher's and subscriber's keys spelled out."""
    kinds: dict[str, list[str]] = {}
    for role, ident in grants:
        for kind, names in PERMISSIONS[role].items():
            names = [name.replace("{id}", ident) for name in names]
            if kind in ADVANCED:
                for base_kind, suffix in ADVANCED[kind]:
                    kinds.setdefault(base_kind, []).extend(k + suffix for k in names)
            else:
                kinds.setdefault(kind, []).extend(names)
    return {kind: list(dict.fromkeys(names)) for kind, names in kinds.items()}


def access_control(run: str, grants: dict[str, list[tuple[str, str]]], trusted_router: str | None = None) -> dict:
    """Zenoh's ``access_control`` section: deny by default, then one rule per user and
    permission kind, for that user only (``grants``: username -> the (role, id) pairs whose
    permissions it holds: a role's, one actor's, or an edge router's link, which holds those
    of every identity behind it). ``trusted_router``: the certificate common name of the
    router this one links to (an edge's main router), whose messages pass both ways."""
    from common.bus import Keys

    keys = Keys(run)
    everything = [f"{keys.prefix}/**", f"{keys.prefix}/**/@adv/**", f"{keys.prefix}/**/@spool"]
    rules, subjects, policies = [], [], []
    for user, pairs in grants.items():
        ids = []
        for kind, keys_of_kind in _kinds_of(pairs).items():
            for message, flow in MESSAGES[kind]:
                rule_id = f"{user}:{kind}-{message}-{flow}"  # (no user name holds a ':')
                rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                              "key_exprs": [_key(keys, k) for k in keys_of_kind]})
                ids.append(rule_id)
        rule_id = f"{user}:declarations"
        rules.append({"id": rule_id, "messages": [m for m, _ in DECLARATIONS], "flows": ["egress"], "permission": "allow",
                      "key_exprs": everything})
        ids.append(rule_id)
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": ids, "subjects": [user]})
    if trusted_router is not None:
        # Matched by the certificate it presents (its key never leaves its host; the CA's is
        # not kept): a client of this router, which shows none, cannot pass for it.
        rules.append({"id": ":main-router", "messages": ALL_MESSAGES, "flows": ["ingress", "egress"],
                      "permission": "allow", "key_exprs": everything})
        subjects.append({"id": ":main-router", "cert_common_names": [trusted_router]})
        policies.append({"id": ":main-router", "rules": [":main-router"], "subjects": [":main-router"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


class _Authority:
    """A certificate authority made for one run; its key lives only as long as this object
    (rotating means generating a new profile)."""

    def __init__(self):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        now = datetime.datetime.now(datetime.timezone.utc)
        self.valid = dict(not_before=now - datetime.timedelta(minutes=5), not_after=now + datetime.timedelta(days=365))
        self.key = ec.generate_private_key(ec.SECP256R1())
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "target-stacking run CA")])
        self.certificate = (
            x509.CertificateBuilder().subject_name(self.name).issuer_name(self.name).public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self.valid["not_before"]).not_valid_after(self.valid["not_after"])
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(self.key, hashes.SHA256()))

    def pem(self) -> bytes:
        from cryptography.hazmat.primitives import serialization

        return self.certificate.public_bytes(serialization.Encoding.PEM)

    def router(self, hosts: list[str], common_name: str) -> tuple[bytes, bytes]:
        """A router's certificate for ``hosts`` (its names and addresses) and its key (PEM)."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        names = []
        for host in hosts:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        key = ec.generate_private_key(ec.SECP256R1())
        certificate = (
            x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self.name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(self.valid["not_before"]).not_valid_after(self.valid["not_after"])
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(self.key, hashes.SHA256()))
        pem = serialization.Encoding.PEM
        return (certificate.public_bytes(pem),
                key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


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
             actors=(), shared_actor: bool | None = None, edges: dict[str, list[str]] | None = None,
             edge_listen: str = "tls/127.0.0.1:7447") -> str:
    """Write the secure profile for ``run`` into ``out`` (see the module docstring); returns
    ``out``. ``mount``: where the services will see this directory (a container's mount
    point), if not at ``out`` itself; ``owner``: the user id to own the files (for compose,
    the image's user: ``image_user_id``); ``actors``: ids that get an identity of their own
    (``<id>.json5``); ``shared_actor``: also the shared ``actor.json5`` (default: only when
    no actor id is given); ``edges``: edge routers, name -> the actor ids (and role names)
    behind each, each written as ``edge-<name>/`` (its router listening on ``edge_listen``).
    Refuses to overwrite a directory that has secrets."""
    from common.bus import ACCEPT_PENDING, ACCEPT_TIMEOUT_MS, Keys

    Keys(run)  # the run name is valid
    actors, edges = list(actors), dict(edges or {})
    if shared_actor is None:  # only where no actor has an identity of its own, here or behind an edge
        shared_actor = not actors and all(member in ROLES for members in edges.values() for member in members)
    accounts = users(actors, shared_actor, edges)  # the actor ids and edges are valid
    for endpoint in (connect, listen, edge_listen):
        if not endpoint.startswith("tls/"):
            raise ValueError(f"endpoint {endpoint!r}: the secure profile uses TLS only (tls/HOST:PORT)")
    if os.path.exists(os.path.join(out, "router.json5")):
        raise FileExistsError(f"{out} already holds a secure profile; to rotate, generate a new directory "
                              "and point the services at it")
    os.makedirs(out, mode=0o700, exist_ok=True)
    os.chmod(out, 0o700)
    seen = os.path.abspath(mount or out)
    authority = _Authority()
    ca = authority.pem()
    router_cert, router_key = authority.router(list(dict.fromkeys([*hosts, "localhost", "127.0.0.1"])), MAIN_ROUTER_NAME)
    _write_private(os.path.join(out, "ca.pem"), ca)
    _write_private(os.path.join(out, "router.pem"), router_cert)
    _write_private(os.path.join(out, "router.key"), router_key)
    passwords = {user: secrets.token_urlsafe(24) for user in [*accounts, *(f"router-{name}" for name in edges)]}
    behind = {name: [*members, f"launcher-{name}"] for name, members in edges.items()}  # each edge's users
    here = [user for user in accounts if not any(user in local for local in behind.values())]
    grants = {user: [accounts[user]] for user in here}
    grants.update({f"router-{name}": [accounts[user] for user in local] for name, local in behind.items()})

    def password_file(where: str, names) -> None:
        _write_private(os.path.join(where, "passwords.txt"), "".join(f"{user}:{passwords[user]}\n" for user in names))

    password_file(out, grants)
    transport = {  # as common/bus.py sets for the project's own hub: for zenohd, which reads only this file
        "shared_memory": {"enabled": False},
        "unicast": {"accept_pending": ACCEPT_PENDING, "accept_timeout": ACCEPT_TIMEOUT_MS},
    }
    router = {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "transport": {
            "link": {"tls": {"listen_certificate": f"{seen}/router.pem", "listen_private_key": f"{seen}/router.key",
                             "root_ca_certificate": f"{seen}/ca.pem"}},
            "auth": {"usrpwd": {"dictionary_file": f"{seen}/passwords.txt"}},
            **transport,
        },
        "access_control": access_control(run, grants),
        "plugins_loading": {"enabled": False},  # zenohd: no REST API, no storages
    }
    _write_private(os.path.join(out, "router.json5"), json.dumps(router, indent=1))

    def client_files(where: str, names: list[str], endpoint: str) -> None:
        for user in names:
            client = {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                # The CA inline: a role's file is all another machine needs to join.
                "transport": {"link": {"tls": {"root_ca_certificate_base64": base64.b64encode(ca).decode()}},
                              "auth": {"usrpwd": {"user": user, "password": passwords[user]}}},
            }
            # An edge host's launcher is the launcher there: its file has the role's name.
            file_name = "launcher" if user.startswith("launcher-") else user
            _write_private(os.path.join(where, f"{file_name}.json5"), json.dumps(client, indent=1))

    client_files(out, here, connect)
    for name, local in behind.items():
        # Everything the edge's host needs, and nothing of another's: copy this directory there.
        where = os.path.join(out, f"edge-{name}")
        os.makedirs(where, mode=0o700, exist_ok=True)
        cert, key = authority.router(["localhost", "127.0.0.1"], EDGE_ROUTER_NAME.format(name))
        password_file(where, local)
        edge = {
            "mode": "router",
            "listen": {"endpoints": [edge_listen]},
            "connect": {"endpoints": [connect]},  # the main router
            "transport": {
                # Inline, and the dictionary beside this file: the directory can be copied anywhere.
                "link": {"tls": {"listen_certificate_base64": base64.b64encode(cert).decode(),
                                 "listen_private_key_base64": base64.b64encode(key).decode(),
                                 "root_ca_certificate_base64": base64.b64encode(ca).decode()}},
                "auth": {"usrpwd": {"user": f"router-{name}", "password": passwords[f"router-{name}"],
                                    "dictionary_file": "passwords.txt"}},
                **transport,
            },
            "access_control": access_control(run, {u: [accounts[u]] for u in local}, trusted_router=MAIN_ROUTER_NAME),
            "plugins_loading": {"enabled": False},
        }
        _write_private(os.path.join(where, "router.json5"), json.dumps(edge, indent=1))
        client_files(where, local, edge_listen)
    if owner is not None:
        for folder, dirs, files in os.walk(out):
            for name in [folder, *(os.path.join(folder, f) for f in files)]:
                os.chown(name, owner, owner)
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
    parser.add_argument("--edge", action="append", default=[], metavar="NAME:ID[,ID...]",
                        help="an edge router, on a host of its own, linked to the main router with a credential of "
                             "its own, and the actor ids (or roles, e.g. learner) behind it (repeatable): edge-NAME/")
    parser.add_argument("--edge-listen", default="tls/127.0.0.1:7447",
                        help="the endpoint each edge router listens on for its own host's services")
    args = parser.parse_args(argv)
    actors = [f"actor-{i}" for i in range(args.actors)] + args.actor
    try:
        edges = dict(parse_edge(text) for text in args.edge)
        if len(edges) != len(args.edge):
            raise ValueError("an edge router name is given twice")
        owner_id = image_user_id(args.owner_of_image) if args.owner_of_image else args.owner
        generate(args.out, args.run, args.host, args.connect, args.listen, args.mount, owner_id, actors,
                 True if args.shared_actor else None, edges, args.edge_listen)
    except (ValueError, FileExistsError, PermissionError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    written = sorted(f for f in os.listdir(args.out) if f.endswith(".json5") and f != "router.json5")
    print(f"wrote the secure profile for run {args.run} to {args.out} (owner-only): router.json5 for the router, "
          f"{', '.join(written)} for the services (--zenoh-config)"
          + "".join(f"; edge-{name}/ for the host of {', '.join(members)} (copy only that directory there)"
                    for name, members in edges.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
