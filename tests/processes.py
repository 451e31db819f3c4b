"""Helpers for tests that drive real child processes (the SITL, the daemon, the demo)."""

from __future__ import annotations

import time

import pytest


def wait_until_serving(proc, ready, what: str, timeout_s: float = 60.0) -> None:
    """Polls ``ready()`` until it holds, so that a test signals a child process only once that
    process is where the test needs it (its signal handlers installed, or its control loop
    flying; on a loaded machine starting Python, numpy and onnxruntime can take longer than any
    fixed sleep). Fails with the child's stderr if it exits first, and after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while not ready():
        if proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr else ""
            pytest.fail(f"the process exited with {proc.returncode} before {what}: {err}")
        if time.monotonic() > end:
            pytest.fail(f"no sign of {what} after {timeout_s:g} s")
        time.sleep(0.05)
