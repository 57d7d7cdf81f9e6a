"""Which CAN bus a node uses, and opening it.

A bus is named by a compact SPEC, the same for virtual and real adapters::

    SPEC      := INTERFACE [":" CHANNEL] ["@" BITRATE] ("," KEY "=" VALUE)*
    INTERFACE := python-can interface name: letters, digits, "_" (up to ":", "@" or ",")
    CHANNEL   := anything but "@" and "," (may hold "/" and ":": /dev/ttyACM0, socket://h:1)
    BITRATE   := positive integer, bit/s
    VALUE     := int, float, true/false (any case) or else a string; no ","

    socketcan:vcan0   socketcan:can0@1000000   slcan:/dev/ttyACM0@1000000,ttyBaudrate=115200
    pcan:PCAN_USBBUS1@500000   virtual:vehicle   loopback   loopback:239.74.67.1,port=45000

Where none is given, python-can's configuration for the role (``vehicle`` or ``io``) is
used, then ``socketcan:vcan0`` / ``socketcan:vcan1`` if SocketCAN and the link exist, then
the loopback multicast fallback (:mod:`firmware.runtime.loopback`). Nothing here knows
which buses are virtual beyond choosing that default: a real adapter is just a SPEC.

Error frames are the one place where it matters which: `error_frame_is_own` says whether
an error frame a bus object hands over describes that bus's own controller (a real
adapter's driver made it) or is a frame another sender put on an emulated bus (which no
node may take as its own controller's state).
"""

from __future__ import annotations

import functools
import logging
import os
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
from can.interfaces.virtual import VirtualBus
from can.util import cast_from_string, load_environment_config, load_file_config

from firmware.runtime.inproc import InProcBus
from firmware.runtime.loopback import (
    DEFAULT_PORT,
    DEFAULT_PORTS,
    IO_GROUP,
    VEHICLE_GROUP,
    LoopbackMulticastBus,
)

log = logging.getLogger(__name__)

OptionValue = str | int | float | bool

LOOPBACK_INTERFACE = "loopback"


@dataclass(frozen=True)
class RoleDefaults:
    """Where a role's bus lives when nothing is configured."""

    socketcan_channel: str
    group: str

    @property
    def fallback(self) -> BusSpec:
        return BusSpec(LOOPBACK_INTERFACE, self.group, options={"port": DEFAULT_PORTS[self.group]})


ROLES: dict[str, RoleDefaults] = {
    "vehicle": RoleDefaults("vcan0", VEHICLE_GROUP),
    "io": RoleDefaults("vcan1", IO_GROUP),
}

_VCAN_HOWTO = (
    "create it with `sudo modprobe vcan && sudo ip link add dev {ch} type vcan && "
    "sudo ip link set up {ch}` (or scripts/vcan_up.sh)"
)

_INTERFACE_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_RESERVED_KEYS = {"interface", "bustype", "channel", "bitrate"}


# What backends raise for a bus that cannot be opened (missing driver, device, kernel
# support, a bad option); anything else is a bug and keeps its traceback.
_OPEN_ERRORS = (can.CanError, OSError, ValueError, TypeError, ImportError, NotImplementedError)


class SpecError(ValueError):
    """A SPEC (or a configuration) that cannot name a bus."""


class BusOpenError(Exception):
    """A bus could not be opened; the message is one line: the SPEC, the cause, a remedy."""

    def __init__(self, message: str, spec: BusSpec, role: str) -> None:
        super().__init__(message)
        self.spec = spec
        self.role = role


def _format_value(value: OptionValue) -> str:
    if isinstance(value, float):
        text = repr(value)
        # cast_from_string reads floats only with a ".": keep "1e-07" a float on the way back
        return text.replace("e", ".0e", 1) if "e" in text and "." not in text else text
    return str(value)


