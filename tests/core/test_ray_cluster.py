"""Joining a running Ray cluster (``ray start --head`` on 127.0.0.1) with ``--ray-address``.

In its own module: ``ray stop`` at the end stops every Ray process of this machine, so no
other module's Ray instance may be alive then.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from aquashield.core.mavlink import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
RAY_CLI = Path(sys.executable).parent / "ray"


@pytest.fixture(scope="module")
def head():
    pytest.importorskip("ray", reason="the ray backend needs pip install 'aquashield[distributed]'")
    port = free_udp_port()  # Ray's GCS listens on TCP; a port free for UDP is almost always free for TCP
    start = subprocess.run([str(RAY_CLI), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                            "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"],
                           capture_output=True, text=True, timeout=120)
    assert start.returncode == 0, start.stdout + start.stderr
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([str(RAY_CLI), "stop", "--force"], capture_output=True, timeout=120)


def _aquashield(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "aquashield.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_verify_and_a_sweep_run_on_a_started_cluster(head, tmp_path):
    policy, props = ROOT / "policies" / "continuous.onnx", ROOT / "shield" / "properties" / "paper_continuous.toml"
    results = {}
    for kind, extra in (("local", []), ("ray", ["--ray-address", head])):
        index = tmp_path / f"{kind}.shield"
        out = _aquashield("verify", str(policy), str(props), "--max-depth", "5", "--timeout", "600", "--samples", "0",
                          "--state-horizon", "600", "--index", str(index), "--json", "--backend", kind, *extra)
        assert out.returncode in (0, 1, 3), out.stderr
        res = json.loads(out.stdout)
        results[kind] = ([(p["result"], p["violation_upper"], p["boxes"]) for p in res["properties"]],
                         index.read_bytes())
    assert results["ray"] == results["local"]

    out = _aquashield("bench", "train", "--out", str(tmp_path / "sweep"), "--seeds", "0", "--episodes", "10",
                      "--algos", "ppo", "--no-verify", "--backend", "ray", "--ray-address", head)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "sweep" / "runs" / "ppo_s0" / "summary.json").exists()
    assert "PPO" in out.stdout


def test_an_unreachable_cluster_is_named_with_the_fix(tmp_path):
    pytest.importorskip("ray", reason="the ray backend needs pip install 'aquashield[distributed]'")
    port = free_udp_port()
    out = _aquashield("verify", str(ROOT / "policies" / "discrete.onnx"),
                      str(ROOT / "shield" / "properties" / "paper_discrete.toml"), "--state-horizon", "600",
                      "--backend", "ray", "--ray-address", f"127.0.0.1:{port}", timeout=180)
    assert out.returncode == 2
    assert f"127.0.0.1:{port}" in out.stderr and "ray start --head" in out.stderr
    assert "Traceback" not in out.stderr
    out = _aquashield("train", "--algo", "ppo", "--out", str(tmp_path / "run"), "--backend", "ray",
                      "--ray-address", "nonsense", timeout=180)
    assert out.returncode == 2
    assert "'nonsense' is not HOST:PORT" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "run").exists()  # refused before any work
