"""bench/results_summary.py: the headline table of docs/results.md is the one the committed runs give."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import results_summary  # noqa: E402
from results_summary import BEGIN, END, Args, Row, main, markdown, row_figures  # noqa: E402


def write_group_run(run_dir: Path, successes: list[float]) -> None:
    path = run_dir / "worker-0" / "metrics.jsonl"
    path.parent.mkdir(parents=True)
    rows = [
        {
            "epoch": i,
            "group_episodes": (i + 1) * 200,
            "group_test_success": s,
            "wall_time_s": 60.0 * (i + 1),
            "sync_share": 0.2,
            "group_env_steps_per_s": 200.0,
        }
        for i, s in enumerate(successes)
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_the_table_in_docs_results_md_is_the_one_the_committed_runs_give(capsys):
    assert main(Args(check=True)) == 0, capsys.readouterr().out


def test_every_row_pairs_every_seed_it_names():
    for row in results_summary.ROWS:
        assert row_figures(row, results_summary.ROOT / "results")["seeds"] == list(row.seeds), row


def test_a_table_that_differs_from_the_data_fails_the_check(tmp_path):
    doc = tmp_path / "results.md"
    real = (results_summary.ROOT / "docs" / "results.md").read_text()
    doc.write_text(
        real.replace("| FetchPush-v4 | HP time-sample | 0, 1, 2, 3, 4 |", "| FetchPush-v4 | HP time-sample | 0, 1, 2 |")
    )
    assert doc.read_text() != real
    assert main(Args(doc=doc, check=True)) == 1
    assert main(Args(doc=doc)) == 0
    assert doc.read_text() == real


def test_a_row_pairs_each_seed_with_her_and_takes_a_seed_from_the_last_folder_holding_it(tmp_path):
    write_group_run(tmp_path / "hp" / "g2-s0", [0.0, 0.0, 0.0, 0.0, 0.0])  # replaced by the re-run below
    write_group_run(tmp_path / "hp-rerun" / "g2-s0", [0.1, 0.5, 0.9, 1.0, 1.0])
    write_group_run(tmp_path / "hp" / "g2-s1", [0.1, 0.3, 0.5, 0.9, 0.9])
    write_group_run(tmp_path / "her" / "g2-s0", [0.0, 0.1, 0.3, 0.9, 0.9])
    write_group_run(tmp_path / "her" / "g2-s1", [0.0, 0.1, 0.2, 0.3, 0.4])
    row = Row("FetchPush-v4", "HP", ("hp", "hp-rerun"), "HER", ("her",), (0, 1), 1_000, "fetchpush")
    f = row_figures(row, tmp_path)
    assert f["seeds"] == [0, 1] and f["budget"] == 1_000
    assert f["reached"] == {"method": 2, "control": 1}
    # to 0.9: HP 600 + 800 episodes, HER 800 + the 1,000 it ran without reaching it
    assert f["ratio"]["ratio"] == (600 + 800) / (800 + 1_000)
    assert abs(f["mean"]["method"] - (0.70 + 0.54) / 2) < 1e-9 and abs(f["mean"]["control"] - (0.44 + 0.20) / 2) < 1e-9
    assert f["difference"]["ahead"] == 2
    table = markdown(tmp_path, (row,))
    assert "| FetchPush-v4 | HP | 0, 1 | 1,000 | 2 / 1 of 2 | 0.78 x" in table and "(a bound)" in table


def test_the_table_is_written_between_the_markers_and_nothing_else_changes(tmp_path):
    doc = tmp_path / "page.md"
    doc.write_text(f"# Title\n\nbefore\n{BEGIN}\nold table\n{END}\nafter\n")
    write_group_run(tmp_path / "runs" / "hp" / "g2-s0", [0.5, 0.9, 0.9, 0.9, 0.9])
    write_group_run(tmp_path / "runs" / "her" / "g2-s0", [0.1, 0.2, 0.5, 0.9, 0.9])
    row = Row("FetchPush-v4", "HP", ("hp",), "HER", ("her",), (0,), 1_000, "fetchpush")
    text = results_summary.replace_between_markers(doc.read_text(), markdown(tmp_path / "runs", (row,)))
    assert text.startswith("# Title\n\nbefore\n" + BEGIN + "\n| task |") and text.endswith(f"|\n{END}\nafter\n")
    assert "old table" not in text


def test_the_readme_results_rows_are_the_ones_the_committed_runs_give():
    generated = {}
    for line in markdown(results_summary.ROOT / "results").splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        task, method, seeds, budget, _, to_09, mean, diff = cells[:8]
        generated[(task, method)] = [str(len(seeds.split(","))), budget, to_09, mean, diff]
    readme = (results_summary.ROOT / "README.md").read_text()
    rows = [
        line for line in readme[readme.index("## Results") :].splitlines() if line.startswith("| ") and "-v" in line
    ]
    assert rows, "README.md has no results table"
    for line in rows:
        task, method, *figures = [c.strip() for c in line.strip("|").split("|")]
        assert figures == generated[(task, method)], (line, generated.get((task, method)))
