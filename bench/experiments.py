"""Paired experiments of the paper's Sec. 5 on our system (issue 5).

Every method runs on the same seeds through the same code path: `hp-run` with the planner
off (HER) or on (HP with time- or route-sample, k subgoals). Each (task, method, seed) has
its own run directory; a finished one is skipped and an interrupted one resumes from its
checkpoints, so the script can be stopped (Ctrl-C or SIGTERM: every run in flight checkpoints)
and started again at will. Results are aggregated into success-vs-episodes curves (mean +- one
std over seeds) and a table; where there is a HER arm, each method paired with it by seed (episodes to
0.5 / 0.9, the mean success over the budget, and each evaluation from the first epoch with plans above, equal
to or below HER's). The methods of one seed run side by side, seed after seed. A command
for only some of the runs on disk (some seeds, some methods) runs them but leaves the task's report
alone and says so; `--aggregate-only` with the seeds and methods the report should have writes it.
Commands for different runs may go side by side; a run that another command is running is skipped.
The k ablation's report adds Fig. 8's measure, each seed's mean test success over the whole budget,
against k (`k_ablation.png`); a run stopped by --stop-at-success counts at the level it stopped at.

    python bench/experiments.py --tasks RestrictedFetchPush-v4 FetchPush-v4 --seeds 0 1 2 --epochs 30
    python bench/experiments.py --ablation-k --tasks FetchPush-v4 --seeds 0 1 2
    python bench/experiments.py --tasks RestrictedFetchPush-v4 --methods her hp-time --seeds 0 --parallel 2
    python bench/experiments.py --tasks FetchPush-v4 --methods hp-time --warmup-episodes 50 --stop-at-success 0.9
    python bench/experiments.py --aggregate-only
"""

from __future__ import annotations

import contextlib
import enum
import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from agent_worker.checkpoint import checkpoint_epoch
from agent_worker.config import StoredGoal
from agent_worker.metrics import read_metrics, set_aside_rows_from

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curves import aggregate_runs, held_at_least, mean_success_over_budget, write_report  # noqa: E402


class ReportedSuccess(enum.Enum):
    """Which test success the report aggregates for the HP methods."""

    PLANNED = "planned"  # test episodes played with the planner's subgoals (the HP method as a whole)
    DIRECT = "direct"  # the same policy on the final goal alone; a HER run's one test success is this


