"""The teacher of a continuous learner (kickstarting): its commands, its refusals, its pull."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from aquashield.core.contract import OBS_HIGH, OBS_LOW
from aquashield.runtime.policy import Policy
from aquashield.training.errors import TrainError
from aquashield.training.export import export_policy, policy_metadata
from aquashield.training.nets import Arch, QNet
from aquashield.training.ppo import PPO, PPOConfig
from aquashield.training.teacher import Teacher
from aquashield.training.train import Algo, TrainConfig, train

from .test_train import _cfg, _rows

ROOT = Path(__file__).resolve().parents[2]
TEACHER = ROOT / "policies" / "teacher" / "discrete.onnx"  # the PER ensemble
ROLLOUTS = 20
"""PPO updates in the pull test: with 10 the recurrent learner came within 0.79 of its start
to the teacher shipped since commit 36c63a4 (0.70 feed-forward), with 20 within 0.63 (0.54)."""


def _obs(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(OBS_LOW, OBS_HIGH, (n, len(OBS_LOW))).astype(np.float32)


def _q_policy(path: Path, arch: Arch = Arch.MLP, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    net = QNet(arch)
    export_policy(net, path, policy_metadata(net, "rainbow", seed, "test"))
    return path


def test_the_commands_are_the_motor_rows_of_the_policys_argmax():
    teacher, policy = Teacher(TEACHER), Policy(TEACHER, warmup=0)
    obs = _obs(64)
    got = teacher.commands(obs)
    want = np.array([policy.motor_table[int(np.argmax(policy.evaluate(o)))] for o in obs])
    assert got.shape == (64, 2)
    np.testing.assert_array_equal(got, want)
    assert len({tuple(r) for r in got}) > 1  # not one constant command
    assert teacher.describe() == {"file": str(TEACHER), "sha256": policy.sha256}


def test_a_teacher_must_be_a_readable_discrete_feed_forward_policy_within_the_range(tmp_path):
    with pytest.raises(TrainError, match="no such file"):
        Teacher(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(TrainError, match="not a loadable ONNX model"):
        Teacher(tmp_path / "junk.onnx")
    with pytest.raises(TrainError, match="continuous policy"):
        Teacher(ROOT / "policies" / "continuous.onnx")
    with pytest.raises(TrainError, match="recurrent"):
        Teacher(_q_policy(tmp_path / "lstm.onnx", Arch.LSTM))
    with pytest.raises(TrainError, match=r"outside the learner's motor range \[0, 1\]"):
        Teacher(TEACHER, motor_range=(0.0, 1.0))  # its pivot turns run a motor astern


def _pull(teacher: Teacher | None, probe: np.ndarray, arch: Arch) -> tuple[float, float]:
    """Mean distance of the policy's mean command to the teacher's on ``probe``, before and
    after ``ROLLOUTS`` rollouts of random observations with no reward at all."""
    cfg = PPOConfig(rollout=32, minibatch=64, epochs=4, lr=1e-3)
    agent = PPO(arch, 4, cfg, seed=3, teacher=teacher)
    target = torch.as_tensor(Teacher(TEACHER).commands(probe))

    def distance() -> float:
        with torch.no_grad():  # a recurrent policy from the zero state
            mean, _ = agent.pi(torch.as_tensor(agent.norm(probe)))
        return float(torch.linalg.vector_norm(mean - target, dim=1).mean())

    before = distance()
    zeros, no = np.zeros(4), np.zeros(4, bool)
    obs = _obs(4, 1)
    for t in range(ROLLOUTS * cfg.rollout):
        agent.begin_episodes(no if t else ~no)
        actions = agent.act(obs)
        nxt = _obs(4, 2 + t)
        agent.observe(obs, actions, zeros, nxt, no, no, no)
        obs = nxt
    assert agent.updates == ROLLOUTS
    return before, distance()


@pytest.mark.parametrize("arch", [Arch.MLP, Arch.LSTM])
def test_the_teacher_term_pulls_the_mean_command_towards_the_teachers(arch):
    probe = _obs(256, 99)
    before, taught = _pull(Teacher(TEACHER), probe, arch)
    same_start, untaught = _pull(None, probe, arch)
    assert before == pytest.approx(same_start)  # the same initial network
    assert taught < 0.75 * before
    assert taught < 0.75 * untaught


def test_value_based_learners_refuse_a_teacher(tmp_path):
    for algo in (Algo.RAINBOW, Algo.GRAINBOW, Algo.PER):
        with pytest.raises(ValueError, match="policy-gradient learners"):
            TrainConfig(algo, tmp_path, teacher=TEACHER).validate()
    with pytest.raises(ValueError, match="teacher_weight"):
        PPOConfig(teacher_weight=-1.0)


def test_a_taught_run_records_its_teacher_and_resumes_exactly_only_with_the_same_file(tmp_path):
    teacher = tmp_path / "teacher.onnx"
    teacher.write_bytes(TEACHER.read_bytes())
    whole = train(_cfg(Algo.PPO, tmp_path / "whole", episodes=16, teacher=teacher))
    assert whole["teacher"] == {"file": str(teacher), "sha256": Teacher(TEACHER).sha256, "weight": 1.0}
    meta = {p.key: p.value for p in onnx.load(str(tmp_path / "whole" / "policy.onnx")).metadata_props}
    assert json.loads(meta["aquashield.teacher"])["sha256"] == whole["teacher"]["sha256"]
    cut = tmp_path / "cut"
    train(_cfg(Algo.PPO, cut, episodes=8, teacher=teacher))
    resumed = train(replace(_cfg(Algo.PPO, cut, episodes=16, teacher=teacher), resume=True))
    assert resumed["steps"] == whole["steps"]
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(cut / "metrics.csv")
    _q_policy(teacher)  # another policy in the same file
    with pytest.raises(TrainError, match="other settings \\(teacher\\)"):
        train(replace(_cfg(Algo.PPO, cut, episodes=24, teacher=teacher), resume=True))
