"""One function from our connection settings to a ``zenoh.Config``."""

from __future__ import annotations

import ipaddress
import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocol import keys
from protocol.codec import DEFAULT_MAX_PAYLOAD_BYTES

# A message is its payload plus key expression, attachment and headers: this much room for them.
MESSAGE_OVERHEAD_BYTES = 64 * 1024


def max_message_bytes(max_payload_bytes: int) -> int:
    """Zenoh's receive limit (transport/link/rx/max_message_size) for a largest accepted payload."""
    if max_payload_bytes <= 0:
        raise ValueError(f"max_payload_bytes must be positive, got {max_payload_bytes}")
    return int(max_payload_bytes) + MESSAGE_OVERHEAD_BYTES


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
    """User name this process authenticates with (its certificate's common name; the password is read from
    password_file)."""
    password_file: Path | None = None
    """File holding the password of user (not on the command line, where `ps` shows it)."""
    users_file: Path | None = None
    """Router only: the accepted `user:password` lines; set, every session must authenticate."""
    access_control: bool = False
    """Router only: deny by default and allow each identity below only what its role needs (`hp_access_control`)."""
    worker_identities: list[str] = field(default_factory=list)
    """Router only: agent workers, each one identity whose name is its worker id (it answers only its own replay key)."""
    group_identities: list[str] = field(default_factory=list)
    """Router only: identities that speak for many workers (a worker host's router, docs/multi-host.md): any worker id."""
    controller_identities: list[str] = field(default_factory=list)
    """Router only: controllers (hp-query, hp-run's status watcher): they may ask for subgoals and status only."""
    planner_identity: str | None = None
    """Router only: the planner's identity, when it is a client of a separate router (none: it is the router)."""
    upstream_planner_identity: str | None = None
    """Router only, a worker host's router (docs/multi-host.md): the identity of the planner's router it dials,
    matched by its certificate alone (the side that listens presents no user name)."""
    insecure: bool = False
    """Allow fail-open settings: a TLS router without access control, plain TCP on a non-loopback address."""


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


def make_zenoh_config(
    settings: ZenohSettings, prefix: str = keys.DEFAULT_PREFIX, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
) -> zenoh.Config:
    """`prefix`: the key prefix the access control (if on) guards; `max_payload_bytes`: the largest payload
    this process accepts (Zenoh drops a longer message while reassembling it, before it is copied)."""
    cfg = zenoh.Config()
    for key, value in zenoh_config_entries(settings, prefix, max_payload_bytes).items():
        cfg.insert_json5(key, json.dumps(value))
    # A client whose router goes away keeps reconnecting (measured with zenoh 1.10.2); opening a client
    # session with no router reachable fails at once with zenoh.ZError.
    return cfg


def zenohd_config_file(
    settings: ZenohSettings, prefix: str = keys.DEFAULT_PREFIX, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
) -> str:
    """The same settings as a configuration file for zenohd (`zenohd -c FILE`): what a separate router,
    e.g. compose's, needs to enforce the fabric's TLS, authentication and access control. The password
    of `user` and every path in it are written as they are: keep the file as private as the keys."""
    tree: dict = {}
    for key, value in zenoh_config_entries(settings, prefix, max_payload_bytes).items():
        *parents, leaf = key.split("/")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return json.dumps(tree, indent=2) + "\n"


