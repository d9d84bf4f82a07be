"""The whole system across separate network hosts (network namespaces on one bridge, tests/multihost.py):
host a runs the planner as the Zenoh router, hosts b and c a router each meshed with a's and one member
each of a training group of 2 that meets on b's address. Nothing here can lean on a shared 127.0.0.1: each
host's loopback is its own, and every worker reaches the planner only through its own host's router.

Needs root (skipped with the reason otherwise). The secure, partition and router-loss runs are marked slow."""

from __future__ import annotations

import ipaddress
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent_worker.__main__ import OUTBOX_DIR
from agent_worker.checkpoint import load_meta, load_training
from agent_worker.config import WorkerConfig
from agent_worker.group import EXIT_GROUP_LOST
from agent_worker.metrics import read_metrics
from protocol.outbox import peek
from tests.conftest import wait_for
from tests.multihost import (
    IFNAME,
    TASK,
    TINY_WORKER,
    TORCHRUN_RENDEZVOUS_PORT,
    Hosts,
    HpSystem,
    sweep_stale,
    unavailable_reason,
    wait_listening,
)
from tests.test_group import _listening_addresses, tensor_checksums

REASON = unavailable_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"multi-host harness: {REASON}")


@pytest.fixture
def system(tmp_path, request):
    sweep_stale()
    hosts = Hosts(3)
    try:
        yield HpSystem(hosts, tmp_path / "hosts", group_timeout_s=45, secure=getattr(request, "param", False))
    finally:
        hosts.close()  # every process on the hosts, the namespaces, their links: pass or fail


def rows(system: HpSystem, host: str) -> list[dict]:
    return read_metrics(system.run_dir(host) / "metrics.jsonl")


def published(system: HpSystem, host: str) -> int:
    """Episodes the worker of `host` has published so far, over all its processes: the seqs in its outbox (one
    stream from 0, none evicted at these sizes), read beside the live worker."""
    stream, seqs = peek(system.run_dir(host) / OUTBOX_DIR)
    assert seqs == list(range(len(seqs))), (stream, seqs)
    return len(seqs)


def answered(counters: dict) -> int:
    """Queries the planner answered (a plan, not ready yet, or an error reply: each one came back from it)."""
    return counters["ok"] + counters["not_ready"] + counters["error"]


def task_stats(system: HpSystem, via: str) -> dict | None:
    st = system.status(via)
    return None if st is None or TASK not in st["tasks"] else st["tasks"][TASK]


def weights(system: HpSystem, host: str) -> dict[str, str]:
    state = load_training(system.run_dir(host) / "checkpoint")
    return tensor_checksums({k: v for k, v in state.items() if k != "torch_rng"})


def assert_nothing_listens_beyond_its_host(system: HpSystem) -> None:
    """The planner listens on host a's address, each router on its host's loopback only, rank 0 on the
    rendezvous address (b's) and gloo on each host's interface address: nothing on 0.0.0.0 or ::."""
    hosts = system.hosts
    listening = {
        "planner": _listening_addresses(system.planner.pid),
        **{f"router-{h}": _listening_addresses(p.pid) for h, p in system.routers.items()},
        **{f"member-{h}": _listening_addresses(p.pid) for h, p in system.members.items()},
    }
    assert listening["planner"] == [f"{hosts['a'].address}:7447"], listening
    for h in ("b", "c"):
        assert listening[f"router-{h}"] == ["127.0.0.1:7447"], listening
        member = [ipaddress.ip_address(a.rsplit(":", 1)[0]) for a in listening[f"member-{h}"]]
        assert member and all(str(a) == hosts[h].address for a in member), listening
    assert f"{hosts['b'].address}:29500" in listening["member-b"], listening


