"""Across hosts against one host (issue 69): a training group's sync share, and subgoal query latency.

On the harness of tests/multihost.py (network namespaces on one bridge; needs root), the layout of
docs/multi-host.md without the workers' training runs:
- plan queries: the planner on host a (router), hp-router on host b meshed with it; a probe warms the planner
  up with synthetic episodes, then times sequential subgoal queries (a reply with a plan each) from
  host a itself (one host), from host b straight to a's address (the veth path, no router between) and from
  host b through b's router (the layout);
- group sync: a group of 2 with the planner off, both members on host b (rendezvous on 127.0.0.1, gloo on
  lo) against one member on b and one on c (rendezvous on b's address, gloo on each host's hp0); each
  member's `sync_share` (time in collectives, waiting included, over its training time).
- with `--delays-ms`: for each one-way delay d, hosts b and c get a router each that dials a delay proxy on
  host a (bench/delay_proxy.py: d each way, so a query's round trip gains 2d), which relays to the planner.
  Through them: host b's subgoal queries, and a group of 2 across b and c with the planner on (its members'
  plan queries cross the delayed links; gloo's own traffic goes host to host, undelayed): each member's
  `sync_share`, `plan_share` and its queries' outcomes.

    python bench/multihost_latency.py --rounds 2 --out results/multihost-latency.json
    python bench/multihost_latency.py --delays-ms 0 5 20 --out results/multihost-latency-delays.json

Prints a markdown table for docs/results.md."""

from __future__ import annotations

import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import tyro

if TYPE_CHECKING:
    from tests.multihost import Hosts

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@dataclass
class Args:
    queries: int = 200
    """Sequential subgoal queries per probe."""
    rounds: int = 2
    """Times each measurement is repeated (interleaved, so that each meets the same machine load)."""
    cycles: int = 5
    """Cycles of each group run's one epoch."""
    updates: int = 20
    """DDPG updates per cycle in each group run."""
    hidden: int = 256
    """Hidden units of the group runs' networks (the default, so that each all-reduce is its real size)."""
    skip_group: bool = False
    """Only the query latencies."""
    delays_ms: tuple[float, ...] = ()
    """One-way delays (ms) on the router-to-router links, each measured through a delay proxy."""
    skip_direct: bool = False
    """Only the delayed measurements (not the one-host, veth and undelayed layout rows)."""
    out: Path | None = None
    """Where to write the rows as JSON (default: nowhere)."""


@dataclass
class ProbeArgs:
    connect: str = "tcp/127.0.0.1:7447"
    """Endpoint of the router the probe is a client of."""
    task: str = "FetchPush-v4"
    """Task the probe publishes and asks about."""
    queries: int = 200
    """Timed queries."""
    warm: bool = False
    """Publish synthetic episodes first, until the planner answers with a plan."""


def probe(a: ProbeArgs) -> None:
    """Runs inside one host: prints {"ms": [...]} of the queries that came back with a plan."""
    import numpy as np
    import zenoh

    from protocol.client import PlannerClient
    from protocol.zenoh_config import ZenohSettings, make_zenoh_config

    rng = np.random.default_rng(0)
    with zenoh.open(make_zenoh_config(ZenohSettings(mode="client", connect=[a.connect]))) as session:
        client = PlannerClient(session, a.task, worker_id=f"probe-{int(time.time() * 1e3) % 100000}", timeout_s=1.0)
        end = time.monotonic() + 300
        while client.plan(np.zeros(3), np.ones(3)) is None:
            if time.monotonic() > end:
                sys.exit("the planner gave no plan within 300 s")
            if a.warm:
                for _ in range(5):
                    start = rng.uniform(-1, 1, 3)
                    client.publish_episode(np.linspace(start, start + 0.4, 21).astype(np.float32), np.ones(3), True)
            time.sleep(0.5)
        ms = []
        for _ in range(a.queries):
            s, g = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
            t0 = time.perf_counter()
            if client.plan(s, g, timeout_s=1.0) is not None:
                ms.append((time.perf_counter() - t0) * 1e3)
        client.close()
    print(json.dumps({"ms": ms, "asked": a.queries}))


