"""The shield index: round trip, queries equal brute force, corruption and model checks."""

from __future__ import annotations

import numpy as np
import pytest

from aquashield.core.index import IndexFileError, load_index, write_index
from aquashield.shield.bab import Label, Method, verify
from tests.shield.test_bab import splitting_spec


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("idx")
    lo, hi = -np.ones(2), np.ones(2)
    net, spec = splitting_spec(tmp, [2, 16, 16, 3], ["Relu", "Relu"], lo, hi)
    res = verify(net, spec, Method.SYMBOLIC, timeout_s=30, max_depth=12, stop_at_counterexample=False)
    path = write_index(tmp / "policy.shield", net.sha256, [(spec, res)])
    return net, spec, res, path


def test_round_trip_keeps_the_tree(built):
    net, spec, res, path = built
    idx = load_index(path, net.sha256)
    t = idx.tree(spec.name)
    assert t.n_nodes == len(res.tree.label)
    assert list(t.label) == res.tree.label and list(t.left) == res.tree.left
    assert t.violation_upper == res.violation_upper and idx.method == "symbolic"


def test_point_queries_match_a_scan_of_all_leaves(built):
    net, spec, res, path = built
    t = load_index(path).tree(spec.name)
    leaves = list(t.leaf_boxes())
    rng = np.random.default_rng(0)
    for x in rng.uniform(-1.0, 1.0, (300, 2)):
        expected = {lab for lo, hi, lab in leaves if (lo <= x).all() and (x <= hi).all()}
        assert t.labels_at(x) == expected
    assert t.labels_at(np.array([5.0, 0.0])) == set()  # outside the domain


def test_box_queries_match_a_scan_of_all_leaves(built):
    net, spec, res, path = built
    t = load_index(path).tree(spec.name)
    leaves = list(t.leaf_boxes())
    rng = np.random.default_rng(1)
    for _ in range(300):
        c, w = rng.uniform(-1, 1, 2), rng.uniform(0, 0.2, 2)
        lo, hi = c - w, c + w
        expected = any(lab in (Label.VIOLATED, Label.UNKNOWN) and (a <= hi).all() and (lo <= b).all()
                       for a, b, lab in leaves)
        assert t.box_touches_bad(lo, hi) == expected


def test_holds_leaves_of_the_index_contain_no_violation(built):
    net, spec, res, path = built
    t = load_index(path).tree(spec.name)
    rng = np.random.default_rng(2)
    for lo, hi, _ in t.leaf_boxes({Label.HOLDS}):
        pts = lo + (hi - lo) * rng.random((30, 2))
        assert not spec.is_counterexample(net.evaluate(pts)).any()


def test_another_model_is_refused(built):
    net, spec, res, path = built
    with pytest.raises(IndexFileError, match="was built for the model with SHA-256"):
        load_index(path, "0" * 64)


@pytest.mark.parametrize("damage", ["truncate", "flip", "magic"])
def test_corrupt_files_are_refused(built, tmp_path, damage):
    net, spec, res, path = built
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data[len(data) // 2] ^= 0xFF
    else:
        data[:8] = b"NOTINDEX"
    bad = tmp_path / "bad.shield"
    bad.write_bytes(bytes(data))
    with pytest.raises(IndexFileError, match=r"corrupt or truncated|not an AquaShield index"):
        load_index(bad)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(IndexFileError, match="does not exist"):
        load_index(tmp_path / "none.shield")
