"""Bound throughput (``aquashield bench bounds``): sub-boxes bounded per second on one core.

Random sub-boxes of a policy's first property box, a given share of it wide in every input,
are bounded with one BLAS thread by each method, in the same run:

- ``interval``, ``crown-ibp``, ``crown``: the batched chain bounds of
  :mod:`aquashield.shield.chain` (interval arithmetic; back-substitution from the output
  with interval pre-activation bounds, its per-box products in single precision;
  back-substitution for every layer too: the verifier's symbolic method applies them in
  that order to the boxes still undecided), ``batch`` boxes per call;
- ``crown-ibp, f64``: CROWN-IBP in double precision throughout, for comparison;
- ``sweep``: the generic operator sweep of :mod:`aquashield.shield.bounds` (forward symbolic
  and back-substitution), ``batch`` boxes per call;
- ``sweep, one box``: the same, one box per call.

Each figure is the best of ``rounds`` timings of at least ``seconds`` each; the shares of
boxes that the bounds decide are printed beside them (the tighter the bounds, the more).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from aquashield.shield.bab import _labels, _spec_net
from aquashield.shield.bounds import backsub_values
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import load_spec


def _rate(fn, boxes: int, seconds: float, rounds: int) -> float:
    best = 0.0
    for _ in range(rounds):
        t0, n = time.perf_counter(), 0
        while True:
            fn()
            n += boxes
            dt = time.perf_counter() - t0
            if dt >= seconds:
                break
        best = max(best, n / dt)
    return best


def run(policy: Path, properties: Path, widths: tuple[float, ...] = (0.25, 0.125, 0.0625), batch: int = 4096,
        seconds: float = 1.0, rounds: int = 3, seed: int = 0) -> list[dict]:
    """One row per (width, method): boxes per second on one core and the share decided."""
    from threadpoolctl import threadpool_limits

    net = load_onnx(policy)
    spec = load_spec(properties, None, net.output_size())[0]
    snet, rows, chain = _spec_net(net, spec)
    if chain is None:
        raise ValueError(f"{policy} is not a feed-forward chain; the batched bounds need one")
    lo0, hi0 = spec.boxes[0]
    rng = np.random.default_rng(seed)
    out = []
    with threadpool_limits(1):
        for w in widths:
            span = (hi0 - lo0) * w
            lo = lo0 + (hi0 - lo0 - span) * rng.random((batch, lo0.size))
            hi = lo + span
            one_lo, one_hi = lo[:1], hi[:1]

            def sweep(a=lo, b=hi):
                return backsub_values(snet, a, b)[snet.outputs[0]]

            def crown(a=lo, b=hi):
                r = chain.crown(a, b)
                return r.lower, r.upper

            def crown_ibp(a=lo, b=hi):
                r = chain.crown_ibp(a, b)
                return r.lower, r.upper

            def crown_ibp64(a=lo, b=hi):
                r = chain.crown(a, b, intermediate="interval")
                return r.lower, r.upper

            def interval(a=lo, b=hi):
                r = chain.interval_bounds(a, b)
                return r.lower, r.upper

            methods = [("interval", interval, batch), ("crown-ibp", crown_ibp, batch),
                       ("crown-ibp, f64", crown_ibp64, batch), ("crown", crown, batch),
                       ("sweep", sweep, batch), ("sweep, one box", lambda a=one_lo, b=one_hi: sweep(a, b), 1)]
            for name, fn, n in methods:
                rate = _rate(fn, n, seconds if n > 1 else seconds / 2, rounds if n > 1 else 1)
                gl, gu = fn() if n > 1 else sweep()
                labels, _ = _labels(gl, gu, rows)
                out.append({"width": w, "method": name, "boxes_per_s": rate,
                            "decided": float((labels != 2).mean())})
    return out


def table(rows: list[dict], policy: Path) -> str:
    base = {r["width"]: r["boxes_per_s"] for r in rows if r["method"] == "sweep, one box"}
    lines = [f"sub-boxes bounded per second on one core, {policy} (first property box)",
             f"{'width':>8}  {'method':<16}{'boxes/s':>10}{'x one box':>11}{'decided':>9}"]
    for r in rows:
        lines.append(f"{r['width']:>8.4g}  {r['method']:<16}{r['boxes_per_s']:>10.0f}"
                     f"{r['boxes_per_s'] / base[r['width']]:>10.1f}x{100 * r['decided']:>8.1f}%")
    return "\n".join(lines)