def group_run(hosts: Hosts, work: Path, across: bool, args: Args, seq: int, connect: str | None = None) -> list[dict]:
    """One group of 2, one epoch; each member's last metrics row. `connect`: the planner on, each member a
    session of the router at that endpoint on its own host."""
    from agent_worker.metrics import read_metrics
    from tests.multihost import IFNAME

    rendezvous = f"tcp://{hosts['b'].address}:29500" if across else "tcp://127.0.0.1:29500"
    placement = ("b", "c") if across else ("b", "b")
    procs = []
    for rank, host in enumerate(placement):
        run = work / f"group{seq}-r{rank}"
        argv = [
            sys.executable,
            "-m",
            "agent_worker",
            "--env",
            "FetchPush-v4",
            *(["--planner", "on", "--connect", connect] if connect else ["--planner", "off"]),
            "--epochs",
            "1",
            "--cycles",
            str(args.cycles),
            "--updates",
            str(args.updates),
            "--hidden",
            str(args.hidden),
            "--test-episodes",
            "1",
            "--no-tensorboard",
            "--no-progress",
            "--seed",
            str(rank),
            "--run-dir",
            str(run),
            "--group-size",
            "2",
            "--group-rank",
            str(rank),
            "--group-rendezvous",
            rendezvous,
            "--group-timeout-s",
            "300",
        ]
        env = {"GLOO_SOCKET_IFNAME": IFNAME} if across else {}
        procs.append((run, hosts.popen(host, argv, work / f"group{seq}-r{rank}.log", **env)))
    last = []
    for run, p in procs:
        if p.wait(timeout=900) != 0:
            raise RuntimeError(f"group member failed: {(run.parent / (run.name + '.log')).read_text()[-2000:]}")
        last.append(read_metrics(run / "metrics.jsonl")[-1])
    return last


def delayed_links(hosts: Hosts, work: Path, delay_ms: float, i: int, a_addr: str) -> str:
    """A delay proxy on host a (d each way, to the planner) and a router on b and on c dialling it; returns the
    routers' endpoint (on each host's own loopback)."""
    from tests.multihost import wait_listening

    a = hosts["a"].address
    proxy_port, router_port = 7450 + i, 7460 + i
    hosts.popen(
        "a",
        [
            sys.executable,
            str(ROOT / "bench" / "delay_proxy.py"),
            "--listen",
            f"{a}:{proxy_port}",
            "--target",
            a_addr.removeprefix("tcp/"),
            "--delay-ms",
            str(delay_ms),
        ],
        work / f"proxy-{i}.log",
    )
    assert wait_listening(hosts, "a", proxy_port), (work / f"proxy-{i}.log").read_text()[-2000:]
    endpoint = f"tcp/127.0.0.1:{router_port}"
    for host in ("b", "c"):
        hosts.popen(
            host,
            [sys.executable, "-m", "protocol.router", "--listen", endpoint, "--connect", f"tcp/{a}:{proxy_port}"],
            work / f"router-{host}-{i}.log",
        )
        assert wait_listening(hosts, host, router_port)
    return endpoint


def delay_name(delay_ms: float) -> str:
    return f"{delay_ms:g} ms each way on the router links"


