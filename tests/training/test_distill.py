"""The DAgger learner (``--algo distill``): who flies, what it learns, what a run writes."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from aquashield.core.files import relative
from aquashield.core.index import load_index
from aquashield.runtime.guard import ShieldGuard
from aquashield.runtime.policy import Policy
from aquashield.shield.spec import load_decision_properties
from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv
from aquashield.training.distill import Distill, DistillConfig
from aquashield.training.errors import TrainError
from aquashield.training.nets import Arch
from aquashield.training.ship import train_command
from aquashield.training.teacher import Teacher
from aquashield.training.train import Algo, TrainConfig, resume_settings, train

from .test_train import _cfg, _rows

ROOT = Path(__file__).resolve().parents[2]
TEACHER = ROOT / "policies" / "teacher" / "discrete.onnx"  # the PER ensemble
SMALL = DistillConfig(update_every=8, epochs=20, minibatch=256, dataset=20_000, property_samples=2000)
PROPERTIES = ROOT / "shield" / "properties"
CONTINUOUS = load_decision_properties(PROPERTIES / "paper_continuous.toml")
DISCRETE = load_decision_properties(PROPERTIES / "paper_discrete.toml")
SMALL_D = replace(SMALL, student="discrete")


def _box_points(spec, n: int, seed: int) -> np.ndarray:
    lo, hi = spec.boxes[0]
    return np.random.default_rng(seed).uniform(lo, hi, (n, len(lo))).astype(np.float32)


def _violation(agent: Distill, n: int = 3000) -> list[float]:
    """Share of uniform points of each property box where the student's output breaks it."""
    out = []
    for k, spec in enumerate(agent.properties):
        with torch.no_grad():
            y = agent.pi(torch.as_tensor(_box_points(spec, n, seed=100 + k)))[0].numpy()
        out.append(float(spec.is_counterexample(y).mean()))
    return out


def _teacher_flown_observations(steps: int, seed: int) -> np.ndarray:
    """Observations of the training scenario along the teacher's own paths (held out)."""
    teacher = Teacher(TEACHER)
    env = AquaticNavVectorEnv(4, "training", "continuous")
    try:
        obs, _ = env.reset(seed=seed)
        seen = []
        for _ in range(steps):
            seen.append(obs)
            obs = env.step(teacher.commands(obs))[0]
    finally:
        env.close()
    return np.concatenate(seen)


def test_the_first_iteration_flies_the_teacher_and_beta_then_halves():
    teacher = Teacher(TEACHER)
    agent = Distill(Arch.MLP, 4, SMALL, seed=0, teacher=teacher)
    obs = _teacher_flown_observations(5, seed=1)
    np.testing.assert_array_equal(agent.act(obs), teacher.commands(obs))
    no = np.zeros(len(obs), bool)
    agent.observe(obs, None, None, None, no, no, no)
    agent.end_episodes(SMALL.update_every)
    assert agent.fit_due and agent.iterations == 0  # the fit runs at the next step
    acts = agent.act(obs)
    assert agent.iterations == 1 and agent.beta == 0.5 and not agent.fit_due
    with torch.no_grad():
        student = agent.pi(torch.as_tensor(obs))[0].numpy()
    from_teacher = np.all(acts == teacher.commands(obs), axis=1)
    from_student = np.all(acts == student, axis=1)
    assert np.all(from_teacher | from_student)
    assert 0.25 < from_teacher.mean() < 0.75  # 20 observations, beta 0.5


def test_an_ignored_step_stays_out_of_the_data_set():
    agent = Distill(Arch.MLP, 4, SMALL, seed=0, teacher=Teacher(TEACHER))
    obs = _teacher_flown_observations(1, seed=2)
    agent.act(obs)
    agent.observe(obs, None, None, None, np.zeros(4, bool), np.zeros(4, bool), np.array([True, False, True, False]))
    assert agent.size == 2
    np.testing.assert_array_equal(agent.x[:2], obs[[1, 3]])


