"""Training groups on FetchPush (issue 25): groups of G workers training one policy, per seed.

One `hp-run --workers G` at a time (a group uses every core of this machine), each run stopped
once the group's test success has held >= --stop-at for --stop-patience epochs. Test episodes are
split over the members (--test-episodes in all, per epoch), so the group's test success is over
that many episodes. Reports per run: total episodes (over all members) to 0.5 and 0.9, the
wall-clock time to 0.9 (the run's own clock: training and test time of rank 0, which waits for the
others at every update), the mean share of training time spent synchronising, the group's env
steps/s; then a curve (mean +- std over seeds, each seed a thin line) per group size.

    python bench/bench_group.py --groups 2 3 --seeds 0 1 2
    python bench/bench_group.py --groups 2 3 --seeds 0 1 2 --aggregate-only
    python bench/bench_group.py --groups 2 --seeds 0 1 2 3 4 --planner on --out results/group-FetchPush-v4-on-w50 \
        --aggregate-only --compare-with results/group-FetchPush-v4-off results/group-FetchPush-v4-off-epyc \
        --label "HP time-sample, warm-up 50" --control-label HER

The same command again resumes unfinished runs from their checkpoints and skips finished ones; a seed added
to a folder later (`--seeds 3 --report-seeds 0 1 2 3`) leaves its report covering every seed. A run
with the planner on keeps its planner's snapshots every 2,000 train steps, for bench/visualize_subgoals.py.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curves import held_at_least, mean_success_over_budget, pair_by_seed, paired_evaluations, paired_table  # noqa: E402
from experiments import PLANNER_SNAPSHOT_FLAGS  # noqa: E402

from agent_worker.metrics import read_metrics  # noqa: E402

STOPPED = "stopped_by_rule.json"


@dataclass
class Args:
    env: str = "FetchPush-v4"
    """Env id to train on."""
    groups: list[int] = field(default_factory=lambda: [2, 3])
    """Group sizes to run (workers training one policy)."""
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    """Seeds; member i of a group gets seed + i."""
    planner: str = "off"
    """off: vanilla HER; on: HP (the planner settings come from --run-args)."""
    total_episodes: int = 10_000
    """Budget in episodes over all members; each member runs total / (G x 100) epochs of 100 episodes."""
    test_episodes: int = 50
    """Test episodes per epoch over the whole group (split evenly over its members)."""
    stop_at: float = 0.9
    """Stop a run once its group test success has held at least this ..."""
    stop_patience: int = 3
    """... for this many epochs in a row."""
    out: Path | None = None
    """Output folder (default runs/group-<env>-<planner>; git ignores runs/, copy a curated set to results/)."""
    aggregate_only: bool = False
    """Only re-aggregate the runs already in --out."""
    report_seeds: list[int] | None = None
    """Seeds the report covers (default: --seeds). A seed run on its own into a folder holding others, e.g.
    --seeds 2 --report-seeds 0 1 2, then leaves the folder's report covering them all, not seed 2 alone."""
    runs_also_in: list[Path] = field(default_factory=list)
    """Other folders holding runs of this folder's method, for the report (e.g. a seed carried on to a larger
    budget in its old folder, the other seeds run from 0 in a new one): a seed with no run in --out is read from
    the last of these that holds one, and its row names that folder. Runs still go to --out."""
    report_dir: Path | None = None
    """Where report.md, summary.json and the plots go (default: --out). One folder's runs can then be reported
    against several controls, or at several budgets, without one report overwriting another."""
    run_args: list[str] = field(default_factory=list)
    """Extra hp-run flags for every run; each item is split as a shell line would be, e.g.
    --run-args="--warmup-episodes=100 --planner-args='--trainer thread'"."""
    lone_runs: Path | None = Path("results/worker-FetchPush-v4")
    """bench_worker.py's output for the same env: its seeds' curves (one lone worker each) are drawn beside."""
    compare_with: list[Path] = field(default_factory=list)
    """Other --out folders of this script holding the control (e.g. results/group-FetchPush-v4-off for HER): the
    report adds, per group size, this folder's episodes to 0.5 / 0.9 over the control's on the same seeds, and the
    paired difference of their mean success over the budget, with bootstrap intervals. Several folders: each seed's
    control run is the one of the last folder that holds it (a re-run of a seed on the machine this folder's run
    of it had)."""
    label: str = ""
    """This folder's method in the paired report and plot (default: the folder's name)."""
    control_label: str = ""
    """The control's (default: its folders' names)."""


def reported_seeds(args: Args) -> list[int]:
    return args.seeds if args.report_seeds is None else args.report_seeds


def run_dir_for(out: Path, group: int, seed: int) -> Path:
    return out / f"g{group}-s{seed}"