def zenoh_config_entries(
    settings: ZenohSettings, prefix: str = keys.DEFAULT_PREFIX, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
) -> dict[str, object]:
    """Our settings as Zenoh configuration entries: key path -> JSON value, in the order they apply."""
    if settings.mode not in ("client", "peer", "router"):
        raise ValueError(f"zenoh mode must be client, peer or router, got {settings.mode!r}")
    entries: dict[str, object] = {
        "mode": settings.mode,
        "scouting/multicast/enabled": bool(settings.multicast_scouting),
        # Zenoh's default is 1 GiB: our own payload check runs only after Zenoh has
        # reassembled and copied a message, so a few large puts could exhaust memory.
        "transport/link/rx/max_message_size": max_message_bytes(max_payload_bytes),
    }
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
    check_fail_open(settings)
    if s.tls_ca is not None:
        if s.tls_cert is None or s.tls_key is None:
            raise ValueError("TLS needs tls_cert and tls_key besides tls_ca (mutual TLS: every side proves who it is)")
        side = "listen" if listen else "connect"
        tls = {
            "root_ca_certificate": str(s.tls_ca),
            "enable_mtls": True,
            f"{side}_certificate": str(s.tls_cert),
            f"{side}_private_key": str(s.tls_key),
            # A link whose peer's certificate expires is closed: an expired (or rotated-out) identity
            # cannot stay connected on the strength of a handshake it made earlier.
            "close_link_on_expiration": True,
        }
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
        entries["access_control"] = hp_access_control(
            prefix,
            workers=s.worker_identities,
            groups=s.group_identities,
            controllers=s.controller_identities,
            planner=s.planner_identity,
            upstream_planner=s.upstream_planner_identity,
        )
    return entries


def check_fail_open(settings: ZenohSettings) -> None:
    """Refuses settings that open the fabric wider than they seem to, unless `security.insecure`: a TLS
    listener without access control (every holder of a certificate of the CA would get every right), and a
    plain (not TLS) listener on an address other than loopback (anyone on the network could join)."""
    s = settings.security
    if s.insecure:
        return
    listen = listened_endpoints(settings)
    if listen and s.tls_ca is not None and not s.access_control:
        raise ValueError(
            "a TLS listener without --access-control gives every certificate holder every right; "
            "add --access-control (with the identities it admits), or --insecure to run it anyway"
        )
    exposed = [e for e in listen if not e.startswith(("tls/", "quic/")) and not endpoint_is_local(e)]
    if exposed:
        raise ValueError(
            f"plain (not TLS) listen endpoint on a non-loopback address: {', '.join(exposed)}: anyone "
            f"who reaches it joins the fabric; listen on 127.0.0.1, use TLS (--tls-ca ...), "
            f"or pass --insecure"
        )