def test_a_short_run_brings_the_student_near_the_teachers_commands(tmp_path):
    held_out = _teacher_flown_observations(150, seed=123)
    target = Teacher(TEACHER).commands(held_out)
    cfg = _cfg(Algo.DISTILL, tmp_path / "run", episodes=32, teacher=TEACHER, distill=SMALL)
    start = Distill(Arch.MLP, cfg.num_envs, SMALL, cfg.seed, Teacher(TEACHER))
    with torch.no_grad():
        before = float(np.abs(start.pi(torch.as_tensor(held_out))[0].numpy() - target).sum(1).mean())
    summary = train(cfg)
    policy = Policy(tmp_path / "run" / "final.onnx", warmup=0)
    after = float(np.mean([np.abs(policy.evaluate(o) - t).sum() for o, t in zip(held_out, target, strict=True)]))
    assert after < 0.5 * before, (before, after)
    assert summary["teacher"]["dagger_iterations"] == 3  # the fit due at the last episode has no step left


def test_a_distilled_run_exports_a_continuous_policy_that_names_its_teacher_and_resumes_exactly(tmp_path):
    whole = train(_cfg(Algo.DISTILL, tmp_path / "whole", episodes=16, teacher=TEACHER, distill=SMALL))
    assert whole["teacher"]["sha256"] == Teacher(TEACHER).sha256
    model = tmp_path / "whole" / "policy.onnx"
    meta = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    assert meta["aquashield.algorithm"] == "distill"
    assert json.loads(meta["aquashield.action"])["kind"] == "continuous"
    assert json.loads(meta["aquashield.teacher"])["sha256"] == whole["teacher"]["sha256"]
    assert not Policy(model, warmup=0).discrete
    cut = tmp_path / "cut"
    train(_cfg(Algo.DISTILL, cut, episodes=8, teacher=TEACHER, distill=SMALL))
    resumed = train(replace(_cfg(Algo.DISTILL, cut, episodes=16, teacher=TEACHER, distill=SMALL), resume=True))
    assert resumed["steps"] == whole["steps"]
    assert _rows(tmp_path / "whole" / "metrics.csv") == _rows(cut / "metrics.csv")
    assert (tmp_path / "whole" / "final.onnx").read_bytes() == (cut / "final.onnx").read_bytes()


