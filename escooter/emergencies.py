"""Which emergency frames of a run are a board's word: those whose MAC verifies.

A run's verdict (`escooter run`'s "safety stop", exit 4) rests on the boards' emergency
frames. Anyone on the bus can send a frame on an EMCY ID, so only a frame whose AES-CMAC
verifies with the run's key (`can_db.secoc`) counts, taken in the order the bus carried
them: a genuine fault played back after its board's NO_ERROR carries a stale freshness
value and is refused, as a board refuses it. Every other frame on an EMCY ID (forged,
replayed, fuzzed, of another key) is kept as suspicious, with what it claims and why it
was refused, and decides nothing: it neither stops a healthy ride nor clears a fault.

With authentication off (``--no-auth``) nothing can be verified: the CRC sorts out noise,
and any sender can forge the verdict, as the warning of ``--no-auth`` says.

The frames are verified after the ride, from the recorder's copies, each with its own bus
time stamp as the receiver's clock. So a flood of forged frames (each costs one CMAC per
freshness value tried) takes no CPU from the boards while they ride, and the verdict is the
one a receiver would have come to as the frames arrived.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import can

import can_db
from can_db.codec import Codec
from can_db.secoc import SecOCSession
from can_db.spec import REASON_AUTH, REASON_CRC, REASON_LENGTH
from escooter.recorder import Recorder

# The name the recorder's session goes by (it sends nothing).
VERIFIER = "recorder"
# The run's key could not be read again after the ride: nothing could be verified.
NO_KEY = "no key"
# In real time, a board's latest frame again, byte for byte: no sender repeats one.
REPLAY = "replay"
# Why a frame is not a board's word, for the metrics and the warning.
WHY = {
    NO_KEY: "the run's key could not be read again to verify it",
    REPLAY: "it is its board's latest frame again, byte for byte (a replay)",
    REASON_AUTH: "its MAC does not verify (forged, replayed, or another key)",
    REASON_CRC: "its CRC is wrong (noise, or a sender with a key while this run has none)",
    REASON_LENGTH: "it has the wrong length (no board sends it so)",
}


def why(reason: str) -> str:
    return WHY.get(reason, f"it fails the DBC's {reason} check")


@dataclass
class JudgedEmergencies:
    """A run's emergency frames, sorted by whether they are a board's word."""

    authenticated: bool  # False: authentication off, the CRC was all there was to check
    # (time stamp, EMCY message, error code) of each frame that verified, in bus order.
    genuine: list[tuple[float, str, str]] = field(default_factory=list)
    # (time stamp, EMCY message, the code it claims, why it was refused), in bus order.
    suspicious: list[tuple[float, str, str, str]] = field(default_factory=list)


@contextlib.contextmanager
def quiet_secoc() -> Iterator[None]:
    """The session's own line per refused frame reads as a board's complaint ("keys
    differ?"); the caller reports the suspicious frames once, with what they claimed."""
    secoc_log = logging.getLogger("can_db.secoc")
    level = secoc_log.level
    secoc_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        secoc_log.setLevel(level)


def judge_emergencies(
    frames: Sequence[can.Message], key: bytes | None, realtime: bool = True
) -> JudgedEmergencies:
    """Sort `frames` (every EMCY frame the recorder heard, in bus order) by their MAC with
    `key`, the run's (None: authentication off, the CRC only). `realtime`: a frame that is
    its sender's latest again, byte for byte, is a replay, as a real-time board takes it;
    in lock-step it is a re-sent tick."""
    now = [0.0]
    session = SecOCSession(key, VERIFIER, clock=lambda: now[0])
    codec = Codec(can_db.load_vehicle()).with_session(session)
    judged = JudgedEmergencies(authenticated=key is not None)
    with quiet_secoc():
        for msg in frames:
            now[0] = msg.timestamp  # the frame's bus time is when a receiver would judge it
            message = codec.db.get_message_by_frame_id(msg.arbitration_id)
            code = Recorder._emergency_code(message, msg)
            result = codec.decode_checked(msg)
            fault = REASON_LENGTH if result is None else result[2]
            if fault is None and realtime and session.authenticated and session.repeat:
                fault = REPLAY
            # With a key, a frame whose MAC verifies is a board's, whatever it holds (a code
            # the DBC does not name is UNDECODABLE in `code`); without, only a whole one is.
            if fault is None or (key is not None and fault not in (REASON_AUTH, REPLAY)):
                judged.genuine.append((msg.timestamp, message.name, code))
            else:
                judged.suspicious.append((msg.timestamp, message.name, code, fault))
    return judged


def describe(suspicious: Sequence[Sequence[object]]) -> str | None:
    """One line on the refused frames (`JudgedEmergencies.suspicious`, or the metrics'
    unauthenticated_emergencies), or None when there were none."""
    if not suspicious:
        return None
    first_at, message, code, reason = suspicious[0]
    return (
        f"{len(suspicious)} frame(s) on EMCY IDs were no board's word and decided nothing "
        f"(the first, at {float(first_at):.6f}: {message} claiming {code}, {why(str(reason))}); "
        "they are in metrics.json, unauthenticated_emergencies"
    )
