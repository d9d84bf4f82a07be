"""The secure fabric, with real Zenoh sessions on loopback: mutual TLS, user/password authentication
and the router's access control, configured from our settings (Zenoh's own mechanisms)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import zenoh
from conftest import free_port, wait_for

from launcher.certs import make_run_pki
from planner_service.config import PlannerServiceConfig
from planner_service.planner import PlannerHyperParams
from planner_service.service import PlannerService
from protocol import codec, keys
from protocol import messages as m
from protocol.client import PlannerClient
from protocol.zenoh_config import FabricSecurity, ZenohSettings, make_zenoh_config

TASK = "FetchPush-v4"
pytestmark = pytest.mark.timeout(120)


WORKERS = ("w0", "w1")


def identity_settings(pki, port: int, name: str, password_of: str | None = None) -> ZenohSettings:
    """A client session with `name`'s certificate and the user name and password of `password_of` (default: its own)."""
    ident, pwd = pki.identities[name], pki.identities[password_of or name]
    return ZenohSettings(
        mode="client",
        connect=[f"tls/localhost:{port}"],
        security=FabricSecurity(
            tls_ca=pki.ca, tls_cert=ident.cert, tls_key=ident.key, user=pwd.name, password_file=pwd.password_file
        ),
    )


@pytest.fixture
def fabric(tmp_path):
    """A planner that is a secure router, and the settings a worker (w0) connects with."""
    pki = make_run_pki(tmp_path / "pki", clients=(*WORKERS, "hp-query"))
    port = free_port()
    planner_id = pki.identities["planner"]
    router = ZenohSettings(
        mode="router",
        listen=[f"tls/localhost:{port}"],
        security=FabricSecurity(
            tls_ca=pki.ca,
            tls_cert=planner_id.cert,
            tls_key=planner_id.key,
            users_file=pki.users_file,
            access_control=True,
            worker_identities=list(WORKERS),
            controller_identities=["hp-query"],
        ),
    )
    cfg = PlannerServiceConfig(
        zenoh=router,
        repair_interval_s=0.3,
        planner=PlannerHyperParams(warmup_episodes=3, updates_per_episode=2, batch_size=8, min_train_steps=1),
    )
    with PlannerService(cfg) as svc:
        yield svc, identity_settings(pki, port, "w0"), pki, tmp_path, port


def traj(rng):
    start = rng.uniform(-1, 1, 3)
    return np.linspace(start, start + 0.4, 21).astype(np.float32)


def test_a_worker_with_its_certificate_and_password_trains_and_gets_plans(fabric):
    svc, worker, *_ = fabric
    with zenoh.open(make_zenoh_config(worker)) as s:
        client = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(0)
        for _ in range(5):
            client.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: TASK in svc.tasks and svc.tasks[TASK].stats()["ready"], 30)
        assert client.plan(np.zeros(3), np.ones(3)) is not None
        assert wait_for(lambda: client.status() is not None and client.status()["workers"] == [f"{TASK}/w0"], 10)
        client.close()


@pytest.mark.parametrize("what", ["no certificate", "a certificate of another CA", "a wrong password", "no password"])
def test_a_session_without_the_right_credentials_cannot_connect(fabric, what):
    _, worker, _, tmp_path, _ = fabric
    if what == "no certificate":
        bad = replace(
            worker,
            security=replace(worker.security, tls_cert=None, tls_key=None, tls_ca=None),
            connect=[e.replace("tls/", "tcp/") for e in worker.connect],
        )
    elif what == "a certificate of another CA":
        other = make_run_pki(tmp_path / "other", clients=("w0",)).identities["w0"]
        bad = replace(worker, security=replace(worker.security, tls_cert=other.cert, tls_key=other.key))
    elif what == "a wrong password":
        (tmp_path / "wrong").write_text("not-the-password")
        bad = replace(worker, security=replace(worker.security, password_file=tmp_path / "wrong"))
    else:
        bad = replace(worker, security=replace(worker.security, user=None, password_file=None))
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_zenoh_config(bad))