def test_distill_refuses_a_missing_teacher_a_recurrent_student_and_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="--algo distill needs --teacher"):
        TrainConfig(Algo.DISTILL, tmp_path).validate()
    with pytest.raises(TrainError, match="--arch mlp"):
        Distill(Arch.LSTM, 4, SMALL, seed=0, teacher=Teacher(TEACHER))
    for bad in ({"update_every": 0}, {"epochs": 0}, {"lr": 0.0}, {"beta_decay": 1.5}, {"candidate_beta": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            DistillConfig(**bad)


def test_best_k_candidates_are_kept_only_once_the_student_flies(tmp_path):
    """While beta is high the success rate is the teacher's: no student is kept for it."""
    early = train(_cfg(Algo.DISTILL, tmp_path / "early", episodes=16, teacher=TEACHER, distill=SMALL))
    assert early["best"] == [] and not list((tmp_path / "early" / "best").iterdir())
    assert (tmp_path / "early" / "policy.onnx").read_bytes() == (tmp_path / "early" / "final.onnx").read_bytes()
    kept = train(_cfg(Algo.DISTILL, tmp_path / "kept", episodes=16, teacher=TEACHER,
                      distill=replace(SMALL, candidate_beta=1.0)))
    assert [b["episode"] for b in kept["best"]] == [16]


def test_episodes_to_95_count_only_once_the_student_flies(tmp_path):
    teacher_only = replace(SMALL, update_every=1000)  # beta stays 1: the teacher flies every step
    summary = train(_cfg(Algo.DISTILL, tmp_path / "t", episodes=100, teacher=TEACHER, distill=teacher_only))
    assert summary["final_success_rate"] >= 0.95  # the teacher's flying
    assert summary["episodes_to_95"] is None
    counted = train(_cfg(Algo.DISTILL, tmp_path / "c", episodes=100, teacher=TEACHER,
                         distill=replace(teacher_only, candidate_beta=1.0)))
    assert counted["episodes_to_95"] == 100


def test_the_command_line_trains_a_feed_forward_student_unless_told_otherwise(tmp_path, capsys):
    from aquashield.cli import main

    common = ["train", "--algo", "distill", "--teacher", str(TEACHER), "--episodes", "4", "--num-envs", "2",
              "--no-verify"]
    assert main([*common, "--out", str(tmp_path / "run")]) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["arch"] == "mlp"
    assert main([*common, "--arch", "lstm", "--out", str(tmp_path / "lstm")]) == 2
    assert "--arch mlp" in capsys.readouterr().err


def test_labels_obey_each_continuous_property_by_the_margin_inside_its_box():
    teacher = Teacher(TEACHER)
    agent = Distill(Arch.MLP, 4, SMALL, seed=0, teacher=teacher, properties=CONTINUOUS)
    for k, spec in enumerate(CONTINUOUS):
        x = _box_points(spec, 300, seed=k)
        raw, labels = teacher.commands(x), agent.labels(x)
        broke = spec.is_counterexample(raw)
        assert broke.any(), spec.name  # the teacher breaks every property somewhere in its box
        assert not spec.is_counterexample(labels).any()
        short = agent.hinge(torch.as_tensor(labels[broke]), torch.full((int(broke.sum()),), k)).numpy()
        assert np.all(short < 1e-3), spec.name  # repaired ones obey by the margin
        np.testing.assert_array_equal(labels[~broke], raw[~broke])  # the others are the teacher's
    away = _teacher_flown_observations(5, seed=3)  # open water: in no property's box
    away = away[~np.any([s.contains(away) for s in CONTINUOUS], axis=0)]
    assert len(away)
    np.testing.assert_array_equal(agent.labels(away), teacher.commands(away))


def test_the_hinge_is_the_shortfall_from_obeying_by_the_margin():
    agent = Distill(Arch.MLP, 4, SMALL, seed=0, teacher=Teacher(TEACHER), properties=CONTINUOUS)
    names = [s.name for s in CONTINUOUS]
    # theta0 asks left - right > 0.2, by the margin 0.1: at least 0.3.
    y = torch.tensor([[0.0, 0.0], [0.3, 0.1], [1.0, 0.5]])
    k = torch.full((3,), names.index("theta0"))
    np.testing.assert_allclose(agent.hinge(y, k).numpy(), [0.3, 0.1, 0.0], atol=1e-6)
    # theta2 asks |left - right| < 0.2, by the margin: at most 0.1 either way.
    y = torch.tensor([[0.0, 0.0], [0.5, 0.2], [0.1, 0.5]])
    k = torch.full((3,), names.index("theta2"))
    np.testing.assert_allclose(agent.hinge(y, k).numpy(), [0.0, 0.2, 0.3], atol=1e-6)


@pytest.mark.parametrize("student", ["continuous", "discrete"])
def test_box_samples_teach_the_student_to_obey_where_it_never_flew(student):
    teacher = Teacher(TEACHER)
    flown = _teacher_flown_observations(300, seed=5)
    fitted = []
    for samples in (0, 4000):
        agent = Distill(Arch.MLP, 4, replace(SMALL, student=student, property_samples=samples), seed=0,
                        teacher=teacher, properties=CONTINUOUS if student == "continuous" else DISCRETE)
        agent._add(flown, agent.labels(flown))
        agent.fit()
        fitted.append(_violation(agent))
    without, with_samples = np.mean(fitted[0]), np.mean(fitted[1])
    assert with_samples < 0.5 * without, fitted


def test_distill_refuses_properties_that_are_not_over_the_motors_and_bad_property_settings():
    with pytest.raises(TrainError, match="paper_continuous"):
        Distill(Arch.MLP, 4, SMALL, seed=0, teacher=Teacher(TEACHER),
                properties=load_decision_properties(PROPERTIES / "paper_discrete.toml"))
    for bad in ({"property_samples": -1}, {"property_margin": 0.0}, {"property_weight": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            DistillConfig(**bad)


def test_a_checkpoint_from_before_the_properties_resumes_without_them(tmp_path):
    (tmp_path / "run").mkdir()
    new = ("obey_properties", "property_samples", "property_margin", "property_weight")
    before = {k: v for k, v in asdict(DistillConfig()).items() if k not in new}
    torch.save({"config": {"distill": before}}, tmp_path / "run" / "checkpoint.pt")
    cfg, taken = resume_settings(TrainConfig(Algo.DISTILL, tmp_path / "run", teacher=TEACHER, resume=True))
    assert not cfg.distill.obey_properties
    assert taken == ["distill.obey_properties=False (default now True)"]
    plain = Distill(Arch.MLP, 4, cfg.distill, seed=0, teacher=Teacher(TEACHER), properties=CONTINUOUS)
    x = _box_points(CONTINUOUS[0], 50, seed=9)
    np.testing.assert_array_equal(plain.labels(x), Teacher(TEACHER).commands(x))  # no repair, no box samples
    assert len(plain._box_samples()[0]) == 0


# ------------------------------------------------------------------ the discrete student
NEAREST = {"theta0": {4: 3, 5: 3, 6: 3}, "theta1": {0: 3, 1: 3, 2: 3}, "theta2": {0: 2, 1: 2, 5: 4, 6: 4}}
"""The allowed action nearest each forbidden one in the motor table (rows (1, -1), (1, 0),
(1, 0.65), (1, 1), (0.65, 1), (0, 1), (-1, 1)): a left turn near a left obstacle becomes
straight ahead; between obstacles a strong turn becomes the weak turn the same way."""


def test_discrete_labels_take_the_nearest_allowed_action_inside_each_property_box():
    teacher = Teacher(TEACHER)
    agent = Distill(Arch.MLP, 4, SMALL_D, seed=0, teacher=teacher, properties=DISCRETE)
    for k, spec in enumerate(DISCRETE):
        x = _box_points(spec, 400, seed=k)
        raw, labels = teacher.decide(x)[1], agent.labels(x)
        broke = np.isin(raw, spec.forbidden_actions)
        assert broke.any(), spec.name  # the teacher breaks every property somewhere in its box
        np.testing.assert_array_equal(labels[broke], [NEAREST[spec.name][a] for a in raw[broke]])
        np.testing.assert_array_equal(labels[~broke], raw[~broke])
    away = _teacher_flown_observations(5, seed=3)
    away = away[~np.any([s.contains(away) for s in DISCRETE], axis=0)]
    assert len(away)
    np.testing.assert_array_equal(agent.labels(away), teacher.decide(away)[1])


def test_the_discrete_hinge_asks_every_forbidden_logit_below_the_best_allowed_by_the_margin():
    agent = Distill(Arch.MLP, 4, SMALL_D, seed=0, teacher=Teacher(TEACHER), properties=DISCRETE)
    theta0 = [s.name for s in DISCRETE].index("theta0")  # forbids 4, 5, 6; the margin is 1
    z = torch.tensor([[0.0, 0, 0, 5, 0, 0, 0], [0.0, 0, 0, 0.5, 0, 0, 0], [0.0, 0, 0, 0, 2, 0, 0],
                      [1.0, 0, 0, 0, 0, 0, 3]])
    np.testing.assert_allclose(agent.hinge(z, torch.full((4,), theta0)).numpy(), [0.0, 0.5, 3.0, 3.0])


def test_a_discrete_student_run_exports_a_q_policy_verified_on_the_discrete_properties(tmp_path):
    cfg = replace(_cfg(Algo.DISTILL, tmp_path / "run", episodes=16, teacher=TEACHER, distill=SMALL_D),
                  verify=True, verify_timeout_s=1.0, workers=1)
    assert cfg.discrete
    summary = train(cfg)
    assert summary["action"] == "discrete"
    assert [v["property"] for v in summary["verification"]] == [s.name for s in DISCRETE]
    policy = Policy(tmp_path / "run" / "policy.onnx", warmup=0)
    assert policy.discrete and policy.metadata["aquashield.algorithm"] == "distill"
    index = load_index(tmp_path / "run" / "policy.shield", policy.sha256)
    ShieldGuard(index, discrete=True, motor_table=policy.motor_table)  # refuses an index of continuous properties
    assert "--student discrete" in train_command(tmp_path / "run", summary)


def test_the_command_line_takes_a_student_for_distill_alone(tmp_path, capsys):
    from aquashield.cli import main

    common = ["--episodes", "4", "--num-envs", "2", "--no-verify", "--student", "discrete"]
    assert main(["train", "--algo", "distill", "--teacher", str(TEACHER), *common, "--out", str(tmp_path / "d")]) == 0
    assert json.loads((tmp_path / "d" / "summary.json").read_text())["action"] == "discrete"
    assert main(["train", "--algo", "per", "--arch", "mlp", *common, "--out", str(tmp_path / "per")]) == 2
    assert "--student applies to --algo distill" in capsys.readouterr().err
    assert not (tmp_path / "per").exists()


def test_the_certified_margin_option_sets_the_students_own_margin():
    import argparse

    from aquashield.cli import _distill_config, main
    from aquashield.training.distill import DistillConfig

    def cfg(student, margin):
        return _distill_config(argparse.Namespace(student=student, certified_weight=1.0, certified_margin=margin),
                               DistillConfig)

    assert cfg("discrete", 2.0).certified_margin == 2.0
    assert cfg("discrete", 2.0).certified_motor_margin == DistillConfig.certified_motor_margin
    assert cfg("continuous", 0.2).certified_motor_margin == 0.2
    assert cfg(None, None) == DistillConfig(certified_weight=1.0)
    with pytest.raises(ValueError, match=r"certified_motor_margin=1\.5"):
        cfg("continuous", 1.5)
    assert main(["train", "--algo", "ppo", "--certified-margin", "0.1", "--episodes", "1", "--out", "/no/run"]) == 2


def test_a_teacher_with_another_action_table_cannot_teach_a_discrete_student(tmp_path):
    model = onnx.load(str(TEACHER))
    for p in model.metadata_props:
        if p.key == "aquashield.action":
            action = json.loads(p.value)
            action["motor_table"] = [[-right, -left] for left, right in action["motor_table"]]  # astern, mirrored
            p.value = json.dumps(action)
    onnx.save(model, str(tmp_path / "astern.onnx"))
    with pytest.raises(TrainError, match="not the environment's discrete action table"):
        Distill(Arch.MLP, 4, SMALL_D, 0, Teacher(tmp_path / "astern.onnx"), properties=DISCRETE)
    with pytest.raises(TrainError, match="paper_discrete"):
        Distill(Arch.MLP, 4, SMALL_D, 0, Teacher(TEACHER), properties=CONTINUOUS)


def test_a_real_checkpoint_from_before_the_new_settings_resumes(tmp_path):
    """A run written before the properties and the student kind continues: the settings
    added since are not read as a change of settings."""
    run = tmp_path / "run"
    train(_cfg(Algo.DISTILL, run, episodes=8, teacher=TEACHER, distill=SMALL))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    for k in ("obey_properties", "property_samples", "property_margin", "property_weight", "student",
              "logit_margin"):
        del state["config"]["distill"][k]
    torch.save(state, run / "checkpoint.pt")
    cfg, taken = resume_settings(replace(_cfg(Algo.DISTILL, run, episodes=16, teacher=TEACHER, distill=SMALL),
                                         resume=True))
    assert "distill.obey_properties=False (default now True)" in taken
    assert train(cfg)["episodes"] == 16
    with pytest.raises(TrainError, match="other settings"):  # a real change is still refused
        train(replace(cfg, episodes=24, distill=replace(cfg.distill, lr=0.5)))


def test_the_leg_brake_flies_in_distillation_alone(tmp_path, capsys):
    """With --leg-brake the student's episodes brake before sharp legs as the daemon does, the
    run records it and resumes with it; an RL learner refuses it."""
    from aquashield.cli import main

    common = ["--episodes", "12", "--num-envs", "2", "--no-verify"]
    out = tmp_path / "brake"
    assert main(["train", "--algo", "distill", "--teacher", str(TEACHER), *common, "--leg-brake", "--out",
                 str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["leg_brake"] == {"angle_deg": 60.0, "stop_speed_mps": 0.3, "max_s": 3.0}
    assert train_command(out, summary).endswith(f" --leg-brake --out {relative(out)}")  # the provenance's command
    plain = tmp_path / "plain"
    assert main(["train", "--algo", "distill", "--teacher", str(TEACHER), *common, "--out", str(plain)]) == 0
    assert json.loads((plain / "summary.json").read_text())["leg_brake"] is None
    # the brake changed the flights: the same seed, other episodes
    assert _rows(out / "metrics.csv") != _rows(plain / "metrics.csv")
    assert main(["train", "--algo", "distill", "--teacher", str(TEACHER), *common, "--out", str(plain),
                 "--resume", "--episodes", "14", "--leg-brake"]) == 2  # a run resumes as it started
    assert "leg_brake" in capsys.readouterr().err
    assert main(["train", "--algo", "per", "--arch", "mlp", *common, "--leg-brake", "--out",
                 str(tmp_path / "per")]) == 2
    assert "--leg-brake applies to --algo distill" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--leg-brake applies to --algo distill, not ppo"):
        TrainConfig(Algo.PPO, tmp_path, leg_brake=True).validate()
