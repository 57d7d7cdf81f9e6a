"""The receiver's E2E check and state machine (firmware/runtime/e2e_supervision.py): every
status and every transition of the state table, and interleaved senders."""

from __future__ import annotations

import pytest

from firmware.runtime.e2e_supervision import (
    E2EConfig,
    E2EState,
    E2EStatus,
    E2ESupervisor,
)

T = 0.005
CONFIG = E2EConfig(period_s=T)


def feed(sup: E2ESupervisor, counters, start: int = 0, fault=None):
    """Frames one period apart with these counters; the checks."""
    return [sup.frame(c, fault, (start + i) * T) for i, c in enumerate(counters)]


def valid() -> E2ESupervisor:
    sup = E2ESupervisor(CONFIG)
    feed(sup, range(8))
    assert sup.state is E2EState.VALID
    return sup


def test_statuses_of_the_check() -> None:
    sup = E2ESupervisor(CONFIG)
    assert sup.frame(5, None, 0.0).status is E2EStatus.OK  # the first frame
    assert sup.frame(6, None, T).status is E2EStatus.OK
    assert sup.frame(6, "repeated", 2 * T).status is E2EStatus.REPEATED
    assert sup.frame(9, None, 3 * T).status is E2EStatus.OK  # 2 lost: within max_delta 3
    assert sup.frame(14, None, 4 * T).status is E2EStatus.WRONG_SEQUENCE  # 4 lost
    assert sup.frame(15, None, 5 * T).status is E2EStatus.OK  # in step with the new one
    for reason in ("crc", "length", "range", "choice", "auth"):
        assert sup.frame(None, reason, 6 * T).status is E2EStatus.ERROR
    assert sup.frame(0, None, 7 * T).status is E2EStatus.OK  # counter wraps 15 → 0


def test_a_late_frame_brings_one_no_new_data_per_gap() -> None:
    sup = E2ESupervisor(CONFIG)
    feed(sup, range(3))
    sup.frame(3, None, 2 * T + 4.9 * T)  # late within the tolerance of four periods
    assert sup.counts[E2EStatus.NO_NEW_DATA] == 0
    sup.frame(4, None, 6.9 * T + 6 * T)  # six periods after, the counter one on: late
    assert sup.counts[E2EStatus.NO_NEW_DATA] == 1
    sup.frame(10, None, 12.9 * T + 6 * T)  # six periods after, six on: it skipped
    assert sup.counts[E2EStatus.NO_NEW_DATA] == 1


def test_a_counter_jump_the_silence_accounts_for_is_ok() -> None:
    """A sender that skipped periods (the master after a stall) moves its counter as far
    as the time it was silent: that is no wrong sequence; the same jump at once is."""
    sup = valid()
    assert sup.frame(8 + 6, None, 7 * T + 7 * T).status is E2EStatus.OK  # 7 periods, +6
    assert sup.frame(15, None, 15 * T).status is E2EStatus.OK
    assert sup.frame(15 + 6, None, 16 * T).status is E2EStatus.WRONG_SEQUENCE
    assert sup.frame(5 + 6, None, 17.5 * T).status is E2EStatus.WRONG_SEQUENCE  # 1.5 periods


def test_nodata_to_init_only_on_a_frame_that_is_no_error() -> None:
    sup = E2ESupervisor(CONFIG)
    check = sup.frame(None, "crc", 0.0)
    assert (check.before, check.state) == (E2EState.NODATA, E2EState.NODATA)
    check = sup.frame(1, None, T)
    assert (check.before, check.state) == (E2EState.NODATA, E2EState.INIT)
    assert check.usable  # INIT's data is used: the first command is driven


def test_init_to_valid_after_min_ok_init() -> None:
    sup = E2ESupervisor(CONFIG)
    feed(sup, [0])
    assert sup.state is E2EState.INIT
    assert feed(sup, [1], start=1)[0].state is E2EState.VALID


def test_init_to_invalid_on_errors() -> None:
    sup = E2ESupervisor(CONFIG)
    sup.frame(0, None, 0.0)
    sup.frame(None, "crc", T)
    assert sup.state is E2EState.INIT  # one error tolerated (max_error_init 1) ...
    sup.frame(None, "crc", 2 * T)
    assert sup.state is E2EState.INVALID  # ... not two
    assert sup.cause is E2EStatus.ERROR


def test_valid_stays_valid_through_one_loss_and_one_bad_crc() -> None:
    sup = valid()
    feed(sup, [8, 13, 14, 15], start=8)  # one WRONG_SEQUENCE (4 lost)
    sup.frame(None, "crc", 12 * T)
    feed(sup, [0, 1, 2], start=13)
    assert sup.state is E2EState.VALID


def test_valid_to_invalid_on_sequence_and_on_errors() -> None:
    sup = valid()
    checks = feed(sup, [8, 8, 8], start=8)  # a sender stuck on one counter
    assert [c.status for c in checks] == [E2EStatus.OK, E2EStatus.REPEATED, E2EStatus.REPEATED]
    assert sup.state is E2EState.VALID  # two non-OK in the window of 8: still 6 OK
    check = feed(sup, [8], start=11)[0]
    assert (check.before, check.state) == (E2EState.VALID, E2EState.INVALID)
    assert not check.usable and sup.cause is E2EStatus.REPEATED
    sup = valid()
    sup.frame(None, "crc", 8 * T)
    sup.frame(None, "length", 9 * T)
    assert sup.state is E2EState.INVALID and sup.cause is E2EStatus.ERROR


