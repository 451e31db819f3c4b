"""The shipped policies: ONNX models with their shield indexes, verification reports and provenance.

``discrete`` and ``continuous`` are the policies flown by default; ``teacher/discrete`` is the
ensemble both were distilled from. Each ``NAME.onnx`` has ``NAME.shield`` (its index),
``NAME.provenance.json`` (how it was trained, verified and tested) and ``NAME_report/``.
"""

from __future__ import annotations

from pathlib import Path

DIR = Path(__file__).resolve().parent
"""The folder holding the shipped files (inside the installed package, or the checkout's ``policies/``)."""
NAMES = ("discrete", "continuous", "teacher/discrete")


def model(name: str) -> Path:
    """The ONNX file of the shipped policy ``name`` (one of :data:`NAMES`)."""
    if name not in NAMES:
        raise ValueError(f"no shipped policy {name!r}; the shipped policies are {', '.join(NAMES)}")
    return DIR / f"{name}.onnx"


def index(name: str) -> Path:
    """The shield index of the shipped policy ``name``."""
    return model(name).with_suffix(".shield")