@dataclass(frozen=True)
class BusSpec:
    """A parsed SPEC: ``str(spec)`` gives it back in SPEC syntax."""

    interface: str
    channel: str | None = None
    bitrate: int | None = None
    options: dict[str, OptionValue] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        # Validated here too, so that every BusSpec, however built, prints as a valid SPEC.
        if not _INTERFACE_RE.fullmatch(self.interface):
            raise SpecError(f"bad interface name {self.interface!r}: use letters, digits, '_'")
        if self.channel is not None and (not self.channel or set("@,") & set(self.channel)):
            raise SpecError(f"bad channel {self.channel!r}: it must be non-empty, no '@' or ','")
        if self.bitrate is not None and (
            isinstance(self.bitrate, bool) or not isinstance(self.bitrate, int) or self.bitrate <= 0
        ):
            raise SpecError(f"bad bitrate {self.bitrate!r}: give a positive integer in bit/s")
        for key, value in self.options.items():
            if not _KEY_RE.fullmatch(key) or key in _RESERVED_KEYS:
                raise SpecError(
                    f"bad option name {key!r}: use letters, digits, '_', and give the "
                    "channel and bitrate as INTERFACE:CHANNEL@BITRATE"
                )
            if not isinstance(value, OptionValue) or (isinstance(value, str) and "," in value):
                raise SpecError(
                    f"bad value {value!r} of option {key!r}: give an int, float, bool "
                    "or a string without ','"
                )
        object.__setattr__(self, "options", dict(self.options))

    def __str__(self) -> str:
        text = self.interface
        if self.channel is not None:
            text += f":{self.channel}"
        if self.bitrate is not None:
            text += f"@{self.bitrate}"
        for key, value in self.options.items():
            text += f",{key}={_format_value(value)}"
        return text


def parse_spec(text: str) -> BusSpec:
    """Parse ``INTERFACE[:CHANNEL][@BITRATE][,key=value…]`` (see the module docstring).

    :raises SpecError: naming the SPEC and what is wrong with it.
    """
    spec = text.strip()

    def fail(problem: str) -> SpecError:
        return SpecError(
            f"bad bus SPEC {text!r}: {problem} "
            "(syntax INTERFACE[:CHANNEL][@BITRATE][,key=value...], e.g. socketcan:can0@500000)"
        )

    if not spec:
        raise fail("it is empty")
    head, *pairs = spec.split(",")
    head, at, bitrate_text = head.partition("@")
    interface, colon, channel = head.partition(":")
    if not _INTERFACE_RE.fullmatch(interface):
        raise fail(f"interface {interface!r} is not a name (letters, digits, '_')")
    if colon and not channel:
        raise fail("the channel after ':' is empty")
    bitrate = None
    if at:
        if not bitrate_text.isdigit() or int(bitrate_text) <= 0:
            raise fail(f"bitrate {bitrate_text!r} is not a positive integer in bit/s")
        bitrate = int(bitrate_text)
    options: dict[str, OptionValue] = {}
    for pair in pairs:
        key, equals, value = pair.partition("=")
        key = key.strip()
        if not equals or not _KEY_RE.fullmatch(key):
            raise fail(f"option {pair!r} is not key=value")
        if key in _RESERVED_KEYS:
            raise fail(f"option {key!r} belongs in INTERFACE:CHANNEL@BITRATE")
        if key in options:
            raise fail(f"option {key!r} is given twice")
        options[key] = cast_from_string(value.strip())
    return BusSpec(interface, channel or None, bitrate, options)


def spec_from_config_context(role: str, config_path: str | None = None) -> BusSpec | None:
    """The bus configured for ``role`` in python-can's config context, or None.

    Reads what ``can.Bus(config_context=role)`` reads for that context: the environment
    (``CAN_INTERFACE_<role>``, ``CAN_CHANNEL_<role>``, ``CAN_BITRATE_<role>``,
    ``CAN_CONFIG_<role>`` as JSON) over the ``[<role>]`` section of the config files
    (``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc``; or ``config_path``).
    Unlike ``can.util.load_config`` it does not fall back to the unsuffixed variables
    and the ``[default]`` section: those usually name the user's one real adapter, and
    both roles would land on it (the io bus is emulated wiring, never the vehicle's).
    """
    config: dict[str, Any] = {}
    for source in (load_environment_config(role), load_file_config(config_path, role)):
        for key, value in source.items():
            config.setdefault(key, value)
    if "bustype" in config:  # python-can's legacy name
        config.setdefault("interface", config.pop("bustype"))
    if not config:
        return None
    where = f"python-can config context {role!r} (CAN_*_{role} variables, [{role}] section)"
    interface = config.pop("interface", None)
    if not interface:
        raise SpecError(f"{where} sets {sorted(config)} but no interface; set CAN_INTERFACE_{role}")
    channel = config.pop("channel", None)
    bitrate = config.pop("bitrate", None)
    try:
        bitrate = None if bitrate in (None, "") else int(bitrate)
        options = {
            key: cast_from_string(value) if isinstance(value, str) else value
            for key, value in config.items()
        }
        return BusSpec(str(interface), None if channel is None else str(channel), bitrate, options)
    except (SpecError, ValueError) as error:
        raise SpecError(f"{where}: {error}") from None


