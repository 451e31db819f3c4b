"""Verification throughput per execution backend (``aquashield bench backends``).

Verifies one decision property of a shipped policy to a fixed bisection depth (the same
tree of sub-boxes whatever the backend) with the local process pool and with Ray on the
same cores, in interleaved rounds, and prints sub-boxes per second, Ray's overhead as a
ratio of the two, and whether both produced the same result and index.
"""

from __future__ import annotations

import hashlib
import statistics
import tempfile
import time
from pathlib import Path

from aquashield import policies
from aquashield.core.backend import Backend
from aquashield.core.index import write_index
from aquashield.shield.bab import Method, Result, verify
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import PROPERTY_DIR, load_spec
from aquashield.shield.verify import extend_with_state_invariant

POLICY = policies.model("baselines/rainbow")
"""A feed-forward policy the verifier does not decide at the root (the certified students are
proven in one sub-box), so that the batches have work."""
PROPERTIES = PROPERTY_DIR / "paper_discrete.toml"


def _index_digest(sha: str, spec, res: Result) -> str:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "index.shield"
        write_index(path, sha, [(spec, res)])
        return hashlib.sha256(path.read_bytes()).hexdigest()


def run(max_depth: int = 14, rounds: int = 3, workers: int = 2, policy: Path = POLICY, prop: int = 0,
        address: str | None = None) -> str:
    net = load_onnx(policy)
    specs = load_spec(PROPERTIES, None, net.output_size())
    if not 0 <= prop < len(specs):
        raise ValueError(f"--property {prop}: {PROPERTIES} has properties 0..{len(specs) - 1}")
    spec, _ = extend_with_state_invariant(net, specs[prop], horizon=600)
    backends = {"local": Backend(), "ray": Backend("ray", address)}
    from aquashield.core.backend import ensure_ray

    ensure_ray(address)  # Ray starts or is joined once, outside the timed runs
    times: dict[str, list[float]] = {k: [] for k in backends}
    outcome: dict[str, tuple] = {}
    boxes = 0
    for _ in range(rounds):
        for name, backend in backends.items():
            t0 = time.perf_counter()
            res = verify(net, spec, Method.SYMBOLIC, timeout_s=float("inf"), max_depth=max_depth, workers=workers,
                         stop_at_counterexample=False, backend=backend)
            times[name].append(time.perf_counter() - t0)
            boxes = len(res.tree.label)
            outcome[name] = (res.outcome, res.violation_lower, res.violation_upper, res.boxes,
                             _index_digest(net.sha256, spec, res))
    same = outcome["local"] == outcome["ray"]
    med = {k: statistics.median(v) for k, v in times.items()}
    lines = [f"{policy.name}, property {spec.name}, symbolic bounds, depth <= {max_depth}: {boxes} sub-boxes bounded, "
             f"{workers} workers, median of {rounds} interleaved rounds",
             f"{'backend':<8}{'seconds':>9}{'sub-boxes/s':>13}"]
    for k in backends:
        lines.append(f"{k:<8}{med[k]:>9.2f}{boxes / med[k]:>13.0f}")
    lines.append(f"Ray / local wall-clock: {med['ray'] / med['local']:.2f}x; same result and index: {same}")
    return "\n".join(lines)
