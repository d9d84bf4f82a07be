"""metrics.jsonl bookkeeping: rows being written are not read, and epochs a restart writes again are set
aside (kept whole beside the file) instead of being appended to a second time."""

import json

from agent_worker.metrics import read_metrics, set_aside_rows_from


def rows_text(epochs) -> str:
    return "".join(json.dumps({"epoch": e, "test_success": e / 10}) + "\n" for e in epochs)


def test_a_line_still_being_written_is_not_a_row(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text(rows_text([0, 1]) + '{"epoch": 2, "test_')
    assert [r["epoch"] for r in read_metrics(f)] == [0, 1]
    assert read_metrics(tmp_path / "absent.jsonl") == []


def test_rows_the_checkpoint_covers_stay_where_they_are(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text(rows_text([0, 1, 2]))
    assert set_aside_rows_from(f, 3) is None
    assert f.read_text() == rows_text([0, 1, 2])
    assert set_aside_rows_from(tmp_path / "absent.jsonl", 0) is None
    assert not (tmp_path / "absent.jsonl").exists()


def test_rows_past_the_checkpoint_are_set_aside_and_kept(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text(rows_text([0, 1, 2, 3]))
    aside = set_aside_rows_from(f, 2)  # a checkpoint of epoch 2: epochs 2 and 3 are run again
    assert aside == tmp_path / "metrics.superseded-1.jsonl"
    assert aside.read_text() == rows_text([0, 1, 2, 3])
    assert f.read_text() == rows_text([0, 1])


def test_with_no_checkpoint_every_row_is_set_aside_and_nothing_is_overwritten(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text(rows_text([0, 1]))
    first = set_aside_rows_from(f, 0)
    f.write_text(rows_text([0]))
    second = set_aside_rows_from(f, 0)
    assert (first.name, second.name) == ("metrics.superseded-1.jsonl", "metrics.superseded-2.jsonl")
    assert first.read_text() == rows_text([0, 1]) and second.read_text() == rows_text([0])
    assert f.read_text() == ""


def test_a_torn_last_line_is_set_aside_so_the_next_row_starts_a_line_of_its_own(tmp_path):
    f = tmp_path / "metrics.jsonl"
    f.write_text(rows_text([0, 1]) + '{"epoch": 2, "te')
    aside = set_aside_rows_from(f, 2)
    assert aside is not None and aside.read_text().endswith('{"epoch": 2, "te')
    assert f.read_text() == rows_text([0, 1])


def test_hp_run_prints_only_the_epochs_its_own_workers_wrote(tmp_path, capsys):
    """A run dir holding an earlier run's rows (its checkpoint gone, or older than them): hp-run showed them
    as this run's progress, next to this planner's status, and then skipped this run's epochs up to the
    last old one."""
    import time

    from launcher.hp_run import Fabric, Supervisor, parse_args

    sup = Supervisor(
        parse_args(["--workers", "1", "--independent", "--run-dir", str(tmp_path)]), tmp_path, Fabric("tcp/127.0.0.1:1")
    )
    worker_dir = tmp_path / "worker-0"
    worker_dir.mkdir()
    old = sup.started_at - 3600.0

    def row(epoch: int, when: float, success: float) -> str:
        return (
            json.dumps(
                {
                    "epoch": epoch,
                    "test_success": success,
                    "train_success": 0.0,
                    "episodes": 100 * (epoch + 1),
                    "env_steps_per_s": 90.0,
                    "time": when,
                }
            )
            + "\n"
        )

    (worker_dir / "metrics.jsonl").write_text(row(0, old, 0.11) + row(1, old, 0.22) + row(2, old, 0.33))
    sup.print_new_epochs()
    assert capsys.readouterr().out == ""
    # This run's workers set the old rows aside and write epoch 0 again, then 1.
    (worker_dir / "metrics.jsonl").write_text(row(0, time.time(), 0.44) + row(1, time.time(), 0.55))
    sup.print_new_epochs()
    out = capsys.readouterr().out.splitlines()
    assert [line.split("|")[0].strip() for line in out] == ["worker-0 epoch 1/50", "worker-0 epoch 2/50 (0 s left)"]
    assert "test 0.44" in out[0] and "test 0.55" in out[1]


def test_hp_run_says_epoch_n_of_m_and_the_time_left_and_redraws_the_curves_as_it_goes(tmp_path, capsys):
    import time

    from launcher.hp_run import CURVES_EVERY_EPOCHS, Fabric, Supervisor, resolve_run

    sup = Supervisor(
        resolve_run(
            ["--env", "FetchReach-v4", "--workers", "1", "--independent", "--epochs", "20", "--run-dir", str(tmp_path)]
        ),
        tmp_path,
        Fabric("tcp/127.0.0.1:1"),
    )
    (tmp_path / "worker-0").mkdir()
    start = time.time()

    def row(epoch: int) -> str:  # epochs 60 s apart on the wall clock, 50 s of it in the epoch itself
        return (
            json.dumps(
                {
                    "epoch": epoch,
                    "test_success": 0.1 * epoch,
                    "train_success": 0.0,
                    "episodes": 100 * (epoch + 1),
                    "env_steps_per_s": 90.0,
                    "epoch_time_s": 50.0,
                    "time": start + 60.0 * epoch,
                }
            )
            + "\n"
        )

    rows = [row(e) for e in range(CURVES_EVERY_EPOCHS + 1)]
    (tmp_path / "worker-0" / "metrics.jsonl").write_text(rows[0])
    sup.print_new_epochs()
    # One epoch seen: its own 50 s per epoch, 19 to go.
    assert capsys.readouterr().out.startswith("worker-0 epoch 1/20 (16 min left) | test 0.00")
    assert not (tmp_path / "learning_curves.png").exists()
    (tmp_path / "worker-0" / "metrics.jsonl").write_text("".join(rows[:CURVES_EVERY_EPOCHS]))
    sup.print_new_epochs()
    out = capsys.readouterr().out.splitlines()
    # From two epochs on, the wall clock between them: 60 s per epoch.
    assert [line.split(" | ")[0] for line in out] == [
        f"worker-0 epoch {e + 1}/20 ({60 * (19 - e) // 60} min left)" for e in range(1, CURVES_EVERY_EPOCHS)
    ]
    # The curves are drawn after every CURVES_EVERY_EPOCHS epochs, while the run goes, not only at its end.
    png = tmp_path / "learning_curves.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    drawn = png.stat().st_mtime_ns
    (tmp_path / "worker-0" / "metrics.jsonl").write_text("".join(rows))
    sup.print_new_epochs()
    assert png.stat().st_mtime_ns == drawn  # epoch 6 of 20: not yet drawn again
