"""The shipped policies: ONNX models with their shield indexes, verification reports and provenance.

``discrete`` and ``continuous`` are the policies flown by default; ``teacher/discrete`` is the
ensemble both were distilled from. Each ``NAME.onnx`` has ``NAME.shield`` (its index),
``NAME.provenance.json`` (how it was trained, verified and tested) and ``NAME_report/``.
``baselines/ppo`` and ``baselines/rainbow`` are weak policies of the project's own training
(66 and 70 % training success), shipped to show what the shield prevents: an ONNX file and
its provenance each, no index.
"""

from __future__ import annotations

from pathlib import Path

DIR = Path(__file__).resolve().parent
"""The folder holding the shipped files (inside the installed package, or the checkout's ``policies/``)."""
NAMES = ("discrete", "continuous", "teacher/discrete", "baselines/ppo", "baselines/rainbow")


def model(name: str) -> Path:
    """The ONNX file of the shipped policy ``name`` (one of :data:`NAMES`)."""
    if name not in NAMES:
        raise ValueError(f"no shipped policy {name!r}; the shipped policies are {', '.join(NAMES)}")
    return DIR / f"{name}.onnx"


def index(name: str) -> Path | None:
    """The shield index of the shipped policy ``name``; None for a policy shipped without one."""
    path = model(name).with_suffix(".shield")
    return path if path.is_file() else None


def provenance(name: str) -> Path:
    """The provenance file of the shipped policy ``name``."""
    return model(name).with_suffix(".provenance.json")