@pytest.mark.timeout(600)  # plain: 64 s alone on the 2-core VM under others' load, in the default suite
@pytest.mark.parametrize(
    "system", [pytest.param(False, id="plain"), pytest.param(True, id="secure", marks=pytest.mark.slow)], indirect=True
)
def test_a_group_across_hosts_trains_and_plans_through_each_hosts_router(system):
    """Plain, and on the secure fabric: every link mutual TLS with a password, host a's router (the planner)
    and each host's router enforcing the access control."""
    system.start_all(epochs=1000)
    assert wait_for(lambda: len(rows(system, "b")) >= 1, timeout_s=300), system.log("member-b").read_text()[-3000:]
    assert_nothing_listens_beyond_its_host(system)

    # Plans, once the planner is past its warm-up: each host's worker gets them through its own router.
    def planned(h: str) -> bool:  # some episode of this host's worker, training or test, acted on a plan
        return any(r["plan_share"] > 0 or r["test_plan_share"] > 0 for r in rows(system, h))

    assert wait_for(lambda: planned("b") and planned("c"), timeout_s=400), [
        rows(system, h)[-1]["planner_queries"] for h in ("b", "c")
    ]
    assert all(rows(system, h)[-1]["planner_queries"]["ok"] > 0 for h in ("b", "c"))
    # SIGTERM to b's member: the group stops at one cycle and both checkpoint (b exits 0, c to be restarted).
    system.members["b"].send_signal(signal.SIGTERM)
    codes = [system.members[h].wait(timeout=200) for h in ("b", "c")]
    assert codes == [0, EXIT_GROUP_LOST], [system.log(f"member-{h}").read_text()[-3000:] for h in ("b", "c")]
    # One policy: the same weights, targets, optimiser state and normalisers on both hosts.
    assert weights(system, "b") == weights(system, "c")
    last = {h: rows(system, h)[-1] for h in ("b", "c")}
    assert last["b"]["group_size"] == 2 and last["b"]["group_episodes"] == last["b"]["episodes"] + last["c"]["episodes"]
    # The planner saw every episode of both hosts.
    published = sum(load_meta(system.run_dir(h) / "checkpoint")["published"] for h in ("b", "c"))
    assert wait_for(
        lambda: (s := task_stats(system, "c")) is not None and s["episodes_received"] == published, timeout_s=60
    ), (task_stats(system, "c"), published)
    assert task_stats(system, "b")["missing"] == 0
    if system.secure:  # a session without the fabric's certificate gets nowhere, not even on the host's loopback
        bare = system.hosts.run(
            "b",
            [
                sys.executable,
                "-m",
                "protocol.query_cli",
                "--status",
                "--task",
                TASK,
                "--connect",
                "tcp/127.0.0.1:7447",
                "--timeout-s",
                "3",
            ],
            timeout_s=120,
        )
        assert bare.returncode != 0 and "cannot connect" in bare.stderr, bare


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_partitions_short_and_long_the_group_pauses_or_stops_and_every_episode_arrives(system):
    """A cut (20 s) shorter than the group timeout (45 s) but longer than Zenoh's 10 s lease: the group pauses (gloo's TCP
    connections ride it out), and what c's lone worker (of no group: it trains on through the cut) published
    meanwhile reaches the planner by replay. A cut longer than the group timeout: both members stop
    (EXIT_GROUP_LOST, their checkpoints intact), nothing hangs, the planner keeps answering; mended and
    restarted, the group resumes from its checkpoints."""
    timeout_s = system.group_timeout_s
    system.start_all(epochs=1000)
    lone = system.start_lone_worker("c", epochs=1000)
    assert wait_for(lambda: len(rows(system, "c")) >= 1 and len(rows(system, "c-lone")) >= 1, timeout_s=300), (
        system.log("member-c").read_text()[-3000:]
    )
    assert wait_for(lambda: "FetchReach-v4/c-lone" in (system.status("c") or {}).get("workers", []), timeout_s=60)
    before = task_stats(system, "b")

    system.hosts.cut("c")
    lone_rows = len(rows(system, "c-lone"))
    time.sleep(20)  # > Zenoh's lease (10 s): a's router drops c's, and c's episodes meanwhile have no route
    assert task_stats(system, "b") is not None  # the planner serves b's side of the cut
    assert len(rows(system, "c-lone")) > lone_rows  # c's lone worker trained (and published) through the cut
    system.hosts.mend("c")
    epochs_at_mend = len(rows(system, "c"))
    assert wait_for(lambda: len(rows(system, "c")) >= epochs_at_mend + 1, timeout_s=timeout_s + 120), system.log(
        "member-c"
    ).read_text()[-3000:]
    assert all(p.poll() is None for p in system.members.values())  # paused, not stopped
    # What c published while cut off came by replay once its router was back in the mesh.
    assert wait_for(
        lambda: (s := task_stats(system, "c")) is not None and s["replayed"] > before["replayed"], timeout_s=120
    ), (before, task_stats(system, "c"))
    after_short = task_stats(system, "b")
    assert after_short["missing"] == 0, after_short
    lone.send_signal(signal.SIGTERM)
    assert lone.wait(timeout=120) == 0

    # Cut while c's member is in a training cycle's rollouts: it publishes the cycle's episodes as they end, with no
    # route to the planner, and then blocks on its group until the group timeout. The moment is halfway between
    # an epoch's first cycle's episodes and its second's (the gap measured just before); an epoch's end (tests,
    # checkpoint) is left out.
    per_cycle = WorkerConfig().rollouts
    per_epoch = per_cycle * int(TINY_WORKER[TINY_WORKER.index("--cycles") + 1])

    def after_first_cycle() -> float:
        n = published(system, "c")
        assert wait_for(lambda: (m := published(system, "c")) > n and m % per_epoch == per_cycle, 300, 0.005)
        return time.monotonic()

    t0 = after_first_cycle()
    assert wait_for(lambda: published(system, "c") % per_epoch == 0, 300, 0.005)
    gap = time.monotonic() - t0
    after_first_cycle()
    time.sleep(gap / 2)
    before_long = task_stats(system, "b")
    c_at_cut = published(system, "c")
    system.hosts.cut("c")
    cut_at = time.monotonic()
    try:
        codes = [system.members[h].wait(timeout=timeout_s + 120) for h in ("b", "c")]
    except subprocess.TimeoutExpired:
        pytest.fail(
            "a member did not stop within the group timeout + 120 s of the cut: "
            + str([system.log(f"member-{h}").read_text()[-2000:] for h in ("b", "c")])
        )
    assert time.monotonic() - cut_at >= timeout_s * 0.9  # noticed by the timeout: nothing was closed
    assert codes == [EXIT_GROUP_LOST, EXIT_GROUP_LOST]
    assert "the training group lost a member" in system.log("member-b").read_text()
    assert task_stats(system, "b") is not None  # the planner still serves
    cut_off = published(system, "c") - c_at_cut
    assert cut_off > 0  # c's member published the episodes of the cycle it was in, cut off: in its outbox only
    system.hosts.mend("c")

    # The supervisor (hp-run, torchrun, a Job's restart) starts both again: they resume from the checkpoints.
    epoch = max(load_meta(system.run_dir(h) / "checkpoint")["epoch"] for h in ("b", "c"))
    system.start_member("b", 0, epoch + 1)
    system.start_member("c", 1, epoch + 1)
    codes = [system.members[h].wait(timeout=400) for h in ("b", "c")]
    assert codes == [0, 0], [system.log(f"member-{h}").read_text()[-3000:] for h in ("b", "c")]
    for h in ("b", "c"):
        assert "resumed from" in (system.run_dir(h) / "worker.log").read_text()
    assert weights(system, "b") == weights(system, "c")
    # Every episode of every worker reached the planner once: c's member's cut-off ones by replay, from the outbox
    # its restarted process found (the same stream, continued).
    every = sum(published(system, h) for h in ("b", "c", "c-lone"))
    assert wait_for(lambda: task_stats(system, "b")["episodes_received"] == every, timeout_s=120), (
        task_stats(system, "b"),
        every,
    )
    final = task_stats(system, "b")
    assert final["missing"] == 0 and final["episodes_received"] > after_short["episodes_received"], final
    c_replayed = rows(system, "c")[-1]["planner_queries"]["replayed"]  # sent by c's restarted member
    assert c_replayed >= cut_off and final["replayed"] - before_long["replayed"] >= cut_off, (c_replayed, final)
    print(
        f"before the cuts: {before}\nafter the short cut: {after_short}\nat the end: {final}\n"
        f"long cut: c's member published {cut_off} episodes while cut off; its restarted process replayed "
        f"{c_replayed}; the planner replayed {final['replayed'] - before_long['replayed']} since; every worker "
        f"published {every} episodes, the planner received {final['episodes_received']}, missing {final['missing']}"
    )


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_lost_router_leaves_its_worker_training_and_it_reattaches(system):
    system.start_all(epochs=1000)
    assert wait_for(lambda: len(rows(system, "b")) >= 1, timeout_s=300), system.log("member-b").read_text()[-3000:]
    router = system.routers["b"]
    router.send_signal(signal.SIGKILL)
    router.wait(timeout=30)
    lost_at = len(rows(system, "b"))
    assert wait_for(lambda: len(rows(system, "b")) >= lost_at + 2, timeout_s=300)  # b trains on, on its own goals
    during = rows(system, "b")[-1]
    assert during["plan_share"] == 0 and during["group_size"] == 2
    assert system.members["b"].poll() is None and system.members["c"].poll() is None
    answered_before = answered(during["planner_queries"])

    system.start_router("b")
    assert wait_for(lambda: "FetchReach-v4/b-member" in (system.status("b") or {}).get("workers", []), timeout_s=120)
    assert wait_for(lambda: answered(rows(system, "b")[-1]["planner_queries"]) > answered_before, timeout_s=300)
    # SIGTERM: the group stops at one cycle and checkpoints (b exits 0, c to be restarted).
    system.members["b"].send_signal(signal.SIGTERM)
    assert [system.members[h].wait(timeout=200) for h in ("b", "c")] == [0, EXIT_GROUP_LOST]
    published = sum(load_meta(system.run_dir(h) / "checkpoint")["published"] for h in ("b", "c"))
    # What b published while its router was gone came by replay once it was back.
    assert wait_for(
        lambda: (s := task_stats(system, "c")) is not None and s["episodes_received"] >= published, timeout_s=60
    ), (task_stats(system, "c"), published)
    final = task_stats(system, "c")
    assert final["replayed"] > 0 and final["missing"] == 0, final


