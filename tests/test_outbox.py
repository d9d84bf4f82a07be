"""The durable outbox (protocol/outbox.py): episodes kept in files, a stream that outlives its process."""

from __future__ import annotations

import json
import logging
import os
import stat
import subprocess
import sys
import textwrap

import pytest

from protocol import outbox as ob
from protocol.outbox import Outbox, OutboxInUse


def payload(seq: int) -> bytes:
    return f"episode {seq} ".encode() * (1 + seq % 7)


def fill(box: Outbox, seqs) -> None:
    for s in seqs:
        box.append(s, payload(s))


def replayed(box: Outbox, from_seq: int = 0, max_count: int = 10_000) -> list[tuple[int, bytes]]:
    return box.read(box.select(from_seq, max_count))


def segments(directory) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(ob.SEGMENT_SUFFIX))


def test_appended_episodes_come_back_after_reopen_with_the_same_stream_and_next_seq(tmp_path):
    box = Outbox(tmp_path / "o", 100, owner="hp/T/w0")
    stream = box.stream
    assert box.next_seq == 0 and len(box) == 0
    fill(box, range(30))
    assert replayed(box, 25) == [(s, payload(s)) for s in range(25, 30)]
    assert [s for s, _ in replayed(box, 3, max_count=4)] == [3, 4, 5, 6]
    box.close()

    again = Outbox(tmp_path / "o", 100, owner="hp/T/w0")
    assert again.stream == stream and again.next_seq == 30  # the stream goes on, no seq skipped after a clean close
    assert replayed(again) == [(s, payload(s)) for s in range(30)]
    fill(again, range(30, 35))
    again.close()
    third = Outbox(tmp_path / "o", 100, owner="hp/T/w0")
    assert third.next_seq == 35 and [s for s, _ in replayed(third)] == list(range(35))
    third.close()


KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    from protocol.outbox import Outbox
    box = Outbox(sys.argv[1], 1000, owner="hp/T/w0")
    for s in range(int(sys.argv[2])):
        box.append(s, b"x%d" % s)
    print(box.stream, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # no close: no fsync, no state written at the end
""")


def test_a_sigkilled_writer_loses_nothing_and_its_successor_goes_on_at_the_next_seq(tmp_path):
    # 300 > one reservation (256): the reservation was renewed on the way, and the same boot skips none of it.
    out = subprocess.run(
        [sys.executable, "-c", KILLED_WRITER, str(tmp_path / "o"), "300"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == -9, out.stderr
    box = Outbox(tmp_path / "o", 1000, owner="hp/T/w0")
    assert box.stream == out.stdout.strip()
    assert box.next_seq == 300 and box.counters["skipped_seqs"] == 0
    assert replayed(box) == [(s, b"x%d" % s) for s in range(300)]
    box.close()


def test_after_a_reboot_the_stream_goes_on_past_its_reservation(tmp_path, monkeypatch):
    box = Outbox(tmp_path / "o", 1000)
    fill(box, range(10))
    # No close (the machine went down): the frames after the last fsync may be gone with it.
    box._lock_file.close()
    monkeypatch.setattr(ob, "_boot_id", lambda: "another-boot")
    again = Outbox(tmp_path / "o", 1000)
    assert [s for s, _ in replayed(again)] == list(range(10))
    assert again.next_seq == ob.SEQ_RESERVATION and again.counters["skipped_seqs"] == ob.SEQ_RESERVATION - 10
    again.close()


def test_the_outbox_keeps_the_last_capacity_episodes_and_deletes_whole_old_segments(tmp_path):
    box = Outbox(tmp_path / "o", 40, segment_episodes=10)
    fill(box, range(200))
    seqs = [s for s, _ in replayed(box)]
    assert seqs[-40:] == list(range(160, 200))  # at least the last `capacity`
    assert len(seqs) < 40 + 10  # at most one segment more
    names = segments(tmp_path / "o")
    assert len(names) <= 5 and int(names[0].removesuffix(ob.SEGMENT_SUFFIX)) == seqs[0]
    box.close()
    again = Outbox(tmp_path / "o", 40, segment_episodes=10)
    assert [s for s, _ in replayed(again)] == seqs and again.next_seq == 200
    again.close()


def test_a_torn_tail_is_truncated_with_a_log_line_and_the_stream_goes_on(tmp_path, caplog):
    box = Outbox(tmp_path / "o", 100)
    fill(box, range(5))
    box.close()
    (last,) = segments(tmp_path / "o")
    path = tmp_path / "o" / last
    whole = path.stat().st_size
    data = payload(5)
    frame = ob.FRAME.pack(len(data), ob._crc(5, data), 5) + data
    with open(path, "ab") as f:  # a crash mid-write: half of the next frame
        f.write(frame[: len(frame) // 2])
    with caplog.at_level(logging.WARNING, logger="hp.outbox"):
        again = Outbox(tmp_path / "o", 100)
    assert "torn frame" in caplog.text and again.counters["torn_tails"] == 1
    assert path.stat().st_size == whole
    assert [s for s, _ in replayed(again)] == list(range(5)) and again.next_seq == 5
    fill(again, range(5, 8))
    again.close()
    third = Outbox(tmp_path / "o", 100)
    assert replayed(third) == [(s, payload(s)) for s in range(8)] and third.counters["torn_tails"] == 0
    third.close()


def test_a_corrupt_frame_sets_its_segment_aside_and_keeps_the_frames_before_it(tmp_path, caplog):
    box = Outbox(tmp_path / "o", 100, segment_episodes=5)
    fill(box, range(12))  # segments of seqs 0-4, 5-9, 10-11
    box.close()
    middle = tmp_path / "o" / segments(tmp_path / "o")[1]
    raw = bytearray(middle.read_bytes())
    # The third frame's payload gets a flipped byte: frames 5 and 6 stay good, 7..9 follow the damage.
    pos = len(ob._header(box.stream))
    for _ in range(2):
        length, _crc, _seq = ob.FRAME.unpack_from(raw, pos)
        pos += ob.FRAME.size + length
    raw[pos + ob.FRAME.size + 1] ^= 0xFF
    middle.write_bytes(bytes(raw))
    with caplog.at_level(logging.ERROR, logger="hp.outbox"):
        again = Outbox(tmp_path / "o", 100, segment_episodes=5)
    assert "CRC does not match" in caplog.text and again.counters["set_aside"] == 1
    assert [s for s, _ in replayed(again)] == [0, 1, 2, 3, 4, 5, 6, 10, 11]
    assert again.next_seq == 12
    assert any(".corrupt-" in p.name for p in (tmp_path / "o").iterdir())
    # A frame that changes on disk after the open is not replayed either: logged and counted.
    kept = again.select(0, 100)
    first = tmp_path / "o" / segments(tmp_path / "o")[0]
    raw = bytearray(first.read_bytes())
    raw[-1] ^= 0xFF
    first.write_bytes(bytes(raw))
    assert [s for s, _ in again.read(kept)] == [0, 1, 2, 3, 5, 6, 10, 11] and again.counters["read_errors"] == 1
    again.close()


def test_foreign_and_unreadable_files_are_set_aside_never_a_crash(tmp_path, caplog):
    d = tmp_path / "o"
    box = Outbox(d, 100, owner="hp/T/w0")
    fill(box, range(3))
    box.close()
    (d / f"{7:020d}{ob.SEGMENT_SUFFIX}").write_bytes(b"not a segment at all")
    with caplog.at_level(logging.ERROR, logger="hp.outbox"):
        again = Outbox(d, 100, owner="hp/T/w0")
    assert "not an outbox segment" in caplog.text and again.counters["set_aside"] == 1
    assert [s for s, _ in replayed(again)] == [0, 1, 2] and again.next_seq == 3
    again.close()

    (d / ob.STATE_FILE).write_text("{ torn")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hp.outbox"):
        third = Outbox(d, 100, owner="hp/T/w0")
    assert "unusable" in caplog.text and third.stream == box.stream  # the segments say which stream it was
    assert [s for s, _ in replayed(third)] == [0, 1, 2]
    assert third.next_seq == 3 + ob.SEQ_RESERVATION  # no state: no seq that may have been used is used again
    third.close()

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hp.outbox"):
        other = Outbox(d, 100, owner="hp/T/w1")  # another worker's directory: its episodes are not w1's
    assert "belongs to" in caplog.text and other.stream != box.stream
    assert len(other) == 0 and other.next_seq == 0
    other.close()


def test_a_second_opener_is_refused_while_the_first_holds_the_outbox(tmp_path):
    d = tmp_path / "o"
    box = Outbox(d, 10)
    holder = textwrap.dedent("""
        import sys
        from protocol.outbox import Outbox, OutboxInUse
        try:
            Outbox(sys.argv[1], 10)
        except OutboxInUse as e:
            print("refused:", e)
    """)
    out = subprocess.run([sys.executable, "-c", holder, str(d)], capture_output=True, text=True, timeout=60)
    assert f"refused: outbox {d} is in use by another process (pid {os.getpid()})" in out.stdout, out.stderr
    with pytest.raises(OutboxInUse):
        Outbox(d, 10)  # a second one in this process too
    box.close()
    Outbox(d, 10).close()  # free again once closed


def test_the_directory_is_0700_and_its_files_0600(tmp_path):
    old = os.umask(0)  # even with a permissive umask
    try:
        box = Outbox(tmp_path / "o", 10, segment_episodes=2)
        fill(box, range(5))
        box.close()
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "o").stat().st_mode) == 0o700
    files = list((tmp_path / "o").iterdir())
    assert {p.name for p in files} >= {ob.STATE_FILE, ob.LOCK_FILE} and len(segments(tmp_path / "o")) >= 2
    assert {p.name: stat.S_IMODE(p.stat().st_mode) for p in files} == {p.name: 0o600 for p in files}
    assert json.loads((tmp_path / "o" / ob.STATE_FILE).read_text())["stream"] == box.stream


def test_a_disk_that_refuses_an_episode_keeps_it_in_memory_and_counts_it(tmp_path, monkeypatch):
    box = Outbox(tmp_path / "o", 100)
    fill(box, range(3))
    real = ob._write_all

    def full(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ob, "_write_all", full)
    box.append(3, payload(3))
    monkeypatch.setattr(ob, "_write_all", real)
    box.append(4, payload(4))
    assert box.counters["write_errors"] == 1
    assert replayed(box) == [(s, payload(s)) for s in range(5)]
    box.close()
    again = Outbox(tmp_path / "o", 100)  # on disk: all but the refused one; no half frame left behind
    assert [s for s, _ in replayed(again)] == [0, 1, 2, 4] and again.counters["torn_tails"] == 0
    assert again.next_seq == 5  # seq 3 was put: it is not used again, though not on disk
    again.close()
