"""bench/curves.py: episodes-to-threshold and curves over seeds, including runs of different lengths."""

import dataclasses
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from curves import (  # noqa: E402
    aggregate_runs,
    markdown_table,
    mean_success_over_budget,
    paired_budget_means,
    paired_difference,
    paired_evaluations,
    paired_ratio,
    paired_table,
    seed_of,
    share_of_seeds_reached,
    write_report,
)


def write_run(path: Path, successes: list[float], per_epoch: int = 100) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [
        {"epoch": i, "episodes": (i + 1) * per_epoch, "test_success": s, "env_steps_per_s": 100.0}
        for i, s in enumerate(successes)
    ]
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return path


def test_runs_of_different_lengths_keep_their_own_figures(tmp_path):
    full = write_run(tmp_path / "a.jsonl", [0.0, 0.2, 0.6, 0.8, 0.9, 1.0])
    stopped = write_run(tmp_path / "b.jsonl", [0.1, 0.5, 0.9, 0.9])  # stopped once it had reached 0.9
    never = write_run(tmp_path / "c.jsonl", [0.0, 0.0, 0.1, 0.3, 0.4, 0.4])
    s = aggregate_runs({"her": [full, stopped, never]})["her"]
    assert s["reach_0.5"] == [300.0, 200.0, None]
    assert s["reach_0.9"] == [500.0, 300.0, None]
    assert s["seeds_per_epoch"] == [3, 3, 3, 3, 2, 2]
    assert s["success_mean"][4] == pytest.approx((0.9 + 0.4) / 2)
    assert s["final_mean"] == pytest.approx(((0.8 + 0.9 + 1.0) / 3 + (0.5 + 0.9 + 0.9) / 3 + (0.3 + 0.4 + 0.4) / 3) / 3)
    row = markdown_table({"her": s}).splitlines()[-1]
    assert "| 400-600 |" in row and "400 +- 100 (2/3 seeds)" in row


def test_mismatched_epoch_sizes_are_refused(tmp_path):
    a = write_run(tmp_path / "a.jsonl", [0.0, 0.5], per_epoch=100)
    b = write_run(tmp_path / "b.jsonl", [0.0, 0.5], per_epoch=20)
    with pytest.raises(ValueError, match="episode counts"):
        aggregate_runs({"her": [a, b]})


def test_a_run_longer_than_the_budget_counts_only_up_to_it(tmp_path):
    longer = write_run(tmp_path / "a.jsonl", [0.0, 0.0, 0.0, 1.0])  # carried on by an earlier, longer command
    budget = write_run(tmp_path / "b.jsonl", [0.0, 0.0, 0.5])
    s = aggregate_runs({"her": [longer, budget]}, max_epochs=3)["her"]
    assert s["episodes_per_run"] == [300.0, 300.0] and s["reach_0.9"] == [None, None]
    assert aggregate_runs({"her": [longer, budget]})["her"]["reach_0.9"] == [400.0, None]


def test_a_missing_metric_is_read_from_the_fallback_only_when_one_is_given(tmp_path):
    her = write_run(tmp_path / "her.jsonl", [0.0, 0.5])  # no test_success_direct: no planner
    with pytest.raises(KeyError):
        aggregate_runs({"her": [her]}, key="test_success_direct")
    s = aggregate_runs({"her": [her]}, key="test_success_direct", fallback_key="test_success")["her"]
    assert s["success_per_run"] == [[0.0, 0.5]]


def test_a_seed_stopped_at_its_success_still_counts_as_having_reached_it(tmp_path):
    stopped = write_run(tmp_path / "a.jsonl", [0.1, 0.9])  # stopped by the rule after epoch 2
    later = write_run(tmp_path / "b.jsonl", [0.0, 0.0, 0.5, 0.9])
    never = write_run(tmp_path / "c.jsonl", [0.0, 0.0, 0.0, 0.2])
    s = aggregate_runs({"hp": [stopped, later, never]})["hp"]
    assert share_of_seeds_reached(s, 0.9).tolist() == pytest.approx([0.0, 1 / 3, 1 / 3, 2 / 3])


