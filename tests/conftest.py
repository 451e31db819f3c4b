"""Shared fixtures: open FMUs with given parameters, place boats exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest

CALM = {"waves.Hs": 0.0, "waves.HsMin": 0.0, "waves.HsMax": 0.0, "gps.noiseStd": 0.0,
        "compass.noiseStd": 0.0}
"""Calm water, noiseless sensors."""
OPEN_WATER = {"arena.northMin": -500.0, "arena.northMax": 500.0, "arena.eastMin": -500.0, "arena.eastMax": 500.0}


@pytest.fixture
def open_fmu():
    """Factory: ``open_fmu(n_boats, **parameters)`` -> BatchFmu, closed after the test."""
    opened: list[BatchFmu] = []

    def factory(n_boats: int = 1, params: dict | None = None) -> BatchFmu:
        fmu = BatchFmu.open(n_boats, params or {})
        opened.append(fmu)
        return fmu

    yield factory
    for f in opened:
        f.close()


def place(fmu: BatchFmu, poses: list[tuple[float, float, float]], seed: int = 1) -> None:
    """Resets boat k to poses[k] = (north_m, east_m, heading_deg) and applies it."""
    fmu.request_resets([ResetRequest(k, n, e, math.radians(h), seed + k) for k, (n, e, h) in enumerate(poses)])
    fmu.inputs[:] = 0.0
    fmu.step()


def col(fmu: BatchFmu, field: str) -> np.ndarray:
    return fmu.outputs[:, fmu.out_index[field]].copy()
