"""The public VNN-COMP suites, found through AQUASHIELD_BENCHMARKS (default ../shared/benchmarks)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def benchmarks_dir() -> Path:
    return Path(os.environ.get("AQUASHIELD_BENCHMARKS", ROOT.parent / "shared" / "benchmarks")) / "verification"


@pytest.fixture(scope="session")
def benchmarks() -> Path:
    d = benchmarks_dir()
    if not (d / "acasxu" / "instances.csv").is_file():
        pytest.skip(f"VNN-COMP suites not found under {d}; set AQUASHIELD_BENCHMARKS to the folder that holds "
                    "verification/acasxu and verification/cartpole")
    return d