def main(args: Args) -> None:
    import tempfile

    from tests.multihost import Hosts, sweep_stale, unavailable_reason, wait_listening

    reason = unavailable_reason()
    if reason:
        sys.exit(f"multihost_latency: {reason}")
    sweep_stale()
    rows: dict[str, list[float]] = {
        "query: one host (a to its own router)": [],
        "query: b to a's address (veth, no router between)": [],
        "query: b through b's router to a (the layout)": [],
    }
    shares: dict[str, list[float]] = {"group: one host (b, loopback)": [], "group: across hosts (b and c, veth)": []}
    if args.skip_direct:
        rows, shares = {}, {}
    for d in args.delays_ms:
        rows[f"query: b through b's router to a, {delay_name(d)}"] = []
        shares[f"group: across hosts, planner on, {delay_name(d)}"] = []
    plans: dict[str, list[dict]] = {f"group: across hosts, planner on, {delay_name(d)}": [] for d in args.delays_ms}
    with Hosts(3) as hosts, tempfile.TemporaryDirectory(prefix="hp-mh-bench-") as tmp:
        work = Path(tmp)
        a_addr = f"tcp/{hosts['a'].address}:7447"
        hosts.popen(
            "a",
            [
                sys.executable,
                "-m",
                "planner_service",
                "--mode",
                "router",
                "--listen",
                a_addr,
                "--insecure",  # a plain listener on host a's address (the harness's own network)
                "--warmup-episodes",
                "10",
                "--min-train-steps",
                "50",
                "--trainer",
                "thread",
            ],
            work / "planner.log",
        )
        assert wait_listening(hosts, "a", 7447), (work / "planner.log").read_text()[-2000:]
        hosts.popen(
            "b",
            [sys.executable, "-m", "protocol.router", "--listen", "tcp/127.0.0.1:7447", "--connect", a_addr],
            work / "router-b.log",
        )
        assert wait_listening(hosts, "b", 7447)
        probes = [] if args.skip_direct else [("a", a_addr), ("b", a_addr), ("b", "tcp/127.0.0.1:7447")]
        delayed = [delayed_links(hosts, work, d, i, a_addr) for i, d in enumerate(args.delays_ms)]
        probes += [("b", endpoint) for endpoint in delayed]
        for r in range(args.rounds):
            for (host, endpoint), name in zip(probes, rows):
                out = hosts.run(
                    host,
                    [
                        sys.executable,
                        str(Path(__file__).resolve()),
                        "probe",
                        "--connect",
                        endpoint,
                        "--queries",
                        str(args.queries),
                        *(["--warm"] if r == 0 and (host, endpoint) == probes[0] else []),
                    ],
                    timeout_s=600,
                )
                if out.returncode != 0:
                    raise RuntimeError(out.stderr[-2000:])
                rows[name] += json.loads(out.stdout.strip().splitlines()[-1])["ms"]
            if not args.skip_group:
                if not args.skip_direct:
                    for across, name in (
                        (False, "group: one host (b, loopback)"),
                        (True, "group: across hosts (b and c, veth)"),
                    ):
                        last = group_run(hosts, work, across, args, seq=100 * r + 10 * across)
                        shares[name] += [m["sync_share"] for m in last]
                for i, (d, endpoint) in enumerate(zip(args.delays_ms, delayed)):
                    name = f"group: across hosts, planner on, {delay_name(d)}"
                    last = group_run(hosts, work, True, args, seq=100 * r + 20 + i, connect=endpoint)
                    shares[name] += [m["sync_share"] for m in last]
                    plans[name] += [
                        {"plan_share": m["plan_share"], "queries": m["planner_queries"], "episodes": m["episodes"]}
                        for m in last
                    ]
    print("| measurement | n | median | p90 |\n|---|---|---|---|")
    for name, ms in rows.items():
        ms = sorted(ms)
        print(f"| {name} | {len(ms)} | {statistics.median(ms):.2f} ms | {ms[int(0.9 * (len(ms) - 1))]:.2f} ms |")
    for name, values in shares.items():
        if values:
            print(
                f"| {name}: sync share per member | {len(values)} | {statistics.median(values):.3f} | "
                f"{min(values):.3f}-{max(values):.3f} (range) |"
            )
    for name, members in plans.items():
        if members:
            ok = sum(m["queries"].get("ok", 0) for m in members)
            asked = sum(sum(v for k, v in m["queries"].items() if k in OUTCOMES) for m in members)
            share = statistics.median(m["plan_share"] for m in members)
            print(
                f"| {name}: plan share (median per member), plans / queries | {len(members)} | {share:.2f} | {ok}/{asked} |"
            )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps(
                {
                    "queries_ms": rows,
                    "sync_share": shares,
                    "plans": plans,
                    "args": {k: str(v) for k, v in vars(args).items()},
                },
                indent=1,
            )
        )


OUTCOMES = ("ok", "not_ready", "error", "timeout", "no_reply")  # a query's outcomes (PlannerClient.counters)


if __name__ == "__main__":
    if sys.argv[1:2] == ["probe"]:
        probe(tyro.cli(ProbeArgs, args=sys.argv[2:], prog="multihost_latency.py probe"))
    else:
        main(tyro.cli(Args))
