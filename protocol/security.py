"""Zenoh security settings for a rig: access control by role, TLS and mutual TLS, user/password.

Every function returns *settings*: a dict of Zenoh config paths to JSON values, the form of
:attr:`protocol.session.TransportConfig.extra`. :func:`secure` adds them to a transport,
:func:`write_config` writes them as a Zenoh config file for ``--zenoh-config``.
docs/security.md explains the threat model and the deployment.

Access control (:func:`access_control`) is Zenoh's ``access_control`` block, generated
from the keys of docs/protocol.md, section 2, with ``default_permission: deny``. Each role
(``plant``, ``controller``, ``recorder``, ``view``, ``observer``, ``router``) is a subject whose
members are certificate common names (mutual TLS) or usernames (user/password
authentication). Zenoh applies the rules on each node, per link, to the node at the
other end: *ingress* rules say what that node may send us, *egress* rules what we may
send it. The same block is meant for every node (and router) of the rig:

- only a controller may put on ``powerbeam/<rig>/command`` and ``powerbeam/<rig>/control/**``;
- only the plant may put frames on ``powerbeam/<rig>/frame``, serve and reply on ``info`` and
  ``frame/latest``, and declare the token ``alive/plant``;
- the live view (``powerbeam view``) may subscribe to frames and commands and query ``frame/latest``;
- each role puts, serves and replies on its own ``status/<node>`` and declares its own
  ``alive/<node>`` token;
- every authorized node may subscribe to status, query ``info`` and ``status/*``, and watch
  liveliness; the recorder and observers may subscribe to everything of the rig;
- data is only sent to nodes that may read it; a node matching no role gets nothing.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from protocol import keys
from protocol.errors import UserError
from protocol.session import TransportConfig

ROLES = ("plant", "controller", "recorder", "view", "observer", "router")
IDENTITY_FIELDS = {"certificate": "cert_common_names", "username": "usernames"}
"""How a role's members are named: certificate common names (mutual TLS) or usrpwd usernames."""

_TO_ANY = ["declare_subscriber", "declare_queryable", "query", "declare_liveliness_subscriber", "liveliness_query",
             "liveliness_token"]
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                 "declare_liveliness_subscriber", "liveliness_query"]


class SecurityConfigError(UserError, ValueError):
    """Security settings that cannot be generated (unknown role, no identities, bad name)."""


@dataclasses.dataclass(frozen=True)
class _Role:
    """What a role may send, as key suffixes under ``powerbeam/<rig>/`` (``{node}`` = its node name)."""

    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    """Beyond what every role may query (``info``, ``status/**``)."""


_ROLES = {
    "plant": _Role(put=("frame", "status/{node}"), subscribe=("command", "control/**"),
                   serve=("info", "frame/latest", "status/{node}"), token=("alive/{node}",)),
    "controller": _Role(put=("command", "control/**", "status/{node}"), subscribe=("frame",),
                        serve=("status/{node}",), token=("alive/{node}",)),
    "recorder": _Role(put=("status/{node}",), subscribe=("**",), serve=("status/{node}",), token=("alive/{node}",)),
    "view": _Role(put=("status/{node}",), subscribe=("frame", "command"), serve=("status/{node}",),
                  token=("alive/{node}",), query=("frame/latest",)),
    "observer": _Role(subscribe=("**",)),
}
_COMMON_SUBSCRIBE = ("status/**",)
_COMMON_QUERY = ("info", "status/**")
_COMMON_LIVELINESS = ("alive/**",)


