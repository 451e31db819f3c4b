"""The shield index: the verifier's bisection trees, stored for the onboard runtime.

File layout (version 1, little-endian)::

    b"AQSHIELD"  magic (8 bytes)
    u32          format version
    u32          header length H
    H bytes      header, UTF-8 JSON: model SHA-256, method, and per tree the property
                 (name, text SHA-256, unsafe clauses), its root boxes and node count
    per tree     int32 dim[n] | int32 left[n] | float64 value[n] | uint8 label[n] | uint8 bad[n]
                 (each array padded to 8 bytes)
    32 bytes     SHA-256 of everything before it

Node ``k`` is a leaf when ``left[k] < 0``; otherwise its children are ``left[k]`` (the part
with ``x[dim[k]] <= value[k]``) and ``left[k] + 1`` (``x[dim[k]] >= value[k]``); boxes are
closed, so a point on a split plane belongs to both. ``bad[k]`` says whether the subtree
holds a violated or unknown leaf, which lets box queries skip safe subtrees. Queries run
on memoryviews of the file's bytes: no per-node Python objects, a tree descent per query.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass
from enum import IntEnum
from operator import le
from pathlib import Path

import numpy as np

from aquashield.core.files import write_atomic

MAGIC = b"AQSHIELD"
VERSION = 1


class Label(IntEnum):
    """A node's label in a verifier's bisection tree."""

    HOLDS = 0
    VIOLATED = 1
    UNKNOWN = 2
    SPLIT = 3
    """An internal node of the tree."""


class IndexFileError(ValueError):
    """The index file is missing, corrupt, truncated, of another version, or of another model."""


def _pad(b: bytes) -> bytes:
    return b + b"\0" * (-len(b) % 8)


def _arrays(tree) -> tuple[np.ndarray, ...]:
    n = len(tree.label)
    dim = np.asarray(tree.dim, np.int32)
    left = np.asarray(tree.left, np.int32)
    value = np.asarray(tree.value, np.float64)
    label = np.asarray(tree.label, np.uint8)
    bad = np.isin(label, (Label.VIOLATED, Label.UNKNOWN)).astype(np.uint8)
    for k in range(n - 1, -1, -1):  # children come after their parent
        if left[k] >= 0:
            bad[k] = bad[left[k]] | bad[left[k] + 1]
    return dim, left, value, label, bad


def write_index(path: str | Path, model_sha256: str, results: list[tuple]) -> Path:
    """Writes the trees of verified properties atomically (temporary file, then rename).

    ``results`` pairs each property (:class:`aquashield.shield.spec.Spec`) with its verification
    result (:class:`aquashield.shield.bab.Result`); the writer reads only their fields, so this
    module needs none of the verifier's code."""
    path = Path(path)
    trees, blobs = [], []
    for spec, res in results:
        dim, left, value, label, bad = _arrays(res.tree)
        trees.append({
            "property": spec.name,
            "property_sha256": spec.sha256(),
            "clauses": [{"C": c.C.tolist(), "d": c.d.tolist()} for c in spec.clauses],
            "n_outputs": spec.n_outputs,
            "forbidden_actions": list(spec.forbidden_actions),
            "roots": [[lo.tolist(), hi.tolist()] for lo, hi in zip(res.tree.lo, res.tree.hi, strict=True)],
            "n_nodes": len(label),
            "outcome": res.outcome.name.lower(),
            "violation_lower": res.violation_lower,
            "violation_upper": res.violation_upper,
        })
        blobs.append(b"".join(_pad(a.tobytes()) for a in (dim, left, value, label, bad)))
    methods = sorted({res.method for _, res in results})
    header = json.dumps({"model_sha256": model_sha256, "method": ",".join(methods), "trees": trees},
                        separators=(",", ":")).encode()
    body = MAGIC + struct.pack("<II", VERSION, len(header)) + _pad(header) + b"".join(blobs)
    data = body + hashlib.sha256(body).digest()
    write_atomic(path, data)
    return path


