"""Per-stream sequence accounting (pure): dedup, holes, and jumps that cannot inflate `missing`."""

from planner_service.seqtrack import MAX_SEQ_JUMP, SeqTracker, StreamSeqs


def test_duplicates_and_holes():
    st = StreamSeqs()
    assert [st.observe(s) for s in (0, 1, 1, 4)] == [True, True, False, True]
    assert st.holes() == 2 and st.missing() == 2
    st.mark_lost_before(4)
    assert st.holes() == 0 and st.lost == 2 and st.missing() == 2 and st.hi == 5


def test_a_jump_of_2_to_the_53_counts_once_and_leaves_only_a_recoverable_window_of_holes():
    st = StreamSeqs()
    for s in range(3):
        st.observe(s)
    assert st.observe(2**53 - 1)
    assert st.jumps == 1 and st.missing() == MAX_SEQ_JUMP  # not 2^53: only what a worker's cache could hold
    st.mark_lost_before(2**53 - 1)  # the worker had none of them
    assert st.missing() == MAX_SEQ_JUMP and st.hi == 2**53
    assert not st.observe(5) and st.observe(2**53)  # old seqs are duplicates now; the stream goes on


def test_a_gap_within_the_window_is_a_gap_not_a_jump():
    st = StreamSeqs()
    st.observe(0)
    st.observe(MAX_SEQ_JUMP)
    assert st.jumps == 0 and st.holes() == MAX_SEQ_JUMP - 1


def test_a_late_first_sight_is_replayable_from_the_window():
    st = StreamSeqs()  # a planner without a checkpoint meets a worker at seq 50,000
    st.observe(50_000)
    assert st.jumps == 1 and st.hi == 50_000 - MAX_SEQ_JUMP and st.holes() == MAX_SEQ_JUMP
    for s in range(50_000 - MAX_SEQ_JUMP, 50_000):  # the worker's cache, replayed
        st.observe(s)
    assert st.missing() == 0 and st.hi == 50_001


def test_jumps_survive_a_checkpoint_and_old_checkpoints_still_load():
    t = SeqTracker()
    t.observe("w", "s", 0)
    t.observe("w", "s", 10**12)
    state = t.state()
    u = SeqTracker()
    u.load(state)
    assert u.jumps() == 1 and u.missing() == t.missing()
    old = {"clock": 1, "streams": [["w", "s", 1, [], 0, 0, 1]]}  # written before jumps were kept
    u.load(old)
    assert u.jumps() == 0 and u.streams[("w", "s")].hi == 1
