"""A worker's durable outbox: the encoded episodes its PlannerClient published, kept in files, so that a worker
restarted after a crash or a lost training group (exit 3) continues the same stream and still answers the
planner's replays of what it published before (PROTOCOL.md, "Delivery guarantee"; docs/faults.md).

The directory (mode 0700, its files 0600; one process at a time, by an exclusive lock on ``outbox.lock``):

    outbox.json       the stream id, its owner (prefix/task/worker id), the seq reservation, the boot it was written in
    <first seq>.seg   append-only segments: a header (MAGIC, the stream id), then one frame per episode:
                      <u32 payload length><u32 CRC32 of seq and payload><u64 seq><payload: the encoded episode>

Bounded to the last ``capacity`` episodes (plus at most one segment, capacity / 8) by deleting whole old
segments. On open, a torn tail (a frame cut short by a crash mid-write) is truncated, and a corrupt or foreign
file is renamed aside (``<name>.corrupt-<unix time>``, ``.foreign-``), each with a log line: never a crash.

Pure python (no Zenoh, no numpy): the client imports it, and a tool can read an outbox with it.
"""

from __future__ import annotations

import bisect
import contextlib
import fcntl
import json
import logging
import os
import secrets
import struct
import threading
import time
import zlib
from collections import deque
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("hp.outbox")

MAGIC = b"HPOUTBX1"
FORMAT = 1
FRAME = struct.Struct("<IIQ")  # payload length, CRC32 of (seq, payload), seq
SEQ = struct.Struct("<Q")
STATE_FILE = "outbox.json"
LOCK_FILE = "outbox.lock"
SEGMENT_SUFFIX = ".seg"
# How often appended frames are fsynced at most (and always at close). Each episode is written and flushed to
# the kernel at once: that survives the death of the process (SIGKILL, the OOM killer, exit 3 after a lost
# group), which is what the outbox is for. Only a crash of the machine loses the kernel's unwritten pages, and an
# fsync per episode would put a disk round trip (milliseconds, more on network disks) on the rollout thread for
# every episode; this bounds what a machine crash can take to the last few seconds.
SYNC_INTERVAL_S = 2.0
# Seqs are reserved this many at a time in outbox.json (fsynced before any is used): after a machine crash the
# frames appended since the last fsync may be gone, and the stream then goes on after the reservation, so that
# no seq the planner may already have seen is used again for another episode (it would be dropped as a duplicate).
SEQ_RESERVATION = 256


class OutboxInUse(RuntimeError):
    """Another process holds this outbox (two writers would interleave one stream's seqs)."""


@dataclass(frozen=True, slots=True)
class Entry:
    """Where one kept episode is: a frame in a segment, or in memory (`data`) for one the disk refused."""

    seq: int
    segment: Path | None
    offset: int  # of the payload in the segment
    length: int
    crc: int
    data: bytes | None = None


@dataclass(slots=True)
class _Segment:
    first_seq: int
    path: Path
    count: int  # frames
    size: int  # bytes, header included