def access_control(rig: str, identities: Mapping[str, Sequence[str]], *, identity: str = "certificate",
                   nodes: Mapping[str, str] | None = None) -> dict[str, object]:
    """Settings with the rig's ``access_control`` block (default deny), one subject per role given.

    ``identities`` maps a role to its members: certificate common names when ``identity`` is
    ``certificate``, usrpwd usernames when it is ``username``. ``nodes`` overrides a role's node
    name (default: the role name, as the services use), which names its status key and token.
    A ``router`` member may relay everything of the rig: the end nodes trust it, and the router,
    running the same block, enforces the roles of the nodes behind it.
    """
    prefix = keys.prefix(rig)
    if identity not in IDENTITY_FIELDS:
        raise SecurityConfigError(f"identity {identity!r}: choose one of {', '.join(IDENTITY_FIELDS)}")
    unknown = sorted(set(identities) - set(ROLES))
    if unknown:
        raise SecurityConfigError(f"unknown role(s) {', '.join(unknown)}; roles are {', '.join(ROLES)}")
    given = {role: [str(m) for m in members] for role, members in identities.items() if members}
    if not given:
        raise SecurityConfigError("no identities: with default deny, nobody could talk to anybody")
    for role, members in given.items():
        if any(not m.strip() for m in members):
            raise SecurityConfigError(f"role {role}: empty identity")

    def ke(suffixes, node: str = "") -> list[str]:
        return [f"{prefix}/{s.format(node=node)}" for s in suffixes]

    # What we may send to any authorized node: declarations and queries ask for data or announce ours;
    # they carry none. What we send it of the rig's data (puts, replies) depends on its role.
    rules = [{"id": "any-interest", "messages": _TO_ANY, "flows": ["egress"], "permission": "allow",
              "key_exprs": [f"{prefix}/**"]}]
    subjects, policies = [], []
    for role in ROLES:
        if role not in given:
            continue
        subjects.append({"id": role, IDENTITY_FIELDS[identity]: given[role]})
        if role == "router":
            rule_ids = [f"{role}-relays"]
            rules.append({"id": rule_ids[0], "messages": _ALL_MESSAGES, "flows": ["ingress", "egress"],
                          "permission": "allow", "key_exprs": [f"{prefix}/**"]})
        else:
            node = keys.check_name("node", (nodes or {}).get(role, role))
            r = _ROLES[role]
            reads = ke(r.subscribe + _COMMON_SUBSCRIBE, node)
            wanted = [  # (what, messages, flow, keys)
                ("publishes", ["put"], "ingress", ke(r.put, node)),
                ("subscribes", ["declare_subscriber"], "ingress", reads),
                ("serves", ["declare_queryable", "reply"], "ingress", ke(r.serve, node)),
                ("presence", ["liveliness_token"], "ingress", ke(r.token, node)),
                ("asks", ["query"], "ingress", ke(_COMMON_QUERY + r.query)),
                ("watches", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", ke(_COMMON_LIVELINESS)),
                ("receives", ["put"], "egress", reads),
                ("answered", ["reply"], "egress", ke(_COMMON_QUERY + r.query)),
            ]
            rule_ids = ["any-interest"]
            for what, messages, flow, key_exprs in wanted:
                if key_exprs:
                    rules.append({"id": f"{role}-{what}", "messages": messages, "flows": [flow],
                                  "permission": "allow", "key_exprs": key_exprs})
                    rule_ids.append(f"{role}-{what}")
        policies.append({"id": role, "rules": rule_ids, "subjects": [role]})
    return {"access_control": {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                               "policies": policies}}


def tls(root_ca: str | Path, certificate: str | Path, private_key: str | Path, *, mutual: bool = True,
        verify_name_on_connect: bool = True, tls_only: bool = True) -> dict[str, object]:
    """TLS settings: this node's certificate for both listening and connecting, trusted only if signed by ``root_ca``.

    ``mutual`` (mTLS) makes a listener demand a client certificate from the same CA; its common
    name is then the identity access control sees, on both ends of every link. ``tls_only``
    restricts links to TLS, so no plain-TCP endpoint can be opened by mistake (or by gossip).
    """
    paths = {name: str(Path(p).resolve()) for name, p in
             (("root_ca", root_ca), ("certificate", certificate), ("private_key", private_key))}
    for name, p in paths.items():
        if not Path(p).is_file():
            raise SecurityConfigError(f"TLS {name.replace('_', ' ')} not found: {p}")
    settings: dict[str, object] = {"transport/link/tls": {
        "root_ca_certificate": paths["root_ca"],
        "listen_certificate": paths["certificate"], "listen_private_key": paths["private_key"],
        "connect_certificate": paths["certificate"], "connect_private_key": paths["private_key"],
        "enable_mtls": mutual, "verify_name_on_connect": verify_name_on_connect,
    }}
    if tls_only:
        settings["transport/link/protocols"] = ["tls"]
    return settings


def user_password(user: str | None = None, password: str | None = None,
                  dictionary_file: str | Path | None = None) -> dict[str, object]:
    """usrpwd authentication: the credentials this node presents, and the users it accepts (``user:password`` lines).

    Only the node that *accepts* a link authenticates the one that opened it, so with usernames
    as identities, access control works on the accepting side: the plant listens, the others
    connect to it (docs/security.md).
    """
    if (user is None) != (password is None):
        raise SecurityConfigError("user and password go together")
    if user is not None and (":" in user or not user.strip()):
        raise SecurityConfigError(f"invalid username {user!r}")
    auth: dict[str, object] = {"user": user, "password": password}
    if dictionary_file is not None:
        path = Path(dictionary_file).resolve()
        if not path.is_file():
            raise SecurityConfigError(f"password dictionary not found: {path}")
        auth["dictionary_file"] = str(path)
    return {"transport/auth/usrpwd": auth}


def write_password_file(path: str | Path, users: Mapping[str, str]) -> Path:
    """Write a usrpwd dictionary (``user:password`` per line), readable by its owner only."""
    lines = []
    for user, password in users.items():
        if ":" in user or not user.strip() or "\n" in user + password:
            raise SecurityConfigError(f"invalid username or password for {user!r}")
        lines.append(f"{user}:{password}\n")
    return _write_private(Path(path), "".join(lines))


def merge(*settings: Mapping[str, object]) -> dict[str, object]:
    """Several settings dicts as one (later ones win on the same path)."""
    out: dict[str, object] = {}
    for s in settings:
        out.update(s)
    return out


def nested(settings: Mapping[str, object]) -> dict:
    """Path-keyed settings (``transport/link/tls``) as a nested Zenoh config document."""
    doc: dict = {}
    for path, value in settings.items():
        node = doc
        *parents, leaf = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise SecurityConfigError(f"config path {path!r} conflicts with a value set above it")
        node[leaf] = value
    return doc


def secure(transport: TransportConfig, *settings: Mapping[str, object]) -> TransportConfig:
    """``transport`` with the settings added to its extras.

    With no listen endpoint the node then listens nowhere: Zenoh's default for a peer
    (plain TCP on all interfaces, random port) would be an unauthenticated door.
    """
    extra = merge(transport.extra, *settings)
    if not transport.listen:
        extra.setdefault("listen/endpoints", [])
    return transport.model_copy(update={"extra": extra})


def write_config(path: str | Path, *settings: Mapping[str, object], mode: str | None = None,
                 listen: Sequence[str] = (), connect: Sequence[str] = ()) -> Path:
    """Write a Zenoh config file (JSON, valid JSON5) with the settings; owner-readable only (it may hold a password).

    The file always names its listen endpoints (none if not given; ``--listen`` overrides them),
    so no default plain-TCP listener opens.
    """
    settings_all = merge({"listen/endpoints": list(listen)}, *settings)
    if connect:
        settings_all["connect/endpoints"] = list(connect)
    if mode:
        settings_all["mode"] = mode
    return _write_private(Path(path), json.dumps(nested(settings_all), indent=2) + "\n")


def _write_private(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)
    return path
