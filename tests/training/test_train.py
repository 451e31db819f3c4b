"""End-to-end training runs: exact resume after a kill, the population phase, learning."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest

from aquashield.core.index import load_index
from aquashield.shield.network import load_onnx
from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv
from aquashield.training.errors import TrainError
from aquashield.training.nets import Arch
from aquashield.training.population import PopulationConfig
from aquashield.training.ppo import PPOConfig
from aquashield.training.rainbow import RainbowConfig
from aquashield.training.train import Algo, TrainConfig, Trainer, git_commit, resume_settings, train
from tests.processes import wait_until_serving

SMALL_RAINBOW = RainbowConfig(buffer=2000, learning_starts=200, batch=32)
SMALL_PPO = PPOConfig(rollout=32, minibatch=64, epochs=2)


def _cfg(algo: Algo, out: Path, arch: Arch = Arch.MLP, episodes: int = 24, **kw) -> TrainConfig:
    kw = {"rainbow": SMALL_RAINBOW, "ppo": SMALL_PPO} | kw
    return TrainConfig(algo, out, arch, seed=5, episodes=episodes, num_envs=4, checkpoint_every=8, best_k=2,
                       verify=False, progress=False, **kw)


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return [r[:-1] for r in csv.reader(f)]  # the last column is wall-clock


_CHILD = """
import sys
from pathlib import Path
from aquashield.training.nets import Arch
from aquashield.training.train import Algo, TrainConfig, train
from tests.training.test_train import _cfg
train(_cfg(Algo(sys.argv[1]), Path(sys.argv[2]), Arch(sys.argv[3]), episodes=int(sys.argv[4])))
"""


def _kill_after_checkpoint(algo: Algo, out: Path, arch: Arch, episodes: int) -> None:
    """Runs training in a child process and SIGKILLs it once a checkpoint beyond the first exists."""
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, algo.value, str(out), arch.value, str(episodes)],
                            cwd=Path(__file__).resolve().parents[2])
    m = out / "metrics.csv"
    try:
        wait_until_serving(proc, lambda: (out / "checkpoint.pt").exists() and m.exists() and len(_rows(m)) > 12,
                           "a checkpoint beyond the first", timeout_s=240)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)


@pytest.mark.parametrize(("algo", "arch"), [(Algo.RAINBOW, Arch.MLP), (Algo.PPO, Arch.LSTM)])
def test_resume_after_a_kill_continues_exactly(tmp_path, algo, arch):
    whole = train(_cfg(algo, tmp_path / "whole", arch))
    _kill_after_checkpoint(algo, tmp_path / "cut", arch, 24)
    resumed = train(replace(_cfg(algo, tmp_path / "cut", arch), resume=True))
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(tmp_path / "cut" / "metrics.csv")
    assert whole["steps"] == resumed["steps"]
    a = onnx.load(str(tmp_path / "whole" / "final.onnx")).graph.initializer
    b = onnx.load(str(tmp_path / "cut" / "final.onnx")).graph.initializer
    assert len(a) == len(b)
    arrays = onnx.numpy_helper.to_array
    assert all(np.array_equal(arrays(x), arrays(y)) for x, y in zip(a, b, strict=True))


def test_a_run_on_random_layouts_resumes_exactly(tmp_path):
    """The varied scenario draws a layout per episode: the checkpoint carries each boat's
    masks and random stream, so a resumed run meets the same layouts, targets and returns."""
    whole = train(_cfg(Algo.RAINBOW, tmp_path / "whole", episodes=16, scenario="varied"))
    train(_cfg(Algo.RAINBOW, tmp_path / "cut", episodes=8, scenario="varied"))
    resumed = train(replace(_cfg(Algo.RAINBOW, tmp_path / "cut", episodes=16, scenario="varied"), resume=True))
    assert resumed["steps"] == whole["steps"] and resumed["scenario"] == "varied"
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(tmp_path / "cut" / "metrics.csv")


def test_a_used_folder_and_a_foreign_checkpoint_are_refused(tmp_path):
    train(_cfg(Algo.RAINBOW, tmp_path / "run", episodes=8))
    with pytest.raises(TrainError, match="pass --resume"):
        train(_cfg(Algo.RAINBOW, tmp_path / "run", episodes=8))
    with pytest.raises(TrainError, match="other settings"):
        train(replace(_cfg(Algo.RAINBOW, tmp_path / "run", episodes=8), seed=6, resume=True))
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainError, match="damaged"):
        train(replace(_cfg(Algo.RAINBOW, tmp_path / "run", episodes=8), resume=True))


def test_resume_keeps_the_agent_settings_the_run_started_with(tmp_path):
    """A default that changed since the run started (here the learning rate) does not block
    --resume: the run continues with its own settings and ends as the uninterrupted run."""
    old = replace(SMALL_RAINBOW, lr=5e-4)
    whole = train(_cfg(Algo.RAINBOW, tmp_path / "whole", episodes=16, rainbow=old))
    train(_cfg(Algo.RAINBOW, tmp_path / "cut", episodes=8, rainbow=old))
    now = replace(_cfg(Algo.RAINBOW, tmp_path / "cut", episodes=16), resume=True)
    with pytest.raises(TrainError, match=r"other settings.*rainbow"):
        train(now)
    cfg, taken = resume_settings(now)
    assert taken == [f"rainbow.lr=0.0005 (default now {SMALL_RAINBOW.lr!r})"]
    assert cfg.rainbow == old and cfg.seed == now.seed
    assert train(cfg)["steps"] == whole["steps"]
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(tmp_path / "cut" / "metrics.csv")
    # What the command line sets is not taken over: a different seed is still refused.
    with pytest.raises(TrainError, match="other settings"):
        train(resume_settings(replace(now, seed=6, episodes=24))[0])
    # Without a readable checkpoint nothing changes; the trainer says what is wrong.
    assert resume_settings(replace(now, out=tmp_path / "none")) == (replace(now, out=tmp_path / "none"), [])


def test_a_collision_margin_applies_to_training_and_the_tour_and_is_kept_on_resume(tmp_path):
    cfg = _cfg(Algo.PER, tmp_path / "run", episodes=8, collision_margin_m=0.3)
    trainer = Trainer(cfg)
    for spec in (cfg.scenario, cfg.population.scenario):
        assert trainer._scenario(spec).episode.collision_margin_m == 0.3
    assert Trainer(replace(cfg, collision_margin_m=None))._scenario(cfg.scenario).episode.collision_margin_m == 0.0
    s = train(cfg)
    assert s["collision_margin_m"] == 0.3
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["collision_margin_m"] == 0.3
    with pytest.raises(TrainError, match=r"other settings \(collision_margin_m\).*0.3.*here 0.5"):
        train(replace(cfg, episodes=16, resume=True, collision_margin_m=0.5))
    with pytest.raises(ValueError, match=r"collision_margin_m = 1.5 must lie in \[0, 1.0\) metres"):
        train(replace(cfg, out=tmp_path / "bad", collision_margin_m=1.5))
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("algo", [Algo.PER, Algo.GPPO])
def test_population_phases_run_in_workers_and_are_logged(tmp_path, algo):
    pop = PopulationConfig(every=8, children=3, workers=2)
    s = train(_cfg(algo, tmp_path / "run", episodes=16, population=pop))
    with open(tmp_path / "run" / "population.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in rows] == [8, 16] or next(int(r["episode"]) for r in rows) >= 8
    for r in rows:
        fit = [int(r["agent_fitness"]), *map(int, r["children_fitness"].split())]
        assert len(fit) == 4 and all(0 <= f <= 12 for f in fit)
        assert r["winner"] == "" or fit[1 + int(r["winner"])] > fit[0]
    assert 0.0 < s["population_share"] < 1.0


def test_the_replay_share_decides_how_much_of_the_evaluation_goes_into_the_replay(tmp_path):
    """PER's lift over Rainbow comes from these transitions (docs/results/training_value_based.md), so the
    setting that keeps them out must keep them out."""
    import torch

    counts = {}
    for share in (0.0, 1.0):
        pop = PopulationConfig(every=4, children=2, workers=1, replay_share=share)
        out = tmp_path / f"share{share:g}"
        s = train(_cfg(Algo.PER, out, episodes=8, population=pop, rainbow=replace(SMALL_RAINBOW, buffer=50_000)))
        replay = torch.load(out / "checkpoint.pt", weights_only=False)["agent"]["replay"]
        counts[share] = (int(replay["count"]), s["steps"])
        assert json.loads((out / "summary.json").read_text())["population"] == {
            "every": 4, "children": 2, "mut_p": 0.2, "mut_v": 0.15, "blend": "crossover", "tau": 0.6,
            "replay_share": share}
    kept, steps = counts[0.0]
    assert kept <= steps  # the training transitions alone
    kept, steps = counts[1.0]
    assert kept > 2 * steps  # and every evaluation transition besides (3 boats, a 12-target tour each)


def _random_success_rate(episodes: int = 200) -> float:
    env = AquaticNavVectorEnv(8, "training")
    rng = np.random.default_rng(0)
    done = succ = 0
    try:
        env.reset(seed=5)
        ignore = np.zeros(8, bool)
        while done < episodes:
            _, _, term, trunc, info = env.step(rng.integers(0, 7, 8))
            ended = (term | trunc) & ~ignore
            done += int(ended.sum())
            succ += int((info["is_success"] & ended).sum())
            ignore = term | trunc
    finally:
        env.close()
    return succ / done


@pytest.mark.slow
def test_short_rainbow_run_learns_and_ships_a_verified_policy(tmp_path):
    cfg = TrainConfig(Algo.RAINBOW, tmp_path / "run", Arch.MLP, seed=0, episodes=500, verify_timeout_s=4,
                      progress=False)
    s = train(cfg)
    random_rate = _random_success_rate()
    assert s["final_success_rate"] > max(0.2, 5 * random_rate), (s["final_success_rate"], random_rate)
    out = tmp_path / "run"
    onnx.checker.check_model(onnx.load(str(out / "policy.onnx")), full_check=True)
    idx = load_index(out / "policy.shield", load_onnx(out / "policy.onnx").sha256)
    assert [t.property for t in idx.trees] == ["theta0", "theta1", "theta2"]
    summary = json.loads((out / "summary.json").read_text())
    assert [v["property"] for v in summary["verification"]] == ["theta0", "theta1", "theta2"]
    assert (out / "report" / "report.md").exists() and len(list((out / "best").glob("*.onnx"))) == 5


def test_git_commit_marks_uncommitted_changes_to_tracked_files(tmp_path):
    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    assert git_commit(tmp_path) == "unknown"  # not a repository
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-qm", "one")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    (tmp_path / "notes.txt").write_text("untracked files do not count\n")
    assert git_commit(tmp_path) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == head + "-dirty"
