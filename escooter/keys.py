"""The boards' SecOC key: where a node finds it, and the codecs it authenticates with.

One 128-bit key is shared by every board of a scooter (`can_db.secoc`). By default it is a
per-user file, made once: ``$XDG_CONFIG_HOME/escooter/secoc.key`` (``~/.config/…``), 32 hex
digits, mode 0600 in a 0700 directory. So `escooter run`, scripts/launch_bus.sh and a board
started on its own with `escooter node` (the HIL case) on the same host find the same key
without a flag; ``--secoc-key FILE`` names another (copy it to each board of a bench), and
``--no-auth`` turns authentication off, with a warning, for hardware without AES.

A key file that others may read or change is refused with one line, as ssh refuses such a
private key: a symbolic link, anything but a regular file (a FIFO would block the reader),
a file of another user's, mode looser than 0600, or one in a directory others can write.
The key is what keeps a rogue sender's torque off the motors.
"""

from __future__ import annotations

import logging
import os
import pwd
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

from can_db.codec import Codec
from can_db.secoc import KEY_BYTES, SecOCSession
from firmware.boards.base import VEHICLE
from firmware.runtime.routing import default_codec

log = logging.getLogger(__name__)

KEY_FILE_NAME = "secoc.key"
# A key file is 33 bytes; more than this is no key file, and is not read further.
MAX_KEY_FILE_BYTES = 4096


class KeyFileError(Exception):
    """A key file that cannot be used; the message says which and what to do."""


def default_key_file() -> Path:
    """The per-user key file: under $XDG_CONFIG_HOME (default ~/.config)/escooter/."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "escooter" / KEY_FILE_NAME


def read_key(path: Path) -> bytes:
    """The key in `path`: 32 hex digits (whitespace ignored), in a regular file of this
    user's, readable by its owner only, in a directory no one else can write (ssh's rules
    for a private key). Nothing but such a file is opened, so a FIFO or a device never
    blocks the caller.

    :raises KeyFileError: one line: what is wrong with the file and what to do.
    """
    try:
        st = os.lstat(path)  # lstat: a symbolic link is judged, not followed
    except FileNotFoundError:
        raise KeyFileError(
            f"SecOC key file {path} does not exist: copy the key of the other boards there "
            f"(or leave --secoc-key out for the per-user {default_key_file()})"
        ) from None
    except OSError as error:
        raise KeyFileError(
            f"cannot read SecOC key file {path}: {error.strerror or error}"
        ) from None
    _check_file(path, st)
    check_key_directory(path)
    return _parse(path, _read_regular(path, st))


def _check_file(path: Path, st: os.stat_result) -> None:
    """The file itself: a regular file, this user's, its mode 0600 or stricter."""
    mode = st.st_mode
    if stat.S_ISLNK(mode):
        # Whoever can change the link, or what it points to, chooses the key.
        raise KeyFileError(
            f"SecOC key file {path} is a symbolic link (to {_link_target(path)}): name the "
            "file it points to with --secoc-key, or put a copy of it (mode 600) in its place"
        )
    if not stat.S_ISREG(mode):
        raise KeyFileError(
            f"SecOC key file {path} is {_kind(mode)}, not a regular file: a key is a file "
            "of 32 hex digits; name such a file with --secoc-key"
        )
    if st.st_uid != os.geteuid():
        # Its owner can rewrite it whatever its mode: that user would choose the key.
        raise KeyFileError(
            f"SecOC key file {path} belongs to {_user(st.st_uid)}, not to {_user(os.geteuid())} "
            f"who runs this: copy it to a file of your own (`install -m 600 {path} FILE`, "
            "then --secoc-key FILE)"
        )
    if mode & 0o077:
        raise KeyFileError(
            f"SecOC key file {path} can be read or written by others (mode "
            f"{stat.S_IMODE(mode):o}): `chmod 600 {path}`, and make a new key if others may "
            "have read it"
        )