def group_rows(run_dir: Path) -> list[dict]:
    return read_metrics(run_dir / "worker-0" / "metrics.jsonl")


def epochs_for(args: Args, group: int) -> int:
    return args.total_episodes // (group * 100)


def budget_for(args: Args, group: int) -> int:
    """The episodes a run of this group size gets in all: the budget rounded down to whole epochs
    (9,900 of 10,000 for a group of 3)."""
    return epochs_for(args, group) * group * 100


def run_command(args: Args, group: int, seed: int, run_dir: Path) -> list[str]:
    """The hp-run command of one run; a planned run keeps planner snapshots for the subgoal figures (hp-run joins
    them with any --planner-args of --run-args)."""
    per_member = max(1, round(args.test_episodes / group))
    snapshots = [PLANNER_SNAPSHOT_FLAGS] if args.planner == "on" else []
    return [
        sys.executable,
        "-m",
        "launcher",
        "--env",
        args.env,
        "--workers",
        str(group),
        "--planner",
        args.planner,
        "--epochs",
        str(epochs_for(args, group)),
        "--seed",
        str(seed),
        "--port",
        "0",
        "--run-dir",
        str(run_dir),
        f"--worker-args=--test-episodes {per_member} --no-tensorboard",
        *snapshots,
        *[a for x in args.run_args for a in shlex.split(x)],
    ]


def run_one(args: Args, group: int, seed: int, run_dir: Path) -> None:
    epochs = epochs_for(args, group)
    if (run_dir / STOPPED).is_file() or len(group_rows(run_dir)) >= epochs:
        print(f"{run_dir}: finished, skipped", flush=True)
        return
    cmd = run_command(args, group, seed, run_dir)
    print("running:", " ".join(cmd), flush=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "hp-run.out", "a") as log:
        # No presets: the command names every setting it varies, as docs/results.md records it.
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "HP_PRESETS": "off"})
        try:
            while proc.poll() is None:
                time.sleep(5)
                success = [r["group_test_success"] for r in group_rows(run_dir)]
                if held_at_least(success, args.stop_at, args.stop_patience):
                    last = group_rows(run_dir)[-1]
                    (run_dir / STOPPED).write_text(
                        json.dumps({"epoch": last["epoch"], "group_episodes": last["group_episodes"]})
                    )
                    proc.send_signal(signal.SIGTERM)
                    proc.wait()
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGTERM)
            proc.wait()
            raise


def first_reach(rows: list[dict], level: float) -> dict | None:
    for r in rows:
        if r["group_test_success"] >= level:
            return r
    return None


def summarise(run_dir: Path, budget: int | None = None) -> dict | None:
    """One run's figures over its epochs within ``budget`` episodes (None: all it ran), so that a run carried on
    past the budget of the command reporting it is read like the runs it is paired with."""
    rows = [r for r in group_rows(run_dir) if budget is None or r["group_episodes"] <= budget]
    if not rows:
        return None
    at_half, at_top = first_reach(rows, 0.5), first_reach(rows, 0.9)
    return {
        "run": run_dir.name,
        "epochs": len(rows),
        "episodes": rows[-1]["group_episodes"],
        "stopped_by_rule": (run_dir / STOPPED).is_file(),
        "episodes_to_0.5": at_half["group_episodes"] if at_half else None,
        "episodes_to_0.9": at_top["group_episodes"] if at_top else None,
        "minutes_to_0.9": at_top["wall_time_s"] / 60 if at_top else None,
        "final_success": float(np.mean([r["group_test_success"] for r in rows[-3:]])),
        "sync_share": float(np.mean([r["sync_share"] for r in rows])),
        "group_env_steps_per_s": float(np.mean([r["group_env_steps_per_s"] for r in rows])),
        "minutes": rows[-1]["wall_time_s"] / 60,
        "curve": [(r["group_episodes"], r["group_test_success"]) for r in rows],
        # The first epoch whose training episodes had plans (member 0's; None: no planner, or never ready).
        "plans_from_epoch": next((i for i, r in enumerate(rows) if r.get("plan_share", 0) > 0), None),
    }


def _cell(x, fmt: str = "{:,.0f}") -> str:
    return "not reached" if x is None else fmt.format(x)