def socketcan_problem(channel: str) -> str | None:
    """Why ``socketcan:<channel>`` cannot be used here, or None if it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this platform has no SocketCAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as error:
        return f"this kernel has no SocketCAN ({error.strerror})"
    flags_path = f"/sys/class/net/{channel}/flags"
    if not os.path.exists(flags_path):
        return f"there is no {channel} link"
    with open(flags_path) as flags_file:
        if not int(flags_file.read(), 16) & 0x1:  # IFF_UP
            return f"{channel} is down (sudo ip link set up {channel})"
    return None


def _role_defaults(role: str) -> RoleDefaults:
    try:
        return ROLES[role]
    except KeyError:
        raise ValueError(f"unknown bus role {role!r}: use one of {sorted(ROLES)}") from None


def resolve_spec(
    role: str,
    spec: str | BusSpec | None = None,
    *,
    config_path: str | None = None,
    probe: Callable[[str], str | None] = socketcan_problem,
) -> BusSpec:
    """Choose the bus for ``role`` ("vehicle" or "io").

    Precedence: the explicit ``spec``; else python-can's config context for the role
    (:func:`spec_from_config_context`); else ``socketcan:vcan0`` (vehicle) /
    ``socketcan:vcan1`` (io) if ``probe`` finds it usable; else the loopback fallback,
    announced in one INFO line.
    """
    defaults = _role_defaults(role)
    if isinstance(spec, BusSpec):
        return spec
    if spec is not None:
        return parse_spec(spec)
    configured = spec_from_config_context(role, config_path)
    if configured is not None:
        log.debug("%s bus from python-can config context: %s", role, configured)
        return configured
    problem = probe(defaults.socketcan_channel)
    if problem is None:
        return BusSpec("socketcan", defaults.socketcan_channel)
    fallback = defaults.fallback
    log.info(
        "%s bus: %s, so it runs on the loopback multicast fallback %s (this host only); "
        "watch it with: %s",
        role,
        problem,
        fallback,
        sniff_hint(fallback),
    )
    return fallback


def _loopback_kwargs(spec: BusSpec, role: str) -> dict[str, Any]:
    kwargs: dict[str, Any] = dict(spec.options)
    kwargs["channel"] = spec.channel or _role_defaults(role).group
    return kwargs


def _remedy(spec: BusSpec, role: str) -> str:
    fallback = f"or run without it on the loopback fallback: --{role} loopback"
    if spec.interface == "socketcan" and (spec.channel or "").startswith("vcan"):
        return f"{_VCAN_HOWTO.format(ch=spec.channel)}, {fallback}"
    if spec.interface == "socketcan":
        link, bitrate = spec.channel or "can0", spec.bitrate or 500_000
        return (
            f"check `ip link show {link}`; bring it up with "
            f"`sudo ip link set {link} up type can bitrate {bitrate}`, {fallback}"
        )
    if spec.interface == LOOPBACK_INTERFACE:
        return "check the group (239.x.y.z) and port options"
    return f"check the adapter is connected and its driver installed, {fallback}"


def open_bus(spec: BusSpec | str, role: str, **overrides: Any) -> can.BusABC:
    """Open the bus a SPEC names, for ``role`` ("vehicle" or "io").

    ``loopback`` opens :class:`LoopbackMulticastBus` directly (no entry point needed; a
    missing channel means the role's default group). Anything else goes through
    ``can.Bus(..., ignore_config=True)``: the SPEC is complete, so python-can's config
    files must not add settings behind its back. ``overrides`` (e.g. ``can_filters``,
    ``receive_own_messages``) are passed to the bus over the SPEC's options.

    :raises BusOpenError: one line naming the SPEC, the cause and what to do.
    :raises SpecError: if ``spec`` is a string that does not parse.
    """
    _role_defaults(role)
    if isinstance(spec, str):
        spec = parse_spec(spec)
    try:
        if spec.interface == LOOPBACK_INTERFACE:
            return LoopbackMulticastBus(**{**_loopback_kwargs(spec, role), **overrides})
        if spec.interface not in can.VALID_INTERFACES:
            raise BusOpenError(
                f"cannot open {role} bus {spec}: unknown interface {spec.interface!r}; "
                f"known: {', '.join(sorted(can.VALID_INTERFACES | {LOOPBACK_INTERFACE}))}",
                spec,
                role,
            )
        kwargs: dict[str, Any] = {**spec.options, **overrides}
        if spec.bitrate is not None:
            kwargs["bitrate"] = spec.bitrate
        return can.Bus(interface=spec.interface, channel=spec.channel, ignore_config=True, **kwargs)
    except BusOpenError:
        raise
    except _OPEN_ERRORS as error:
        cause = " ".join(str(error).split()) or type(error).__name__  # keep it one line
        if spec.interface == "socketcan" and (problem := socketcan_problem(spec.channel or "")):
            cause = problem  # clearer than the bare errno ("Address family not supported")
        raise BusOpenError(
            f"cannot open {role} bus {spec}: {cause}; {_remedy(spec, role)}", spec, role
        ) from error


def sniff_hint(spec: BusSpec) -> str:
    """A command line that shows the traffic of the bus ``spec`` names.

    python-can's logger finds the ``loopback`` plug-in only when the package's entry point
    is registered (``pip install -e .``); otherwise this module's own dumper is named.
    """
    if spec.interface == "socketcan":
        return f"candump -L {spec.channel or 'any'}"
    if spec.interface == "virtual":
        return "nothing outside this process: python-can virtual buses are in-process only"
    options = dict(spec.options)
    channel = spec.channel
    if spec.interface == LOOPBACK_INTERFACE:
        channel = channel or VEHICLE_GROUP
        options.setdefault("port", DEFAULT_PORTS.get(channel, DEFAULT_PORT))
        if LOOPBACK_INTERFACE not in can.VALID_INTERFACES:
            return f"python -m firmware.runtime.loopback {channel} --port={options['port']}"
    command = f"python -m can.logger -i {spec.interface}"
    if channel is not None:
        command += f" -c {channel}"
    if spec.bitrate is not None:
        command += f" -b {spec.bitrate}"
    if options:
        pairs = " ".join(f"{key}={_format_value(value)}" for key, value in options.items())
        command += f" --bus-kwargs {pairs}"
    return command


# Buses in this process or between processes of one host, with no CAN controller behind
# them: an error frame on one is a frame some bus object sent, never a driver's report.
_CONTROLLERLESS_BUSES: tuple[type[can.BusABC], ...] = (VirtualBus, InProcBus)
_CONTROLLERLESS_MODULES = ("can.interfaces.udp_multicast",)
_SYS_NET = "/sys/class/net"


@functools.lru_cache(maxsize=16)
def _socketcan_has_controller(channel: str) -> bool:
    """A SocketCAN link backed by a device (USB, PCI, SPI: ``/sys/class/net/X/device``)
    has a controller whose driver makes its error frames; a vcan/vxcan link has none, and
    an error frame on it is one some process wrote to the link."""
    return os.path.exists(os.path.join(_SYS_NET, channel, "device"))


def error_frame_is_own(bus: can.BusABC, msg: can.Message) -> bool:
    """Whether the error frame `msg`, received on `bus`, describes `bus`'s own controller.

    The one place that decides it. A bus object that knows (the loopback fallback's
    `LoopbackMulticastBus.own_error_frame`: only the controller faults injected on that
    object) answers itself; the in-process, virtual and UDP-multicast buses have no
    controller, so their error frames are other senders' frames; SocketCAN's are the
    driver's when the link has a device behind it (not on vcan); any other interface is a
    real adapter whose driver makes them.
    """
    own = getattr(bus, "own_error_frame", None)
    if callable(own):
        return bool(own(msg))
    if isinstance(bus, _CONTROLLERLESS_BUSES):
        return False
    module = type(bus).__module__
    if module.startswith(_CONTROLLERLESS_MODULES):
        return False
    if module.startswith("can.interfaces.socketcan"):
        return _socketcan_has_controller(str(bus.channel))
    return True