def check_key_directory(path: Path) -> None:
    """The directories above key file `path`, as ssh checks a key's: each this user's or
    root's, its own directory writable by them alone, an ancestor either that or sticky
    (as /tmp: no one can rename what is not theirs in it). Anyone who can write a
    directory on the way can put another file, or another directory, in the key's place.

    :raises KeyFileError: one line naming the directory and what to do.
    """
    directory = Path(os.path.realpath(os.path.dirname(os.path.abspath(path))))
    me = os.geteuid()
    for depth, place in enumerate((directory, *directory.parents)):
        try:
            st = os.stat(place)
        except OSError as error:
            raise KeyFileError(
                f"cannot check the directory {place} of SecOC key file {path}: "
                f"{error.strerror or error}"
            ) from None
        if st.st_uid not in (me, 0):
            raise KeyFileError(
                f"SecOC key file {path} lies in {place}, which belongs to {_user(st.st_uid)}: "
                "that user could put another key in its place; keep the key in a directory "
                "of your own (mode 700)"
            )
        writable = st.st_mode & 0o022
        if writable and (depth == 0 or not st.st_mode & stat.S_ISVTX):
            raise KeyFileError(
                f"SecOC key file {path} lies in {place}, which others can write (mode "
                f"{stat.S_IMODE(st.st_mode):o}): they could put another key in its place; "
                f"`chmod go-w {place}`, or keep the key in a directory of your own (mode 700)"
            )


def _read_regular(path: Path, st: os.stat_result) -> bytes:
    """The bytes of the regular file `st` describes, opened so that it cannot block: no
    link followed, non-blocking, and refused if another file took its name meanwhile."""
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC
    try:
        fd = os.open(path, flags)
    except OSError as error:
        raise KeyFileError(
            f"cannot read SecOC key file {path}: {error.strerror or error}"
        ) from None
    try:
        opened = os.fstat(fd)
        if (opened.st_dev, opened.st_ino) != (st.st_dev, st.st_ino) or not stat.S_ISREG(
            opened.st_mode
        ):
            raise KeyFileError(
                f"SecOC key file {path} was replaced while it was read: someone else can "
                "write its directory? Check it, then run again"
            )
        # Bounded: a key is 33 bytes; a huge file is not one, and need not be read whole.
        data = os.read(fd, MAX_KEY_FILE_BYTES + 1)
    except OSError as error:
        raise KeyFileError(
            f"cannot read SecOC key file {path}: {error.strerror or error}"
        ) from None
    finally:
        os.close(fd)
    return data


def _parse(path: Path, data: bytes) -> bytes:
    digits = "".join(data[:MAX_KEY_FILE_BYTES].decode("ascii", "replace").split())
    try:
        key = bytes.fromhex(digits) if len(data) <= MAX_KEY_FILE_BYTES else b""
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        size = (
            f"{len(data)}+ bytes" if len(data) > MAX_KEY_FILE_BYTES else f"{len(digits)} characters"
        )
        raise KeyFileError(
            f"SecOC key file {path} must hold {2 * KEY_BYTES} hex digits (an AES-128 key), "
            f"got {size}: restore it, or delete it to have a new one made "
            "(then copy it to every board)"
        )
    return key


def _kind(mode: int) -> str:
    """What a non-regular file is, for the refusal."""
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a plain file"


def _link_target(path: Path) -> str:
    try:
        return os.readlink(path)
    except OSError:  # gone meanwhile: the refusal stands, the target is only a hint
        return "?"


def _user(uid: int) -> str:
    try:
        return f"user {pwd.getpwuid(uid).pw_name} (uid {uid})"
    except KeyError:
        return f"uid {uid}"


def ensure_key(path: Path) -> bytes:
    """The key in `path`, made there first (random, 0600) when nothing has that name.

    Two processes making it at once agree: the file is created exclusively, complete, by
    a rename, and the loser reads the winner's. A new key is never written into a
    directory others can write (`check_key_directory`).
    """
    if os.path.lexists(path):  # a dangling link too: read_key refuses it with its reason
        return read_key(path)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as error:
        raise KeyFileError(
            f"cannot make the SecOC key file {path}: {error.strerror or error}; name a key "
            "file with --secoc-key FILE"
        ) from None
    check_key_directory(path)
    try:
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
