"""One function from our connection settings to a ``zenoh.Config``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocol import keys


@dataclass
class FabricSecurity:
    """Zenoh's own TLS, user/password authentication and access control; all off by default."""

    tls_ca: Path | None = None
    """PEM of the CA that signed every process's certificate. Set: links are TLS with mutual authentication
    (endpoints tls/<host>:<port>; tls_cert and tls_key are then required)."""
    tls_cert: Path | None = None
    """PEM certificate of this process (its common name is its identity in the access control)."""
    tls_key: Path | None = None
    """PEM private key of tls_cert."""
    user: str | None = None
    """User name this process authenticates with (the password is read from password_file)."""
    password_file: Path | None = None
    """File holding the password of user (not on the command line, where `ps` shows it)."""
    users_file: Path | None = None
    """Router only: the accepted `user:password` lines; set, every session must authenticate."""
    access_control: bool = False
    """Router only: deny by default and allow only what HP's roles need (`hp_access_control`)."""


@dataclass
class ZenohSettings:
    mode: str = "client"
    """Zenoh session mode: client, peer or router (router = this process is the Zenoh router)."""
    listen: list[str] = field(default_factory=list)
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    connect: list[str] = field(default_factory=list)
    """Endpoints to connect to, e.g. tcp/127.0.0.1:7447."""
    multicast_scouting: bool = False
    """Enable multicast scouting (off by default: explicit endpoints only)."""
    retry_connect: bool = False
    """Open even when no connect endpoint answers yet, and keep trying them forever (peer mode;
    a client-mode session cannot open without a router). Workers use this so that they can
    start before the planner and survive its restarts."""
    security: FabricSecurity = field(default_factory=FabricSecurity)
    """TLS, authentication and access control (all off by default)."""


def make_zenoh_config(settings: ZenohSettings, prefix: str = keys.DEFAULT_PREFIX) -> zenoh.Config:
    """`prefix`: the key prefix the access control (if on) guards."""
    cfg = zenoh.Config()
    for key, value in zenoh_config_entries(settings, prefix).items():
        cfg.insert_json5(key, json.dumps(value))
    # A client whose router goes away keeps reconnecting (measured with zenoh 1.10.2); opening a client
    # session with no router reachable fails at once with zenoh.ZError.
    return cfg


def zenohd_config_file(settings: ZenohSettings, prefix: str = keys.DEFAULT_PREFIX) -> str:
    """The same settings as a configuration file for zenohd (`zenohd -c FILE`): what a separate router,
    e.g. compose's, needs to enforce the fabric's TLS, authentication and access control. The password
    of `user` and every path in it are written as they are: keep the file as private as the keys."""
    tree: dict = {}
    for key, value in zenoh_config_entries(settings, prefix).items():
        *parents, leaf = key.split("/")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return json.dumps(tree, indent=2) + "\n"


def zenoh_config_entries(settings: ZenohSettings, prefix: str = keys.DEFAULT_PREFIX) -> dict[str, object]:
    """Our settings as Zenoh configuration entries: key path -> JSON value, in the order they apply."""
    if settings.mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {settings.mode!r}")
    entries: dict[str, object] = {"mode": settings.mode,
                                  "scouting/multicast/enabled": bool(settings.multicast_scouting)}
    listen = listened_endpoints(settings)
    if listen or settings.mode == "peer":
        # A peer otherwise listens on every interface on a random port; ours only dial out.
        entries["listen/endpoints"] = listen
    if settings.connect:
        entries["connect/endpoints"] = list(settings.connect)
    if settings.retry_connect:
        if settings.mode != "peer":
            raise ValueError("retry_connect needs mode peer: a client session cannot open without a router")
        entries["connect/exit_on_failure"] = False
        entries["connect/timeout_ms"] = -1
        # Zenoh's default backoff grows to 4 s between tries; a restarted planner should get
        # its workers back within about a second.
        entries["connect/retry"] = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
    entries.update(_security_entries(settings, prefix))
    return entries


def listened_endpoints(settings: ZenohSettings) -> list[str]:
    """A client session never listens (Zenoh's client mode only dials out): its listen endpoints,
    e.g. the planner's default when it is started with --mode client, are not used."""
    return [] if settings.mode == "client" else list(settings.listen)


