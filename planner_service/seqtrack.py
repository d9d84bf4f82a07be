"""Per-stream sequence tracking: deduplicate replays, count gaps. Pure python, checkpointable."""

from __future__ import annotations

MAX_ABOVE = 200_000
# A stream that jumps further ahead than this (a worker's default replay cache: no more could ever be
# recovered) is flagged, and only the last MAX_SEQ_JUMP seqs it skipped count as holes (to be replayed, else
# missing): one message must not be able to inflate `missing` by 2^53.
MAX_SEQ_JUMP = 10_000


class StreamSeqs:
    __slots__ = ("hi", "above", "max_seen", "lost", "stamp", "jumps")

    def __init__(self, hi=0, above=(), max_seen=-1, lost=0, stamp=0, jumps=0):
        self.hi = int(hi)  # every seq < hi is resolved (seen or declared lost)
        self.above = set(int(x) for x in above)  # seen seqs > hi
        self.max_seen = int(max_seen)
        self.lost = int(lost)
        self.stamp = int(stamp)
        self.jumps = int(jumps)  # times the stream leapt more than MAX_SEQ_JUMP ahead

    def observe(self, seq: int) -> bool:
        """True if seq is new (and records it), False for a duplicate."""
        if seq < self.hi or seq in self.above:
            return False
        if seq > max(self.max_seen, self.hi - 1) + MAX_SEQ_JUMP:
            # Everything seen lies below seq - MAX_SEQ_JUMP: resolve it all, uncounted, and keep the last
            # MAX_SEQ_JUMP seqs before this one as holes, which a replay from the worker's cache can fill.
            self.jumps += 1
            self.above.clear()
            self.hi = seq - MAX_SEQ_JUMP
        self.max_seen = max(self.max_seen, seq)
        if seq == self.hi:
            self.hi += 1
            while self.hi in self.above:
                self.above.remove(self.hi)
                self.hi += 1
        else:
            self.above.add(seq)
            if len(self.above) > MAX_ABOVE:  # give up on the oldest gap
                self.mark_lost_before(min(self.above))
        return True

    def holes(self) -> int:
        return (self.max_seen + 1 - self.hi - len(self.above)) if self.max_seen >= self.hi else 0

    def missing(self) -> int:
        return self.lost + self.holes()

    def mark_lost_before(self, seq: int) -> None:
        """Seqs below ``seq`` not seen by now will never come (the publisher's cache no longer holds them)."""
        while self.hi < seq:
            if self.hi in self.above:
                self.above.remove(self.hi)
            else:
                self.lost += 1
            self.hi += 1
        while self.hi in self.above:
            self.above.remove(self.hi)
            self.hi += 1

    def state(self) -> list:
        return [self.hi, sorted(self.above), self.max_seen, self.lost, self.stamp, self.jumps]


class SeqTracker:
    """Streams keyed by (worker_id, stream); bounded to ``max_streams`` (least recently used dropped)."""

    def __init__(self, max_streams: int = 10_000):
        self.streams: dict[tuple[str, str], StreamSeqs] = {}
        self.max_streams = max_streams
        self._clock = 0

    def observe(self, worker_id: str, stream: str, seq: int) -> bool:
        key = (worker_id, stream)
        st = self.streams.get(key)
        if st is None:
            if len(self.streams) >= self.max_streams:
                oldest = min(self.streams, key=lambda k: self.streams[k].stamp)
                del self.streams[oldest]
            st = self.streams[key] = StreamSeqs()
        self._clock += 1
        st.stamp = self._clock
        return st.observe(seq)

    def latest_stream(self, worker_id: str) -> tuple[str, StreamSeqs] | None:
        best = None
        for (w, s), st in self.streams.items():
            if w == worker_id and (best is None or st.stamp > best[1].stamp):
                best = (s, st)
        return best

    def missing(self) -> int:
        return sum(st.missing() for st in self.streams.values())

    def jumps(self) -> int:
        return sum(st.jumps for st in self.streams.values())

    def state(self) -> dict:
        return {"clock": self._clock, "streams": [[w, s, *st.state()] for (w, s), st in self.streams.items()]}

    def load(self, st: dict) -> None:
        self._clock = int(st["clock"])
        self.streams = {}
        for w, s, *fields in st["streams"]:  # older checkpoints lack the last field (jumps)
            self.streams[(w, s)] = StreamSeqs(*fields)