def endpoint_is_local(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (`proto/address[?config][#metadata]`) reaches only this machine: a loopback
    address, `localhost`, or a unix socket."""
    proto, _, address = str(endpoint).partition("/")
    if proto.startswith("unixsock") or proto == "unixpipe":
        return True
    address = address.split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        return False


PLANNER_IDENTITY = "planner"  # certificate common name and user name of the planner, as a client of a router
QUERY_IDENTITY = "hp-query"  # ... of the hp-query controller
WATCH_IDENTITY = "hp-run-watch"  # ... of hp-run's status watcher


def hp_access_control(
    prefix: str = keys.DEFAULT_PREFIX,
    *,
    workers: list[str] = (),
    groups: list[str] = (),
    controllers: list[str] = (),
    planner: str | None = None,
    upstream_planner: str | None = None,
) -> dict:
    """The router's access control: everything a remote session does is denied unless its identity (the
    certificate's common name AND the user name, one subject each: both must match) is one of
    - `workers`: an agent worker whose name is its worker id. It puts episodes (on any task), announces its
      own presence (`workers/<id>`), serves its own replay cache (`replay/<id>`), asks for subgoals and
      status. It cannot read any replay, serve another worker's, subscribe to episodes or serve plans.
    - `groups`: the same for any worker id: an identity that speaks for many workers (a worker host's router).
    - `controllers`: asks for subgoals and status, nothing else.
    - `planner`, when the planner is a client of a separate router (zenohd, compose): takes the episodes,
      serves subgoals and status, watches presence, asks workers for their replays.
    When the planner is itself the router its own session is local and needs no rule."""
    p = keys.check_prefix(prefix)
    names = [*workers, *groups, *controllers, *([planner] if planner else [])]
    for name in names:
        keys.check_chunk(name, "identity")
    if len(set(names)) != len(names):
        raise ValueError(f"an identity may have one role only: {sorted({n for n in names if names.count(n) > 1})}")
    if not names:
        raise ValueError(
            "access control with no identity (--worker-identities, --group-identities, "
            "--controller-identities, --planner-identity) lets no one in"
        )

    def rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
        return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}

    plans = [f"{p}/*/subgoals", f"{p}/status"]
    ask_plans = [
        rule("ask-plans", ["query"], "ingress", plans),
        rule("ask-plans-replies", ["reply"], "egress", plans),
        # A worker host's router (docs/multi-host.md) asks on its workers' behalf and routes their queries
        # only to queryables it was told of: denied the planner's, its workers' queries got no reply.
        # Egress only: it learns where the planner is, it cannot serve in its place.
        rule("learn-plans-queryable", ["declare_queryable"], "egress", plans),
    ]
    episodes = [
        rule("put-episodes", ["put"], "ingress", [f"{p}/*/episodes"]),
        # A worker's publisher sends only where it knows a subscriber (Zenoh's write-side filtering): denied
        # the planner's subscription, it put its first episodes and then nothing, and replay repair had to
        # fetch every later one. Egress only: the worker learns of the subscriber, it cannot subscribe.
        rule("learn-episodes-subscriber", ["declare_subscriber"], "egress", [f"{p}/*/episodes"]),
    ]

    def own(rid: str, worker_id: str) -> list[dict]:
        replay, presence = f"{p}/*/replay/{worker_id}", f"{p}/*/workers/{worker_id}"
        return [
            rule(f"{rid}-presence", ["liveliness_token"], "ingress", [presence]),
            rule(f"{rid}-replay-serve", ["declare_queryable", "reply"], "ingress", [replay]),
            rule(f"{rid}-replay-asked", ["query"], "egress", [replay]),
        ]

    rules, subjects, policies = [*ask_plans, *episodes], [], []

    def role(name: str, rule_ids: list[str], by_certificate_only: bool = False) -> None:
        subject = {"id": f"id-{name}", "cert_common_names": [name]}
        if not by_certificate_only:
            subject["usernames"] = [name]
        subjects.append(subject)
        policies.append({"id": f"policy-{name}", "rules": rule_ids, "subjects": [f"id-{name}"]})

    worker_common = [r["id"] for r in ask_plans + episodes]
    for i, name in enumerate(workers):
        mine = own(f"worker-{i}", name)
        rules += mine
        role(name, worker_common + [r["id"] for r in mine])
    if groups:
        mine = own("group", "*")
        rules += mine
        for name in groups:
            role(name, worker_common + [r["id"] for r in mine])
    for name in controllers:
        role(name, [r["id"] for r in ask_plans])
    if planner or upstream_planner:
        replay, presence = f"{p}/*/replay/*", f"{p}/*/workers/*"
        mine = [
            rule("planner-episodes", ["declare_subscriber"], "ingress", [f"{p}/*/episodes"]),
            rule("planner-episodes-in", ["put"], "egress", [f"{p}/*/episodes"]),
            rule("planner-serves", ["declare_queryable", "reply"], "ingress", plans),
            rule("planner-serves-asked", ["query"], "egress", plans),
            # compose's healthcheck: the planner's container asks its own status through the router
            rule("planner-health", ["query"], "ingress", [f"{p}/status"]),
            rule("planner-health-replies", ["reply"], "egress", [f"{p}/status"]),
            rule("planner-presence", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [presence]),
            rule("planner-presence-in", ["liveliness_token", "reply"], "egress", [presence]),
            rule("planner-replay", ["query"], "ingress", [replay]),
            rule("planner-replay-replies", ["reply"], "egress", [replay]),
        ]
        rules += mine
        if planner:
            role(planner, [r["id"] for r in mine])
        if upstream_planner:  # the router this one dials: it proved its certificate, and has no user name here
            role(upstream_planner, [r["id"] for r in mine], by_certificate_only=True)
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