def test_frames_failing_their_mac_are_errors_that_leave_the_stream_alone() -> None:
    """SecOC is below E2E: a forged or replayed frame is not the sender's, so a flood of
    them (five a period, as the campaign's rogue) neither invalidates the stream nor moves
    its counter or arrival time."""
    sup = valid()
    for k in range(40):
        check = sup.frame(None, "auth", 8 * T + k * T / 5)
        assert check.status is E2EStatus.ERROR and not check.usable
    assert sup.state is E2EState.VALID
    (check,) = feed(sup, [8], start=8)  # the genuine sender's next counter, in time
    assert check.status is E2EStatus.OK and check.usable


def test_invalid_to_valid_after_min_ok_invalid_without_error() -> None:
    sup = valid()
    for i in range(3):
        sup.frame(None, "crc", (8 + i) * T)
    assert sup.state is E2EState.INVALID
    checks = feed(sup, range(5), start=11)
    assert all(c.state is E2EState.INVALID and not c.usable for c in checks)
    check = feed(sup, [5], start=16)[0]  # six OK, but an ERROR still in the window
    assert check.state is E2EState.INVALID
    check = feed(sup, [6, 7], start=17)[-1]  # the last ERROR leaves the window
    assert (check.before, check.state) == (E2EState.INVALID, E2EState.VALID)


def test_no_new_data_alone_makes_a_valid_stream_invalid() -> None:
    """A sender late by more than the tolerance three times within the window."""
    sup = valid()
    t = 7 * T
    for counter in (8, 9, 10):
        t += 6 * T
        check = sup.frame(counter, None, t)
        assert check.status is E2EStatus.OK
    assert sup.state is E2EState.INVALID and sup.cause is E2EStatus.NO_NEW_DATA


def test_restart_goes_back_to_nodata() -> None:
    sup = valid()
    sup.restart()
    assert sup.state is E2EState.NODATA
    # After a restart a counter anywhere is a new sequence, and a late arrival no gap.
    check = sup.frame(11, None, 10.0)
    assert check.status is E2EStatus.OK and check.state is E2EState.INIT


@pytest.mark.parametrize("offset", range(16))
def test_two_interleaved_senders_are_invalid_within_a_few_frames(offset: int) -> None:
    """A second sender on the same ID, its own counter, at the same rate: INVALID within
    nine frames (4.5 periods, 22.5 ms at 200 Hz) from the first rogue frame, whatever its
    counter's offset from the legitimate one (one frame more than a stream that forgave
    no odd frame: the first rogue frame a step or two ahead looks like one forgery)."""
    sup = valid()
    legit, rogue = 8, 8 + offset
    t = 8 * T
    for frame in range(40):
        if frame % 2 == 0:
            counter, legit = legit % 16, legit + 1
        else:
            counter, rogue = rogue % 16, rogue + 1
        sup.frame(counter, None, t)
        t += T / 2
        if sup.state is E2EState.INVALID:
            break
    assert sup.state is E2EState.INVALID, f"offset {offset}: still {sup.state}"
    assert frame < 9, f"offset {offset}: INVALID only after {frame + 1} frames"


def test_config_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="period_s"):
        E2EConfig(period_s=0)
    with pytest.raises(ValueError, match="max_delta_counter"):
        E2EConfig(period_s=T, max_delta_counter=16)
    with pytest.raises(ValueError, match="min_ok_valid"):
        E2EConfig(period_s=T, min_ok_valid=9)


def test_lockstep_repeats_are_re_sent_ticks_not_stale_data() -> None:
    """Without arrival times (lock-step) a repeated counter is the plant's re-sent tick:
    the stream stays VALID however often it comes."""
    sup = E2ESupervisor(CONFIG)
    for counter in range(8):
        sup.frame(counter, None, None)
    for _ in range(10):
        assert sup.frame(7, "repeated", None).status is E2EStatus.REPEATED
    assert sup.state is E2EState.VALID


@pytest.mark.parametrize("forged", range(16))
def test_one_forged_frame_changes_one_sample_whatever_its_counter(forged: int) -> None:
    """A forgery whose MAC matched by chance (SecOC let it through) with any counter, between
    two genuine frames: the next genuine frames are OK and usable, the stream stays VALID;
    at most the forged frame itself is out of sequence, or takes the genuine one's counter
    (then that one is a repeat: the forgery replaced one sample)."""
    sup = valid()
    t = 8 * T
    sup.frame(8, None, t)
    sup.frame(forged, None, t + T / 2)
    checks = [sup.frame(c, None, t + k * T) for k, c in enumerate((9, 10, 11, 12), start=1)]
    statuses = [c.status for c in checks]
    if forged == 9:
        assert statuses[0] is E2EStatus.REPEATED and checks[0].usable
        statuses = statuses[1:]
    assert all(s is E2EStatus.OK for s in statuses), (forged, statuses)
    assert all(c.usable and c.state is E2EState.VALID for c in checks), forged


def test_forgeries_now_and_then_over_a_long_stream_never_invalidate_it() -> None:
    """One forged frame (random counter) every 17 periods over 2,000 frames: every genuine
    frame but a forgery's twin stays usable."""
    import random

    rng = random.Random(7)
    sup = valid()
    t, refused = 8 * T, 0
    for k in range(8, 2008):
        check = sup.frame(k % 16, None, t)
        refused += not check.usable
        if k % 17 == 0:
            sup.frame(rng.randrange(16), None, t + T / 2)
        t += T
    assert sup.state is E2EState.VALID
    assert refused == 0
