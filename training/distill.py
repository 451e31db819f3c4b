"""A policy distilled from a discrete teacher by DAgger (``--algo distill``).

DAgger (Ross, Gordon and Bagnell, AISTATS 2011, "A Reduction of Imitation Learning and
Structured Prediction to No-Regret Online Learning") trains the student on the states it
visits itself, labelled by the teacher, so that it learns to recover from its own mistakes
and not only from the teacher's path. The teacher is a trained discrete policy
(:class:`aquashield.training.teacher.Teacher`), the student feed-forward, of one of two kinds
(``student``):

* ``continuous``: the continuous learners' policy network (:class:`aquashield.training.nets.PolicyNet`)
  fitted by squared distance to the (left, right) row of the teacher's argmax, so the result
  is a continuous policy of the ONNX contract like PPO's;
* ``discrete``: the value-based learners' network (:class:`aquashield.training.nets.QNet`) whose seven
  outputs are fitted as logits, by cross-entropy, to the teacher's argmax, so the result is
  a discrete policy like PER's (output ``q``, the action its argmax). Distilling an
  averaging ensemble of discrete policies into one network of the same size keeps its
  flying and makes it obey the properties (below), which the ensemble breaks on a third of
  their boxes and more.

Either is exported, kept by best-k and verified the same way as the learners of its kind.

Labels obey the safety properties the policy is verified against (``properties``: the
paper's continuous Θ0-Θ2 or its discrete ones): wherever an observation lies in a property's
input box, the teacher's command that breaks it is repaired by the runtime shield's own rule
until it obeys (:func:`aquashield.runtime.guard.repair_continuous`, by ``property_margin``; for a
discrete student :func:`aquashield.runtime.guard.nearest_allowed`). Each fit also draws
``property_samples`` observations uniformly from every property box, which carry no label:
on them the loss adds ``property_weight`` times a hinge, the distance by which the student
falls short of obeying the property by the margin (zero where it does): for a continuous
student how far its command lies inside a violation clause, for a discrete one how far its
largest forbidden logit is not below its largest allowed one by ``logit_margin``.
The student learns the properties over the whole box, not only on the states it visits: it
needs its shield less (the figures: docs/results/training_distillation.md). With
``certified_weight`` the loss also adds a hinge on sound bounds over sub-boxes of every
property box, growing to the whole box (certified training,
:mod:`aquashield.training.certified`), so that the verifier can prove what the samples
only suggest.

One iteration is ``update_every`` episodes. In each control step every boat flies the
teacher's command with probability beta, else the student's mean (no exploration noise);
every observation goes into the aggregated data set with the teacher's command as its
label (the oldest leave it once it holds ``dataset`` rows). At the end of an iteration the
student is fitted to all of it (``epochs`` passes of Adam), and
beta is multiplied by ``beta_decay``: the first iteration is the teacher's alone, later
ones more and more the student's. Best-k candidates are kept, and the episodes to 95 %
counted, only once beta is at most ``candidate_beta`` (from the sixth iteration on with the
defaults): until then the success rate is mostly the teacher's, and a student kept for it
may never have flown.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, N_OBS
from aquashield.runtime.guard import nearest_allowed, repair_continuous
from aquashield.shield.spec import Spec
from aquashield.training.certified import CertifiedConfig, CertifiedLoss
from aquashield.training.errors import TrainError
from aquashield.training.nets import N_ACTIONS, Arch, PolicyNet, QNet
from aquashield.training.options import Student
from aquashield.training.teacher import Teacher

STUDENTS = tuple(s.value for s in Student)


@dataclass(frozen=True)
class DistillConfig:
    student: Student = Student.CONTINUOUS
    """The student's kind: motor powers fitted by squared distance, or seven logits fitted by
    cross-entropy to the teacher's action."""
    update_every: int = 200
    """Episodes per DAgger iteration (between two fits)."""
    epochs: int = 8
    """Passes over the aggregated data set per fit."""
    minibatch: int = 512
    lr: float = 1e-3
    dataset: int = 400_000
    """Observations kept (about 2000 episodes; the oldest are dropped first)."""
    beta_start: float = 1.0
    """Probability that a step flies the teacher's command in the first iteration."""
    beta_decay: float = 0.5
    """Factor on beta after each iteration."""
    obey_properties: bool = True
    """Labels repaired to obey the properties and the hinge on their boxes; False is the plain
    DAgger of the runs before them (a checkpoint written then resumes so)."""
    property_samples: int = 20_000
    """Observations drawn uniformly from each property's input box for every fit, where the
    loss asks the student to obey (0: the visited observations alone)."""
    property_margin: float = 0.1
    """How far inside the obeying side repaired labels lie and the hinge asks the student to
    be (in the units of the property's motor clauses; the runtime's shield repairs by 1e-3)."""
    logit_margin: float = 1.0
    """A discrete student's margin: how far below its largest allowed logit the hinge asks its
    largest forbidden one to lie."""
    property_weight: float = 1.0
    """Weight of the hinge on the box samples beside the squared distance to the labels."""
    candidate_beta: float = 0.05
    """Best-k candidates are kept, and the episodes to 95 % counted, only while beta is at
    most this: before, the success rate measures the teacher's flying more than the student's."""
    certified_weight: float = CertifiedConfig.weight
    """Weight of the certified-training hinge (:mod:`aquashield.training.certified`): sound
    bounds over sub-boxes of the property boxes (0: off). This and the five below are the
    fields of :class:`~aquashield.training.certified.CertifiedConfig`, with its defaults."""
    certified_boxes: int = CertifiedConfig.boxes
    certified_start_width: float = CertifiedConfig.start_width
    certified_ramp_fits: int = CertifiedConfig.ramp_fits
    certified_margin: float = CertifiedConfig.margin
    certified_motor_margin: float = CertifiedConfig.motor_margin

    def __post_init__(self):
        if self.student not in STUDENTS:
            raise ValueError(f"distill.student={self.student!r} is not one of {', '.join(STUDENTS)}")
        object.__setattr__(self, "student", Student(self.student))
        for name in ("update_every", "epochs", "minibatch", "dataset"):
            if getattr(self, name) < 1:
                raise ValueError(f"distill.{name}={getattr(self, name)} must be at least 1")
        if self.property_samples < 0:
            raise ValueError(f"distill.property_samples={self.property_samples} must be at least 0")
        if not 0.0 < self.property_margin < 1.0:
            raise ValueError(f"distill.property_margin={self.property_margin} must lie in (0, 1)")
        if not self.logit_margin > 0.0:
            raise ValueError(f"distill.logit_margin={self.logit_margin} must be positive")
        if not self.property_weight >= 0.0:
            raise ValueError(f"distill.property_weight={self.property_weight} must be at least 0")
        if not self.lr > 0:
            raise ValueError(f"distill.lr={self.lr} must be positive")
        for name in ("beta_start", "beta_decay", "candidate_beta"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"distill.{name}={getattr(self, name)} must lie in [0, 1]")
        try:
            self.certified()
        except ValueError as e:
            raise ValueError(f"distill.{e}") from None

    def certified(self) -> CertifiedConfig:
        """The certified-training settings as their own configuration."""
        return CertifiedConfig(self.certified_weight, self.certified_boxes, self.certified_start_width,
                               self.certified_ramp_fits, self.certified_margin, self.certified_motor_margin)


