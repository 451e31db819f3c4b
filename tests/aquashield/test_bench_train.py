"""The comparison benchmark's statistics and its outputs on a tiny budget."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from aquashield.bench.train import bootstrap_ci, iqm


def test_iqm_trims_a_quarter_from_each_end():
    assert iqm([4, 1, 3, 2]) == 2.5
    assert iqm(np.arange(1, 9)) == 4.5
    assert iqm([1, 2, 100]) == pytest.approx(103 / 3)  # three runs: nothing to trim


def test_bootstrap_interval_brackets_the_estimate():
    x = np.random.default_rng(0).normal(0.9, 0.05, 10)
    lo, hi = bootstrap_ci(x)
    assert lo < iqm(x) < hi and hi - lo < 0.2
    assert bootstrap_ci(np.full(5, 0.7)) == pytest.approx((0.7, 0.7))


@pytest.mark.parametrize("algos, panels", [(("ppo", "peppo"), 1), (("per",), 1), (("rainbow", "ppo"), 2)])
def test_the_curves_have_a_panel_per_family_that_ran(tmp_path, algos, panels):
    from aquashield.bench.train import BenchTrainConfig, _plot
    from aquashield.training.options import Algo, Arch

    cfg = BenchTrainConfig(out=tmp_path, seeds=(0, 1), episodes=10, algos=tuple(Algo(a) for a in algos), arch=Arch.MLP,
                           jobs=1, verify_timeout_s=1.0, verify=False)
    curves = {a: np.random.default_rng(0).random((2, 10)) for a in algos}
    png = _plot(cfg, curves).read_bytes()
    width = int.from_bytes(png[16:20], "big")  # the PNG header's width
    assert width == round(5.5 * 110) * panels


def test_bench_train_writes_curves_and_table(tmp_path):
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "aquashield.cli", "bench", "train", "--out", str(out), "--seeds", "0",
           "--episodes", "6", "--algos", "rainbow,ppo", "--verify-timeout", "1"]
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert cp.returncode == 0, cp.stderr[-2000:]
    assert "| Rainbow | 0 |" in cp.stdout and "| PPO | 0 |" in cp.stdout
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = json.loads((out / "table.json").read_text())
    assert set(table) == {"rainbow", "ppo"} and table["rainbow"]["runs"] == 1 and table["ppo"]["seeds"] == [0]
    assert 0.0 <= table["ppo"]["final_success"]["iqm"] <= 1.0
    # A second call reuses the finished runs instead of training again.
    cp = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert cp.returncode == 0 and "| Rainbow | 0 |" in cp.stdout