def report(args: Args, out: Path) -> str:
    lines = [
        f"# Training groups on {args.env}, planner {args.planner}",
        "",
        "| group | seed | episodes run | to 0.5 | to 0.9 | minutes to 0.9 | final (last 3) | sync share | group env steps/s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    summaries: dict[int, list[dict]] = {}
    for group in args.groups:
        runs = method_runs(args, out, group)
        for seed in reported_seeds(args):
            s = summarise(runs[seed], budget_for(args, group)) if seed in runs else None
            if s is None:
                continue
            summaries.setdefault(group, []).append(s)
            state = (
                " (stopped: held 0.9)"
                if s["stopped_by_rule"]
                else " (unfinished: running, or stopped short)"
                if s["episodes"] < budget_for(args, group)
                else ""
            )
            where = "" if runs[seed].parent == out else f" (in {runs[seed].parent})"
            lines.append(
                f"| {group} | {seed}{where} | {s['episodes']:,}{state} | "
                f"{_cell(s['episodes_to_0.5'])} | {_cell(s['episodes_to_0.9'])} | "
                f"{_cell(s['minutes_to_0.9'], '{:.0f}')} | {s['final_success']:.2f} | {100 * s['sync_share']:.1f} % | "
                f"{s['group_env_steps_per_s']:.0f} |"
            )
    dest = args.report_dir or out
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "summary.json").write_text(json.dumps(summaries, indent=2))
    lone = {}
    if args.lone_runs is not None:
        for seed in reported_seeds(args):
            rows = read_metrics(args.lone_runs / f"seed{seed}" / "metrics.jsonl")
            if rows:
                lone[seed] = [(r["episodes"], r["test_success"]) for r in rows]
    _plot(summaries, lone, dest / "curve.png", f"{args.env}, planner {args.planner}: training groups")
    if args.compare_with:
        lines += ["", paired_against(args, out, args.compare_with, dest)]
    text = "\n".join(lines) + "\n"
    (dest / "report.md").write_text(text)
    return text


def control_runs(folders: list[Path], group: int, seeds: list[int]) -> dict[int, Path]:
    """Per seed, the control's run: that of the last folder in ``folders`` that holds one."""
    runs = {}
    for folder in folders:
        for seed in seeds:
            if group_rows(run_dir_for(folder, group, seed)):
                runs[seed] = run_dir_for(folder, group, seed)
    return runs


def method_runs(args: Args, out: Path, group: int) -> dict[int, Path]:
    """Per seed, this folder's method's run: out's own, else that of the last --runs-also-in folder holding one."""
    return control_runs([*args.runs_also_in, out], group, reported_seeds(args))


def paired_against(args: Args, out: Path, controls: list[Path], dest: Path) -> str:
    """This folder's runs against the control's, seed by seed, per group size: episodes to 0.5 / 0.9
    (curves.paired_table) and the mean test success over the budget (curves.pair_by_seed); the plots go to dest."""
    control = args.control_label or "+".join(c.name for c in controls)
    method = args.label or out.name
    parts = []
    for group in args.groups:
        runs = {method: method_runs(args, out, group), control: control_runs(controls, group, reported_seeds(args))}
        budget = budget_for(args, group)
        summaries = {
            label: {seed: summarise(d, budget) for seed, d in by_seed.items()} for label, by_seed in runs.items()
        }
        summary = {
            label: {
                "runs": [d.name for d in by_seed.values()],
                "reach_0.5": [s["episodes_to_0.5"] for s in summaries[label].values()],
                "reach_0.9": [s["episodes_to_0.9"] for s in summaries[label].values()],
                "episodes_per_run": [s["episodes"] for s in summaries[label].values()],
            }
            for label, by_seed in runs.items()
        }
        table = paired_table(summary, control=control, budget=budget_for(args, group))
        if not (table and runs[method] and runs[control]):  # nothing to pair on this group size
            continue
        sources = "; ".join(f"seed {seed}: {d.parent}" for seed, d in sorted(runs[control].items()))
        picture = f"paired-g{group}.png"
        _plot_pair(group, method, control, summaries, dest / picture, f"{args.env}, groups of {group}, paired seeds")
        parts.append(
            f"Group of {group}, paired by seed with {control} ({sources}):\n\n{table}\n\n"
            + budget_mean_table(args, group, method, control, summaries)
            + evaluations_table(args, group, method, control, summaries)
            + f"\n\n![paired]({picture})"
        )
    return "\n\n".join(parts)