@dataclass
class Args:
    tasks: list[str] = field(
        default_factory=lambda: ["RestrictedFetchPush-v4", "FetchPush-v4", "FetchReach-v4", "FetchPickAndPlace-v4"]
    )
    """Tasks, run in this order."""
    methods: list[str] = field(default_factory=lambda: ["her", "hp-time", "hp-route"])
    """Methods: her, her-ebp (HER with energy-based prioritisation, the paper's other baseline), hp-time,
    hp-route (k = --k)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """The same seeds for every method."""
    epochs: int = 30
    """Epochs per run; also the budget the report judges every seed on (a run carried further by an
    earlier command counts only up to it)."""
    cycles: int = 50
    """Cycles per epoch."""
    workers: int = 1
    """Agent workers per run (each an independent learner sharing the planner)."""
    k: int = 4
    """Subgoals for the hp-* methods."""
    warmup_episodes: int = 500
    """Planner warm-up (qualified episodes before it plans)."""
    test_episodes: int | None = None
    """Test episodes per epoch and worker (default: the worker's, 10)."""
    ablation_k: bool = False
    """Run the k ablation instead (k = 0..5 with time-sample; k = 0 is HER). Give its report command the runs'
    --stop-at-success too, or the runs that rule stopped have no Fig. 8 figure (with --report-success direct the
    rule is judged on the direct success, so a run it stopped on planned success may have none there either)."""
    out: Path = Path("runs/experiments")
    """Where every run directory and the aggregated reports go."""
    aggregate_only: bool = False
    """Only aggregate what is already there."""
    her_runs_from: Path | None = None
    """Take the HER arm from bench_worker.py runs in this folder (seed<N>/metrics.jsonl) instead of running it:
    a lone hp-worker and `hp-run --planner off` with the same seed produce identical learning metrics, so the
    issue-2 benchmark of a task is also its HER arm here (and k = 0 of the k ablation). Applies to the first
    task in --tasks."""
    parallel: int = 1
    """Runs at once. Each run is a planner plus --workers worker processes; give each worker a core."""
    stop_at_success: float | None = None
    """Stop a run early once every worker's test success is >= this for --stop-patience epochs in a row
    (frees the core once a run has clearly learnt; its episodes to 0.5 / 0.9 are unaffected, but its final
    success then describes only the stopping point). Off by default."""
    stop_patience: int = 3
    """Epochs in a row for --stop-at-success."""
    report_success: ReportedSuccess = ReportedSuccess.PLANNED
    """Test success the report aggregates: planned (HP's test episodes with subgoals; the stop rule's) or
    direct (HP's policy on the final goal without them), written to `<task>-direct/`. HER's is the same in both."""
    stored_goal: StoredGoal = StoredGoal.FINAL
    """Goal the HP workers store transitions with before HER relabelling: final (the paper's Algorithm 1)
    or subgoal (the goal being pursued, as the authors' code does). A subgoal run is a variant with its
    own `-sg` directories."""
    gamma: float | None = None
    """Discount of every run's DDPG (None: the worker's default, 1 - 1/T of the env). A set gamma changes every
    method, HER included, so such runs need an --out of their own (e.g. results/experiments-gamma0.98)."""
    ant_gear: float | None = None
    """Torque of the ant's motors per unit of action, for every run (ant mazes only; None: gymnasium's 150). Like
    --gamma it changes every method, so such runs need an --out of their own."""


DEFAULT_WARMUP_EPISODES = 500  # the reference's; a run with another warm-up is a variant with its own label


def method_label(method: str, warmup_episodes: int, stored_goal: StoredGoal = StoredGoal.FINAL) -> str:
    """The run directory's name for a method: HP runs with a non-default warm-up get a `-w<N>` suffix, and
    those storing transitions with the subgoal an `-sg` suffix, so that variants never resume or overwrite
    each other's runs."""
    plans = method.startswith("hp-") or (method.startswith("k") and method != "k0")
    if plans and warmup_episodes != DEFAULT_WARMUP_EPISODES:
        method = f"{method}-w{warmup_episodes}"
    if plans and stored_goal is StoredGoal.SUBGOAL:
        method = f"{method}-sg"
    return method


# hp-run's flag that keeps a snapshot of each task's planner every 2,000 train steps: they feed
# bench/visualize_subgoals.py and subgoal_stats.py (Fig. 4) without anyone copying planner.pt by hand.
PLANNER_SNAPSHOT_FLAGS = "--planner-args=--keep-snapshots --checkpoint-every 2000"


def method_flags(method: str, k: int, stored_goal: StoredGoal = StoredGoal.FINAL) -> list[str]:
    if method == "her" or (method.startswith("hp-") and k == 0):
        return ["--planner", "off"]
    if method == "her-ebp":
        return ["--planner", "off", "--worker-args=--prioritize energy"]
    strategy = method.split("-", 1)[1]
    flags = ["--planner", "on", "--strategy", strategy, "--k", str(k), PLANNER_SNAPSHOT_FLAGS]
    if stored_goal is not StoredGoal.FINAL:
        flags.append(f"--worker-args=--stored-goal {stored_goal.value}")
    return flags


@dataclass(frozen=True)
class Run:
    """One (task, method, seed) of the plan."""

    task: str
    label: str  # the method as the report names it
    seed: int
    flags: tuple[str, ...]
    run_dir: Path
    reused_metrics: Path | None = None  # a bench_worker.py run that stands in for this one

    def metrics_files(self) -> list[Path]:
        if self.reused_metrics is not None:
            return [self.reused_metrics]
        return sorted(self.run_dir.glob("worker-*/metrics.jsonl"))


def runs_for(args: Args) -> list[Run]:
    plan = []
    for task in args.tasks:
        if args.ablation_k:
            # k = 0 is exactly the her arm's command and k = --k the hp-time arm's, so they are those
            # runs, not second copies.
            same_as = {0: "her", args.k: "hp-time"}
            methods = [
                (
                    method_label(f"k{k}", args.warmup_episodes, args.stored_goal),
                    method_label(same_as.get(k, f"k{k}"), args.warmup_episodes, args.stored_goal),
                    method_flags("hp-time", k, args.stored_goal),
                    k == 0,
                )
                for k in range(6)
            ]
        else:
            methods = [
                (
                    method_label(m, args.warmup_episodes, args.stored_goal),
                    method_label(m, args.warmup_episodes, args.stored_goal),
                    method_flags(m, args.k, args.stored_goal),
                    m == "her",
                )
                for m in args.methods
            ]
        # Seed-major: the methods of one seed run side by side, so a command stopped part-way leaves
        # whole pairs (same seed, every method) rather than one method's seeds without their partners.
        for seed in args.seeds:
            for label, dir_name, flags, is_her in methods:
                reused = None
                if is_her and args.her_runs_from is not None and task == args.tasks[0]:
                    path = args.her_runs_from / f"seed{seed}" / "metrics.jsonl"
                    reused = path if path.is_file() else None
                plan.append(Run(task, label, seed, tuple(flags), args.out / task / dir_name / f"seed{seed}", reused))
    return plan


STOPPED_EARLY = "stopped_early.json"


def finished(run_dir: Path, epochs: int, workers: int) -> bool:
    if (run_dir / STOPPED_EARLY).is_file():
        return True
    return all(len(read_metrics(run_dir / f"worker-{i}" / "metrics.jsonl")) >= epochs for i in range(workers))


def run_command(args: Args, task: str, seed: int, flags: list[str], run_dir: Path) -> list[str]:
    if args.test_episodes is not None:  # hp-run joins it to the method's own --worker-args, if any
        flags = [*flags, f"--worker-args=--test-episodes {args.test_episodes}"]
    if args.gamma is not None:
        flags = [*flags, f"--worker-args=--gamma {args.gamma}"]
    if args.ant_gear is not None:
        flags = [*flags, f"--worker-args=--ant-gear {args.ant_gear:g}"]
    # --port 0: every run gets its own free router port, so runs can share the machine.
    return [
        sys.executable,
        "-m",
        "launcher",
        "--env",
        task,
        "--workers",
        str(args.workers),
        "--epochs",
        str(args.epochs),
        "--cycles",
        str(args.cycles),
        "--seed",
        str(seed),
        "--warmup-episodes",
        str(args.warmup_episodes),
        "--port",
        "0",
        "--run-dir",
        str(run_dir),
        *flags,
    ]


def met_stop_rule(run_dir: Path, workers: int, threshold: float, patience: int) -> dict | None:
    """The last epoch of each worker when every worker's last `patience` test successes are >= threshold."""
    last = {}
    for i in range(workers):
        rows = read_metrics(run_dir / f"worker-{i}" / "metrics.jsonl")
        if not held_at_least([r["test_success"] for r in rows], threshold, patience):
            return None
        last[f"worker-{i}"] = {"epoch": rows[-1]["epoch"], "episodes": rows[-1]["episodes"]}
    return last


def set_aside_unresumable_epochs(run_dir: Path, workers: int) -> None:
    """Before a run starts: epochs its checkpoints do not cover (checkpoints are not committed, so a fresh
    clone of a part-done run has none) are set aside, as each worker does itself when it starts. Done here
    too so that the stop rule never reads the old rows in the seconds before the worker is up."""
    for i in range(workers):
        worker_dir = run_dir / f"worker-{i}"
        aside = set_aside_rows_from(worker_dir / "metrics.jsonl", checkpoint_epoch(worker_dir / "checkpoint"))
        if aside is not None:
            log_line(f"{worker_dir}: epochs past its checkpoint set aside in {aside.name}; the run writes them again")


class RunPool:
    """The runs in flight. SIGTERM or Ctrl-C to this script stops them all cleanly: each hp-run gets
    SIGTERM (its workers finish their cycle and checkpoint, and resume there next time), and no
    new run starts."""

    def __init__(self, poll_s: float = 10.0) -> None:
        self.poll_s = poll_s  # how often the stop rule reads the run's metrics
        self.stopping = threading.Event()
        self.procs: set[subprocess.Popen] = set()
        self.lock = threading.Lock()

    def stop_all(self, _signum=None, _frame=None) -> None:
        self.stopping.set()
        with self.lock:
            for proc in self.procs:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)

    def run_until_done(self, args: Args, cmd: list[str], run_dir: Path) -> int | None:
        """Runs one hp-run to its end, or until the stop rule is met; None if stopped before it began."""
        with self.lock:
            if self.stopping.is_set():
                return None
            # hp-run prints every worker's epochs; with several runs at once that is noise, and each
            # run keeps its own logs in its run directory anyway. Its own session: a Ctrl-C in the
            # terminal reaches this script only, which stops the runs in order.
            # No presets: the command names every setting it varies, as docs/results.md records it.
            proc = subprocess.Popen(
                cmd,
                stdout=subprocess.DEVNULL if args.parallel > 1 else None,
                start_new_session=True,
                env={**os.environ, "HP_PRESETS": "off"},
            )
            self.procs.add(proc)
        try:
            while proc.poll() is None:
                time.sleep(self.poll_s)
                if args.stop_at_success is None or self.stopping.is_set():
                    continue
                met = met_stop_rule(run_dir, args.workers, args.stop_at_success, args.stop_patience)
                if met is not None:
                    proc.send_signal(signal.SIGTERM)
                    rc = proc.wait()
                    (run_dir / STOPPED_EARLY).write_text(
                        json.dumps(
                            {
                                "rule": f"test_success >= {args.stop_at_success} for {args.stop_patience} epochs in a row",
                                "met_at": met,
                                "exit_code": rc,
                            },
                            indent=1,
                        )
                    )
                    return rc
            return proc.returncode
        finally:
            with self.lock:
                self.procs.discard(proc)