def test_mean_over_the_budget_holds_a_run_stopped_at_its_success_and_waits_for_the_others():
    assert mean_success_over_budget([0.0, 0.5, 1.0, 0.5], 4, 0.9, 3) == pytest.approx(0.5)
    assert mean_success_over_budget([0.0, 0.5, 1.0, 0.5, 1.0], 4, 0.9, 3) == pytest.approx(0.5)  # budget only
    # Stopped by the rule after 3 epochs at >= 0.9: the 5 skipped epochs count at the level it kept.
    held = mean_success_over_budget([0.0, 0.9, 1.0, 1.0, 0.9], 10, 0.9, 3)
    assert held == pytest.approx((0.0 + 0.9 + 1.0 + 1.0 + 0.9 + 5 * (1.0 + 1.0 + 0.9) / 3) / 10)
    assert mean_success_over_budget([0.0, 0.2, 0.9, 0.9], 10, 0.9, 3) is None  # short, and not stopped by the rule
    assert mean_success_over_budget([1.0, 1.0, 1.0], 10, None, 3) is None  # no rule given: short runs wait
    assert mean_success_over_budget([1.0, 1.0], 10, 0.9, 3) is None


def test_methods_are_compared_pair_by_pair_on_the_seeds_both_ran(tmp_path):
    her = [
        write_run(tmp_path / "her" / f"seed{i}" / "metrics.jsonl", c)
        for i, c in enumerate(
            [
                [0.0, 0.2, 0.4, 0.6, 0.9, 0.9],  # seed 0: 0.9 at 500
                [0.0, 0.1, 0.2, 0.3, 0.4, 0.5],  # seed 1: never in 600
                [0.1, 0.2, 0.3, 0.5, 0.7, 0.9],  # seed 2: 0.9 at 600
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # seed 3: never, and HP neither
                [0.2, 0.5, 0.9, 0.9, 0.9, 0.9],
            ]
        )
    ]  # seed 4: 0.9 at 300
    hp = [
        write_run(tmp_path / "hp" / f"g2-s{i}" / "worker-0" / "metrics.jsonl", c)
        for i, c in enumerate(
            [
                [0.1, 0.5, 0.9, 0.9],  # seed 0: 0.9 at 300 (stopped there)
                [0.2, 0.5, 0.7, 0.9, 0.9, 0.9],  # seed 1: 0.9 at 400
                [0.0, 0.1, 0.2, 0.3, 0.4, 0.6],  # seed 2: never in 600
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # seed 3
                [0.1, 0.2],  # seed 4: still running (200 of the 600 episodes, not there yet)
                [0.9, 0.9, 0.9],
            ]
        )
    ]  # seed 5: no HER run to pair it with
    summary = aggregate_runs({"her": her, "hp": hp})
    assert [seed_of(r) for r in summary["hp"]["runs"]] == ["0", "1", "2", "3", "4", "5"]
    r = paired_ratio(summary, "hp", "her", 0.9, budget=600)
    # seed 3: neither reached; seed 4: HP's run unfinished, says nothing yet; seed 5: unpaired
    assert r["seeds"] == ["0", "1", "2"] and r["neither"] == 1 and r["unfinished"] == 1
    assert paired_ratio(summary, "hp", "her", 0.9)["seeds"] == ["0", "1", "2", "4"]  # no budget: 200 is a bound
    assert r["method"] == [300.0, 400.0, 600.0] and r["control"] == [500.0, 600.0, 600.0]
    assert r["method_reached"] == [True, True, False] and r["control_reached"] == [True, False, True]
    assert r["ratio"] == pytest.approx(1300 / 1700)
    lo, hi = r["ci95"]
    # The resamples of 3 pairs: the extremes are seed 0 alone (0.6) and seed 2 alone (1.0).
    assert 0.6 <= lo < r["ratio"] < hi <= 1.0
    row = [line for line in paired_table(summary).splitlines() if line.startswith("| hp | 0.9 |")][0]
    assert "seed 1: 400 / >600" in row and "seed 2: >600 / 600" in row
    assert "(+1 where neither reached it) (+1 unfinished)" in row  # the budget: the longest run, 600
    assert paired_table({"hp": summary["hp"]}) == ""  # nothing to pair against


def test_the_paired_difference_resamples_seeds_together():
    d = paired_difference([0.6, 0.3, 0.6], [0.5, 0.2, 0.7])  # differences +0.1, +0.1, -0.1
    assert d["mean"] == pytest.approx(0.1 / 3) and (d["ahead"], d["behind"]) == (2, 1)
    # A resample of the one seed behind, 3 times over, has probability 1/27 > 2.5 %: the interval reaches it.
    assert d["ci95"] == pytest.approx([-0.1, 0.1])
    # Paired, a constant lead has no spread at all, however far apart the seeds are.
    assert paired_difference([0.9, 0.2, 0.5], [0.8, 0.1, 0.4])["ci95"] == pytest.approx([0.1, 0.1])
    with pytest.raises(ValueError):
        paired_difference([], [])


