"""Planner under load (not a test): simulated workers against one hp-planner over Zenoh on 127.0.0.1.

Each simulated worker does what a real FetchPush worker here does, at a real worker's rate: it announces
itself (liveliness token, replay queryable, episode cache: protocol.client.PlannerClient), publishes one
50-step episode every 1/--episode-rate s and asks for subgoals every 1/--query-rate s with the worker's
deadline (--deadline-ms, the worker's default 50 ms). The workers are spread over --procs client processes,
one Zenoh session each; their queries are asynchronous, so a slow answer never delays the next query.

The planner starts from a checkpoint of a trained FetchPush-like task (ready, nothing owed), so every
query can be answered with subgoals and every qualified episode owes --updates-per-episode updates.

Per level it reports: offered load; query latency p50 / p99 over the queries answered; the share answered
(with subgoals or a refusal code) within the deadline, the share not answered at all, and the queries
answered twice; episodes published and received (lost = published - received, after a drain); training
steps/s and what status says it owes, dropped and made per episode; the CPU the planner and its trainer
used; their RSS.

    .venv/bin/python bench/planner_load.py --workers 16 64 256 --trainer process thread

Writes runs/planner_load.json (and prints a table).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_planner import TASK, fake_episode, free_port, make_checkpoint, wait_listening  # noqa: E402

CHECKPOINT_EPISODES = 600  # make_checkpoint's qualified episodes


@dataclass
class LoadConfig:
    workers: list[int] = field(default_factory=lambda: [16, 64, 256])
    """Simulated workers per level."""
    trainer: list[str] = field(default_factory=lambda: ["process"])
    """Planner trainer modes to measure (process, thread), each at every level; `default`: pass no --trainer
    flag (for a --planner-root checkout that has none)."""
    planner_root: str = ""
    """Run the planner of another checkout (e.g. a `git worktree` of the commit before a change), to measure
    before and after in the same session; empty: this one."""
    duration_s: float = 30.0
    """Measured seconds per level (after --warmup-s)."""
    warmup_s: float = 5.0
    """Seconds of load before the measurement starts."""
    procs: int = 4
    """Client processes the simulated workers are spread over."""
    episode_rate: float = 4.0
    """Episodes per second per simulated worker."""
    query_rate: float = 4.0
    """Subgoal queries per second per simulated worker."""
    deadline_ms: float = 50.0
    """A query's deadline (the worker's timeout)."""
    updates_per_episode: int = 20
    """The planner's updates per qualified episode."""
    planner_args: str = ""
    """More hp-planner arguments."""
    out: str = "runs/planner_load.json"
    """Where the JSON summary goes."""
    role: str = "bench"
    """Internal: 'sim' runs one client process."""
    port: int = 0
    """Internal (--role sim): the planner's port."""
    first_worker: int = 0
    """Internal (--role sim): index of this process's first worker."""
    n_workers: int = 0
    """Internal (--role sim): workers in this process."""