@dataclass
class IndexTree:
    """One property's tree, queryable in microseconds."""

    property: str
    clauses: list[dict]
    n_outputs: int
    forbidden_actions: tuple[int, ...]
    roots: list[tuple[list[float], list[float]]]
    outcome: str
    violation_lower: float
    violation_upper: float
    dim: memoryview
    left: memoryview
    value: memoryview
    label: memoryview
    bad: memoryview

    @property
    def n_nodes(self) -> int:
        return len(self.label)

    @property
    def n_leaves(self) -> int:
        return (len(self.label) + len(self.roots)) // 2

    def contains(self, x) -> bool:
        """Whether point ``x`` lies in one of the tree's closed root boxes (the property's precondition holds)."""
        return any(all(map(le, lo, x)) and all(map(le, x, hi)) for lo, hi in self.roots)

    def labels_at(self, x) -> set[Label]:
        """Labels of the leaves whose closed boxes contain point ``x`` (empty: outside the domain)."""
        dim, left, value, label = self.dim, self.left, self.value, self.label
        out: set[int] = set()
        for r, (lo, hi) in enumerate(self.roots):
            if not (all(map(le, lo, x)) and all(map(le, x, hi))):
                continue
            stack = [r]
            while stack:
                k = stack.pop()
                while True:
                    c = left[k]
                    if c < 0:
                        out.add(label[k])
                        break
                    xv, v = x[dim[k]], value[k]
                    if xv < v:
                        k = c
                    elif xv > v:
                        k = c + 1
                    else:  # on the split plane: both sides
                        stack.append(c + 1)
                        k = c
        return {Label(v) for v in out}

    def box_meets(self, lo, hi) -> bool:
        """Whether the closed box [lo, hi] meets one of the property's input boxes."""
        return any(all(map(le, rlo, hi)) and all(map(le, lo, rhi)) for rlo, rhi in self.roots)

    def box_touches_bad(self, lo, hi) -> bool:
        """Whether the closed box [lo, hi] meets any violated or unknown leaf."""
        dim, left, value, bad = self.dim, self.left, self.value, self.bad
        for r, (rlo, rhi) in enumerate(self.roots):
            if not (all(map(le, rlo, hi)) and all(map(le, lo, rhi))):
                continue
            stack = [r]
            while stack:
                k = stack.pop()
                if not bad[k]:
                    continue
                c = left[k]
                if c < 0:
                    return True
                d, v = dim[k], value[k]
                if hi[d] >= v:
                    stack.append(c + 1)
                if lo[d] <= v:
                    stack.append(c)
        return False

    def leaf_boxes(self, labels: set[Label] | None = None):
        """Yields (lo, hi, Label) of the leaves (optionally only those with the given labels)."""
        for r, (lo, hi) in enumerate(self.roots):
            stack = [(r, np.asarray(lo, float), np.asarray(hi, float))]
            while stack:
                k, a, b = stack.pop()
                c = self.left[k]
                if c < 0:
                    lab = Label(self.label[k])
                    if labels is None or lab in labels:
                        yield a, b, lab
                    continue
                d, v = self.dim[k], self.value[k]
                bh, al = b.copy(), a.copy()
                bh[d], al[d] = v, v
                stack.append((c + 1, al, b))
                stack.append((c, a, bh))


@dataclass
class ShieldIndex:
    path: Path
    model_sha256: str
    method: str
    trees: list[IndexTree]

    def tree(self, prop: str) -> IndexTree:
        for t in self.trees:
            if t.property == prop:
                return t
        raise KeyError(f"no property {prop!r} in {self.path}; it has {[t.property for t in self.trees]}")


def load_index(path: str | Path, model_sha256: str | None = None) -> ShieldIndex:
    """Loads and checks an index; ``model_sha256`` must match the model it was built for."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise IndexFileError(f"shield index {path} does not exist; build it with `aquashield verify --index`") from None
    if len(data) < 16 + 32 or data[:8] != MAGIC:
        raise IndexFileError(f"{path} is not an AquaShield index (bad magic or too short)")
    body, digest = data[:-32], data[-32:]
    if hashlib.sha256(body).digest() != digest:
        raise IndexFileError(f"{path} is corrupt or truncated (checksum mismatch); rebuild it with `aquashield verify`")
    version, hlen = struct.unpack_from("<II", body, 8)
    if version != VERSION:
        raise IndexFileError(f"{path} has index format version {version}; this AquaShield reads version {VERSION}")
    try:
        header = json.loads(body[16:16 + hlen])
    except ValueError as e:
        raise IndexFileError(f"{path}: unreadable header ({e})") from None
    if model_sha256 is not None and header["model_sha256"] != model_sha256:
        raise IndexFileError(f"{path} was built for the model with SHA-256 {header['model_sha256'][:16]}..., not "
                             f"{model_sha256[:16]}...; verify this model again to get its index")
    view = memoryview(body)
    offset = 16 + hlen + (-hlen % 8)
    trees = []
    for t in header["trees"]:
        n = t["n_nodes"]
        parts = []
        for fmt, size in (("i", 4), ("i", 4), ("d", 8), ("B", 1), ("B", 1)):
            nbytes = n * size
            parts.append(view[offset:offset + nbytes].cast(fmt))
            offset += nbytes + (-nbytes % 8)
        trees.append(IndexTree(t["property"], t["clauses"], t["n_outputs"], tuple(t.get("forbidden_actions", ())),
                               [(lo, hi) for lo, hi in t["roots"]], t["outcome"], t["violation_lower"],
                               t["violation_upper"], *parts))
    if offset != len(body):
        raise IndexFileError(f"{path}: {len(body) - offset} unexpected bytes after the trees")
    return ShieldIndex(path, header["model_sha256"], header["method"], trees)
