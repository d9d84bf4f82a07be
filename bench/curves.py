"""Aggregate per-epoch metrics of several runs into curves (mean +- std) and a table.

Shared by every bench script. Input: {method: [run_dir/metrics.jsonl, ...]}.
"Episodes to reach x" is the first epoch whose test success is >= x (the epoch's
episode count), per seed; a seed that never reaches it counts as not reached and the
cell says how many seeds did. "Final" is the mean test success of each seed's last 3
epochs. Runs may differ in length; the table's episodes column then gives the shortest
and the longest. Methods run on the same seeds are compared pair by pair: the ratio of
their episodes to a level, with a bootstrap confidence interval over the seeds
(`paired_ratio`), and their mean success over a budget by the paired difference
(`paired_difference`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

FINAL_WINDOW = 3


def load_metrics(path: Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def episodes_to_reach(episodes: np.ndarray, success: np.ndarray, level: float) -> float | None:
    hit = np.flatnonzero(success >= level)
    return float(episodes[hit[0]]) if len(hit) else None


def aggregate_runs(
    runs: dict[str, list[Path]],
    key: str = "test_success",
    max_epochs: int | None = None,
    fallback_key: str | None = None,
) -> dict:
    """Per method: the mean +- std curve over seeds, and per seed the episodes to 0.5 / 0.9 and the final success.

    Runs may differ in length (one stopped early, one still going): each seed's figures come from its own whole
    run, and the curve at an epoch is over the seeds that got that far (``seeds_per_epoch``). A run longer than
    ``max_epochs`` (one that an earlier, longer command carried on) counts only up to it, so that every seed is
    judged on the same budget. A run whose rows lack ``key`` is read from ``fallback_key`` if one is given (a HER
    run has no planner, so its one test success stands for HP's success without subgoals), and refused otherwise."""
    summary: dict[str, dict] = {}
    for method, paths in runs.items():
        curves = [(p, load_metrics(p)[:max_epochs]) for p in paths]
        curves = [(p, c) for p, c in curves if c]
        if not curves:
            continue
        longest = max((c for _, c in curves), key=len)
        episodes = np.array([r["episodes"] for r in longest], float)
        for p, c in curves:  # same epoch size for every seed, or the curves cannot be averaged
            if [r["episodes"] for r in c] != episodes[: len(c)].tolist():
                raise ValueError(f"{p}: its epochs do not match the other runs' episode counts")
        per_seed = [
            np.array([r[key] if key in r or fallback_key is None else r[fallback_key] for r in c], float)
            for _, c in curves
        ]
        at = [np.array([s[i] for s in per_seed if len(s) > i]) for i in range(len(episodes))]
        final = np.array([s[-FINAL_WINDOW:].mean() for s in per_seed])
        # The first epoch whose training episodes had plans (a HER run, or a planner never ready: None).
        plans_from = [next((i for i, r in enumerate(c) if r.get("plan_share", 0) > 0), None) for _, c in curves]
        speed = [np.mean([r["env_steps_per_s"] for r in c]) for _, c in curves]
        summary[method] = {
            "runs": [str(p) for p, _ in curves],
            "epochs": len(episodes),
            "episodes": episodes.tolist(),
            "episodes_per_run": [float(episodes[len(s) - 1]) for s in per_seed],
            "seeds_per_epoch": [len(a) for a in at],
            "success_per_run": [x.tolist() for x in per_seed],
            "success_mean": [float(a.mean()) for a in at],
            "success_std": [float(a.std()) for a in at],
            "reach_0.5": [episodes_to_reach(episodes[: len(s)], s, 0.5) for s in per_seed],
            "reach_0.9": [episodes_to_reach(episodes[: len(s)], s, 0.9) for s in per_seed],
            "plans_from_epoch": plans_from,
            "final_mean": float(final.mean()),
            "final_std": float(final.std()),
            "steps_per_s_mean": float(np.mean(speed)),
            "steps_per_s_std": float(np.std(speed)),
        }
    return summary


def held_at_least(success, level: float, epochs: int) -> bool:
    """Whether the last ``epochs`` successes are all >= ``level``: the runner's stop rule, on one run's curve."""
    return len(success) >= epochs and all(s >= level for s in success[-epochs:])


def mean_success_over_budget(
    success: np.ndarray, budget_epochs: int, held_level: float | None, held_epochs: int
) -> float | None:
    """The paper's Fig. 8 measure: a run's mean test success over the first ``budget_epochs`` epochs.

    A run that ended sooner counts only if a success rule stopped it (its last ``held_epochs`` epochs all at
    ``held_level`` or more): it is held at the mean of those epochs for the epochs it skipped, the level it had
    kept. A run that ended short for another reason (still running, stopped by hand) has no figure yet, and
    neither has any short run when no rule is given (``held_level`` None)."""
    success = np.asarray(success, float)[:budget_epochs]
    if len(success) == budget_epochs:
        return float(success.mean())
    if held_level is None or not held_at_least(success, held_level, held_epochs):
        return None
    return float(np.concatenate([success, np.full(budget_epochs - len(success), success[-held_epochs:].mean())]).mean())


def share_of_seeds_reached(method_summary: dict, level: float) -> np.ndarray:
    """Per epoch of ``method_summary["episodes"]``: the share of its seeds that have reached ``level`` by then.

    Unlike the mean curve this needs no seed to be still running: a seed stopped at its success counts as having
    reached it from then on, one that stopped or ended short of it never does."""
    episodes = np.array(method_summary["episodes"], float)
    reached = [r for r in method_summary[f"reach_{level}"] if r is not None]
    return np.array([sum(r <= e for r in reached) for e in episodes], float) / len(method_summary["runs"])


def seed_of(run: str) -> str | None:
    """The seed a run's path names (`.../seed2/...` or `.../g2-s2/...`), the key that pairs runs of two methods."""
    found = re.findall(r"(?:^|/)(?:seed|g\d+-s)(\d+)(?=/|$)", str(run))
    return found[-1] if found else None


def _resampled_pairs(n: int, n_boot: int, rng_seed: int) -> np.ndarray:
    """``n_boot`` bootstrap resamples of ``n`` pairs, as indices (n_boot x n): each pair drawn whole."""
    return np.random.default_rng(rng_seed).integers(0, n, size=(n_boot, n))


def paired_ratio(
    summary: dict,
    method: str,
    control: str,
    level: float,
    budget: float | None = None,
    n_boot: int = 20_000,
    rng_seed: int = 0,
) -> dict | None:
    """``method``'s episodes to ``level`` over ``control``'s, on the seeds both ran, with a 95 % percentile
    bootstrap interval over those seeds (pairs resampled together).

    The ratio is of the totals over the pairs (sum of method's episodes / sum of control's), so a seed that
    needed many episodes weighs as much as it cost. A run that did not reach the level counts with the
    episodes it ran, a lower bound of what it would have needed (``method_reached`` / ``control_reached`` say
    which: the ratio is then a bound in that run's favour or against it); a pair where neither reached says nothing about the ratio and
    is left out (counted in ``neither``). Given the ``budget`` (episodes a run may take), a run that has not
    reached the level and ran fewer episodes is unfinished, still running or stopped by hand, and its pair is
    left out too (counted in ``unfinished``). With n pairs a bootstrap has few distinct resamples (3 for 2 pairs, 10
    for 3, 126 for 5): its interval is only as good as the seeds are many."""
    t, c = summary.get(method), summary.get(control)
    if t is None or c is None:
        return None

    def by_seed(s: dict) -> dict[str, tuple[float | None, float]]:
        return {
            seed_of(r): (reach, ran)
            for r, reach, ran in zip(s["runs"], s[f"reach_{level}"], s["episodes_per_run"])
            if seed_of(r) is not None
        }

    def finished(reach: float | None, ran: float) -> bool:
        return reach is not None or budget is None or ran >= budget

    tb, cb = by_seed(t), by_seed(c)
    both = sorted(set(tb) & set(cb), key=int)
    common = [s for s in both if finished(*tb[s]) and finished(*cb[s])]
    pairs = [s for s in common if tb[s][0] is not None or cb[s][0] is not None]
    if not pairs:
        return {"seeds": [], "neither": len(common), "unfinished": len(both) - len(common), "ratio": None, "ci95": None}
    x = np.array([tb[s][0] if tb[s][0] is not None else tb[s][1] for s in pairs])
    y = np.array([cb[s][0] if cb[s][0] is not None else cb[s][1] for s in pairs])
    idx = _resampled_pairs(len(pairs), n_boot, rng_seed)
    boot = x[idx].sum(axis=1) / y[idx].sum(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {
        "seeds": pairs,
        "method": x.tolist(),
        "control": y.tolist(),
        "method_reached": [tb[s][0] is not None for s in pairs],
        "control_reached": [cb[s][0] is not None for s in pairs],
        "neither": len(common) - len(pairs),
        "unfinished": len(both) - len(common),
        "ratio": float(x.sum() / y.sum()),
        "ci95": [float(lo), float(hi)],
    }


def paired_difference(method: list[float], control: list[float], n_boot: int = 20_000, rng_seed: int = 0) -> dict:
    """The mean of ``method`` - ``control`` over paired seeds, with a 95 % percentile bootstrap interval (pairs
    resampled together): for a measure where more is better and no run is left out, such as the mean success
    over the budget."""
    diff = np.asarray(method, float) - np.asarray(control, float)
    if diff.size == 0:
        raise ValueError("no pairs")
    lo, hi = np.percentile(diff[_resampled_pairs(diff.size, n_boot, rng_seed)].mean(axis=1), [2.5, 97.5])
    return {
        "mean": float(diff.mean()),
        "ci95": [float(lo), float(hi)],
        "ahead": int((diff > 0).sum()),
        "behind": int((diff < 0).sum()),
    }


def paired_table(
    summary: dict, control: str = "her", levels: tuple[float, ...] = (0.5, 0.9), budget: float | None = None
) -> str:
    """Markdown: every other method against ``control`` on their common seeds (empty if there is no control).
    ``budget``: as in paired_ratio; by default the most episodes any run of the summary ran."""
    if control not in summary:
        return ""
    if budget is None:
        budget = max(max(s["episodes_per_run"], default=0) for s in summary.values())
    lines = [
        f"| method / {control} | level | paired seeds | episodes per seed (method / {control}; > : did not "
        "reach it in the episodes shown) | ratio of totals | 95 % bootstrap interval |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for method in summary:
        if method == control:
            continue
        for level in levels:
            r = paired_ratio(summary, method, control, level, budget)
            if r is None:
                continue
            unfinished = f" (+{r['unfinished']} unfinished)" if r["unfinished"] else ""
            if not r["seeds"]:
                neither = f" (neither reached it on {r['neither']})" if r["neither"] else ""
                lines.append(f"| {method} | {level} | 0{neither}{unfinished} | | | |")
                continue
            cells = [
                f"seed {s}: {'' if ra else '>'}{a:.0f} / {'' if rb else '>'}{b:.0f}"
                for s, a, b, ra, rb in zip(
                    r["seeds"], r["method"], r["control"], r["method_reached"], r["control_reached"]
                )
            ]
            neither = f" (+{r['neither']} where neither reached it)" if r["neither"] else ""
            lines.append(
                f"| {method} | {level} | {len(r['seeds'])}{neither}{unfinished} | {'; '.join(cells)} | {r['ratio']:.2f} | "
                f"{r['ci95'][0]:.2f}-{r['ci95'][1]:.2f} |"
            )
    return "\n".join(lines)


def pair_by_seed(method: dict, control: dict) -> tuple[list, list, dict | None]:
    """Two methods' per-seed figures (seed -> value, None while a run has none yet) paired by seed: the seeds both
    have a value for, the common seeds either lacks one for (unfinished), and paired_difference over the first
    (None if there are none)."""
    both = sorted(set(method) & set(control), key=int)
    seeds = [k for k in both if method[k] is not None and control[k] is not None]
    unfinished = [k for k in both if k not in seeds]
    return (
        seeds,
        unfinished,
        (paired_difference([method[k] for k in seeds], [control[k] for k in seeds]) if seeds else None),
    )


def paired_budget_means(
    summary: dict,
    control: str = "her",
    budget_epochs: int | None = None,
    held_level: float | None = None,
    held_epochs: int = 3,
) -> str:
    """Markdown: Fig. 8's measure paired by seed, every other method against ``control``: each seed's mean test
    success over the first ``budget_epochs`` epochs (by default the longest run's; a run a success rule stopped
    is held at its level, mean_success_over_budget), and the mean difference with its bootstrap interval. A seed
    either method has no figure for yet (a run still going) is left out and counted. Empty if there is no control."""
    if control not in summary:
        return ""
    if budget_epochs is None:
        budget_epochs = max(s["epochs"] for s in summary.values())

    def means(method: str) -> dict[str, float | None]:
        s = summary[method]
        return {
            seed_of(r): mean_success_over_budget(c, budget_epochs, held_level, held_epochs)
            for r, c in zip(s["runs"], s["success_per_run"])
            if seed_of(r) is not None
        }

    ctrl = means(control)
    lines = [
        f"Mean test success over the first {budget_epochs} epochs, paired by seed against {control}:",
        "",
        f"| method | paired seeds | per seed (method / {control}) | mean difference | 95 % bootstrap interval | "
        "ahead / behind |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for method in summary:
        if method == control:
            continue
        ours = means(method)
        seeds, left_out, d = pair_by_seed(ours, ctrl)
        unfinished = f" (+{len(left_out)} unfinished)" if left_out else ""
        if d is None:
            lines.append(f"| {method} | 0{unfinished} | | | | |")
            continue
        cells = "; ".join(f"seed {k}: {ours[k]:.3f} / {ctrl[k]:.3f}" for k in seeds)
        lines.append(
            f"| {method} | {len(seeds)}{unfinished} | {cells} | {d['mean']:+.3f} | "
            f"{d['ci95'][0]:+.3f} to {d['ci95'][1]:+.3f} | {d['ahead']} / {d['behind']} |"
        )
    return "\n".join(lines)


def paired_evaluations(
    summary: dict, control: str = "her", budget_epochs: int | None = None, windows: tuple[int, ...] = (1, 5)
) -> str:
    """Markdown: at each evaluation (epoch) from the first one whose training episodes had plans, whether a
    method's test success was above, equal to or below ``control``'s, per seed and on the mean over the paired
    seeds; also on the means of consecutive windows of evaluations (``windows``; at 20 test episodes an epoch a
    success of 0.05 is one goal, so single evaluations tie at 0 often). The measure of a target "HP above HER at
    every evaluation after the planner starts". Only the first ``budget_epochs`` epochs count (by default the
    longest run's); each pair counts the epochs both runs have, and the mean over seeds starts where the
    last seed's plans started and ends where the shortest run ends. Empty if there is no control."""
    if control not in summary:
        return ""
    if budget_epochs is None:
        budget_epochs = max(s["epochs"] for s in summary.values())

    def curves(method: str) -> dict[str, tuple[np.ndarray, int | None]]:
        s = summary[method]
        starts = s.get("plans_from_epoch", [0] * len(s["runs"]))
        return {
            seed_of(r): (np.asarray(c, float)[:budget_epochs], start)
            for r, c, start in zip(s["runs"], s["success_per_run"], starts)
            if seed_of(r) is not None
        }

    def window_means(x: np.ndarray, w: int) -> np.ndarray:
        n = len(x) // w * w
        return x[:n].reshape(-1, w).mean(axis=1)

    def counts(a: np.ndarray, b: np.ndarray) -> tuple[int, int, int]:
        # Means of successes over the same number of test episodes: rounded, so that float noise is no lead.
        a, b = np.round(a, 9), np.round(b, 9)
        return int((a > b).sum()), int((a == b).sum()), int((a < b).sum())

    ctrl = curves(control)
    lines = [
        f"Test success at each evaluation from the first epoch with plans (within {budget_epochs} epochs), "
        f"paired by seed against {control}: above / equal / below",
        "",
        "| method | window (epochs) | per seed | mean over the paired seeds | above at every one |",
        "| --- | --- | --- | --- | --- |",
    ]
    for method in summary:
        if method == control:
            continue
        ours = curves(method)
        paired = sorted(set(ours) & set(ctrl), key=int)
        seeds = [k for k in paired if ours[k][1] is not None]
        unplanned = [k for k in paired if ours[k][1] is None]
        never = f"no plans on seed {', '.join(unplanned)}" if unplanned else ""
        if not seeds:
            lines.append(f"| {method} | | {never or 'no paired seeds'} | | |")
            continue
        start = max(ours[k][1] for k in seeds)
        end = min(min(len(ours[k][0]), len(ctrl[k][0])) for k in seeds)
        for w in windows:
            cells, every = [], True
            for k in seeds:
                (m, first), c = ours[k], ctrl[k][0]
                n = min(len(m), len(c))
                above, equal, below = counts(window_means(m[first:n], w), window_means(c[first:n], w))
                every &= equal == below == 0 and above > 0
                cells.append(f"seed {k}: {above} / {equal} / {below}")
            if end > start:
                mean_m = np.mean([ours[k][0][start:end] for k in seeds], axis=0)
                mean_c = np.mean([ctrl[k][0][start:end] for k in seeds], axis=0)
                above, equal, below = counts(window_means(mean_m, w), window_means(mean_c, w))
                on_mean = f"{above} / {equal} / {below} (from epoch {start})"
                every_mean = equal == below == 0 and above > 0
            else:
                on_mean, every_mean = "no epoch in common", False
            verdict = f"each seed: {'yes' if every else 'no'}; the mean: {'yes' if every_mean else 'no'}"
            cells += [never] if never else []
            lines.append(f"| {method} | {w} | {'; '.join(cells)} | {on_mean} | {verdict} |")
    return "\n".join(lines)


def _reach_cell(values: list[float | None]) -> str:
    hit = [v for v in values if v is not None]
    if not hit:
        return f"not reached (0/{len(values)})"
    cell = f"{np.mean(hit):.0f} +- {np.std(hit):.0f}"
    return cell if len(hit) == len(values) else f"{cell} ({len(hit)}/{len(values)} seeds)"


def markdown_table(summary: dict) -> str:
    lines = [
        "| method | seeds | episodes | episodes to 0.5 | episodes to 0.9 | final success | env steps/s |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for method, s in summary.items():
        lo, hi = min(s["episodes_per_run"]), max(s["episodes_per_run"])
        episodes = f"{hi:.0f}" if lo == hi else f"{lo:.0f}-{hi:.0f}"
        lines.append(
            f"| {method} | {len(s['runs'])} | {episodes} | {_reach_cell(s['reach_0.5'])} | "
            f"{_reach_cell(s['reach_0.9'])} | {s['final_mean']:.2f} +- {s['final_std']:.2f} | "
            f"{s['steps_per_s_mean']:.0f} +- {s['steps_per_s_std']:.0f} |"
        )
    return "\n".join(lines)


def plot(summary: dict, path: Path, title: str, ylabel: str = "test success rate") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Left: test success, mean +- std over seeds. Right: the share of seeds at 0.9 by each episode count, which
    # needs no seed to be still running and so shows the speed to 0.9 where the mean curve has ended.
    fig, (ax, reached_ax) = plt.subplots(1, 2, figsize=(10.4, 4.2), dpi=120, gridspec_kw={"width_ratios": [3, 2]})
    for method, s in summary.items():
        # The mean and its band only while every seed is still running: once a seed has stopped
        # (early, at its success), a mean over the others would drop to the seeds that failed.
        n = int(np.sum(np.array(s["seeds_per_epoch"]) == len(s["runs"])))
        x = np.array(s["episodes"])
        m, sd = np.array(s["success_mean"])[:n], np.array(s["success_std"])[:n]
        (line,) = ax.plot(x[:n], m, label=f"{method} ({len(s['runs'])} seeds)")
        ax.fill_between(x[:n], np.clip(m - sd, 0, 1), np.clip(m + sd, 0, 1), alpha=0.2, color=line.get_color())
        for run in s.get("success_per_run", []):  # thin lines: a mean over 3 seeds can hide a seed that fails
            ax.plot(x[: len(run)], run, lw=0.6, alpha=0.45, color=line.get_color())
        reached_ax.step(x, share_of_seeds_reached(s, 0.9), where="post", color=line.get_color(), label=method)
    ax.set_xlabel("training episodes")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize="medium")
    ax.legend(loc="best")  # lower right hides the curves of runs that stay low (the ant mazes)
    reached_ax.set_xlabel("training episodes")
    reached_ax.set_ylabel("share of seeds that have reached 0.9")
    reached_ax.set_ylim(-0.02, 1.02)
    reached_ax.grid(alpha=0.3)
    reached_ax.set_title("seeds at 0.9 by then", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(
    summary: dict,
    out: Path,
    title: str,
    ylabel: str = "test success rate",
    budget_epochs: int | None = None,
    held_level: float | None = None,
    held_epochs: int = 3,
) -> None:
    """summary.json, curve.png and report.md: the table over seeds and, where there is a HER arm, each method
    paired with it by seed (episodes to 0.5 / 0.9, and the mean success over the budget; the budget and the stop
    rule as in paired_budget_means)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot(summary, out / "curve.png", title, ylabel)
    paired = paired_table(summary)
    if paired:
        means = paired_budget_means(
            summary, budget_epochs=budget_epochs, held_level=held_level, held_epochs=held_epochs
        )
        evaluations = paired_evaluations(summary, budget_epochs=budget_epochs)
        paired = f"\n\nPaired by seed against HER:\n\n{paired}\n\n{means}\n\n{evaluations}"
    (out / "report.md").write_text(f"## {title}\n\n{markdown_table(summary)}{paired}\n\n![curve](curve.png)\n")
