"""A continuous policy distilled from a discrete teacher by DAgger (``--algo distill``).

DAgger (Ross, Gordon and Bagnell, AISTATS 2011, "A Reduction of Imitation Learning and
Structured Prediction to No-Regret Online Learning") trains the student on the states it
visits itself, labelled by the teacher, so that it learns to recover from its own mistakes
and not only from the teacher's path. Here the teacher is a trained discrete policy
(:class:`training.teacher.Teacher`: the (left, right) row of its argmax), the student the
continuous learners' policy network (:class:`training.nets.PolicyNet`, feed-forward), so the
result is a continuous policy of the ONNX contract like PPO's, exported, kept by best-k and
verified the same way.

One iteration is ``update_every`` episodes. In each control step every boat flies the
teacher's command with probability beta, else the student's mean (no exploration noise);
every observation goes into the aggregated data set with the teacher's command as its
label (the oldest leave it once it holds ``dataset`` rows). At the end of an iteration the
student is fitted to all of it (``epochs`` passes of Adam on the squared distance), and
beta is multiplied by ``beta_decay``: the first iteration is the teacher's alone, later
ones more and more the student's. Best-k candidates are kept, and the episodes to 95 %
counted, only once beta is at most ``candidate_beta`` (from the sixth iteration on with the
defaults): until then the success rate is mostly the teacher's, and a student kept for it
may never have flown.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sim_fmu.contract import N_OBS
from training.errors import TrainError
from training.nets import Arch, PolicyNet
from training.teacher import Teacher


@dataclass(frozen=True)
class DistillConfig:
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
    candidate_beta: float = 0.05
    """Best-k candidates are kept, and the episodes to 95 % counted, only while beta is at
    most this: before, the success rate measures the teacher's flying more than the student's."""

    def __post_init__(self):
        for name in ("update_every", "epochs", "minibatch", "dataset"):
            if getattr(self, name) < 1:
                raise ValueError(f"distill.{name}={getattr(self, name)} must be at least 1")
        if not self.lr > 0:
            raise ValueError(f"distill.lr={self.lr} must be positive")
        for name in ("beta_start", "beta_decay", "candidate_beta"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"distill.{name}={getattr(self, name)} must lie in [0, 1]")


class Distill:
    """The DAgger learner, with the trainer's agent interface (act, observe, end_episodes)."""

    def __init__(self, arch: Arch, num_envs: int, cfg: DistillConfig, seed: int, teacher: Teacher,
                 motor_range: tuple[float, float] = (-1.0, 1.0)):
        """``num_envs`` is the trainer's agent interface; a feed-forward student without noise
        keeps nothing per boat. A missing teacher is refused by ``TrainConfig.validate``."""
        if arch is not Arch.MLP:
            raise TrainError(f"--algo distill fits a feed-forward student (--arch mlp), not --arch {arch.value}: "
                             "its data set holds single observations, not sequences")
        torch.manual_seed(seed)
        self.cfg, self.teacher = cfg, teacher
        self.pi = PolicyNet(arch, motor_range=motor_range)
        self.opt = torch.optim.Adam(self.pi.parameters(), lr=cfg.lr)
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros((cfg.dataset, N_OBS), np.float32)
        self.y = np.zeros((cfg.dataset, 2), np.float32)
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

    def _act(self, obs: np.ndarray) -> np.ndarray:
        target = self.teacher.commands(obs)
        mean = self.pi(torch.as_tensor(obs))[0].numpy()
        self._last = (obs, target)
        teach = self.rng.random(len(obs)) < self.beta
        return np.where(teach[:, None], target, mean)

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
        loss = torch.zeros(())
        for _ in range(c.epochs):
            perm = torch.as_tensor(self.rng.permutation(self.size))
            for k in range(0, self.size, c.minibatch):
                j = perm[k:k + c.minibatch]
                mean, _ = self.pi(x[j])
                loss = ((mean - y[j]) ** 2).sum(-1).mean()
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