def runs_on_disk(task_dir: Path) -> set[Path]:
    """Every run directory of a task (<method>/seed<N>), whichever command made it."""
    return {d for d in task_dir.glob("*/seed*") if d.is_dir() and d.name[4:].isdigit()}


@contextlib.contextmanager
def run_lock(run_dir: Path):
    """Yields True while this process alone holds the run, False if another command is running it.

    Two commands with a run in common would both resume it from the same checkpoint and write the same files.
    The lock sits beside the run directory (``.seed<N>.lock``), which hp-run creates itself; the OS drops it
    when the holder exits, however it exits."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(run_dir.parent / f".{run_dir.name}.lock", "w") as lock_file:
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True


def log_line(line: str) -> None:
    # One write per line: the runs' threads print side by side, and print() writes its pieces separately.
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def main(args: Args) -> None:
    # Settings that change every method, HER included: the runs they make are a variant of the default ones.
    variant = [
        (flag, value) for flag, value in (("gamma", args.gamma), ("ant-gear", args.ant_gear)) if value is not None
    ]
    flags = " ".join(f"--{flag} {value:g}" for flag, value in variant)
    if variant and args.out == Args.out:
        # The default folder holds the default runs: resuming them with another setting would mix the two.
        raise SystemExit(
            f"{flags}: give these runs a folder of their own, e.g. --out "
            f"runs/experiments-{'-'.join(f'{flag}{value:g}' for flag, value in variant)}"
        )
    if variant and args.her_runs_from is not None:
        raise SystemExit(f"{flags} with --her-runs-from: those HER runs have the default settings")
    if args.ant_gear is not None and not all(task.startswith("AntMaze") for task in args.tasks):
        raise SystemExit(f"--ant-gear {args.ant_gear:g} is for the ant mazes alone: {args.tasks}")
    plan = runs_for(args)
    if not args.aggregate_only:
        todo = [r for r in plan if r.reused_metrics is None and not finished(r.run_dir, args.epochs, args.workers)]
        pool_of_runs = RunPool()
        previous = {signum: signal.signal(signum, pool_of_runs.stop_all) for signum in (signal.SIGINT, signal.SIGTERM)}

        def start(r: Run) -> int | None:
            cmd = run_command(args, r.task, r.seed, list(r.flags), r.run_dir)
            with run_lock(r.run_dir) as ours:
                if not ours:
                    log_line(f"skipped, another command is running it: {r.run_dir}")
                    return None
                # `todo` was drawn up when this command began; another command may have finished the run since
                # (or stopped it by the stop rule, which a relaunch would train on past its stopping point).
                if finished(r.run_dir, args.epochs, args.workers):
                    log_line(f"skipped, another command finished it: {r.run_dir}")
                    return None
                if not pool_of_runs.stopping.is_set():
                    set_aside_unresumable_epochs(r.run_dir, args.workers)
                    log_line(f"running: {' '.join(cmd)}")
                rc = pool_of_runs.run_until_done(args, cmd, r.run_dir)
            if rc not in (0, None):
                log_line(f"exit {rc}: {' '.join(cmd)}")
            return rc

        try:
            with ThreadPoolExecutor(max_workers=max(1, args.parallel)) as pool:
                list(pool.map(start, todo))
        finally:  # main() may be called from other code (the tests do), whose handlers it must give back
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        if pool_of_runs.stopping.is_set():
            print("stopped: every run in flight checkpointed; run the same command to resume", flush=True)
    for task in args.tasks:
        runs: dict[str, list[Path]] = {}
        for r in plan:
            if r.task == task:
                runs.setdefault(r.label, []).extend(r.metrics_files())
        runs = {label: files for label, files in sorted(runs.items()) if files}
        if not runs:
            continue
        ours = {r.run_dir for r in plan if r.task == task}
        others = runs_on_disk(args.out / task) - ours
        # The comparison and the k ablation share a task directory but not a report: the ablation's report is
        # its ks alone (only other seeds of them count), and the comparison's has none of the ablation's runs.
        if args.ablation_k:
            others = {d for d in others if d.parent.name in {r.parent.name for r in ours}}
        else:
            others = {d for d in others if not re.match(r"k\d+(-|$)", d.parent.name)}
        others = sorted(others)
        if others and not args.aggregate_only:
            # A command for some of the seeds or methods must not replace the report of all of them with its own.
            print(
                f"{task}: report not written, because {len(others)} runs on disk are not in this command "
                f"({', '.join(str(p.relative_to(args.out / task)) for p in others)}); write it with "
                f"--aggregate-only and the seeds and methods it should have",
                flush=True,
            )
            continue
        direct = args.report_success is ReportedSuccess.DIRECT
        # HER runs have no planner: their one test success is already on the final goal alone.
        summary = aggregate_runs(
            runs,
            key="test_success_direct" if direct else "test_success",
            max_epochs=args.epochs,  # the budget of this command, for every seed
            fallback_key="test_success" if direct else None,
        )
        name = f"{task}-k-ablation" if args.ablation_k else task
        name += "-direct" if direct else ""
        write_report(
            summary,
            args.out / name,
            title=f"{name}: test success{' without subgoals' if direct else ''} (mean +- std over seeds)",
            ylabel="test success rate, final goal only" if direct else "test success rate",
            budget_epochs=args.epochs,
            held_level=args.stop_at_success,
            held_epochs=args.stop_patience,
        )
        if args.ablation_k:
            write_k_ablation(summary, args.out / name, args.epochs, args.stop_at_success, args.stop_patience)
        if not args.aggregate_only:  # keep the record of the command that ran the runs
            (args.out / name / "command.json").write_text(json.dumps(sys.argv))
        print((args.out / name / "report.md").read_text())


def k_ablation_rows(summary: dict, budget_epochs: int, held_level: float | None, held_epochs: int) -> list[dict]:
    """Per k: each seed's mean test success over the budget (Fig. 8's measure), or why it has none yet."""
    rows = []
    for method, s in summary.items():
        k = int(re.match(r"k(\d+)", method).group(1))
        per_epoch = s["episodes"][0]
        seeds = {}
        for path, success in zip(s["runs"], s["success_per_run"]):
            seed = re.search(r"seed(\d+)", path).group(1)
            seeds[seed] = (
                mean_success_over_budget(success, budget_epochs, held_level, held_epochs),
                len(success) * per_epoch,
            )
        rows.append({"k": k, "method": method, "budget_episodes": budget_epochs * per_epoch, "seeds": seeds})
    return sorted(rows, key=lambda r: r["k"])


def write_k_ablation(summary: dict, out: Path, budget_epochs: int, held_level: float | None, held_epochs: int) -> None:
    """Fig. 8: mean test success over training against k, as a table appended to report.md and k_ablation.png.

    Averaging over a fixed budget needs every run to have reached it, or to have been stopped by the success rule
    (--stop-at-success, which this command must be given to say so), and is then held at its final level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = k_ablation_rows(summary, budget_epochs, held_level, held_epochs)
    budget = rows[0]["budget_episodes"] if rows else 0
    lines = [
        "",
        f"### Mean test success over the first {budget:.0f} episodes, against k (Fig. 8)",
        "",
        "A run stopped by the success rule is held at its last epochs' level for the episodes it skipped; "
        "a run that is short of the budget otherwise has no figure yet.",
        "",
        "| k | method | seeds with a figure | per seed | mean +- std |",
        "| --- | --- | --- | --- | --- |",
    ]
    fig, ax = plt.subplots(figsize=(5.2, 3.8), dpi=120)
    for r in rows:
        done = {seed: v for seed, (v, _) in r["seeds"].items() if v is not None}
        cells = [
            f"seed {seed}: {v:.2f}" if v is not None else f"seed {seed}: - (at {ep:.0f} episodes)"
            for seed, (v, ep) in sorted(r["seeds"].items())
        ]
        mean = f"{np.mean(list(done.values())):.2f} +- {np.std(list(done.values())):.2f}" if done else "-"
        lines.append(f"| {r['k']} | {r['method']} | {len(done)} of {len(r['seeds'])} | {', '.join(cells)} | {mean} |")
        if done:
            values = list(done.values())
            ax.scatter([r["k"]] * len(values), values, color="0.6", s=12, zorder=2)
            ax.errorbar([r["k"]], [np.mean(values)], yerr=[np.std(values)], fmt="o", color="C0", capsize=4, zorder=3)
    ax.set_xlabel("subgoals k (0 = HER)")
    ax.set_ylabel(f"mean test success, first {budget:.0f} episodes")
    ax.set_xticks(range(6))
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title("k ablation: mean over seeds (grey: each seed)", fontsize="medium")
    fig.tight_layout()
    fig.savefig(out / "k_ablation.png")
    plt.close(fig)
    (out / "k_ablation.json").write_text(json.dumps(rows, indent=2))
    with open(out / "report.md", "a") as report:
        report.write("\n".join(lines) + "\n\n![k ablation](k_ablation.png)\n")


if __name__ == "__main__":
    main(tyro.cli(Args, config=(tyro.conf.EnumChoicesFromValues,)))