def test_the_hosts_are_separate_and_a_cut_isolates_one(tmp_path):
    """The harness itself: each host has its own loopback and address; a cut host is unreachable until mended;
    and nothing of it is left after close()."""
    sweep_stale()
    probe = [sys.executable, "-c", "import socket, sys; socket.create_connection((sys.argv[1], 9), 2)"]
    with Hosts(3) as hosts:
        listener = hosts.popen(
            "c",
            [sys.executable, "-c", ("import socket, time; s = socket.create_server(('0.0.0.0', 9)); time.sleep(120)")],
            tmp_path / "listener.log",
        )

        assert wait_listening(hosts, "c", 9, timeout_s=60)
        assert hosts.run("a", [*probe, hosts["c"].address]).returncode == 0
        assert hosts.run("a", [*probe, "127.0.0.1"]).returncode != 0  # a's loopback is a's own
        hosts.cut("c")
        assert hosts.run("a", [*probe, hosts["c"].address]).returncode != 0
        hosts.mend("c")
        assert wait_for(lambda: hosts.run("a", [*probe, hosts["c"].address]).returncode == 0, timeout_s=30)
        assert IFNAME in hosts.run("b", ["ip", "-br", "link"]).stdout
        names = [h.ns for h in hosts.hosts.values()] + [hosts.switch]
    assert listener.poll() is not None
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    assert not any(n in left for n in names), left


