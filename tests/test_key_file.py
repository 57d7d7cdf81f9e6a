"""The SecOC key file is refused, with one line and exit 2, unless it is a regular file of
this user's, mode 0600, in directories no one else can write: as ssh refuses a private key.
A FIFO or a device is refused at once, never opened for a blocking read."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from escooter import cli
from escooter.keys import KeyFileError, ensure_key, read_key

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(16))
NOBODY = 65534  # a uid and gid no file of this test's belongs to
AS_ROOT = pytest.mark.skipif(os.geteuid() != 0, reason="giving a file away needs root")


def _key_file(directory: Path, name: str = "secoc.key") -> Path:
    """A good key file: 32 hex digits, mode 0600, this user's, in `directory` (made 0700)."""
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = directory / name
    path.write_text(KEY.hex() + "\n")
    path.chmod(0o600)
    return path


def _run_refuses(capsys: pytest.CaptureFixture[str], key: Path, tmp_path: Path) -> str:
    """`escooter run --secoc-key key` in this process: exit 2 before anything starts, one
    line on stderr, which is returned."""
    argv = ["run", "--scenario", "balance", "--log-dir", str(tmp_path / "out"), "--secoc-key"]
    status = cli.main([*argv, str(key)])
    out, err = capsys.readouterr()
    assert status == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert not (tmp_path / "out" / "vehicle.log").exists()  # nothing was started
    return lines[0]


def test_a_good_key_file_is_read(tmp_path: Path) -> None:
    assert read_key(_key_file(tmp_path / "keys")) == KEY


def test_a_fifo_as_the_key_file_is_refused_at_once(tmp_path: Path) -> None:
    # A subprocess with a deadline: reading a FIFO that no one writes blocks for ever, and
    # `escooter run` would hang silently, as it did.
    fifo = tmp_path / "keys" / "secoc.key"
    fifo.parent.mkdir(mode=0o700)
    os.mkfifo(fifo, 0o600)
    argv = [sys.executable, "-m", "escooter", "run", "--scenario", "balance"]
    argv += ["--log-dir", str(tmp_path / "out"), "--secoc-key", str(fifo)]
    try:
        done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("escooter run blocked reading a FIFO as its key file")
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1, done.stderr
    assert "FIFO" in done.stderr and "not a regular file" in done.stderr


def test_a_device_is_refused_as_no_regular_file(tmp_path: Path) -> None:
    # A character device of this user's with mode 0600 (the null device's numbers): only
    # what it is refuses it.
    device = tmp_path / "keys" / "secoc.key"
    device.parent.mkdir(mode=0o700)
    try:
        os.mknod(device, 0o600 | stat.S_IFCHR, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("this host may not make device nodes")
    with pytest.raises(KeyFileError, match="a character device, not a regular file"):
        read_key(device)


def test_a_symlink_to_a_good_key_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = _key_file(tmp_path / "real")
    link = tmp_path / "keys" / "secoc.key"
    link.parent.mkdir(mode=0o700)
    link.symlink_to(target)
    line = _run_refuses(capsys, link, tmp_path)
    assert f"{link} is a symbolic link (to {target})" in line
    assert read_key(target) == KEY  # the file it points to is good, named itself


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o1777], ids=["777", "770", "1777"])
def test_a_key_in_a_directory_others_can_write_is_refused(
    mode: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key = _key_file(tmp_path / "shared")
    key.parent.chmod(mode)  # after the umask: exactly this mode
    line = _run_refuses(capsys, key, tmp_path)
    assert f"lies in {key.parent}, which others can write (mode {mode:o})" in line
    assert "chmod go-w" in line


def test_a_sticky_ancestor_is_no_danger_but_a_writable_one_is(tmp_path: Path) -> None:
    # Under a sticky directory (as /tmp) no one renames the key's own directory away.
    sticky = tmp_path / "tmp"
    key = _key_file(sticky / "mine")
    sticky.chmod(0o1777)
    assert read_key(key) == KEY
    sticky.chmod(0o777)  # now anyone can put another "mine" there
    with pytest.raises(KeyFileError, match=f"lies in {sticky}, which others can write"):
        read_key(key)


@AS_ROOT
def test_a_key_file_of_another_user_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    key = _key_file(tmp_path / "keys")
    os.chown(key, NOBODY, NOBODY)
    line = _run_refuses(capsys, key, tmp_path)
    assert f"{key} belongs to" in line and f"uid {NOBODY}" in line
    assert "install -m 600" in line


@AS_ROOT
def test_a_key_in_a_directory_of_another_user_is_refused(tmp_path: Path) -> None:
    key = _key_file(tmp_path / "theirs")
    os.chown(key.parent, NOBODY, NOBODY)
    with pytest.raises(KeyFileError, match=f"lies in {key.parent}, which belongs to"):
        read_key(key)


def test_no_new_key_is_made_in_a_directory_others_can_write(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(KeyFileError, match="which others can write"):
        ensure_key(shared / "secoc.key")
    assert list(shared.iterdir()) == []  # no key there for others to read or swap


def test_a_dangling_link_in_the_keys_place_is_refused_not_written_through(
    tmp_path: Path,
) -> None:
    # Whoever planted the link would have the new key written where they chose.
    keys = tmp_path / "config" / "escooter"
    keys.mkdir(mode=0o700, parents=True)
    planted = tmp_path / "planted"
    (keys / "secoc.key").symlink_to(planted)
    with pytest.raises(KeyFileError, match="is a symbolic link"):
        ensure_key(keys / "secoc.key")
    assert not planted.exists()
