"""``aquashield ship``: the run that reaches most evaluation targets is installed with a
provenance that matches its files."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from aquashield.evaluate import evaluate_policy
from shield.index import load_index
from training.nets import Arch
from training.ppo import PPOConfig
from training.rainbow import RainbowConfig
from training.ship import ShipConfig, ShipError, ship
from training.train import Algo, TrainConfig, train


def _run(out: Path, algo: Algo, seed: int, verify: bool = True) -> Path:
    train(TrainConfig(algo, out, Arch.MLP, seed=seed, episodes=8, num_envs=4, checkpoint_every=8, best_k=2,
                      verify=verify, verify_timeout_s=1.0, workers=1, progress=False,
                      rainbow=RainbowConfig(buffer=2000, learning_starts=200, batch=32),
                      ppo=PPOConfig(rollout=32, minibatch=64, epochs=2)))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ship")
    return [_run(root / f"per_s{s}", Algo.PER, s) for s in (0, 1)], root


def test_the_best_run_on_the_evaluation_targets_is_installed(runs):
    candidates, root = runs
    dest = root / "policies"
    prov = ship(ShipConfig(candidates, "discrete", dest, eval_episodes=4, test_episodes=4, run_by="pytest"),
                log=lambda _m: None)
    reached = {str(r): evaluate_policy(r / "policy.onnx", "evaluation", 4, 0)["reached"] for r in candidates}
    assert prov["evaluation_scenario_targets"]["candidates"] == reached
    chosen = Path(prov["command"].split("--out ")[1])
    assert reached[str(chosen)] == max(reached.values())
    onnx_bytes = (dest / "discrete.onnx").read_bytes()
    assert onnx_bytes == (chosen / "policy.onnx").read_bytes()
    sha = hashlib.sha256(onnx_bytes).hexdigest()
    assert prov["onnx_sha256"] == sha
    load_index(dest / "discrete.shield", sha)  # the index belongs to the installed model
    assert (dest / "discrete_report" / "report.md").exists()
    on_disk = json.loads((dest / "discrete.provenance.json").read_text())
    assert on_disk == prov and prov["run_by"] == "pytest" and prov["algorithm"] == "per"
    test = evaluate_policy(dest / "discrete.onnx", "test", 4, 0)
    assert prov["test_scenario_targets_unshielded_env"]["reached"] == test["reached"]
    assert not [p for p in dest.iterdir() if p.name.startswith(".")]  # no staging left behind
    other = next(r for r in candidates if r != chosen)
    ship(ShipConfig([other], "discrete", dest, eval_episodes=4, test_episodes=4), log=lambda _m: None)
    assert (dest / "discrete.onnx").read_bytes() == (other / "policy.onnx").read_bytes()
    assert (dest / "discrete_report" / "report.md").read_bytes() == (other / "report" / "report.md").read_bytes()
    assert not [p for p in dest.iterdir() if p.name.startswith(".")]


def test_unusable_runs_are_refused_with_the_fix(runs, tmp_path):
    candidates, _ = runs
    with pytest.raises(ShipError, match="does not make a continuous policy"):
        ship(ShipConfig(candidates[:1], "continuous", tmp_path), log=lambda _m: None)
    unverified = _run(tmp_path / "rainbow", Algo.RAINBOW, 0, verify=False)
    with pytest.raises(ShipError, match="without --no-verify"):
        ship(ShipConfig([unverified], "discrete", tmp_path / "dest"), log=lambda _m: None)
    assert not (tmp_path / "dest").exists()
    r = subprocess.run([sys.executable, "-m", "aquashield.cli", "ship", str(tmp_path / "missing"), "--name", "discrete",
                        "--dest", str(tmp_path / "dest")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a finished, verified training run" in r.stderr
    assert "Traceback" not in r.stderr