def _security_entries(settings: ZenohSettings, prefix: str) -> dict[str, object]:
    s = settings.security
    listen, connect = listened_endpoints(settings), settings.connect
    entries: dict[str, object] = {}
    if s.tls_ca is not None:
        if s.tls_cert is None or s.tls_key is None:
            raise ValueError("TLS needs tls_cert and tls_key besides tls_ca (mutual TLS: every side proves who it is)")
        side = "listen" if listen else "connect"
        tls = {"root_ca_certificate": str(s.tls_ca), "enable_mtls": True,
               f"{side}_certificate": str(s.tls_cert), f"{side}_private_key": str(s.tls_key)}
        if listen and connect:  # a process that listens and dials out presents its certificate both ways
            tls.update(connect_certificate=str(s.tls_cert), connect_private_key=str(s.tls_key))
        entries["transport/link/tls"] = tls
        plain = [e for e in [*listen, *connect] if not e.startswith("tls/")]
        if plain:
            raise ValueError(f"with TLS every endpoint must be tls/<host>:<port>, got {plain}")
    usrpwd = {}
    if s.user is not None:
        if s.password_file is None:
            raise ValueError("user needs password_file")
        usrpwd.update(user=s.user, password=Path(s.password_file).read_text().strip())
    if s.users_file is not None:
        usrpwd["dictionary_file"] = str(s.users_file)
    if usrpwd:
        entries["transport/auth/usrpwd"] = usrpwd
    if s.access_control:
        entries["access_control"] = hp_access_control(prefix)
    return entries


WORKER_IDENTITY = "worker"  # certificate common name and user name of agent workers (and other controllers)
PLANNER_IDENTITY = "planner"  # ... of the planner service, when it is a client of a separate router


def hp_access_control(prefix: str = keys.DEFAULT_PREFIX, worker: str = WORKER_IDENTITY,
                      planner: str = PLANNER_IDENTITY) -> dict:
    """The router's access control: everything a remote session does is denied unless
    - it is a worker (certificate common name or user `worker`) doing what a worker does: put episodes,
      announce its presence, serve its own replay cache, ask for subgoals and status; so a worker cannot
      serve a rival `subgoals` or `status` queryable, or put anywhere else;
    - or it is the planner (`planner`), when it runs as a client of a separate router (zenohd, compose):
      take the episodes, serve subgoals and status, watch presence, ask workers for replays.
    When the planner is itself the router its own session is local and needs no rule."""
    p = keys.check_prefix(prefix)
    both = ["ingress", "egress"]
    worker_rules = [
        {"id": "worker-episodes", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/*/episodes"]},
        # A worker's publisher sends only where it knows a subscriber (Zenoh's write-side filtering): denied
        # the planner's subscription, it put its first episodes and then nothing, and replay repair had to
        # fetch every later one. Egress only: the worker learns of the subscriber, it cannot subscribe.
        {"id": "worker-episodes-subscriber", "messages": ["declare_subscriber"], "flows": ["egress"],
         "permission": "allow", "key_exprs": [f"{p}/*/episodes"]},
        {"id": "worker-presence", "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/*/workers/*"]},
        {"id": "worker-replay", "messages": ["declare_queryable", "query", "reply"], "flows": both,
         "permission": "allow", "key_exprs": [f"{p}/*/replay/*"]},
        {"id": "worker-plans", "messages": ["query", "reply"], "flows": both, "permission": "allow",
         "key_exprs": [f"{p}/*/subgoals", f"{p}/status"]},
        # A worker host's router (docs/multi-host.md) is a worker to this one, and routes its workers' queries
        # only to queryables it was told of: denied the planner's, its workers' queries got no reply. Egress
        # only, as for the subscriber above: it learns where the planner is, it cannot serve in its place.
        {"id": "worker-plans-queryable", "messages": ["declare_queryable"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{p}/*/subgoals", f"{p}/status"]},
    ]
    planner_rules = [
        {"id": "planner-episodes", "messages": ["declare_subscriber", "put"], "flows": both, "permission": "allow",
         "key_exprs": [f"{p}/*/episodes"]},
        {"id": "planner-serves", "messages": ["declare_queryable", "query", "reply"], "flows": both,
         "permission": "allow", "key_exprs": [f"{p}/*/subgoals", f"{p}/status"]},
        {"id": "planner-presence", "messages": ["declare_liveliness_subscriber", "liveliness_token", "liveliness_query"],
         "flows": both, "permission": "allow", "key_exprs": [f"{p}/*/workers/*"]},
        {"id": "planner-replay", "messages": ["query", "reply"], "flows": both, "permission": "allow",
         "key_exprs": [f"{p}/*/replay/*"]},
    ]
    # Two subjects per role: Zenoh matches a subject only if every attribute it lists matches.
    subjects = [{"id": f"{role}-{kind}", attr: [name]} for role, name in (("worker", worker), ("planner", planner))
                for kind, attr in (("cert", "cert_common_names"), ("user", "usernames"))]
    return {"enabled": True, "default_permission": "deny", "rules": worker_rules + planner_rules,
            "subjects": subjects,
            "policies": [{"rules": [r["id"] for r in worker_rules], "subjects": ["worker-cert", "worker-user"]},
                         {"rules": [r["id"] for r in planner_rules], "subjects": ["planner-cert", "planner-user"]}]}
