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

    sup = Supervisor(parse_args(["--workers", "1", "--independent", "--run-dir", str(tmp_path)]), tmp_path,
                     Fabric("tcp/127.0.0.1:1"))
    worker_dir = tmp_path / "worker-0"
    worker_dir.mkdir()
    old = sup.started_at - 3600.0

    def row(epoch: int, when: float, success: float) -> str:
        return json.dumps({"epoch": epoch, "test_success": success, "train_success": 0.0, "episodes": 100 * (epoch + 1),
                           "env_steps_per_s": 90.0, "time": when}) + "\n"

    (worker_dir / "metrics.jsonl").write_text(row(0, old, 0.11) + row(1, old, 0.22) + row(2, old, 0.33))
    sup.print_new_epochs()
    assert capsys.readouterr().out == ""
    # This run's workers set the old rows aside and write epoch 0 again, then 1.
    (worker_dir / "metrics.jsonl").write_text(row(0, time.time(), 0.44) + row(1, time.time(), 0.55))
    sup.print_new_epochs()
    out = capsys.readouterr().out.splitlines()
    assert [line.split("|")[0].strip() for line in out] == ["worker-0 epoch   0", "worker-0 epoch   1"]
    assert "test 0.44" in out[0] and "test 0.55" in out[1]