def test_the_mean_over_the_budget_is_paired_by_seed_in_the_report(tmp_path):
    her = [
        write_run(tmp_path / "her" / f"seed{i}" / "metrics.jsonl", c)
        for i, c in enumerate([[0.0, 0.2, 0.4, 0.6], [0.0, 0.0, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1]])
    ]
    hp = [
        write_run(tmp_path / "hp" / f"seed{i}" / "metrics.jsonl", c)
        for i, c in enumerate(
            [
                [0.2, 0.4, 0.6, 0.8],  # seed 0: +0.2 a seed over HER's 0.3
                [0.5, 0.9, 0.9],  # seed 1: stopped by the rule (0.9 for 2 epochs), held there: 0.8 against 0.1
                [0.3],  # seed 2: still running, no figure yet
                [0.9, 0.9, 0.9, 0.9],
            ]
        )
    ]  # seed 3: no HER run
    summary = aggregate_runs({"her": her, "hp": hp})
    table = paired_budget_means(summary, budget_epochs=4, held_level=0.9, held_epochs=2)
    row = [line for line in table.splitlines() if line.startswith("| hp |")][0]
    assert row.startswith("| hp | 2 (+1 unfinished) | seed 0: 0.500 / 0.300; seed 1: 0.800 / 0.100 | +0.450 |"), row
    assert "| +0.200 to +0.700 | 2 / 0 |" in row  # the resamples: seed 0 twice, seed 1 twice
    # Without a rule, seed 1's short run has no figure either.
    assert "| hp | 1 (+2 unfinished) |" in paired_budget_means(summary, budget_epochs=4)
    write_report(summary, tmp_path / "report", "t", budget_epochs=4, held_level=0.9, held_epochs=2)
    assert row in (tmp_path / "report" / "report.md").read_text()
    assert paired_budget_means({"hp": summary["hp"]}) == ""


def write_planned_run(path: Path, successes: list[float], plans_from: int | None) -> Path:
    """A run's metrics whose training episodes had plans from epoch ``plans_from`` on (None: never)."""
    write_run(path, successes)
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    for i, row in enumerate(rows):
        row["plan_share"] = 1.0 if plans_from is not None and i >= plans_from else 0.0
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return path


def test_each_evaluation_after_the_plans_start_is_compared_with_her_per_seed_and_on_the_mean(tmp_path):
    her = [
        write_run(tmp_path / "her" / f"seed{i}" / "metrics.jsonl", c)
        for i, c in enumerate([[0.0, 0.0, 0.1, 0.0, 0.2, 0.1], [0.0] * 6, [0.0] * 6])
    ]
    hp = [
        write_planned_run(tmp_path / "hp" / "seed0" / "metrics.jsonl", [0.5, 0.0, 0.2, 0.1, 0.1, 0.3], plans_from=1),
        write_planned_run(tmp_path / "hp" / "seed1" / "metrics.jsonl", [0.1, 0.2, 0.3, 0.3, 0.4, 0.5], plans_from=0),
        write_planned_run(tmp_path / "hp" / "seed2" / "metrics.jsonl", [0.9] * 6, plans_from=None),
    ]  # never planned
    summary = aggregate_runs({"her": her, "hp": hp})
    assert summary["hp"]["plans_from_epoch"] == [1, 0, None] and summary["her"]["plans_from_epoch"] == [None] * 3
    rows = [line for line in paired_evaluations(summary, windows=(1, 2)).splitlines() if line.startswith("| hp |")]
    # Seed 0 from epoch 1 (its 0.5 before the plans is not counted): tie, above, above, below, above. The mean over
    # seeds 0 and 1 from epoch 1: 0.1, 0.25, 0.2, 0.25, 0.4 against 0, 0.05, 0, 0.1, 0.05. Seed 2 never planned.
    assert rows[0] == (
        "| hp | 1 | seed 0: 3 / 1 / 1; seed 1: 6 / 0 / 0; no plans on seed 2 | 5 / 0 / 0 (from epoch 1) | "
        "each seed: no; the mean: yes |"
    ), rows[0]
    # Windows of 2 (a last, incomplete window dropped): seed 0 0.1, 0.1 against 0.05, 0.1.
    assert rows[1] == (
        "| hp | 2 | seed 0: 1 / 1 / 0; seed 1: 3 / 0 / 0; no plans on seed 2 | 2 / 0 / 0 (from epoch 1) | "
        "each seed: no; the mean: yes |"
    ), rows[1]
    assert paired_evaluations({"hp": summary["hp"]}) == ""
    only_unplanned = aggregate_runs({"her": her[2:], "hp": hp[2:]})
    assert "| hp | | no plans on seed 2 | | |" in paired_evaluations(only_unplanned)
    write_report(summary, tmp_path / "report", "t")
    assert "from the first epoch with plans" in (tmp_path / "report" / "report.md").read_text()