def _boot_id() -> str:
    """This boot of the machine ('' where unknown): the same boot means the kernel kept every page written."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _crc(seq: int, data: bytes) -> int:
    return zlib.crc32(data, zlib.crc32(SEQ.pack(seq)))


def _header(stream: str) -> bytes:
    raw = stream.encode("ascii")
    return MAGIC + bytes([len(raw)]) + raw


def _scan(
    data: bytes, start: int, last_seq: int, max_frame_bytes: int
) -> tuple[list[tuple[int, int, int, int]], int, str | None, int]:
    """The whole frames of a segment's bytes from `start` on, as (seq, payload offset, length, crc), up to the
    first damage; then the end of the last good frame, what is wrong after it (None: nothing; "torn": a frame
    the end of the data cuts short or a damaged last frame, as a crash mid-write leaves it) and where."""
    pos = good_end = start
    found: list[tuple[int, int, int, int]] = []
    problem = None
    while pos < len(data):
        if len(data) - pos < FRAME.size:
            problem = "torn"
            break
        length, crc, seq = FRAME.unpack_from(data, pos)
        end = pos + FRAME.size + length
        if end > len(data):
            problem = "torn"
            break
        if length > max_frame_bytes:
            problem = f"a frame of {length} bytes"
        elif _crc(seq, data[pos + FRAME.size : end]) != crc:
            problem = "a frame whose CRC does not match"
        elif seq <= last_seq:
            problem = f"seq {seq} after seq {last_seq}"
        if problem is not None:
            if end == len(data):  # the last frame, damaged: a tail the crash left half written
                problem = "torn"
            break
        found.append((seq, pos + FRAME.size, length, crc))
        last_seq = seq
        pos = good_end = end
    return found, good_end, problem, pos


def peek(directory: str | Path) -> tuple[str | None, list[int]]:
    """(stream, the seqs of the whole frames on disk) of an outbox, read only: no lock taken (its writer may be
    appending), nothing truncated or moved. For tools and tests; (None, []) where there is no outbox."""
    directory = Path(directory)
    try:
        stream = json.loads((directory / STATE_FILE).read_text())["stream"]
    except (OSError, ValueError, KeyError, TypeError):
        return None, []
    seqs: list[int] = []
    names = [p for p in directory.glob(f"*{SEGMENT_SUFFIX}") if p.name[: -len(SEGMENT_SUFFIX)].isdigit()]
    for p in sorted(names, key=lambda p: int(p.name[: -len(SEGMENT_SUFFIX)])):
        try:
            data = p.read_bytes()
        except FileNotFoundError:  # deleted (evicted) meanwhile
            continue
        head = Outbox._parse_header(data)
        if head is None or head[0] != stream:
            continue
        found, _, _, _ = _scan(data, head[1], seqs[-1] if seqs else -1, 1 << 30)
        seqs += [f[0] for f in found]
    return stream, seqs


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


class Outbox:
    """The episodes of one stream, on disk. `append` (in seq order), `select` + `read` for replays, `close`.

    Thread-safe: `append` and `select` take the outbox's lock; `read` needs none (a segment deleted meanwhile
    was evicted: its episodes are skipped)."""

    def __init__(
        self,
        directory: str | Path,
        capacity: int,
        *,
        owner: str = "",
        max_frame_bytes: int = 1 << 20,
        segment_episodes: int | None = None,
        sync_interval_s: float = SYNC_INTERVAL_S,
    ) -> None:
        self.directory = Path(directory)
        self.capacity = max(1, int(capacity))
        self.segment_episodes = max(1, int(segment_episodes or -(-self.capacity // 8)))
        self.owner = owner
        self.max_frame_bytes = int(max_frame_bytes)
        self.sync_interval_s = float(sync_interval_s)
        self.counters = {"torn_tails": 0, "set_aside": 0, "write_errors": 0, "read_errors": 0, "skipped_seqs": 0}
        self._lock = threading.Lock()
        self._entries: deque[Entry] = deque()
        self._segments: list[_Segment] = []
        self._fd: int | None = None  # the segment being appended to (this process's own, made lazily)
        self._last_sync = time.monotonic()
        self._closed = False
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.chmod(self.directory, 0o700)
        self._lock_file = self._take_lock()
        try:
            self._load()
        except BaseException:
            self._lock_file.close()
            raise

    # ------------------------------------------------------------ open
    def _take_lock(self):
        fd = os.open(self.directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o600)
        f = os.fdopen(fd, "r+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = f.read().strip() or "?"
            f.close()
            raise OutboxInUse(
                f"outbox {self.directory} is in use by another process (pid {holder}); each worker needs its own "
                f"(its own run directory)"
            ) from None
        f.seek(0)
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        return f

    def _set_aside(self, path: Path, why: str) -> Path:
        dest = path.with_name(f"{path.name}.{why}-{int(time.time())}")
        n = 1
        while dest.exists():
            n += 1
            dest = path.with_name(f"{path.name}.{why}-{int(time.time())}-{n}")
        os.replace(path, dest)
        self.counters["set_aside"] += 1
        return dest

    def _read_state(self) -> dict | None:
        path = self.directory / STATE_FILE
        if not path.exists():
            return None
        try:
            state = json.loads(path.read_text())
            if state.get("format") != FORMAT or not isinstance(state.get("stream"), str):
                raise ValueError(f"not an outbox state of format {FORMAT}")
            if not state["stream"].isascii() or not 0 < len(state["stream"]) < 64:
                raise ValueError("bad stream id")
            int(state["reserved"])
            return state
        except Exception as e:
            log.error(
                "outbox %s: %s unusable (%s); moved to %s",
                self.directory,
                path.name,
                e,
                self._set_aside(path, "corrupt").name,
            )
            return None

    def _write_state(self, reserved: int) -> None:
        """outbox.json, replaced atomically and fsynced (file and directory) before this returns. `unsure`: an
        episode was put that the disk refused, so the next open must not trust the frames for the next seq."""
        path = self.directory / STATE_FILE
        tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
        state = {"format": FORMAT, "stream": self.stream, "owner": self.owner, "reserved": reserved}
        state |= {"boot_id": _boot_id(), "unsure": self.counters["write_errors"] > 0}
        body = json.dumps(state).encode()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            _write_all(fd, body)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        self._fsync_dir()
        self._reserved = reserved

    def _fsync_dir(self) -> None:
        fd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _segment_files(self) -> list[Path]:
        out = []
        for p in self.directory.iterdir():
            if p.name.endswith(SEGMENT_SUFFIX) and p.name[: -len(SEGMENT_SUFFIX)].isdigit() and p.is_file():
                out.append(p)
        return sorted(out, key=lambda p: int(p.name[: -len(SEGMENT_SUFFIX)]))

    @staticmethod
    def _parse_header(data: bytes) -> tuple[str, int] | None:
        """(stream, header size), or None if `data` does not start with a segment header."""
        if len(data) < len(MAGIC) + 1 or data[: len(MAGIC)] != MAGIC:
            return None
        n = data[len(MAGIC)]
        end = len(MAGIC) + 1 + n
        raw = data[len(MAGIC) + 1 : end]
        if len(raw) != n or n == 0 or not raw.isascii():
            return None
        return raw.decode("ascii"), end

    def _load(self) -> None:
        for tmp in self.directory.glob(f".{STATE_FILE}.tmp.*"):  # of a writer killed mid-write (we hold the lock)
            tmp.unlink(missing_ok=True)
        state = self._read_state()
        files = self._segment_files()
        if state is not None and self.owner and state.get("owner") != self.owner:
            log.warning(
                "outbox %s belongs to %r, not %r: its files are set aside and a new stream starts",
                self.directory,
                state.get("owner"),
                self.owner,
            )
            for p in [self.directory / STATE_FILE, *files]:
                self._set_aside(p, "foreign")
            state, files = None, []
        stream = state["stream"] if state is not None else None
        if stream is None:  # the state is lost: the newest segment says which stream this was
            for p in reversed(files):
                with open(p, "rb") as f:
                    head = self._parse_header(f.read(len(MAGIC) + 256))
                if head is not None:
                    stream = head[0]
                    log.warning(
                        "outbox %s had no usable %s: going on with stream %s of its segments",
                        self.directory,
                        STATE_FILE,
                        stream,
                    )
                    break
        self.stream = stream or secrets.token_hex(4)
        last_seq = -1
        for i, p in enumerate(files):
            last_seq = self._load_segment(p, last_seq, is_last=i == len(files) - 1)
        on_disk_next = last_seq + 1
        if state is None:
            # Nothing says which seqs were reserved: skip a reservation's worth, rather than risk reusing one.
            self.next_seq = on_disk_next + (SEQ_RESERVATION if files else 0)
        elif state.get("boot_id") == _boot_id() != "" and not state.get("unsure") and not self.counters["set_aside"]:
            # The same boot: the kernel kept every frame this stream ever appended, so the stream goes on after the last.
            self.next_seq = on_disk_next
        else:
            # The machine restarted since: the frames appended after the last fsync may be gone, with seqs that may
            # have reached the planner (likewise after a segment was set aside, or an episode the disk refused).
            # Go on after the reservation (the planner counts the skipped ones missing).
            self.next_seq = max(on_disk_next, int(state["reserved"]))
        if self.next_seq > on_disk_next:
            self.counters["skipped_seqs"] += self.next_seq - on_disk_next
            log.warning(
                "outbox %s: seqs %d..%d of stream %s are skipped (they may have been published and lost with a crash "
                "of the machine); the stream goes on at %d",
                self.directory,
                on_disk_next,
                self.next_seq - 1,
                self.stream,
                self.next_seq,
            )
        self._write_state(self.next_seq + SEQ_RESERVATION)
        self._bound()

    def _load_segment(self, path: Path, last_seq: int, is_last: bool) -> int:
        """Indexes one segment's frames (after `last_seq`); a torn tail is truncated, a corrupt or foreign
        segment set aside (its good frames before the damage kept in a fresh copy). Returns the last seq."""
        data = path.read_bytes()
        head = self._parse_header(data)
        if head is None or head[0] != self.stream:
            if (
                head is None
                and is_last
                and len(data) < len(_header(self.stream))
                and _header(self.stream).startswith(data)
            ):
                path.unlink()  # a segment torn while its header was written: it held nothing
                return last_seq
            why = "not an outbox segment" if head is None else f"a segment of another stream ({head[0]})"
            log.error(
                "outbox %s: %s is %s; moved to %s",
                self.directory,
                path.name,
                why,
                self._set_aside(path, "foreign").name,
            )
            return last_seq
        found, good_end, problem, pos = _scan(data, head[1], last_seq, self.max_frame_bytes)
        entries = [Entry(seq, path, offset, length, crc) for seq, offset, length, crc in found]
        if entries:
            last_seq = entries[-1].seq
        if problem == "torn":
            self.counters["torn_tails"] += 1
            log.warning(
                "outbox %s: %s ends in a torn frame (a crash mid-write); %d bytes after its last whole frame "
                "(seq %s) truncated",
                self.directory,
                path.name,
                len(data) - good_end,
                entries[-1].seq if entries else "none",
            )
            os.truncate(path, good_end)
        elif problem is not None:
            aside = self._set_aside(path, "corrupt")
            log.error(
                "outbox %s: %s holds %s at byte %d; moved to %s, its %d frames before it kept",
                self.directory,
                path.name,
                problem,
                pos,
                aside.name,
                len(entries),
            )
            if entries:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                try:
                    _write_all(fd, data[:good_end])
                    os.fsync(fd)
                finally:
                    os.close(fd)
        if not entries:
            if path.exists():
                path.unlink()
            return last_seq
        self._segments.append(_Segment(entries[0].seq, path, len(entries), good_end))
        self._entries.extend(entries)
        return last_seq

    # ------------------------------------------------------------ write
    def append(self, seq: int, data: bytes) -> None:
        """Keeps one encoded episode (seqs ascending; one skipped by the caller stays a gap). A disk that
        refuses it (full, failing) is logged and counted, and the episode kept in memory instead."""
        with self._lock:
            if self._closed:
                raise ValueError(f"outbox {self.directory} is closed")
            if seq < self.next_seq:
                raise ValueError(f"seq {seq} appended after seq {self.next_seq - 1}")
            crc = _crc(seq, data)
            if seq >= self._reserved:
                try:
                    self._write_state(seq + SEQ_RESERVATION)
                except OSError as e:  # the frame may still be written; only a machine crash could then reuse seqs
                    self.counters["write_errors"] += 1
                    log.error("outbox %s: seq reservation not written (%s)", self.directory, e)
            try:
                seg = self._current_segment(seq)
                offset = seg.size + FRAME.size
                try:
                    _write_all(self._fd, FRAME.pack(len(data), crc, seq) + data)
                except OSError:
                    with contextlib.suppress(OSError):
                        os.ftruncate(self._fd, seg.size)  # no half frame for the next append to follow
                    self._close_segment()
                    raise
                seg.count += 1
                seg.size = offset + len(data)
                entry = Entry(seq, seg.path, offset, len(data), crc)
                if time.monotonic() - self._last_sync >= self.sync_interval_s:
                    os.fsync(self._fd)
                    self._last_sync = time.monotonic()
            except OSError as e:
                self.counters["write_errors"] += 1
                n = self.counters["write_errors"]
                if n <= 5 or n % 1000 == 0:
                    log.error("outbox %s: episode seq %d not written (%s); kept in memory only", self.directory, seq, e)
                entry = Entry(seq, None, 0, len(data), crc, data)
                if n == 1:  # best effort: the disk may refuse this too
                    with contextlib.suppress(OSError):
                        self._write_state(max(self._reserved, seq + 1))
            self.next_seq = seq + 1
            self._entries.append(entry)
            self._bound()

    def _current_segment(self, seq: int) -> _Segment:
        if self._fd is not None and self._segments and self._segments[-1].count >= self.segment_episodes:
            self._close_segment()
        if self._fd is None:
            path = self.directory / f"{seq:020d}{SEGMENT_SUFFIX}"
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o600)
            header = _header(self.stream)
            try:
                _write_all(fd, header)
            except OSError:
                os.close(fd)
                path.unlink(missing_ok=True)
                raise
            self._fd = fd
            self._segments.append(_Segment(seq, path, 0, len(header)))
            self._fsync_dir()  # the new name is durable with the data fsynced into it
        return self._segments[-1]

    def _close_segment(self) -> None:
        if self._fd is None:
            return
        try:
            os.fsync(self._fd)
        except OSError as e:
            log.error("outbox %s: fsync failed: %s", self.directory, e)
        finally:
            os.close(self._fd)
            self._fd = None
            self._last_sync = time.monotonic()

    def _bound(self) -> None:
        """Deletes whole old segments while the rest hold `capacity` episodes; the episodes kept in memory only
        (the disk refused them) are bounded alike."""
        while len(self._segments) > 1 and len(self._entries) - self._segments[0].count >= self.capacity:
            old = self._segments.pop(0)
            with contextlib.suppress(FileNotFoundError):
                old.path.unlink()
            first = self._segments[0].first_seq
            while self._entries and self._entries[0].seq < first:
                self._entries.popleft()
        while len(self._entries) > self.capacity + self.segment_episodes and self._entries[0].segment is None:
            self._entries.popleft()

    # ------------------------------------------------------------ read
    def __len__(self) -> int:
        return len(self._entries)

    def seqs(self) -> list[int]:
        with self._lock:
            return [e.seq for e in self._entries]

    def select(self, from_seq: int, max_count: int) -> list[Entry]:
        """The kept episodes with seq >= from_seq, oldest first, at most max_count."""
        with self._lock:
            if self._closed or max_count <= 0:
                return []
            i = bisect.bisect_left(self._entries, from_seq, key=lambda e: e.seq)
            return [self._entries[j] for j in range(i, min(len(self._entries), i + max_count))]

    def read(self, entries: list[Entry]) -> list[tuple[int, bytes]]:
        """(seq, encoded episode) of each entry still on disk and intact; one whose segment was deleted since
        (evicted) is skipped, one whose bytes changed on disk is logged, counted and skipped."""
        out: list[tuple[int, bytes]] = []
        fds: dict[Path, int | None] = {}
        try:
            for e in entries:
                if e.data is not None:
                    out.append((e.seq, e.data))
                    continue
                if e.segment not in fds:
                    try:
                        fds[e.segment] = os.open(e.segment, os.O_RDONLY)
                    except FileNotFoundError:
                        fds[e.segment] = None
                fd = fds[e.segment]
                if fd is None:
                    continue
                try:
                    data = os.pread(fd, e.length, e.offset)
                except OSError as err:
                    data, why = b"", str(err)
                else:
                    why = "its CRC does not match"
                if len(data) == e.length and _crc(e.seq, data) == e.crc:
                    out.append((e.seq, data))
                    continue
                self.counters["read_errors"] += 1
                log.error(
                    "outbox %s: episode seq %d in %s cannot be read back (%s); not replayed",
                    self.directory,
                    e.seq,
                    e.segment.name,
                    why,
                )
        finally:
            for fd in fds.values():
                if fd is not None:
                    os.close(fd)
        return out

    # ------------------------------------------------------------ close
    def close(self) -> None:
        """Fsyncs what was appended, records the next seq (a clean end skips none) and releases the lock."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._close_segment()
            try:
                self._write_state(self.next_seq)
            except OSError as e:
                log.error("outbox %s: state not written at close: %s", self.directory, e)
            self._lock_file.close()

    def __enter__(self) -> Outbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
