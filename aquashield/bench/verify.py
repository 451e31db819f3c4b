"""Completeness figures on the public suites (``aquashield bench verify``).

Runs every instance of the ACAS Xu and cartpole suites (found under
``$AQUASHIELD_BENCHMARKS/verification``, default ``../shared/benchmarks``) with each bound
method and a per-instance time budget, and prints how many instances each method
decides, whether any decision contradicts the ground truth, the total time and the median
time of a decided instance; a CSV per suite and method lists every instance.
"""

from __future__ import annotations

import csv
import os
import statistics
import time
from pathlib import Path

from aquashield.shield.bab import Method, ort_confirmer, verify
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import load_vnnlib


def benchmarks_dir() -> Path:
    """The VNN-COMP suites: ``$AQUASHIELD_BENCHMARKS/verification``, by default
    ``../shared/benchmarks/verification`` from the working directory (a checkout's root)."""
    return Path(os.environ.get("AQUASHIELD_BENCHMARKS", "../shared/benchmarks")) / "verification"


def run_suite(suite: str, method: Method, timeout_s: float, workers: int, progress: bool = True,
              only: str | None = None) -> dict:
    """Counts by outcome, wrong answers, total seconds and the median seconds of the decided
    instances; ``rows`` holds one record per instance. ``only``: a substring that the
    instance's network or property file name must contain."""
    root = benchmarks_dir() / suite
    with open(root / "instances.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if only is None or only in r["onnx"] or only in r["vnnlib"]]
    from tqdm import tqdm

    counts = {"holds": 0, "violated": 0, "unknown": 0, "wrong": 0}
    records = []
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
        records.append({"onnx": r["onnx"], "vnnlib": r["vnnlib"], "expected": r["expected"], "outcome": got,
                        "seconds": round(res.seconds, 3), "boxes": sum(res.boxes.values()),
                        "decided_by": " ".join(f"{k}:{v}" for k, v in sorted(res.decided_by.items()))})
    counts["instances"] = len(rows)
    counts["seconds"] = time.perf_counter() - t0
    decided = [r["seconds"] for r in records if r["outcome"] != "unknown"]
    counts["median_decided_s"] = float(statistics.median(decided)) if decided else float("nan")
    counts["rows"] = records
    return counts


def run(timeout_s: float = 60.0, workers: int = 2, suites: tuple[str, ...] = ("cartpole", "acasxu"),
        methods: tuple[Method, ...] = (Method.INTERVAL, Method.SYMBOLIC), only: str | None = None,
        out: Path | None = None) -> str:
    """The table of every (suite, method); with ``out``, one CSV per pair there, a row per
    instance (outcome, seconds, sub-boxes, what decided them)."""
    if not (benchmarks_dir() / "acasxu" / "instances.csv").is_file():
        raise FileNotFoundError(f"VNN-COMP suites not found under {benchmarks_dir()}; set AQUASHIELD_BENCHMARKS")
    lines = [f"{'suite':<10}{'method':<10}{'decided':>9}{'holds':>7}{'violated':>10}{'unknown':>9}{'wrong':>7}"
             f"{'seconds':>9}{'median':>8}   (budget {timeout_s:g} s per instance, {workers} workers; median: "
             "seconds per decided instance)"]
    for suite in suites:
        for m in methods:
            c = run_suite(suite, m, timeout_s, workers, only=only)
            lines.append(f"{suite:<10}{m.name.lower():<10}{c['holds'] + c['violated']:>5}/{c['instances']:<3}"
                         f"{c['holds']:>7}{c['violated']:>10}{c['unknown']:>9}{c['wrong']:>7}{c['seconds']:>9.0f}"
                         f"{c['median_decided_s']:>8.2f}")
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
                path = out / f"{suite}_{m.name.lower()}.csv"
                with open(path, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=list(c["rows"][0]) if c["rows"] else ["onnx"])
                    w.writeheader()
                    w.writerows(c["rows"])
                lines.append(f"  per instance: {path}")
    return "\n".join(lines)