def test_a_worker_can_neither_serve_rival_plans_nor_put_outside_its_keys(fabric):
    svc, worker, pki, _, port = fabric
    rogue_settings = identity_settings(pki, port, "w1")
    with zenoh.open(make_zenoh_config(rogue_settings)) as rogue, zenoh.open(make_zenoh_config(worker)) as honest:
        rng = np.random.default_rng(1)
        client = PlannerClient(honest, TASK, worker_id="w1", timeout_s=1.0)
        for _ in range(5):
            client.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: TASK in svc.tasks and svc.tasks[TASK].stats()["ready"], 30)
        rival = rogue.declare_queryable(keys.subgoals_key("hp", TASK), lambda q: q.reply(q.key_expr, b"rival plan"))
        heard = []
        tap = svc.session.declare_subscriber("hp/**", lambda sample: heard.append(str(sample.key_expr)))
        rogue.put(f"hp/{TASK}/other", b"x")  # not a key a worker may put on
        rogue.put(keys.episodes_key("hp", TASK), b"junk")  # an episodes key: delivered (and rejected as not_msgpack)
        assert wait_for(lambda: keys.episodes_key("hp", TASK) in heard, 10)
        time.sleep(0.3)
        assert f"hp/{TASK}/other" not in heard
        tap.undeclare()
        req = codec.encode(m.SubgoalRequest(TASK, np.zeros(3), np.ones(3)))
        for _ in range(3):
            replies = [
                r.ok.payload.to_bytes()
                for r in honest.get(keys.subgoals_key("hp", TASK), payload=req, timeout=1.0)
                if r.ok is not None
            ]
            assert len(replies) == 1 and isinstance(codec.decode_reply(replies[0]), m.SubgoalReply)
        rival.undeclare()
        client.close()


@pytest.mark.timeout(300)
def test_hp_run_secure_trains_with_plans_over_mutual_tls(tmp_path):
    import subprocess
    import sys

    from agent_worker.metrics import read_metrics

    run = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "launcher",
            "--env",
            "FetchReach-v4",
            "--workers",
            "2",
            "--epochs",
            "3",
            "--cycles",
            "3",
            "--warmup-episodes",
            "4",
            "--port",
            "0",
            "--run-dir",
            str(run),
            "--secure",
            "--worker-args=--updates 3 --batch-size 32 --hidden 32 --test-episodes 2 --no-tensorboard",
            "--planner-args=--qualify-factor 0.5 --min-train-steps 5",
        ],
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "planner listening on tls/localhost:" in proc.stdout
    assert sorted(p.name for p in (run / "pki").iterdir()) == sorted(
        ["ca.pem", "users.txt"]
        + [f"{n}.{x}" for n in ("planner", "worker-0", "worker-1", "hp-run-watch") for x in ("pem", "key", "password")]
    )
    assert all(oct((run / "pki" / f"{n}.key").stat().st_mode & 0o777) == "0o600" for n in ("planner", "worker-0"))
    # the workers' episodes reached the planner and its plans came back, over TLS, through the access control
    assert any(r["plan_share"] > 0 for i in range(2) for r in read_metrics(run / f"worker-{i}" / "metrics.jsonl"))
    last = [x for x in (run / "planner" / "planner.log").read_text().splitlines() if "status: workers" in x][-1]
    # all of them on the live path: none had to be fetched by replay repair
    assert " eps 36 " in last and " miss 0 replayed 0" in last, last


@pytest.fixture
def separate_router(tmp_path):
    """The compose layout: a router of its own (here a router-mode session, as zenohd would be), the planner
    and the workers its clients, each with its own identity."""
    pki = make_run_pki(
        tmp_path / "pki", servers={"router": ("localhost",), "planner": ("localhost",)}, clients=("planner", *WORKERS)
    )
    port = free_port()
    router = ZenohSettings(
        mode="router",
        listen=[f"tls/localhost:{port}"],
        security=FabricSecurity(
            tls_ca=pki.ca,
            tls_cert=pki.identities["router"].cert,
            tls_key=pki.identities["router"].key,
            users_file=pki.users_file,
            access_control=True,
            worker_identities=list(WORKERS),
            planner_identity="planner",
        ),
    )
    cfg = PlannerServiceConfig(
        zenoh=identity_settings(pki, port, "planner"),
        repair_interval_s=0.3,
        planner=PlannerHyperParams(warmup_episodes=3, updates_per_episode=2, batch_size=8, min_train_steps=1),
    )
    with zenoh.open(make_zenoh_config(router)), PlannerService(cfg) as svc:
        yield svc, pki, port