def listening_on_host(system: HpSystem, host: str) -> dict[int, list[str]]:
    """Every TCP address some process on `host` listens on, by pid (all its processes: `ip netns pids`)."""
    pids = subprocess.run(["ip", "netns", "pids", system.hosts[host].ns], capture_output=True, text=True).stdout
    found = {}
    for pid in map(int, pids.split()):
        try:
            found[pid] = _listening_addresses(pid)
        except OSError:  # it exited meanwhile
            pass
    return found


def children(pid: int) -> list[int]:
    return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


@pytest.mark.timeout(600)
def test_a_group_across_hosts_meets_through_torchruns_rendezvous(system):
    """The torchrun layout of docs/multi-host.md: `hp-worker rendezvous` on host b's address, torchrun on b and c
    (--nnodes 2, c10d rendezvous there, --local-addr each host's address), members as sessions of their own
    host's router. The group forms and trains to one policy, the planner gets every episode, and nothing on b
    or c listens beyond its host: not torchrun's agents, and not rank 0's store (torch's env:// store would
    bind every interface; the member opens it on MASTER_ADDR, rank 0's --local-addr)."""
    hosts = system.hosts
    system.start_fabric()
    system.start_rendezvous()
    assert wait_listening(hosts, "b", TORCHRUN_RENDEZVOUS_PORT), system.log("rendezvous").read_text()[-2000:]
    for seed, h in enumerate(("b", "c")):
        system.start_torchrun_member(h, seed, epochs=4)
    assert wait_for(lambda: len(rows(system, "b")) >= 1 and len(rows(system, "c")) >= 1, timeout_s=300), [
        system.log(f"member-{h}").read_text()[-3000:] for h in ("b", "c")
    ]

    listening = {h: listening_on_host(system, h) for h in ("b", "c")}
    for h, by_pid in listening.items():
        for address in (a for addresses in by_pid.values() for a in addresses):
            ip = ipaddress.ip_address(address.rsplit(":", 1)[0].strip("[]"))
            assert not ip.is_unspecified and str(ip) in (hosts[h].address, "127.0.0.1"), listening
    assert listening["b"][system.rendezvous_service.pid] == [f"{hosts['b'].address}:{TORCHRUN_RENDEZVOUS_PORT}"]
    rank = {h: rows(system, h)[0]["group_rank"] for h in ("b", "c")}
    assert sorted(rank.values()) == [0, 1], rank
    for h in ("b", "c"):
        agent = system.members[h].pid
        assert listening[h][agent] == [], listening  # torchrun's agent: no store of its own
        (member,) = children(agent)
        own = listening[h][member]  # gloo's pair on the host's address; rank 0 its store too
        assert len(own) == (2 if rank[h] == 0 else 1) and all(a.startswith(hosts[h].address + ":") for a in own)

    codes = [system.members[h].wait(timeout=300) for h in ("b", "c")]
    assert codes == [0, 0], [system.log(f"member-{h}").read_text()[-3000:] for h in ("b", "c")]
    assert weights(system, "b") == weights(system, "c")
    last = {h: rows(system, h)[-1] for h in ("b", "c")}
    assert [r["epoch"] for r in rows(system, "b")] == [0, 1, 2, 3]
    assert last["b"]["group_size"] == 2 and last["b"]["group_episodes"] == last["b"]["episodes"] + last["c"]["episodes"]
    assert all(answered(last[h]["planner_queries"]) > 0 for h in ("b", "c"))  # through each host's router
    published = sum(load_meta(system.run_dir(h) / "checkpoint")["published"] for h in ("b", "c"))
    assert wait_for(
        lambda: (s := task_stats(system, "c")) is not None and s["episodes_received"] == published, timeout_s=60
    ), (task_stats(system, "c"), published)
    assert task_stats(system, "b")["missing"] == 0


