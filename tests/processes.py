"""Helpers for tests that drive real child processes (the SITL, the daemon, the demo)."""

from __future__ import annotations

import time

import pytest


def wait_until(ready, what: str, timeout_s: float = 60.0, proc=None) -> None:
    """Polls ``ready()`` until it holds; fails after ``timeout_s``, and with the child's stderr
    if ``proc`` (a child process the condition depends on) exits first."""
    end = time.monotonic() + timeout_s
    while not ready():
        if proc is not None and proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr else ""
            pytest.fail(f"the process exited with {proc.returncode} before {what}: {err}")
        if time.monotonic() > end:
            pytest.fail(f"no sign of {what} after {timeout_s:g} s")
        time.sleep(0.05)


def wait_until_serving(proc, ready, what: str, timeout_s: float = 60.0) -> None:
    """Waits until ``proc`` is where the test needs it before the test signals it (its signal
    handlers installed, or its control loop flying; on a loaded machine starting Python, numpy
    and onnxruntime can take longer than any fixed sleep): :func:`wait_until` with ``proc``."""
    wait_until(ready, what, timeout_s, proc)