def test_the_planner_as_a_client_of_a_separate_secure_router(separate_router):
    """The access control lets each identity do its part only."""
    svc, pki, port = separate_router
    with (
        zenoh.open(make_zenoh_config(identity_settings(pki, port, "w0"))) as s,
        zenoh.open(make_zenoh_config(identity_settings(pki, port, "w1"))) as rogue,
    ):
        stolen, served = [], []
        rogue.declare_subscriber(keys.episodes_key("hp", TASK), lambda sample: stolen.append(sample))  # eavesdropping
        rival = rogue.declare_queryable(keys.subgoals_key("hp", TASK), lambda q: q.reply(q.key_expr, b"rival plan"))
        # posing as the planner: its status, and asking a worker for its replay as the planner does
        rogue.declare_queryable(keys.status_key("hp"), lambda q: served.append(q) or q.reply(q.key_expr, b"forged"))
        time.sleep(0.5)
        worker = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(2)
        for _ in range(5):
            worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: TASK in svc.tasks and svc.tasks[TASK].stats()["ready"], 30)
        req = codec.encode(m.SubgoalRequest(TASK, np.zeros(3), np.ones(3)))
        replies = [
            r.ok.payload.to_bytes()
            for r in s.get(keys.subgoals_key("hp", TASK), payload=req, timeout=1.0)
            if r.ok is not None
        ]
        assert len(replies) == 1 and isinstance(codec.decode_reply(replies[0]), m.SubgoalReply)
        assert wait_for(lambda: worker.status() is not None and worker.status()["workers"] == [f"{TASK}/w0"], 10)
        # Episodes put once the worker's publisher has settled go on the live path, not by replay repair
        # (the router told the worker of the planner's subscription: Zenoh sends puts only where it knows one).
        for _ in range(5):
            worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: svc.tasks[TASK].stats()["episodes_received"] == 10, 10)
        assert svc.tasks[TASK].stats()["replayed"] == 0
        asked = codec.encode(m.ReplayRequest(from_seq=0, max_count=100))
        assert [r for r in rogue.get(keys.replay_key("hp", TASK, "w0"), payload=asked, timeout=1.0) if r.ok] == []
        assert stolen == [] and served == []  # a worker can neither subscribe to the others' episodes nor serve status
        rival.undeclare()
        worker.close()


def test_a_worker_certificate_with_the_planners_password_gets_no_planner_rights(separate_router):
    """Certificate AND user name make an identity: w1's certificate with the planner's user and password
    matches no role (both attributes are in one subject), so it gets nothing, the planner's rights least."""
    svc, pki, port = separate_router
    try:
        mixed = zenoh.open(make_zenoh_config(identity_settings(pki, port, "w1", password_of="planner")))
    except zenoh.ZError:
        return  # refused outright: as good
    with mixed, zenoh.open(make_zenoh_config(identity_settings(pki, port, "w0"))) as s:
        stolen, served = [], []
        mixed.declare_subscriber(keys.all_episodes_key("hp"), lambda sample: stolen.append(sample))
        mixed.declare_queryable(keys.all_subgoals_key("hp"), lambda q: served.append(q) or q.reply(q.key_expr, b"x"))
        time.sleep(0.5)
        worker = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(3)
        for _ in range(5):
            worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: TASK in svc.tasks and svc.tasks[TASK].stats()["episodes_received"] == 5, 30)
        req = codec.encode(m.SubgoalRequest(TASK, np.zeros(3), np.ones(3)))
        list(s.get(keys.subgoals_key("hp", TASK), payload=req, timeout=1.0))
        time.sleep(0.3)
        assert stolen == [] and served == []
        worker.close()


def test_a_worker_cannot_read_or_answer_for_another_workers_replay(fabric):
    """w0 can neither read w1's replay cache nor serve w1's replay key (forged episodes for the planner's
    repair), nor announce itself as w1; w1 answers the planner's replay queries itself."""
    svc, worker, pki, _, port = fabric
    with (
        zenoh.open(make_zenoh_config(worker)) as a,
        zenoh.open(make_zenoh_config(identity_settings(pki, port, "w1"))) as b,
    ):
        forged, honest = [], []
        client_b = PlannerClient(b, TASK, worker_id="w1", timeout_s=1.0)
        rng = np.random.default_rng(4)
        for _ in range(5):
            client_b.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: TASK in svc.tasks and svc.tasks[TASK].stats()["episodes_received"] == 5, 30)
        asked = codec.encode(m.ReplayRequest(from_seq=0, max_count=100))
        assert [r for r in a.get(keys.replay_key("hp", TASK, "w1"), payload=asked, timeout=1.0) if r.ok] == []
        # (declared after a's own query, which a session delivers to its own queryables without the router)
        a.declare_queryable(keys.replay_key("hp", TASK, "w1"), lambda q: forged.append(q))
        a.liveliness().declare_token(keys.worker_presence_key("hp", TASK, "w9"))
        b.declare_queryable(keys.replay_key("hp", TASK, "w1"), lambda q: honest.append(q))
        # the planner sweeps quiet live workers for replays: w1's own queryable is asked, w0's forgery never
        assert wait_for(lambda: len(honest) >= 2, 20)
        assert forged == []
        assert svc.repair.live_workers() == {(TASK, "w1")}
        client_b.close()


