"""Waiting for a condition in a test: one polling helper for every test package (the server,
viewer and browser tests wait for threads, websockets and the controller process)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_for(predicate: Callable[[], T], timeout_s: float = 10.0, interval_s: float = 0.01) -> T:
    """Call ``predicate`` every ``interval_s`` until it returns a truthy value, and return that
    value; after ``timeout_s`` return its last (falsy) value, so ``assert wait_for(...)``
    fails with what it saw."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    return predicate()
