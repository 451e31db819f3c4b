"""The violation bracket on a property with fixed inputs (``aquashield bench bracket``).

A VNN-LIB property is built from a shipped feed-forward discrete policy (default: the
Rainbow baseline, 17-64-64-7): the ten side rays (0-4, 10-14) are fixed at the readings of a
boat with obstacles near on both sides, the five front rays, the target distance and its
bearing (7 inputs) range over their whole domain, and the unsafe set is "the policy takes one
of the actions F". Among the single actions and adjacent pairs, F is the one whose violated
share of the box (by 200,000 uniform samples) is nearest ``target`` (40 %). The verifier
then brackets the violated share in ``timeout`` seconds with the whole-box metric; the bench
prints the bracket, its width and the sampled share, which must lie inside it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from aquashield.core.contract import N_OBS

FREE = (5, 6, 7, 8, 9, 15, 16)
"""The inputs that range over their domain: the front rays, target distance and bearing."""
SIDES = np.array([0.20, 0.18, 0.22, 0.30, 0.45, 0.0, 0.0, 0.0, 0.0, 0.0, 0.40, 0.28, 0.21, 0.19, 0.17])
"""The fixed side-ray readings (share of the lidar's range): near on both sides."""


def build(policy: Path, out: Path, target: float = 0.4, samples: int = 200_000, seed: int = 0) -> tuple[Path, float]:
    """Writes the VNN-LIB file; returns it and the sampled violated share of its box."""
    from aquashield.shield.network import load_onnx

    net = load_onnx(policy)
    m = net.output_size()
    lo, hi = np.zeros(N_OBS), np.zeros(N_OBS)
    lo[:15], hi[:15] = SIDES, SIDES
    for j in FREE:
        lo[j], hi[j] = (-1.0, 1.0) if j == 16 else (0.0, 1.0)
    rng = np.random.default_rng(seed)
    x = lo + (hi - lo) * rng.random((samples, N_OBS))
    act = net.evaluate(x).argmax(axis=1)
    options = [(a,) for a in range(m)] + [(a, a + 1) for a in range(m - 1)]
    share = {F: float(np.isin(act, F).mean()) for F in options}
    F = min(options, key=lambda f: abs(share[f] - target))
    lines = [f"; {policy.name}: side rays fixed, front rays, target distance and bearing free;",
             f"; unsafe: the argmax is one of {list(F)} (sampled share {share[F]:.4f})"]
    lines += [f"(declare-const X_{i} Real)" for i in range(N_OBS)]
    lines += [f"(declare-const Y_{k} Real)" for k in range(m)]
    for i in range(N_OBS):
        lines += [f"(assert (>= X_{i} {float(lo[i])!r}))", f"(assert (<= X_{i} {float(hi[i])!r}))"]
    others = [k for k in range(m) if k not in F]
    clauses = ["(and " + " ".join(f"(>= Y_{j} Y_{k})" for k in others) + ")" for j in F]
    lines.append("(assert (or " + " ".join(clauses) + "))")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    return out, share[F]


def run(policy: Path, out_dir: Path, timeout_s: float = 60.0, workers: int = 2) -> dict:
    from aquashield.shield.verify import VerifyConfig, run_verify

    spec, sampled = build(policy, out_dir / "bracket.vnnlib")
    t0 = time.perf_counter()
    results, _, _ = run_verify(VerifyConfig(policy, spec, timeout_s, workers, metric=True, samples=20_000))
    res = results[0][1]
    return {"policy": str(policy), "property": str(spec), "free_inputs": len(FREE), "sampled_share": sampled,
            "violation_lower": res.violation_lower, "violation_upper": res.violation_upper,
            "width": res.violation_upper - res.violation_lower, "boxes": res.boxes, "decided_by": res.decided_by,
            "seconds": round(res.seconds, 1), "wall_s": round(time.perf_counter() - t0, 1), "timeout_s": timeout_s}


def table(r: dict) -> str:
    inside = r["violation_lower"] <= r["sampled_share"] <= r["violation_upper"]
    return (f"{r['policy']}: {r['free_inputs']} free inputs, sampled violation {100 * r['sampled_share']:.2f} %\n"
            f"bracket [{100 * r['violation_lower']:.2f} %, {100 * r['violation_upper']:.2f} %], width "
            f"{100 * r['width']:.2f} points, verified in {r['seconds']:.0f} s (budget {r['timeout_s']:g} s; "
            f"{r['wall_s']:.0f} s with the property's construction and the sampled estimate); sampled share "
            f"{'inside' if inside else 'OUTSIDE'} the bracket\nboxes {r['boxes']}, decided by {r['decided_by']}")
