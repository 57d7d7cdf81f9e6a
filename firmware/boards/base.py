"""What every board is to the runtime: decoded frames and time in, frames to send out.

A board never encodes bytes, opens a bus or reads a clock. The runtime decodes each frame
with the bus's DBC (`can_db.codec.Codec`), checks its CRC, range and rolling counter, and
hands it over as a `Received`; it encodes what the board returns, filling in the rolling
counter of a protected message when the board leaves it out, and the CRC always.

Time `now` is in seconds: the wall clock in real time, the plant's tick in lock-step.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum

VEHICLE = "vehicle"  # the scooter's own CAN bus: escooter.dbc
IO = "io"  # the emulated wiring between plant and boards: plant_io.dbc


class NmtState(IntEnum):
    """CANopen NMT states, as the heartbeat's NMT_STATE carries them (CiA 301)."""

    BOOT = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


# Frame and Received are not frozen: one of each is made for every frame on the bus, and a
# frozen dataclass's construction costs four times a plain one's (in `escooter sim` that was
# a twentieth of the run). Treat them as values all the same: the runtime never changes one.
@dataclass(slots=True)
class Frame:
    """A frame by name, with physical signal values (enumerations as their numbers)."""

    bus: str
    name: str
    signals: Mapping[str, float] = field(default_factory=dict)


@dataclass(slots=True)
class Received:
    frame: Frame
    # None for a good frame, else why it is bad: the codec's check reason ("crc", "range",
    # "length", "choice"), "auth" (its MAC) or "repeated" (the same rolling counter twice).
    fault: str | None = None
    lost: int = 0  # frames missing before this one, by its rolling counter
    # For a message of `Board.supervised`: its E2E status ("ok", "repeated",
    # "wrong_sequence", "error"; firmware.runtime.e2e_supervision), else None.
    e2e: str | None = None
    # False when the E2E supervision says its values must not be acted on (the stream is
    # INVALID, or this frame is out of sequence or bad); True for unsupervised messages.
    usable: bool = True
    # Real time: seconds between the frame's bus time stamp and its handling (a board that
    # stalled reads a backlog of old frames); 0 in lock-step.
    age: float = 0.0
    # True for a frame of a secured message whose MAC verified (with authentication off,
    # whose CRC checked); False for heartbeats, NMT, unsecured messages and bad frames.
    authenticated: bool = False
    # The node whose SecOC data ID verified it (MASTER or MASTER_B for MASTER's messages;
    # with authentication off, where no MAC tells them apart, the DBC sender); None for a
    # frame not authenticated.
    source: str | None = None


