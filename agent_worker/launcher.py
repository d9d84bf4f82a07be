"""`hp-run`: the whole Hindsight Planner system on one machine (the embedded default).

Starts the planner service as the Zenoh router and N agent workers as separate processes
connected to it, shows each worker's epochs as they finish, and leaves everything in one
run directory:

    <run_dir>/planner/            planner log and per-task checkpoints
    <run_dir>/worker-<i>/         metrics.jsonl/.csv, worker.log, policy checkpoint (and
                                  metrics.superseded-<n>.jsonl: rows a restart wrote again)
    <run_dir>/learning_curves.png
    <run_dir>/summary.json        the last metrics of every worker, planner status

Ctrl-C or SIGTERM stops every process cleanly: workers finish their cycle and checkpoint,
the planner checkpoints, then hp-run exits.
"""
from __future__ import annotations

import enum
import json
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

import tyro

from agent_worker.config import PlannerMode
from agent_worker.envs import EnvSpecError, make_env
from agent_worker.metrics import read_metrics
from agent_worker.plots import plot_learning_curves


class Strategy(str, enum.Enum):
    TIME = "time"
    ROUTE = "route"


@dataclass
class RunConfig:
    env: str = "FetchPush-v4"
    """Env id every worker trains on."""
    workers: int = 2
    """Agent worker processes."""
    epochs: int = 50
    """Epochs per worker."""
    cycles: int = 50
    """Cycles per epoch of every worker."""
    seed: int = 0
    """Worker i gets seed + i; the planner gets seed."""
    planner: PlannerMode = PlannerMode.ON
    """off: the same workers run vanilla HER and no planner is started."""
    k: int = 4
    """Subgoals per plan."""
    strategy: Strategy = Strategy.TIME
    """Waypoint strategy the planner learns from: time-sample or route-sample."""
    warmup_episodes: int = 500
    """Qualified episodes the planner needs before it answers with subgoals."""
    port: int = 7447
    """TCP port on 127.0.0.1 where the planner listens as the Zenoh router (0: pick a free one)."""
    run_dir: Path | None = None
    """Run directory (default runs/hp-<env>-<time>)."""
    worker_args: str = ""
    """Extra flags for every hp-worker, one string: --worker-args="--test-episodes 20 --updates 40"."""
    planner_args: str = ""
    """Extra flags for hp-planner, one string: --planner-args="--qualify-factor 1.0"."""
    stop_timeout_s: float = 60.0
    """How long to wait for processes to checkpoint and exit before killing them."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def planner_command(c: RunConfig, endpoint: str, run_dir: Path) -> list[str]:
    return [sys.executable, "-m", "planner_service", "--mode", "router", "--listen", endpoint,
            "--k", str(c.k), "--strategy", c.strategy.value, "--warmup-episodes", str(c.warmup_episodes),
            "--checkpoint-dir", str(run_dir / "planner"), "--seed", str(c.seed), *shlex.split(c.planner_args)]


def worker_command(c: RunConfig, i: int, endpoint: str, run_dir: Path) -> list[str]:
    return [sys.executable, "-m", "agent_worker", "--env", c.env, "--seed", str(c.seed + i),
            "--epochs", str(c.epochs), "--cycles", str(c.cycles), "--planner", c.planner.value,
            "--connect", endpoint, "--worker-id", f"worker-{i}", "--run-dir", str(run_dir / f"worker-{i}"),
            "--no-progress", *shlex.split(c.worker_args)]


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the planner exited with code {proc.returncode} before listening; see its log")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"the planner did not listen on port {port} within {timeout_s:.0f} s")


def stop(procs: list[subprocess.Popen], timeout_s: float) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main(c: RunConfig) -> int:
    try:  # fail before starting anything if the env id is wrong
        make_env(c.env).close()
    except EnvSpecError as exc:
        print(f"hp-run: {exc}", file=sys.stderr)
        return 2
    run_dir = c.run_dir or Path("runs") / f"hp-{c.env}-{datetime.now():%Y%m%d-%H%M%S}"
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run_config.json").write_text(json.dumps(asdict(c), indent=2, default=str))
    port = c.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    print(f"hp-run: {c.workers} worker(s) on {c.env}, planner {c.planner.value}, run dir {run_dir}", flush=True)

    stopping = {"now": False}

    def on_signal(signum, _frame):
        stopping["now"] = True

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)

    planner = None
    workers: list[subprocess.Popen] = []
    logs = []
    try:
        if c.planner is PlannerMode.ON:
            (run_dir / "planner").mkdir(exist_ok=True)
            log = open(run_dir / "planner" / "planner.log", "a")
            logs.append(log)
            # start_new_session: a Ctrl-C in the terminal reaches hp-run only, which then
            # stops the children in order (workers first, so their last episodes arrive).
            planner = subprocess.Popen(planner_command(c, endpoint, run_dir), stdout=log, stderr=subprocess.STDOUT,
                                       start_new_session=True)
            wait_for_port(port, 60.0, planner)
            print(f"hp-run: planner listening on {endpoint} (log: {run_dir / 'planner' / 'planner.log'})", flush=True)
        for i in range(c.workers):
            wdir = run_dir / f"worker-{i}"
            wdir.mkdir(exist_ok=True)
            log = open(wdir / "stdout.log", "a")
            logs.append(log)
            workers.append(subprocess.Popen(worker_command(c, i, endpoint, run_dir), stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True))
        seen = [0] * c.workers
        while not stopping["now"] and any(w.poll() is None for w in workers):
            time.sleep(1.0)
            for i in range(c.workers):
                rows = read_metrics(run_dir / f"worker-{i}" / "metrics.jsonl")
                for row in rows[seen[i]:]:
                    print(f"worker-{i} " + _line(row), flush=True)
                seen[i] = len(rows)
            if planner is not None and planner.poll() is not None:
                print(f"hp-run: the planner exited (code {planner.returncode}); workers go on without plans", flush=True)
                planner = None
        if stopping["now"]:
            print("hp-run: stopping: workers checkpoint first, then the planner", flush=True)
    finally:
        stop(workers, c.stop_timeout_s)
        if planner is not None:
            stop([planner], c.stop_timeout_s)
        for log in logs:
            log.close()
    files = {f"worker-{i}": run_dir / f"worker-{i}" / "metrics.jsonl" for i in range(c.workers)}
    plot_learning_curves(files, run_dir / "learning_curves.png", f"{c.env}: HP {c.planner.value}, {c.workers} workers")
    summary = {name: (read_metrics(f) or [{}])[-1] for name, f in files.items()}
    summary["exit_codes"] = {f"worker-{i}": w.returncode for i, w in enumerate(workers)}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    for i, w in enumerate(workers):
        if w.returncode != 0:  # say why, so nobody has to go looking
            tail = (run_dir / f"worker-{i}" / "stdout.log").read_text().strip().splitlines()[-5:]
            print(f"hp-run: worker-{i} exited with code {w.returncode}:\n  " + "\n  ".join(tail), flush=True)
    print(f"hp-run: done; curves in {run_dir / 'learning_curves.png'}", flush=True)
    return 0 if all(w.returncode == 0 for w in workers) else 1


def _line(m: dict) -> str:
    s = (f"epoch {m['epoch']:3d} | test {m['test_success']:.2f} | train {m['train_success']:.2f} | "
         f"episodes {m['episodes']} | {m['env_steps_per_s']:.0f} steps/s")
    if "plan_share" in m:
        s += (f" | direct {m['test_success_direct']:.2f} | planned {m['plan_share']:.2f} | "
              f"reached {m['subgoals_reached']:.2f} | planner v{m['planner_version']}")
    return s


def cli() -> None:
    sys.exit(main(tyro.cli(RunConfig, prog="hp-run", config=(tyro.conf.EnumChoicesFromValues,))))


if __name__ == "__main__":
    cli()