def budget_mean_table(args: Args, group: int, method: str, control: str, summaries: dict[str, dict[int, dict]]) -> str:
    """Fig. 8's measure, paired: each seed's mean test success over the budget's epochs (a run the stop rule ended
    held at the level it kept, curves.mean_success_over_budget), and the mean difference over the seeds."""
    epochs = epochs_for(args, group)

    def budget_mean(s: dict) -> float | None:
        return mean_success_over_budget([y for _, y in s["curve"]], epochs, args.stop_at, args.stop_patience)

    means = {label: {seed: budget_mean(s) for seed, s in by_seed.items()} for label, by_seed in summaries.items()}
    seeds, unfinished, d = pair_by_seed(means[method], means[control])
    lines = [
        f"Mean test success over the budget ({budget_for(args, group):,} episodes; a run stopped by the rule "
        f"held at its last {args.stop_patience} epochs' level):",
        "",
        f"| seed | {method} | {control} | difference |",
        "| --- | --- | --- | --- |",
    ]
    lines += [
        f"| {seed} | {means[method][seed]:.3f} | {means[control][seed]:.3f} | "
        f"{means[method][seed] - means[control][seed]:+.3f} |"
        for seed in seeds
    ]
    if d is not None:
        lines.append(
            f"| mean over {len(seeds)} | {np.mean([means[method][s] for s in seeds]):.3f} | "
            f"{np.mean([means[control][s] for s in seeds]):.3f} | {d['mean']:+.3f} (95 % bootstrap interval "
            f"{d['ci95'][0]:+.3f} to {d['ci95'][1]:+.3f}; ahead on {d['ahead']}, behind on {d['behind']}) |"
        )
    if unfinished:
        lines += [
            "",
            f"Left out, unfinished: seed{'s' if len(unfinished) > 1 else ''} {', '.join(map(str, unfinished))}.",
        ]
    return "\n".join(lines)


def evaluations_table(args: Args, group: int, method: str, control: str, summaries: dict[str, dict[int, dict]]) -> str:
    """Where the method planned: at each evaluation from its first epoch with plans, above / equal / below the
    control, per seed and on the seed mean, single evaluations and windows of 5 (curves.paired_evaluations).
    Empty for a method that never planned (a HER variant against HER)."""
    if all(s["plans_from_epoch"] is None for s in summaries[method].values()):
        return ""
    summary = {
        label: {
            "runs": [f"g{group}-s{seed}" for seed in by_seed],
            "success_per_run": [[y for _, y in s["curve"]] for s in by_seed.values()],
            "plans_from_epoch": [s["plans_from_epoch"] for s in by_seed.values()],
        }
        for label, by_seed in summaries.items()
    }
    return "\n\n" + paired_evaluations(summary, control=control, budget_epochs=epochs_for(args, group))


def _draw_runs(ax, runs: list[dict], step: int, color: str, label: str) -> None:
    """Each run a thin line, and the mean +- std over the runs that got that far (a run stopped by the rule is
    held at its last level)."""
    for r in runs:
        x, y = zip(*r["curve"])
        ax.plot(x, y, color=color, lw=0.7, alpha=0.5)
    grid = np.arange(step, max(x for r in runs for x, _ in r["curve"]) + 1, step)
    ys = np.array(
        [np.interp(grid, *zip(*r["curve"]), right=r["final_success"] if r["stopped_by_rule"] else np.nan) for r in runs]
    )
    mean, std = np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)
    ax.plot(grid, mean, color=color, lw=2, label=f"{label} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
    ax.fill_between(grid, mean - std, mean + std, color=color, alpha=0.15)


def _figure(title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    ax.set_xlabel("training episodes, all members together")
    ax.set_ylabel("group test success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return plt, fig, ax


def _save(plt, fig, ax, path: Path) -> None:
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot(summaries: dict[int, list[dict]], lone: dict[int, list[tuple[int, float]]], path: Path, title: str) -> None:
    if not summaries:
        return
    plt, fig, ax = _figure(title)
    for seed, curve in sorted(lone.items()):
        x, y = zip(*curve)
        ax.plot(
            x,
            y,
            color="0.55",
            lw=0.9,
            ls="--",
            label="lone worker, same seeds (10 test episodes)" if seed == min(lone) else None,
        )
    for (group, runs), color in zip(sorted(summaries.items()), ("C0", "C1", "C2", "C3")):
        _draw_runs(ax, runs, 100 * group, color, f"group of {group}, 50 test episodes")
    _save(plt, fig, ax, path)


def _plot_pair(
    group: int, method: str, control: str, summaries: dict[str, dict[int, dict]], path: Path, title: str
) -> None:
    """The method's and the control's runs of one group size on the same axes."""
    plt, fig, ax = _figure(title)
    for label, color in ((control, "C7"), (method, "C3")):
        _draw_runs(ax, list(summaries[label].values()), 100 * group, color, label)
    _save(plt, fig, ax, path)


def main(args: Args) -> None:
    out = args.out or Path("runs") / f"group-{args.env}-{args.planner}"
    out.mkdir(parents=True, exist_ok=True)
    if not args.aggregate_only:
        for seed in args.seeds:
            for group in args.groups:
                run_one(args, group, seed, run_dir_for(out, group, seed))
    print(report(args, out))


if __name__ == "__main__":
    main(tyro.cli(Args))
