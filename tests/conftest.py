"""Fixtures and helpers shared by the test modules.

Helpers are plain functions, imported as `from conftest import wait_for`: pytest puts this
directory on the path for the test modules beside it.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable

import pytest

from can_db import load_io, load_vehicle
from can_db.codec import Codec


def unique_channel(prefix: str = "test") -> str:
    """A python-can channel name no other test uses (virtual and in-process buses)."""
    return f"{prefix}-{uuid.uuid4().hex}"


def wait_for(condition: Callable[[], object], timeout: float = 3.0, poll_s: float = 0.01) -> bool:
    """True as soon as `condition()` is true, False when `timeout` seconds pass first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(poll_s)
    return bool(condition())


@pytest.fixture
def channel() -> str:
    return unique_channel()


@pytest.fixture(scope="session")
def vehicle() -> Codec:
    """The vehicle bus's codec (can_db/escooter.dbc)."""
    return Codec(load_vehicle())


@pytest.fixture(scope="session")
def io_codec() -> Codec:
    """The io bus's codec (can_db/plant_io.dbc)."""
    return Codec(load_io())