def write_group_run(run_dir: Path, successes: list[float], group: int = 2, plans_from: int | None = None) -> None:
    path = run_dir / "worker-0" / "metrics.jsonl"
    path.parent.mkdir(parents=True)
    rows = [
        {
            "epoch": i,
            "group_episodes": (i + 1) * 100 * group,
            "group_test_success": s,
            "wall_time_s": 60.0 * (i + 1),
            "sync_share": 0.2,
            "group_env_steps_per_s": 200.0,
            "plan_share": 0.0 if plans_from is None or i < plans_from else 1.0,
        }
        for i, s in enumerate(successes)
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_a_group_benchmark_pairs_each_seed_with_the_control_run_of_the_last_folder_holding_it(tmp_path):
    import bench_group

    hp, her_old, her_rerun = tmp_path / "hp", tmp_path / "her", tmp_path / "her-rerun"
    write_group_run(hp / "g2-s0", [0.5, 0.9, 0.9, 0.9])  # stopped by the rule at 800 episodes
    (hp / "g2-s0" / bench_group.STOPPED).write_text("{}")
    write_group_run(hp / "g2-s1", [0.1, 0.5, 0.6, 0.9, 0.9])
    write_group_run(her_old / "g2-s0", [0.1, 0.2, 0.5, 0.5, 0.9])
    write_group_run(her_old / "g2-s1", [0.0, 0.0, 0.0, 0.0, 0.0])  # superseded by the re-run below
    write_group_run(her_rerun / "g2-s1", [0.1, 0.2, 0.3, 0.5, 0.5])
    args = bench_group.Args(
        seeds=[0, 1],
        groups=[2],
        total_episodes=1000,
        lone_runs=None,
        planner="on",
        out=hp,
        compare_with=[her_old, her_rerun],
    )
    assert bench_group.control_runs(args.compare_with, 2, [0, 1]) == {0: her_old / "g2-s0", 1: her_rerun / "g2-s1"}
    text = bench_group.report(args, hp)
    assert "seed 0: 400 / 1000" in text and "seed 1: 800 / >1000" in text  # to 0.9: HP / HER, s1 from the re-run
    # Over the budget's 5 epochs: seed 0's HP run held at 0.9 for the epoch it skipped.
    assert "| 0 | 0.820 | 0.440 | +0.380 |" in text
    assert "| 1 | 0.600 | 0.320 | +0.280 |" in text
    assert (
        "| mean over 2 | 0.710 | 0.380 | +0.330 (95 % bootstrap interval +0.280 to +0.380; ahead on 2, behind on 0) |"
        in text
    )
    # A group size the control never ran has nothing to pair: the report says so by leaving the pairing out.
    write_group_run(hp / "g3-s0", [0.5, 0.9], group=3)
    args.groups = [2, 3]
    assert "Group of 3" not in bench_group.report(args, hp)


def test_a_group_run_carried_on_past_the_budget_is_read_to_the_budget_alone(tmp_path):
    """A run resumed to a larger budget is paired, under the smaller budget's command, with runs that stopped
    there: its 0.9 after the budget is not a crossing, and its budget mean counts the budget's epochs only."""
    import bench_group

    hp, her = tmp_path / "hp", tmp_path / "her"
    write_group_run(hp / "g2-s0", [0.1, 0.2, 0.3, 0.4, 0.5, 0.9, 0.9])  # 1,400 episodes, 0.9 from 1,200 on
    write_group_run(her / "g2-s0", [0.1, 0.2, 0.5, 0.5, 0.6])
    args = bench_group.Args(
        seeds=[0], groups=[2], total_episodes=1000, lone_runs=None, planner="on", out=hp, compare_with=[her]
    )
    text = bench_group.report(args, hp)
    assert "| 2 | 0 | 1,000 | 1,000 | not reached | not reached | 0.40 |" in text
    assert "seed 0: 1000 / 600" in text and "0.9 | 0 (neither reached it on 1)" in text
    assert "| 0 | 0.300 | 0.380 | -0.080 |" in text
    # The larger budget reads the whole run; reported elsewhere, it leaves the folder's own report as it was.
    args.total_episodes, args.report_dir = 1400, tmp_path / "report-1400"
    assert "| 2 | 0 | 1,400 | 1,000 | 1,200 |" in bench_group.report(args, hp)
    assert (hp / "report.md").read_text() == text
    assert "| 2 | 0 | 1,400 | 1,000 | 1,200 |" in (args.report_dir / "report.md").read_text()
    assert (args.report_dir / "paired-g2.png").exists() and (args.report_dir / "summary.json").exists()


def test_a_method_s_seeds_are_read_from_several_folders_its_own_first(tmp_path):
    """Seed 0 carried on in its old folder, seeds 1-2 run from 0 in a new one: the new folder's report reads seed 0
    from the old, says so in its row, and pairs all three; a seed both hold is read from --out."""
    import bench_group

    old, new, her = tmp_path / "hp-old", tmp_path / "hp-new", tmp_path / "her"
    write_group_run(old / "g2-s0", [0.1, 0.5, 0.9])
    write_group_run(old / "g2-s1", [0.0, 0.0, 0.0])  # the 3-epoch run superseded by the new folder's
    write_group_run(new / "g2-s1", [0.2, 0.5, 0.5])
    write_group_run(new / "g2-s2", [0.0, 0.1, 0.2])
    for seed in (0, 1, 2):
        write_group_run(her / f"g2-s{seed}", [0.1, 0.1, 0.1])
    args = bench_group.Args(
        seeds=[0, 1, 2], groups=[2], total_episodes=600, lone_runs=None, planner="on", out=new, compare_with=[her]
    )
    assert bench_group.method_runs(args, new, 2) == {1: new / "g2-s1", 2: new / "g2-s2"}
    assert "| 0 |" not in bench_group.report(args, new)  # without the option seed 0 is simply absent
    args.runs_also_in = [old]
    assert bench_group.method_runs(args, new, 2) == {0: old / "g2-s0", 1: new / "g2-s1", 2: new / "g2-s2"}
    text = bench_group.report(args, new)
    assert f"| 2 | 0 (in {old}) | 600 | 400 | 600 |" in text and "| 2 | 1 | 600 | 400 | not reached |" in text
    assert "| 0 | 0.500 | 0.100 | +0.400 |" in text and "| 1 | 0.400 | 0.100 | +0.300 |" in text
    assert "| 2 | 0.100 | 0.100 | +0.000 |" in text and "| mean over 3 |" in text


def test_a_planned_group_run_is_compared_with_the_control_at_each_evaluation_after_its_plans_start(tmp_path):
    """The U target's measure in a group report: seed 0 plans from epoch 1, so its lead in epoch 0 does not count;
    a method without plans (HER+EBP against HER) gets no such table."""
    import bench_group

    hp, her, ebp = tmp_path / "hp", tmp_path / "her", tmp_path / "ebp"
    write_group_run(hp / "g2-s0", [0.5, 0.0, 0.2, 0.3], plans_from=1)
    write_group_run(hp / "g2-s1", [0.1, 0.2, 0.1, 0.4], plans_from=0)
    write_group_run(her / "g2-s0", [0.0, 0.0, 0.1, 0.1])
    write_group_run(her / "g2-s1", [0.0, 0.1, 0.1, 0.5])
    write_group_run(ebp / "g2-s0", [0.0, 0.0, 0.1, 0.2])
    args = bench_group.Args(
        seeds=[0, 1],
        groups=[2],
        total_episodes=800,
        lone_runs=None,
        planner="on",
        out=hp,
        compare_with=[her],
        label="hp",
        control_label="her",
    )
    rows = [line for line in bench_group.report(args, hp).splitlines() if line.startswith("| hp | 1 |")]
    # Seed 0 from epoch 1: tie, above, above. Seed 1: above, above, equal, below. Mean from epoch 1: 0.1, 0.15,
    # 0.35 against 0.05, 0.1, 0.3.
    assert rows == [
        "| hp | 1 | seed 0: 2 / 1 / 0; seed 1: 2 / 1 / 1 | 3 / 0 / 0 (from epoch 1) | each seed: no; the mean: yes |"
    ], rows
    args = bench_group.Args(
        seeds=[0], groups=[2], total_episodes=800, lone_runs=None, planner="off", out=ebp, compare_with=[her]
    )
    text = bench_group.report(args, ebp)
    assert "| mean over 1 |" in text and "from the first epoch with plans" not in text


def test_window_means_average_each_window_per_seed_and_over_seeds(tmp_path):
    """Two windows of 2 epochs (a fifth epoch, an incomplete window, left out); subgoals only for the method that
    reports them."""
    import window_means

    def rows(test, train, subgoals=None):
        out = [
            {"group_episodes": 200 * (i + 1), "group_test_success": t, "train_success": r}
            for i, (t, r) in enumerate(zip(test, train))
        ]
        for r, s in zip(out, subgoals or []):
            r["subgoals_reached"] = s
        return out

    runs = {
        "her": [rows([0.0, 0.2, 0.0, 0.0, 0.9], [0.1] * 5), rows([0.0, 0.0, 0.2, 0.2, 0.9], [0.3] * 5)],
        "hp": [
            rows([0.2, 0.4, 0.6, 0.6, 0.9], [0.2] * 5, [1, 2, 3, 3, 4]),
            rows([0.0, 0.0, 0.2, 0.4, 0.9], [0.4] * 5, [1, 1, 2, 2, 4]),
        ],
    }
    lines = window_means.window_table(runs, 2).splitlines()
    assert lines[0] == (
        "| episodes | her: test, mean of 2 seeds (per seed) | her: train | hp: test, mean of 2 seeds "
        "(per seed) | hp: train | hp: subgoals passed |"
    )
    assert lines[2:] == [
        "| 1-400 | 0.050 (0.100, 0.000) | 0.200 | 0.150 (0.300, 0.000) | 0.300 | 1.25 |",
        "| 401-800 | 0.100 (0.000, 0.200) | 0.200 | 0.450 (0.600, 0.300) | 0.300 | 2.50 |",
    ]


def test_a_planned_group_run_keeps_planner_snapshots_beside_the_users_planner_flags(tmp_path):
    """The subgoal figures need planner snapshots; before, a planned group run kept none unless asked, and they
    were copied by hand. A HER run has no planner, so no planner flags."""
    import bench_group

    from launcher.hp_run import parse_args

    args = bench_group.Args(
        env="AntMazeU-v5",
        groups=[2],
        seeds=[0],
        total_episodes=400,
        lone_runs=None,
        planner="on",
        run_args=["--strategy route --planner-args=--rho-weighting"],
    )
    cmd = bench_group.run_command(args, 2, 0, tmp_path / "g2-s0")
    assert cmd[:3] == [sys.executable, "-m", "launcher"]
    c = parse_args(cmd[3:])
    assert c.run.planner_args == "--keep-snapshots --checkpoint-every 2000 --rho-weighting"
    assert (c.worker.config.epochs, c.run.workers, c.planner.config.planner.strategy.value, c.run.worker_args) == (
        2,
        2,
        "route",
        "--test-episodes 25 --no-tensorboard",
    )
    her = parse_args(bench_group.run_command(dataclasses.replace(args, planner="off", run_args=[]), 2, 0, tmp_path)[3:])
    assert her.run.planner_args == ""


def test_a_seed_run_on_its_own_leaves_the_report_covering_the_seeds_named_for_it(tmp_path):
    """--seeds names the runs to make, --report-seeds those the report covers: adding seed 1 to a folder that holds
    seed 0 must not shrink the folder's report, and its pairing, to seed 1."""
    import bench_group

    hp, her = tmp_path / "hp", tmp_path / "her"
    for folder in (hp, her):
        write_group_run(folder / "g2-s0", [0.5, 0.9, 0.9])
        write_group_run(folder / "g2-s1", [0.1, 0.2, 0.5])
    args = bench_group.Args(
        seeds=[1],
        groups=[2],
        total_episodes=600,
        lone_runs=None,
        planner="on",
        out=hp,
        compare_with=[her],
        aggregate_only=True,
    )
    alone = bench_group.report(args, hp)
    assert "| 2 | 1 |" in alone and "| 2 | 0 |" not in alone and "seed 0:" not in alone
    args.report_seeds = [0, 1]
    both = bench_group.report(args, hp)
    assert "| 2 | 0 |" in both and "| 2 | 1 |" in both
    assert "seed 0: 400 / 400" in both and "seed 1: 600 / 600" in both
    assert (hp / "report.md").read_text() == both