# ---- one client process ---------------------------------------------------------------------------
def sim_main(cfg: LoadConfig) -> None:
    import zenoh

    from protocol import codec, keys
    from protocol import messages as m
    from protocol.client import PlannerClient
    from protocol.zenoh_config import ZenohSettings, make_zenoh_config

    rng = np.random.default_rng(cfg.first_worker)
    episodes = [fake_episode(rng) for _ in range(200)]
    key = keys.subgoals_key("hp", TASK)
    deadline = cfg.deadline_ms / 1e3
    lock = threading.Lock()
    replies: dict[int, list] = {}  # query id -> [sent, first reply time, outcome, replies, measured]
    published = [0, 0]  # all, in the measured window
    twice: dict[str, int] = {}  # the outcomes of queries that got more than one reply

    with zenoh.open(make_zenoh_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{cfg.port}"]))) as s:
        clients = [
            PlannerClient(s, TASK, worker_id=f"sim-{cfg.first_worker + i}", timeout_s=deadline)
            for i in range(cfg.n_workers)
        ]
        reqs = [codec.encode(m.SubgoalRequest(TASK, e[0], e[-1], deadline_ms=cfg.deadline_ms)) for e in episodes[:50]]
        # Ready: the bench answers with the load's start, the measurement's start and the load's end (time.time()).
        print(json.dumps({"ready": True}), flush=True)
        t0, start_at, stop_at = map(float, sys.stdin.readline().split())

        def make_callbacks(qid: int):
            def on_reply(r):
                t = time.perf_counter()
                if r.ok is not None:
                    try:
                        rep = codec.decode_reply(r.ok.payload.to_bytes())
                        outcome = "ok" if rep.ready else "not_ready"
                    except Exception:
                        outcome = "bad_reply"
                else:
                    body = r.err.payload.to_bytes()
                    try:
                        outcome = "error:" + codec.decode_error(body).code
                    except Exception:  # Zenoh's own reply when the deadline passed
                        outcome = "timeout" if b"imeout" in body else "error:?"
                with lock:
                    rec = replies[qid]
                    rec[3] += 1
                    if rec[3] > 1:
                        twice[f"{rec[2]} then {outcome}"] = twice.get(f"{rec[2]} then {outcome}", 0) + 1
                        return
                    rec[1], rec[2] = t, outcome

            return on_reply

        # One schedule for all this process's workers: (due time, worker, what), phases spread evenly.
        events = []
        for i in range(cfg.n_workers):
            ph = rng.uniform(0, 1)
            events += [
                (t0 + (ph + j) / cfg.episode_rate, i, "ep") for j in range(int((stop_at - t0) * cfg.episode_rate) + 1)
            ]
            ph = rng.uniform(0, 1)
            events += [
                (t0 + (ph + j) / cfg.query_rate, i, "q") for j in range(int((stop_at - t0) * cfg.query_rate) + 1)
            ]
        events.sort()
        qid = 0
        late = []
        for due, i, what in events:
            if due >= stop_at:
                break
            now = time.time()
            if due > now:
                time.sleep(due - now)
            else:
                late.append(now - due)
            measured = time.time() >= start_at
            if what == "ep":
                e = episodes[(qid + i) % len(episodes)]
                clients[i].publish_episode(e, e[-1], False)
                published[0] += 1
                published[1] += measured
            else:
                qid += 1
                with lock:
                    replies[qid] = [time.perf_counter(), None, None, 0, measured]
                s.get(
                    key,
                    zenoh.handlers.Callback(make_callbacks(qid), lambda: None),
                    payload=reqs[qid % len(reqs)],
                    timeout=deadline,
                )
        time.sleep(deadline + 1.0)  # the last queries' deadlines
        # Keep the workers (and their replay caches) up while the bench drains the planner.
        print(json.dumps({"published": published[0]}), flush=True)
        sys.stdin.readline()
        for c in clients:
            c.close()
    with lock:
        recs = [r for r in replies.values() if r[4]]
    lat = [(r[1] - r[0]) * 1e3 for r in recs if r[1] is not None and r[2] != "timeout"]
    outcomes: dict[str, int] = {}
    for r in recs:
        outcomes[r[2] or "unanswered"] = outcomes.get(r[2] or "unanswered", 0) + 1
    print(
        json.dumps(
            {
                "queries": len(recs),
                "latencies_ms": lat,
                "outcomes": outcomes,
                "answered_twice": sum(r[3] > 1 for r in recs),
                "twice": twice,
                "published": published[0],
                "published_measured": published[1],
                "schedule_late_p99_ms": float(np.percentile(late, 99) * 1e3) if late else 0.0,
            }
        ),
        flush=True,
    )


# ---- the bench --------------------------------------------------------------------------------------
def _cpu_s(pid: int) -> float:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError):
        return float("nan")