def established_peers(system: HpSystem, host: str, port: int) -> list[str]:
    """The remote addresses of the TCP connections established to `port` on `host` (its /proc/net/tcp)."""
    peers = []
    for row in system.hosts.run(host, ["cat", "/proc/net/tcp"], timeout_s=10).stdout.splitlines()[1:]:
        local, remote, state = row.split()[1:4]
        if state == "01" and int(local.split(":")[1], 16) == port:  # 01: ESTABLISHED
            peers.append(str(ipaddress.IPv4Address(bytes.fromhex(remote.split(":")[0])[::-1])))
    return peers


@pytest.mark.timeout(300)
def test_the_router_links_run_through_a_delay_proxy_when_asked(tmp_path):
    """HpSystem(delay_ms=...): each worker host's router dials bench/delay_proxy.py on host a, which relays to
    the planner; the planner answers through it, and every connection it has comes from the proxy."""
    sweep_stale()
    with Hosts(3) as hosts:
        system = HpSystem(hosts, tmp_path / "hosts", delay_ms=20)
        system.start_fabric()
        for h in ("b", "c"):
            assert wait_for(lambda h=h: system.status(h) is not None, timeout_s=120), system.log(f"router-{h}")
        peers = established_peers(system, "a", 7447)
        assert peers and set(peers) == {hosts["a"].address}, peers  # the proxy's, on a; none from b or c
        assert "relaying" in system.log("delay-proxy").read_text()