class Board:
    """Base class: override what the board uses. Every handler returns frames to send."""

    node: str = ""  # the DBC node name: MASTER, WHEEL_L, WHEEL_R, HMI, PLANT

    def __init__(self) -> None:
        self.nmt = NmtState.BOOT

    def tasks(self) -> Mapping[str, float]:
        """Periodic tasks: name → period [s]; the runtime calls `on_task` for each."""
        return {}

    def watches(self) -> Mapping[str, float]:
        """Command watchdogs: frame name → timeout [s]. The runtime calls `on_timeout`
        once when no good frame of that name has come for that long (counting from
        `start`, in lock-step from the first tick, for a frame never received), and again
        only after a fresh one has come and lapsed.

        The runtime only measures the silence; whether it is a fault is the board's to
        say (docs/faults.md): a board arms its watchdog with the first valid frame once
        the sender is operational, disarms it when the sender stops in order, and returns
        nothing from `on_timeout` while disarmed, so that power-up and shutdown are no
        faults. What makes a frame valid (its mode, the sender's NMT state) is the
        board's domain, so the arming lives with it and not in the runtime."""
        return {}

    def heartbeats(self) -> Mapping[str, float]:
        """Heartbeat consumer: node → timeout [s]; see `on_node_lost`/`on_node_back`.

        As for `watches`, a node never heard lapses too, counting from `start`: a board
        following CiA 301 takes that as "not up yet" (no fault), and a node whose last
        heartbeat said STOPPED as stopped in order."""
        return {}

    def supervised(self) -> frozenset[str]:
        """Protected messages whose stream the runtime supervises end to end (counter, CRC,
        arrival time: `firmware.runtime.e2e_supervision`); see `on_e2e_invalid`."""
        return frozenset()

    def listens(self) -> frozenset[str]:
        """Extra message names this board wants beyond the DBC's receivers, e.g. a bench
        recorder. The runtime decodes only the frames whose DBC message lists this board's
        node as a receiver (of the message or of any signal), the heartbeats of
        `heartbeats`, the frames of `watches` and these; every other frame is counted as
        foreign and never reaches `on_frame`."""
        return frozenset()

    def background_buses(self) -> frozenset[str]:
        """Bus roles whose frames do not wake this board by themselves: a board that only
        records them, or one that needs them only when a frame of another bus comes (a
        lock-step wheel's command, read when its encoder sample comes), so that the board
        does not take a core from the boards acting on the same frame at the moment they
        need it. They are read whenever something else wakes it (a frame, a timer): in
        lock-step before the other buses, so that what it sees of tick k is what came
        before k's frames on the other bus; in real time after them and after the timers
        due, so that they never delay a frame acted on or a deadline. A board with every
        bus in the background (it only watches, as a display in lock-step) reads them all
        in batches, every 20 ms, in the order of the frames' time stamps."""
        return frozenset()

    def wake_on_background(self) -> bool:
        """True while the board cannot go on without a frame of a background bus (a
        lock-step wheel whose drive waits for its command): then those buses wake it too.
        Asked before every wait."""
        return False

    def start(self, now: float) -> list[Frame]:
        return []

    def on_frame(self, rx: Received, now: float) -> list[Frame]:
        return []

    def on_task(self, task: str, now: float) -> list[Frame]:
        return []

    def on_timeout(self, watched: str, now: float) -> list[Frame]:
        return []

    def on_node_lost(self, node: str, now: float) -> list[Frame]:
        return []

    def on_node_back(self, node: str, now: float) -> list[Frame]:
        return []

    def on_e2e_invalid(self, name: str, cause: str, now: float) -> list[Frame]:
        """The stream of supervised message `name` went INVALID (`cause`: the E2E status
        that tipped it, e.g. "wrong_sequence", "error", "no_new_data", "repeated"). Its
        frames come with ``usable`` False until `on_e2e_valid`."""
        return []

    def on_e2e_valid(self, name: str, now: float) -> list[Frame]:
        """The stream of `name` is VALID again after `on_e2e_invalid`."""
        return []

    def on_duplicate(self, name: str, node: str, now: float, proven: bool = True) -> list[Frame]:
        """A frame `name` shows a second node with id `node`: this board's own id used by
        another sender, or two producers of `node`'s heartbeat. Called for every such
        frame; CANopen's answer is not to go (or stay) operational. `proven` False: with
        SecOC on, only unauthenticated frames show it (an impostor, a replay): report it,
        do not act on it."""
        return []

    def on_bus_lost(self, bus: str, now: float) -> list[Frame]:
        """The runtime lost `bus` (VEHICLE or IO): its adapter failed or was unplugged, the
        controller went bus-off, or every send failed for a while. Return what makes the
        board safe; frames for a bus whose adapter failed are dropped until it is reopened,
        so the ones for the other bus are what gets out. If it does not come back within
        the runtime's grace, `stop` follows."""
        return []

    def on_bus_back(self, bus: str, now: float) -> list[Frame]:
        """`bus` works again after `on_bus_lost` (reopened, or traffic on it again)."""
        return []

    def stop(self, now: float) -> list[Frame]:
        """SIGINT/SIGTERM: the last frames (zero torque); the runtime then sends a last
        heartbeat saying STOPPED."""
        self.nmt = NmtState.STOPPED
        return []