class Distill:
    """The DAgger learner, with the trainer's agent interface (act, observe, end_episodes)."""

    def __init__(self, arch: Arch, num_envs: int, cfg: DistillConfig, seed: int, teacher: Teacher,
                 motor_range: tuple[float, float] = (-1.0, 1.0), properties: Sequence[Spec] = ()):
        """``num_envs`` is the trainer's agent interface; a feed-forward student without noise
        keeps nothing per boat. A missing teacher is refused by ``TrainConfig.validate``.
        ``properties`` are the ones the labels obey: continuous decision properties over the
        two motors for a continuous student, discrete ones over the seven actions for a
        discrete student."""
        if arch is not Arch.MLP:
            raise TrainError(f"--algo distill fits a feed-forward student (--arch mlp), not --arch {arch.value}: "
                             "its data set holds single observations, not sequences")
        self.discrete = cfg.student == "discrete"
        if self.discrete:
            bad = [p.name for p in properties if p.n_outputs != N_ACTIONS or not p.forbidden_actions]
            fix = "discrete properties over the seven actions (shield/properties/paper_discrete.toml)"
            if not np.array_equal(teacher.motor_table, np.asarray(DISCRETE_MOTOR_TABLE, np.float32)):
                raise TrainError(f"--teacher {teacher.path}: its motor table {teacher.motor_table.tolist()} is not "
                                 "the environment's discrete action table, so its actions are not the student's; "
                                 "distil it into a continuous student (--student continuous)")
        else:
            bad = [p.name for p in properties if p.n_outputs != 2 or p.forbidden_actions]
            fix = "continuous properties over the two motor powers (shield/properties/paper_continuous.toml)"
        if bad:
            raise TrainError(f"distill: properties {bad} do not fit a {cfg.student} student; its labels obey {fix}")
        torch.manual_seed(seed)
        self.cfg, self.teacher, self.motor_range = cfg, teacher, motor_range
        self.properties = list(properties) if cfg.obey_properties else []
        self._clauses = [[{"C": c.C, "d": c.d} for c in p.clauses] for p in self.properties]  # the repair's form
        self._hinge_clauses = [[(torch.as_tensor(c.C, dtype=torch.float32), torch.as_tensor(c.d, dtype=torch.float32))
                                for c in p.clauses] for p in self.properties]
        self._forbidden = torch.as_tensor(np.array([np.isin(np.arange(N_ACTIONS), p.forbidden_actions)
                                                    for p in self.properties], bool).reshape(-1, N_ACTIONS))
        self.pi = QNet(arch) if self.discrete else PolicyNet(arch, motor_range=motor_range)
        self.certified = (CertifiedLoss(self.properties, self.discrete, cfg.certified(), motor_range)
                          if cfg.certified_weight > 0 and self.properties else None)
        self.opt = torch.optim.Adam(self.pi.parameters(), lr=cfg.lr)
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros((cfg.dataset, N_OBS), np.float32)
        self.y = np.zeros(cfg.dataset, np.int64) if self.discrete else np.zeros((cfg.dataset, 2), np.float32)
        self.size = self.pos = 0
        self.episodes = self.iterations = 0
        self.fit_due = False
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def policy(self) -> PolicyNet:
        return self.pi

    @property
    def beta(self) -> float:
        return self.cfg.beta_start * self.cfg.beta_decay ** self.iterations

    @property
    def flies_itself(self) -> bool:
        """Whether the success rate now measures the student: the trainer keeps best-k
        candidates only then."""
        return self.beta <= self.cfg.candidate_beta

    @property
    def epsilon(self) -> float:
        """The teacher's share of the steps, shown in the metrics' exploration column."""
        return self.beta

    def begin_episodes(self, envs: np.ndarray) -> None:
        """Nothing to reset: the student is feed-forward and flies without noise."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.fit_due:
            self.fit()
        with torch.no_grad():
            return self._act(np.asarray(obs, np.float32))

    def labels(self, obs: np.ndarray) -> np.ndarray:
        """The teacher's commands for ``obs`` (B, 17): motor powers (B, 2) for a continuous
        student, action indices (B,) for a discrete one. Where a command breaks a property
        whose input box holds its observation, it is repaired by the runtime shield's rule to
        obey every such property (a continuous one by the margin)."""
        if self.discrete:
            return self._discrete_labels(obs)
        y = self.teacher.commands(obs)
        if not self.properties:
            return y
        y = y.astype(np.float64)
        inside = np.stack([p.contains(obs) for p in self.properties], axis=1)
        broken = np.stack([p.is_counterexample(y) for p in self.properties], axis=1) & inside
        for i in np.flatnonzero(broken.any(axis=1)):
            clauses = [c for k in np.flatnonzero(inside[i]) for c in self._clauses[k]]
            fixed = repair_continuous(y[i], clauses, self.motor_range, self.cfg.property_margin)
            if fixed is not None:
                y[i] = fixed
        return y.astype(np.float32)

    def _discrete_labels(self, obs: np.ndarray) -> np.ndarray:
        q, a = self.teacher.decide(obs)
        if not self.properties:
            return a
        inside = np.stack([p.contains(obs) for p in self.properties], axis=1)
        forbidden = (inside.astype(np.int64) @ self._forbidden.numpy().astype(np.int64)) > 0  # (B, 7)
        table = self.teacher.motor_table
        for i in np.flatnonzero(forbidden[np.arange(len(a)), a]):
            allowed = np.flatnonzero(~forbidden[i]).tolist()
            if allowed:  # else the properties contradict each other here: the teacher's choice stays
                a[i] = nearest_allowed(int(a[i]), q[i], allowed, table)
        return a

    def _box_samples(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``property_samples`` observations drawn uniformly from each property box, and the
        index of the property each belongs to."""
        n = self.cfg.property_samples
        xs, ks = [], []
        for k, p in enumerate(self.properties):
            for lo, hi in p.boxes:
                xs.append(self.rng.uniform(lo, hi, (n, N_OBS)).astype(np.float32))
                ks.append(np.full(n, k))
        if not n or not xs:
            return torch.zeros((0, N_OBS)), torch.zeros(0, dtype=torch.long)
        return torch.as_tensor(np.concatenate(xs)), torch.as_tensor(np.concatenate(ks))

    def hinge(self, y: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Per sample, how far the student's outputs ``y`` fall short of obeying property ``k``
        (B,) by the margin. Continuous, commands (B, 2): for each violation clause, the least
        shortfall over its rows (one row past its bound breaks the clause), summed over the
        clauses. Discrete, logits (B, 7): the largest forbidden logit less the largest allowed
        one, plus ``logit_margin``, where positive."""
        if self.discrete:
            forbidden = self._forbidden[k]
            worst = y.masked_fill(~forbidden, -torch.inf).max(dim=-1).values
            best = y.masked_fill(forbidden, -torch.inf).max(dim=-1).values
            return torch.relu(worst - best + self.cfg.logit_margin)
        out = torch.zeros(len(y))
        m = self.cfg.property_margin
        for j, clauses in enumerate(self._hinge_clauses):
            sel = (k == j).float()
            for C, d in clauses:
                out = out + sel * torch.relu(d + m - y @ C.T).min(dim=-1).values
        return out

    def _act(self, obs: np.ndarray) -> np.ndarray:
        target = self.labels(obs)
        out = self.pi(torch.as_tensor(obs))[0].numpy()
        self._last = (obs, target)
        teach = self.rng.random(len(obs)) < self.beta
        if self.discrete:
            return np.where(teach, target, out.argmax(axis=1))
        return np.where(teach[:, None], target, out)

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated, ignore: np.ndarray) -> None:
        x, y = self._last
        keep = ~np.asarray(ignore, bool)  # an autoreset step's action is not flown
        self._add(x[keep], y[keep])

    def _add(self, x: np.ndarray, y: np.ndarray) -> None:
        n, cap = len(x), self.cfg.dataset
        idx = (self.pos + np.arange(n)) % cap
        self.x[idx], self.y[idx] = x, y
        self.pos = (self.pos + n) % cap
        self.size = min(cap, self.size + n)

    def end_episodes(self, n: int) -> None:
        """At the end of an iteration the fit is due; it runs at the next :meth:`act`, so that
        the policy kept (best-k) and checkpointed at that episode is the one that flew it,
        and the fit's time counts in the training's wall-clock."""
        before = self.episodes
        self.episodes += n
        if self.episodes // self.cfg.update_every > before // self.cfg.update_every:
            self.fit_due = True

    def fit(self) -> float:
        """Fits the student to the whole data set; the next iteration flies less of the teacher.
        Returns the last minibatch's loss."""
        c = self.cfg
        x, y = torch.as_tensor(self.x[:self.size]), torch.as_tensor(self.y[:self.size])
        bx, bk = self._box_samples()
        loss = torch.zeros(())
        for _ in range(c.epochs):
            perm = torch.as_tensor(self.rng.permutation(self.size))
            for k in range(0, self.size, c.minibatch):
                j = perm[k:k + c.minibatch]
                out, _ = self.pi(x[j])
                if self.discrete:
                    loss = torch.nn.functional.cross_entropy(out, y[j])
                else:
                    loss = ((out - y[j]) ** 2).sum(-1).mean()
                if len(bx) and c.property_weight:
                    b = torch.as_tensor(self.rng.integers(0, len(bx), c.minibatch))
                    loss = loss + c.property_weight * self.hinge(self.pi(bx[b])[0], bk[b]).mean()
                if self.certified is not None:
                    loss = loss + c.certified_weight * self.certified(self.pi, self.rng, self.iterations)
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
        self.iterations += 1
        self.fit_due = False
        return float(loss.detach())

    def policy_changed(self) -> None:
        """No population blends into a distilled student."""

    def obs_normaliser(self) -> None:
        """The student reads the raw observation: nothing to fold into the export."""
        return None

    def state_dict(self) -> dict:
        return {"pi": self.pi.state_dict(), "opt": self.opt.state_dict(), "rng": self.rng.bit_generator.state,
                "x": self.x[:self.size].copy(), "y": self.y[:self.size].copy(), "pos": self.pos,
                "episodes": self.episodes, "iterations": self.iterations, "fit_due": self.fit_due}

    def load_state_dict(self, d: dict) -> None:
        self.pi.load_state_dict(d["pi"])
        self.opt.load_state_dict(d["opt"])
        self.rng.bit_generator.state = d["rng"]
        self.size = len(d["x"])
        self.x[:self.size], self.y[:self.size] = d["x"], d["y"]
        self.pos, self.episodes, self.iterations, self.fit_due = d["pos"], d["episodes"], d["iterations"], d["fit_due"]
