"""Completeness figures on the public suites (``aquashield bench verify``).

Runs every instance of the ACAS Xu and cartpole suites (found under
``$AQUASHIELD_BENCHMARKS/verification``, default ``../shared/benchmarks``) with each bound
method and a per-instance time budget, and prints how many instances each method
decides, whether any decision contradicts the ground truth, and the total time.
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

from aquashield.shield.bab import Method, ort_confirmer, verify
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import load_vnnlib


def benchmarks_dir() -> Path:
    """The VNN-COMP suites: ``$AQUASHIELD_BENCHMARKS/verification``, by default
    ``../shared/benchmarks/verification`` from the working directory (a checkout's root)."""
    return Path(os.environ.get("AQUASHIELD_BENCHMARKS", "../shared/benchmarks")) / "verification"


def run_suite(suite: str, method: Method, timeout_s: float, workers: int, progress: bool = True) -> dict:
    root = benchmarks_dir() / suite
    with open(root / "instances.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    from tqdm import tqdm

    counts = {"holds": 0, "violated": 0, "unknown": 0, "wrong": 0}
    t0 = time.perf_counter()
    nets: dict[str, object] = {}
    for r in tqdm(rows, desc=f"{suite} {method.name.lower()}", disable=not progress):
        net = nets.setdefault(r["onnx"], load_onnx(root / r["onnx"]))
        spec = load_vnnlib(root / r["vnnlib"], net.input_size, net.output_size())
        res = verify(net, spec, method, timeout_s, workers=workers,
                     confirm=ort_confirmer(root / r["onnx"], spec, net.inputs))
        got = res.outcome.name.lower()
        counts[got] += 1
        counts["wrong"] += got not in ("unknown", r["expected"])
    counts["instances"] = len(rows)
    counts["seconds"] = time.perf_counter() - t0
    return counts


def run(timeout_s: float = 60.0, workers: int = 2, suites: tuple[str, ...] = ("cartpole", "acasxu"),
        methods: tuple[Method, ...] = (Method.INTERVAL, Method.SYMBOLIC)) -> str:
    if not (benchmarks_dir() / "acasxu" / "instances.csv").is_file():
        raise FileNotFoundError(f"VNN-COMP suites not found under {benchmarks_dir()}; set AQUASHIELD_BENCHMARKS")
    lines = [f"{'suite':<10}{'method':<10}{'decided':>9}{'holds':>7}{'violated':>10}{'unknown':>9}{'wrong':>7}"
             f"{'seconds':>9}   (budget {timeout_s:g} s per instance, {workers} workers)"]
    for suite in suites:
        for m in methods:
            c = run_suite(suite, m, timeout_s, workers)
            lines.append(f"{suite:<10}{m.name.lower():<10}{c['holds'] + c['violated']:>5}/{c['instances']:<3}"
                         f"{c['holds']:>7}{c['violated']:>10}{c['unknown']:>9}{c['wrong']:>7}{c['seconds']:>9.0f}")
    return "\n".join(lines)