def _rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def run_level(cfg: LoadConfig, trainer: str, n_workers: int, env: dict) -> dict:
    import zenoh

    from protocol import codec, keys
    from protocol import messages as m
    from protocol.client import PlannerClient
    from protocol.zenoh_config import ZenohSettings, make_zenoh_config

    planner_root = Path(cfg.planner_root).resolve() if cfg.planner_root else ROOT
    planner_env = dict(env, PYTHONPATH=str(planner_root))
    with tempfile.TemporaryDirectory() as ck:
        make_checkpoint(ck, 300)
        port = free_port()
        planner = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "planner_service",
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--checkpoint-dir",
                ck,
                "--warmup-episodes",
                "1",
                "--min-train-steps",
                "1",
                "--updates-per-episode",
                str(cfg.updates_per_episode),
                *(["--trainer", trainer] if trainer != "default" else []),
                "--log-level",
                "WARNING",
                *cfg.planner_args.split(),
            ],
            env=planner_env,
            cwd=str(planner_root),
        )
        sims = []
        try:
            wait_listening(port)
            with zenoh.open(make_zenoh_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"]))) as s:
                ctl = PlannerClient(s, TASK, timeout_s=5.0)
                assert wait_ready(ctl), "the planner did not load its checkpoint"
                per = [n_workers // cfg.procs + (i < n_workers % cfg.procs) for i in range(cfg.procs)]
                first = 0
                for n in per:
                    if n == 0:
                        continue
                    sims.append(
                        subprocess.Popen(
                            [
                                sys.executable,
                                __file__,
                                "--role",
                                "sim",
                                "--port",
                                str(port),
                                "--first-worker",
                                str(first),
                                "--n-workers",
                                str(n),
                                "--episode-rate",
                                str(cfg.episode_rate),
                                "--query-rate",
                                str(cfg.query_rate),
                                "--deadline-ms",
                                str(cfg.deadline_ms),
                            ],
                            env=env,
                            cwd=str(ROOT),
                            stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE,
                            text=True,
                        )
                    )
                    first += n
                for p in sims:
                    assert json.loads(p.stdout.readline()).get("ready")
                load_at = time.time() + 0.5
                start_at = load_at + cfg.warmup_s
                stop_at = start_at + cfg.duration_s
                for p in sims:
                    p.stdin.write(f"{load_at} {start_at} {stop_at}\n")
                    p.stdin.flush()
                time.sleep(max(0.0, start_at - time.time()))
                st0, t0 = ctl.status()["tasks"][TASK], time.monotonic()
                trainer_pid = ((st0["training"] or {}).get("trainer") or {}).get("pid")
                cpu0 = (_cpu_s(planner.pid), _cpu_s(trainer_pid) if trainer_pid else 0.0)
                rss_max = [0.0, 0.0]
                # The probe: this process, idle otherwise, asks one query at a time (20 a second) and times
                # it: the planner's latency as a client that is not itself loaded sees it.
                probe_ep = fake_episode(np.random.default_rng(7))
                probe_req = codec.encode(m.SubgoalRequest(TASK, probe_ep[0], probe_ep[-1], deadline_ms=1000.0))
                probe, next_rss = [], 0.0
                while time.time() < stop_at:
                    t = time.perf_counter()
                    ok = [
                        r
                        for r in s.get(keys.subgoals_key("hp", TASK), payload=probe_req, timeout=1.0)
                        if r.ok is not None
                    ]
                    probe.append((time.perf_counter() - t) * 1e3 if ok else float("inf"))
                    if time.time() >= next_rss:
                        next_rss = time.time() + 1.0
                        rss_max = [
                            max(rss_max[0], _rss_mib(planner.pid)),
                            max(rss_max[1], _rss_mib(trainer_pid) if trainer_pid else 0.0),
                        ]
                    time.sleep(max(0.0, 0.05 - (time.perf_counter() - t)))
                st1, t1 = ctl.status()["tasks"][TASK], time.monotonic()
                cpu1 = (_cpu_s(planner.pid), _cpu_s(trainer_pid) if trainer_pid else 0.0)
                # Drain: every episode published should arrive (or be replayed from the workers' caches, which
                # stay up until then).
                published_total = sum(json.loads(p.stdout.readline())["published"] for p in sims)
                end = time.monotonic() + 60
                while True:
                    drained = ctl.status(timeout_s=5.0)["tasks"][TASK]
                    if drained["episodes_received"] - CHECKPOINT_EPISODES >= published_total or time.monotonic() > end:
                        break
                    time.sleep(1.0)
                outs = []
                for p in sims:
                    p.stdin.write("\n")
                    p.stdin.flush()
                    outs.append(json.loads(p.stdout.readline()))
                    p.wait(30)
                ctl.close()
        finally:
            for p in sims:
                if p.poll() is None:
                    p.kill()
            planner.send_signal(signal.SIGTERM)
            try:
                planner.wait(60)
            except subprocess.TimeoutExpired:
                planner.kill()
    lat = np.array([x for o in outs for x in o["latencies_ms"]])
    n_q = sum(o["queries"] for o in outs)
    outcomes: dict[str, int] = {}
    for o in outs:
        for k, v in o["outcomes"].items():
            outcomes[k] = outcomes.get(k, 0) + v
    answered = sum(v for k, v in outcomes.items() if k not in ("timeout", "unanswered"))
    within = int((lat <= cfg.deadline_ms).sum()) if lat.size else 0
    dt = t1 - t0
    tr0, tr1 = st0["training"], st1["training"]
    received = drained["episodes_received"] - CHECKPOINT_EPISODES
    steps = st1["train_steps"] - st0["train_steps"]
    qualified = st1["qualified"] - st0["qualified"]
    return {
        "trainer": trainer,
        "workers": n_workers,
        "planner_root": str(planner_root),
        "offered": {
            "episodes_per_s": n_workers * cfg.episode_rate,
            "queries_per_s": n_workers * cfg.query_rate,
            "updates_per_s": n_workers * cfg.episode_rate * cfg.updates_per_episode,
        },
        "queries": n_q,
        "outcomes": outcomes,
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "max_ms": float(lat.max()) if lat.size else None,
        "answered_within_deadline": within / n_q if n_q else None,
        "answered": answered / n_q if n_q else None,
        "probe_p50_ms": float(np.percentile(probe, 50)),
        "probe_p99_ms": float(np.percentile(probe, 99)),
        "probe_queries": len(probe),
        "probe_unanswered": int(np.isinf(probe).sum()),
        "answered_twice": sum(o["answered_twice"] for o in outs),
        "answered_twice_as": {
            k: sum(o["twice"].get(k, 0) for o in outs) for k in {k for o in outs for k in o["twice"]}
        },
        "episodes_published": published_total,
        "episodes_received": received,
        "episodes_lost": published_total - received,
        "duplicates": drained["duplicates"],
        "missing": drained["missing"],
        "train_steps_per_s": steps / dt,
        "qualified_per_s": qualified / dt,
        "updates_per_episode_made": steps / qualified if qualified else None,
        "updates_dropped": tr1["updates_dropped"] - tr0["updates_dropped"],
        "updates_pending_at_end": tr1["updates_pending"],
        "weights_age_s_at_end": tr1["weights_age_s"],
        "planner_cores": (cpu1[0] - cpu0[0]) / dt,
        "trainer_cores": (cpu1[1] - cpu0[1]) / dt,
        "planner_rss_mib": rss_max[0],
        "trainer_rss_mib": rss_max[1],
        "schedule_late_p99_ms": max(o["schedule_late_p99_ms"] for o in outs),
        "loadavg": os.getloadavg(),
    }


def wait_ready(ctl, timeout_s: float = 120.0) -> bool:
    """The checkpoint's task loaded, and its trainer process (if any) started."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = ctl.status()
        t = st["tasks"].get(TASK) if st else None
        if t and t["ready"] and ((t.get("training") or {}).get("trainer") or {}).get("up", True):
            return True
        time.sleep(0.2)
    return False


def main(cfg: LoadConfig) -> list[dict]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rows = []
    for trainer in cfg.trainer:
        for w in cfg.workers:
            r = run_level(cfg, trainer, w, env)
            rows.append(r)
            print(json.dumps({k: v for k, v in r.items() if k != "loadavg"}), flush=True)
    out = ROOT / cfg.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "machine": os.uname().nodename,
                "cpus": os.cpu_count(),
                "config": {
                    k: v
                    for k, v in vars(cfg).items()
                    if k not in ("role", "port", "first_worker", "n_workers", "start_at", "stop_at")
                },
                "levels": rows,
            },
            indent=2,
        )
    )

    def f(x, spec: str) -> str:
        return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)

    print(
        "| trainer | workers | p50 ms | p99 ms | probe p50 / p99 ms | answered in deadline | refused | unanswered | twice "
        "| lost | train steps/s | made/episode | planner cores | trainer cores | RSS MiB |"
    )
    for r in rows:
        un = (r["outcomes"].get("timeout", 0) + r["outcomes"].get("unanswered", 0)) / max(1, r["queries"])
        refused = r["outcomes"].get("error:overloaded", 0) / max(1, r["queries"])
        print(
            f"| {r['trainer']} | {r['workers']} | {f(r['p50_ms'], '.2f')} | {f(r['p99_ms'], '.2f')} | "
            f"{f(r['probe_p50_ms'], '.2f')} / {f(r['probe_p99_ms'], '.2f')} | "
            f"{f(r['answered_within_deadline'], '.3f')} | {refused:.3f} | {un:.3f} | {r['answered_twice']} | "
            f"{r['episodes_lost']} | {f(r['train_steps_per_s'], '.0f')} | {f(r['updates_per_episode_made'], '.1f')} | "
            f"{f(r['planner_cores'], '.2f')} | {f(r['trainer_cores'], '.2f')} | "
            f"{f(r['planner_rss_mib'], '.0f')} + {f(r['trainer_rss_mib'], '.0f')} |"
        )
    return rows


if __name__ == "__main__":
    c = tyro.cli(LoadConfig)
    if c.role == "sim":
        sim_main(c)
    else:
        main(c)