def test_a_replay_request_for_more_than_the_cap_is_refused():
    with pytest.raises(m.ProtocolError, match="max_count"):
        codec.decode_replay_request(codec.encode(m.ReplayRequest(from_seq=0, max_count=2**53 - 1)))
    assert codec.decode_replay_request(codec.encode(m.ReplayRequest(0, m.MAX_REPLAY_EPISODES))).max_count == 2000


def test_only_servers_hold_server_certificates_and_a_workers_key_cannot_pose_as_the_router(tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    pki = make_run_pki(tmp_path / "pki", clients=("w0", "w1"))

    def ext(name: str, kind):
        cert = x509.load_pem_x509_certificate(pki.identities[name].cert.read_bytes())
        try:
            return cert.extensions.get_extension_for_class(kind).value
        except x509.ExtensionNotFound:
            return None

    assert list(ext("planner", x509.ExtendedKeyUsage)) == [ExtendedKeyUsageOID.SERVER_AUTH]
    assert ext("planner", x509.SubjectAlternativeName).get_values_for_type(x509.DNSName) == ["localhost"]
    for leaf in ("w0", "w1"):
        assert list(ext(leaf, x509.ExtendedKeyUsage)) == [ExtendedKeyUsageOID.CLIENT_AUTH]
        assert ext(leaf, x509.SubjectAlternativeName) is None  # no host names: it is nobody's server
    # A router listening with w0's key and certificate: w1, trusting the same CA, refuses to connect to it.
    port = free_port()
    w0 = pki.identities["w0"]
    fake = ZenohSettings(
        mode="router",
        listen=[f"tls/localhost:{port}"],
        security=FabricSecurity(tls_ca=pki.ca, tls_cert=w0.cert, tls_key=w0.key, insecure=True),
    )
    with zenoh.open(make_zenoh_config(fake)), pytest.raises(zenoh.ZError):
        zenoh.open(make_zenoh_config(identity_settings(pki, port, "w1")))


def test_fail_open_settings_are_refused_unless_insecure(tmp_path):
    import subprocess
    import sys

    from protocol.zenoh_config import check_fail_open

    pki = make_run_pki(tmp_path / "pki", clients=("w0",))
    p = pki.identities["planner"]
    tls_router = ZenohSettings(
        mode="router",
        listen=["tls/localhost:7447"],
        security=FabricSecurity(tls_ca=pki.ca, tls_cert=p.cert, tls_key=p.key, users_file=pki.users_file),
    )
    with pytest.raises(ValueError, match="access-control"):
        make_zenoh_config(tls_router)
    for exposed in ("tcp/0.0.0.0:7447", "tcp/192.168.1.10:7447", "udp/[::]:7447", "tcp/myhost:7447"):
        with pytest.raises(ValueError, match="non-loopback"):
            check_fail_open(ZenohSettings(mode="router", listen=[exposed]))
    for local in ("tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "unixsock-stream//tmp/z.sock"):
        check_fail_open(ZenohSettings(mode="router", listen=[local]))
    check_fail_open(ZenohSettings(mode="client", listen=["tcp/0.0.0.0:7447"]))  # a client never listens
    make_zenoh_config(replace(tls_router, security=replace(tls_router.security, insecure=True)))
    check_fail_open(ZenohSettings(mode="router", listen=["tcp/0.0.0.0:7447"], security=FabricSecurity(insecure=True)))
    # hp-planner says so in one line and exits 2, before it loads anything
    proc = subprocess.run(
        [sys.executable, "-m", "planner_service", "--listen", "tcp/0.0.0.0:7447"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2 and "--insecure" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_key_files_are_created_private_not_chmod_ed_afterwards(tmp_path, monkeypatch):
    """With a umask that lets everyone read new files, and chmod doing nothing, every secret is still 0600:
    it was created so (no moment in which another user could open it)."""
    import os

    from launcher.certs import PkiConfig, write_fabric_pki

    old = os.umask(0)
    try:
        monkeypatch.setattr(os, "chmod", lambda *a, **k: None)
        pki = make_run_pki(tmp_path / "run", clients=("w0",))
        write_fabric_pki(
            PkiConfig(out=tmp_path / "fabric", worker_identities=["agent-0", "agent-1"]), log=lambda msg: None
        )
    finally:
        os.umask(old)
    secrets_made = [
        pki.users_file,
        *(p for i in pki.identities.values() for p in (i.key, i.password_file)),
        *(tmp_path / "fabric").glob("*/*.key"),
        *(tmp_path / "fabric").glob("*/*.password"),
        *(tmp_path / "fabric").glob("*/users.txt"),
        *(tmp_path / "fabric").glob("*/router.json5"),
    ]
    assert len(secrets_made) == 1 + 2 * 2 + 6 + 5 + 1 + 1  # fabric: the CA's key, 5 identities' keys and passwords
    assert {oct(p.stat().st_mode & 0o777) for p in secrets_made} == {"0o600"}, {
        p.name: oct(p.stat().st_mode & 0o777) for p in secrets_made
    }
    monkeypatch.undo()  # the real chmod again
    from launcher.certs import write_private

    loose = tmp_path / "loose.key"  # a secret file already there, readable by all: rewritten, it is private
    loose.write_bytes(b"old")
    os.chmod(loose, 0o644)
    write_private(loose, b"new")
    assert oct(loose.stat().st_mode & 0o777) == "0o600" and loose.read_bytes() == b"new"


@pytest.mark.timeout(240)
def test_a_64_mib_put_is_dropped_by_zenoh_before_the_planner_copies_it(processes, client_session_factory):
    """Zenoh's receive limit comes from the payload limit: a 64 MiB put on the episodes key never reaches the
    planner's code (not counted as too_large: it never got that far), its peak memory does not grow by the
    message's size, and the link stays up (the next episode arrives)."""
    import subprocess
    import sys

    port = free_port()
    planner = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "planner_service",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--trainer",
            "thread",
            "--heap-trim-interval-s",
            "0",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    processes.append(planner)

    def peak_rss_kib() -> int:
        with open(f"/proc/{planner.pid}/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))

    session = client_session_factory(port)
    client = PlannerClient(session, TASK, worker_id="w0", timeout_s=1.0)
    rng = np.random.default_rng(5)

    def received() -> int:
        st = client.status()
        return st["tasks"][TASK]["episodes_received"] if st and TASK in st["tasks"] else 0

    client.publish_episode(traj(rng), np.ones(3), True)
    assert wait_for(lambda: received() == 1, 60, 0.2)
    before = peak_rss_kib()
    session.put(keys.episodes_key("hp", TASK), bytes(64 << 20), congestion_control=zenoh.CongestionControl.BLOCK)
    client.publish_episode(traj(rng), np.ones(3), True)
    assert wait_for(lambda: received() == 2, 60, 0.2)
    grown_mib = (peak_rss_kib() - before) / 1024
    assert grown_mib < 16, f"the planner's peak RSS grew by {grown_mib:.0f} MiB"
    assert "too_large" not in client.status()["tasks"][TASK]["rejected"]
    client.close()


def test_the_fabric_pki_renews_certificates_near_their_end_from_the_kept_ca(tmp_path):
    from cryptography import x509

    from launcher.certs import PkiConfig, write_fabric_pki

    out = tmp_path / "fabric"

    def certs() -> dict[str, bytes]:
        return {p.name: p.read_bytes() for p in out.glob("*/*.pem") if p.name != "ca.pem"}

    agents = ["agent-0", "agent-1"]
    write_fabric_pki(PkiConfig(out=out, cert_days=90, worker_identities=agents), log=lambda msg: None)
    first, passwords = certs(), {p.name: p.read_bytes() for p in out.glob("*/*.password")}
    assert sorted(first) == ["agent-0.pem", "agent-1.pem", "hp-query.pem", "planner.pem", "router.pem"]
    write_fabric_pki(PkiConfig(out=out, cert_days=90, worker_identities=agents), log=lambda msg: None)
    assert certs() == first  # 90 days left: kept
    said = []
    # under 100 days left: renewed
    write_fabric_pki(PkiConfig(out=out, cert_days=90, renew_days=100, worker_identities=agents), log=said.append)
    renewed = certs()
    assert all(renewed[n] != first[n] for n in first) and len(said) == 5, said
    assert {p.name: p.read_bytes() for p in out.glob("*/*.password")} == passwords  # passwords kept
    ca = x509.load_pem_x509_certificate((out / "ca" / "ca.pem").read_bytes())
    for pem in renewed.values():
        cert = x509.load_pem_x509_certificate(pem)
        cert.verify_directly_issued_by(ca)
        assert cert.not_valid_after_utc <= ca.not_valid_after_utc
    # a brought CA without its key: nothing can be renewed, and it says which certificate needed it
    (out / "ca" / "ca.key").unlink()
    (out / "agent-1" / "agent-1.pem").unlink()
    with pytest.raises(FileNotFoundError, match="agent-1.pem must be issued again"):
        write_fabric_pki(PkiConfig(out=out, worker_identities=agents), log=lambda msg: None)
