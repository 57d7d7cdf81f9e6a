"""The boards' SecOC key: where a node finds it, and the codecs it authenticates with.

One 128-bit key is shared by every board of a scooter (`can_db.secoc`). By default it is a
per-user file, made once: ``$XDG_CONFIG_HOME/escooter/secoc.key`` (``~/.config/…``), 32 hex
digits, mode 0600 in a 0700 directory. So `escooter run`, scripts/launch_bus.sh and a board
started on its own with `escooter node` (the HIL case) on the same host find the same key
without a flag; ``--secoc-key FILE`` names another (copy it to each board of a bench), and
``--no-auth`` turns authentication off, with a warning, for hardware without AES.

A key file that others may read is refused, as ssh refuses such a private key: the key is
what keeps a rogue sender's torque off the motors.
"""

from __future__ import annotations

import logging
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from can_db.codec import Codec
from can_db.secoc import KEY_BYTES, SecOCSession
from firmware.boards.base import VEHICLE
from firmware.runtime.routing import default_codec

log = logging.getLogger(__name__)

KEY_FILE_NAME = "secoc.key"


class KeyFileError(Exception):
    """A key file that cannot be used; the message says which and what to do."""


def default_key_file() -> Path:
    """The per-user key file: under $XDG_CONFIG_HOME (default ~/.config)/escooter/."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "escooter" / KEY_FILE_NAME


def read_key(path: Path) -> bytes:
    """The key in `path`: 32 hex digits (whitespace ignored), readable by its owner only."""
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise KeyFileError(
            f"SecOC key file {path} does not exist: copy the key of the other boards there "
            f"(or leave --secoc-key out for the per-user {default_key_file()})"
        ) from None
    except (OSError, UnicodeDecodeError) as error:
        raise KeyFileError(f"cannot read SecOC key file {path}: {error}") from None
    if mode & 0o077:
        raise KeyFileError(
            f"SecOC key file {path} can be read by others (mode {mode & 0o777:o}): "
            f"`chmod 600 {path}`, and make a new key if others may have read it"
        )
    digits = "".join(text.split())
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise KeyFileError(
            f"SecOC key file {path} must hold {2 * KEY_BYTES} hex digits (an AES-128 key), "
            f"got {len(digits)} characters: restore it, or delete it to have a new one made "
            "(then copy it to every board)"
        )
    return key


def ensure_key(path: Path) -> bytes:
    """The key in `path`, made there first (random, 0600) when the file does not exist.

    Two processes making it at once agree: the file is created exclusively, complete, by
    a rename, and the loser reads the winner's.
    """
    if path.exists():
        return read_key(path)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as out:
            out.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
        try:
            os.link(tmp, path)  # fails if another process made it meanwhile
            log.info("made a new SecOC key in %s (copy it to any other board)", path)
        except FileExistsError:
            pass
        finally:
            tmp.unlink(missing_ok=True)
    except OSError as error:
        raise KeyFileError(
            f"cannot make the SecOC key file {path}: {error}; name a key file with --secoc-key FILE"
        ) from None
    return read_key(path)


@dataclass(frozen=True)
class Security:
    """How a node authenticates: its key, or None for authentication off."""

    key: bytes | None
    source: str  # where the key came from, for the log ("off" when there is none)

    @classmethod
    def off(cls) -> Security:
        return cls(None, "off")

    @classmethod
    def from_options(cls, key_file: Path | None = None, no_auth: bool = False) -> Security:
        """``--secoc-key FILE`` (must exist), ``--no-auth``, or the per-user default key
        (made on first use).

        :raises KeyFileError: a key file that cannot be used, or both options given.
        """
        if no_auth:
            if key_file is not None:
                raise KeyFileError("--no-auth and --secoc-key contradict each other: give one")
            return cls.off()
        if key_file is not None:
            return cls(read_key(key_file), str(key_file))
        path = default_key_file()
        return cls(ensure_key(path), str(path))

    def codecs(self, node: str) -> dict[str, Codec]:
        """The codecs of one node (`Node(codecs=…)`): the vehicle bus's with this node's
        own `SecOCSession`; the io bus (the emulated wiring) is not secured."""
        return {VEHICLE: default_codec(VEHICLE).with_session(SecOCSession(self.key, node))}

    def announce(self, node: str) -> None:
        """One line in the node's log: authenticated with which key, or the warning."""
        if self.key is None:
            log.warning(
                "%s: authentication OFF (--no-auth): TORQUE_CMD and WHEEL_STATUS carry a "
                "CRC only, so any sender on the bus can command torque or hide a wheel "
                "fault; use it only for hardware without AES, and on a closed bench",
                node,
            )
        else:
            log.info("%s: frames authenticated (AES-CMAC) with the key in %s", node, self.source)
