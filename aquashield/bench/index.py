"""Shield-index query speed (``aquashield bench index``).

Builds a balanced bisection tree with 2**20 (1,048,576) leaves over the 17-dimensional
observation box, with random split dimensions and leaf labels (5 % violated or unknown,
in clusters), writes and reloads it as a real index file, then times point queries
(``labels_at``) and box queries (``box_touches_bad``, boxes of half-width 0.01 per input,
the size of the runtime's uncertainty box) one by one, and prints p50 and p99.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from aquashield.core.index import load_index, write_index
from aquashield.shield.bab import Label, Method, Outcome, Result, Tree
from aquashield.shield.spec import Spec, argmax_clauses


def synthetic_tree(depth: int = 20, n_inputs: int = 17, seed: int = 0) -> Tree:
    rng = np.random.default_rng(seed)
    lo, hi = np.zeros(n_inputs), np.ones(n_inputs)
    n_nodes = 2 ** (depth + 1) - 1
    dim = np.full(n_nodes, -1, np.int64)
    value = np.zeros(n_nodes)
    left = np.full(n_nodes, -1, np.int64)
    # Level order: node k at level L has children 2k+1, 2k+2 (consecutive, as the verifier writes them).
    boxes_lo, boxes_hi = lo[None].copy(), hi[None].copy()
    start = 0
    for level in range(depth):
        count = 2 ** level
        ks = np.arange(start, start + count)
        d = rng.integers(0, n_inputs, count)
        mid = 0.5 * (boxes_lo[np.arange(count), d] + boxes_hi[np.arange(count), d])
        dim[ks], value[ks], left[ks] = d, mid, 2 * ks + 1
        new_lo = np.repeat(boxes_lo, 2, axis=0)
        new_hi = np.repeat(boxes_hi, 2, axis=0)
        new_hi[0::2][np.arange(count), d] = mid
        new_lo[1::2][np.arange(count), d] = mid
        boxes_lo, boxes_hi = new_lo, new_hi
        start += count
    label = np.full(n_nodes, int(Label.SPLIT), np.int64)
    n_leaves = 2 ** depth
    leaf_labels = np.zeros(n_leaves, np.int64)
    bad_blocks = rng.random(n_leaves // 64) < 0.05  # clusters of 64 neighbouring leaves
    leaf_labels[np.repeat(bad_blocks, 64)] = np.where(rng.random(int(bad_blocks.sum()) * 64) < 0.6,
                                                      int(Label.VIOLATED), int(Label.UNKNOWN))
    label[start:] = leaf_labels
    tree = Tree([lo], [hi], 1)
    tree.dim, tree.value, tree.left, tree.label = dim.tolist(), value.tolist(), left.tolist(), label.tolist()
    tree.depth = [0] * n_nodes
    return tree


def run(queries: int = 20000) -> str:
    tree = synthetic_tree()
    spec = Spec("synthetic", ((tree.lo[0], tree.hi[0]),), argmax_clauses([0], 7), 7)
    res = Result("synthetic", Outcome.UNKNOWN, 0.0, 1.0, None, {}, 0.0, Method.SYMBOLIC.name.lower(), tree, False)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path = write_index(Path(tmp) / "synthetic.shield", "0" * 64, [(spec, res)])
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        idx = load_index(path)
        t_load = time.perf_counter() - t0
        size = path.stat().st_size
        t = idx.trees[0]
        rng = np.random.default_rng(1)
        pts = rng.random((queries, 17)).tolist()
        point_ns = []
        for x in pts:
            a = time.perf_counter_ns()
            t.labels_at(x)
            point_ns.append(time.perf_counter_ns() - a)
        box_ns, hits = [], 0
        for x in pts:
            lo = [v - 0.01 for v in x]
            hi = [v + 0.01 for v in x]
            a = time.perf_counter_ns()
            hits += t.box_touches_bad(lo, hi)
            box_ns.append(time.perf_counter_ns() - a)
    p = np.percentile
    return "\n".join([
        f"index: {t.n_leaves:,} leaves, {t.n_nodes:,} nodes, {size / 2**20:.1f} MiB; "
        f"write {t_write:.2f} s, load {t_load * 1e3:.0f} ms",
        f"point query (labels_at):       p50 {p(point_ns, 50) / 1e3:6.2f} us   p99 {p(point_ns, 99) / 1e3:6.2f} us"
        f"   ({queries} queries; target p99 < 20 us)",
        f"box query (box_touches_bad):   p50 {p(box_ns, 50) / 1e3:6.2f} us   p99 {p(box_ns, 99) / 1e3:6.2f} us"
        f"   (half-width 0.01, {hits / queries:.0%} touch a bad leaf; target p99 < 200 us)",
    ])


if __name__ == "__main__":
    print(run())
