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


@pytest.fixture
def fabric(tmp_path):
    """A planner that is a secure router, and the settings a worker connects with."""
    pki = make_run_pki(tmp_path / "pki")
    port = free_port()
    planner_id, worker_id = pki.identities["planner"], pki.identities["worker"]
    router = ZenohSettings(mode="router", listen=[f"tls/localhost:{port}"], security=FabricSecurity(
        tls_ca=pki.ca, tls_cert=planner_id.cert, tls_key=planner_id.key, users_file=pki.users_file, access_control=True))
    worker = ZenohSettings(mode="client", connect=[f"tls/localhost:{port}"], security=FabricSecurity(
        tls_ca=pki.ca, tls_cert=worker_id.cert, tls_key=worker_id.key, user="worker",
        password_file=worker_id.password_file))
    cfg = PlannerServiceConfig(zenoh=router, repair_interval_s=0.3, planner=PlannerHyperParams(
        warmup_episodes=3, updates_per_episode=2, batch_size=8, min_train_steps=1))
    with PlannerService(cfg) as svc:
        yield svc, worker, pki, tmp_path


def traj(rng):
    start = rng.uniform(-1, 1, 3)
    return np.linspace(start, start + 0.4, 21).astype(np.float32)


def test_a_worker_with_its_certificate_and_password_trains_and_gets_plans(fabric):
    svc, worker, _, _ = fabric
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
    _, worker, _, tmp_path = fabric
    if what == "no certificate":
        bad = replace(worker, security=replace(worker.security, tls_cert=None, tls_key=None, tls_ca=None),
                      connect=[e.replace("tls/", "tcp/") for e in worker.connect])
    elif what == "a certificate of another CA":
        other = make_run_pki(tmp_path / "other").identities["worker"]
        bad = replace(worker, security=replace(worker.security, tls_cert=other.cert, tls_key=other.key))
    elif what == "a wrong password":
        (tmp_path / "wrong").write_text("not-the-password")
        bad = replace(worker, security=replace(worker.security, password_file=tmp_path / "wrong"))
    else:
        bad = replace(worker, security=replace(worker.security, user=None, password_file=None))
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_zenoh_config(bad))


def test_a_worker_can_neither_serve_rival_plans_nor_put_outside_its_keys(fabric):
    svc, worker, _, _ = fabric
    with zenoh.open(make_zenoh_config(worker)) as rogue, zenoh.open(make_zenoh_config(worker)) as honest:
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
            replies = [r.ok.payload.to_bytes() for r in honest.get(keys.subgoals_key("hp", TASK), payload=req, timeout=1.0)
                       if r.ok is not None]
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
        [sys.executable, "-m", "launcher", "--env", "FetchReach-v4", "--workers", "2", "--epochs", "3", "--cycles", "3",
         "--warmup-episodes", "4", "--port", "0", "--run-dir", str(run), "--secure",
         "--worker-args=--updates 3 --batch-size 32 --hidden 32 --test-episodes 2 --no-tensorboard",
         "--planner-args=--qualify-factor 0.5 --min-train-steps 5"],
        capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "planner listening on tls/localhost:" in proc.stdout
    assert sorted(p.name for p in (run / "pki").iterdir()) == sorted(
        ["ca.pem", "users.txt"] + [f"{n}.{x}" for n in ("planner", "worker") for x in ("pem", "key", "password")])
    assert oct((run / "pki" / "worker.key").stat().st_mode & 0o777) == "0o600"
    # the workers' episodes reached the planner and its plans came back, over TLS, through the access control
    assert any(r["plan_share"] > 0 for i in range(2) for r in read_metrics(run / f"worker-{i}" / "metrics.jsonl"))
    last = [x for x in (run / "planner" / "planner.log").read_text().splitlines() if "status: workers" in x][-1]
    # all of them on the live path: none had to be fetched by replay repair
    assert " eps 36 " in last and " miss 0 replayed 0" in last, last


def test_the_planner_as_a_client_of_a_separate_secure_router(tmp_path):
    """The compose layout: a router of its own (here a router-mode session, as zenohd would be), the planner
    and the workers its clients, each with its own identity; the access control lets each do its part only."""
    pki = make_run_pki(tmp_path / "pki", names=("router", "planner", "worker"))
    port = free_port()
    ident = pki.identities
    router = ZenohSettings(mode="router", listen=[f"tls/localhost:{port}"], security=FabricSecurity(
        tls_ca=pki.ca, tls_cert=ident["router"].cert, tls_key=ident["router"].key, users_file=pki.users_file,
        access_control=True))

    def client(name: str) -> ZenohSettings:
        return ZenohSettings(mode="client", connect=[f"tls/localhost:{port}"], security=FabricSecurity(
            tls_ca=pki.ca, tls_cert=ident[name].cert, tls_key=ident[name].key, user=name,
            password_file=ident[name].password_file))

    cfg = PlannerServiceConfig(zenoh=client("planner"), repair_interval_s=0.3, planner=PlannerHyperParams(
        warmup_episodes=3, updates_per_episode=2, batch_size=8, min_train_steps=1))
    with zenoh.open(make_zenoh_config(router)), PlannerService(cfg) as svc, \
            zenoh.open(make_zenoh_config(client("worker"))) as s, zenoh.open(make_zenoh_config(client("worker"))) as rogue:
        stolen = []
        rogue.declare_subscriber(keys.episodes_key("hp", TASK), lambda sample: stolen.append(sample))  # eavesdropping
        rival = rogue.declare_queryable(keys.subgoals_key("hp", TASK), lambda q: q.reply(q.key_expr, b"rival plan"))
        time.sleep(0.5)
        worker = PlannerClient(s, TASK, worker_id="w0", timeout_s=1.0)
        rng = np.random.default_rng(2)
        for _ in range(5):
            worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: TASK in svc.tasks and svc.tasks[TASK].stats()["ready"], 30)
        req = codec.encode(m.SubgoalRequest(TASK, np.zeros(3), np.ones(3)))
        replies = [r.ok.payload.to_bytes() for r in s.get(keys.subgoals_key("hp", TASK), payload=req, timeout=1.0)
                   if r.ok is not None]
        assert len(replies) == 1 and isinstance(codec.decode_reply(replies[0]), m.SubgoalReply)
        assert wait_for(lambda: worker.status() is not None and worker.status()["workers"] == [f"{TASK}/w0"], 10)
        # Episodes put once the worker's publisher has settled go on the live path, not by replay repair
        # (the router told the worker of the planner's subscription: Zenoh sends puts only where it knows one).
        for _ in range(5):
            worker.publish_episode(traj(rng), np.ones(3), True)
        assert wait_for(lambda: svc.tasks[TASK].stats()["episodes_received"] == 10, 10)
        assert svc.tasks[TASK].stats()["replayed"] == 0
        assert stolen == []  # a worker cannot subscribe to the others' episodes
        rival.undeclare()
        worker.close()
