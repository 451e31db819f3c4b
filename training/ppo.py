"""PPO with the clipped surrogate objective (Schulman et al., 2017) for the two motor powers.

The policy is a Gaussian whose mean is ``sigmoid`` of the network's last layer scaled to
the motor range (so the deterministic, exported action lies in it: [-1, 1] with astern
thrust, the paper's [0, 1] without) and whose log standard deviation is a learned vector;
sampled actions are clipped to the range and their log-probability is that of the
unclipped sample. Advantages come from GAE(lambda); a truncated episode bootstraps from
the value of its final observation. Observations are normalised by running statistics;
the exported policy folds them into its first layer.

Exploration noise is correlated in time (``noise_correlation``): at 10 Hz a boat with
momentum averages white noise away, and with astern thrust white noise mostly makes the
boat shudder in place. An AR(1) sequence (each step's noise standard normal, as the
log-probability assumes, but correlated with the last) holds a perturbation for about
``1 / (1 - beta)`` steps, long enough to change where the boat goes, in the spirit of
generalized state-dependent exploration (Raffin et al., CoRL 2021). The log-probability
is the per-step Gaussian, as there: the marginal of the noise, not its density given the
noise before it (the probes: docs/results/training_ppo.md).

Rollouts are ``rollout`` steps of every environment. A recurrent policy is trained on
whole per-environment sequences (minibatches of environments), run by ``nn.LSTM`` from
the state at the rollout's start and zeroed at every episode start inside it. The critic
is feed-forward in both architectures (it is never exported).

With a ``teacher`` (:class:`aquashield.training.teacher.Teacher`, a trained discrete policy) the loss
also holds ``teacher_weight`` times the squared distance of the policy's mean command to
the teacher's command on each visited observation (kickstarting, Schmitt et al., 2018); the
rollouts stay the learner's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from aquashield.training.nets import Arch, PolicyNet, ValueNet, zero_state_where
from aquashield.training.teacher import Teacher


@dataclass(frozen=True)
class PPOConfig:
    gamma: float = 0.995
    """Discount per control step (a 20 s horizon; 0.99 learned slower with astern thrust and
    correlated noise: docs/results/training_ppo.md)."""
    gae_lambda: float = 0.9
    """GAE's lambda (0.95 ended 2-16 points lower on each of seeds 0-2, last 100 episodes)."""
    rollout: int = 256
    """Steps per environment between updates."""
    epochs: int = 4
    """Passes over each rollout."""
    minibatch: int = 512
    """Samples per minibatch (feed-forward); recurrent minibatches hold whole sequences
    of ``max(1, minibatch // rollout)`` environments."""
    lr: float = 3e-4
    clip: float = 0.2
    """Ratio clip range epsilon."""
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    log_std_init: float = -1.0
    """Initial log standard deviation, in units of the motor range (-1: 0.37 of it)."""
    noise_correlation: float = 0.9
    """Correlation beta of the exploration noise from one step to the next (AR(1):
    e_t = beta e_(t-1) + sqrt(1 - beta^2) xi_t, each e_t standard normal; fresh at every
    episode start); 0 is white noise."""
    astern: bool = True
    """Motor powers in [-1, 1] (astern thrust: the boat can brake and pivot); False is the
    paper's forward-only [0, 1]."""
    teacher_weight: float = 1.0
    """Weight of the distance to a teacher's commands, where a teacher is given (the
    squared distance in motor units summed over both motors, a mean over the samples)."""

    def __post_init__(self):
        if not 0.0 <= self.noise_correlation < 1.0:
            raise ValueError(f"noise_correlation={self.noise_correlation} must lie in [0, 1)")
        if not self.teacher_weight >= 0.0:
            raise ValueError(f"teacher_weight={self.teacher_weight} must be at least 0")

    @property
    def motor_range(self) -> tuple[float, float]:
        return (-1.0, 1.0) if self.astern else (0.0, 1.0)


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray, gamma: float,
        lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalized advantage estimates and returns, arrays (T, N); ``dones[t]`` means the
    episode ended at step t (no bootstrap through it). Returns (advantages, returns)."""
    T = rewards.shape[0]
    adv = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1:], np.float64)
    for t in range(T - 1, -1, -1):
        next_v = last_value if t == T - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_v * alive - values[t]
        running = delta + gamma * lam * alive * running
        adv[t] = running
    return adv, adv + values


def clipped_surrogate(logp_new: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, clip: float,
                      weights: torch.Tensor | None = None) -> torch.Tensor:
    """PPO's loss to minimise: -mean(min(r A, clip(r, 1-eps, 1+eps) A)), r = exp(new - old);
    with ``weights`` (summing to 1) a weighted sum instead of the mean."""
    ratio = torch.exp(logp_new - logp_old)
    surr = torch.min(ratio * adv, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * adv)
    return -surr.mean() if weights is None else -(weights * surr).sum()


class RunningNorm:
    """Running mean and variance of observations (parallel Welford / Chan et al.)."""

    def __init__(self, dim: int, eps: float = 1e-4):
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = eps

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, self.mean.size)
        bm, bv, bn = x.mean(0), x.var(0), x.shape[0]
        delta = bm - self.mean
        tot = self.count + bn
        self.mean = self.mean + delta * bn / tot
        self.var = (self.var * self.count + bv * bn + delta**2 * self.count * bn / tot) / tot
        self.count = tot

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var + 1e-8)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.std).astype(np.float32)


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """log N(a; mean, exp(log_std)^2) summed over the last axis."""
    var = torch.exp(2 * log_std)
    return (-0.5 * (a - mean) ** 2 / var - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


class PPO:
    def __init__(self, arch: Arch, num_envs: int, cfg: PPOConfig = PPOConfig(), seed: int = 0,
                 teacher: Teacher | None = None):
        self.cfg, self.arch, self.num_envs, self.teacher = cfg, arch, num_envs, teacher
        torch.manual_seed(seed)
        self.pi = PolicyNet(arch, cfg.log_std_init, cfg.motor_range)
        self.vf = ValueNet(Arch.MLP)
        self.opt = torch.optim.Adam([*self.pi.parameters(), *self.vf.parameters()], lr=cfg.lr)
        self.norm = RunningNorm(self.pi.body.fc1.in_features)
        self.rng = np.random.default_rng(seed)
        self.episodes = 0
        self.updates = 0
        self.state = self.pi.body.initial_state(num_envs) if arch is Arch.LSTM else None
        self._noise = np.zeros((num_envs, 2))
        self._fresh_noise = np.ones(num_envs, bool)
        self._clear()

    @property
    def policy(self) -> PolicyNet:
        return self.pi

    def _clear(self) -> None:
        keys = ("obs", "raw", "act", "logp", "val", "rew", "done", "valid", "start")
        self.buf: dict[str, list] = {k: [] for k in keys}
        self._start_state = None if self.state is None else (self.state[0].clone(), self.state[1].clone())
        self._starts_next = np.zeros(self.num_envs, bool)

    def begin_episodes(self, envs: np.ndarray) -> None:
        self._starts_next = self._starts_next | envs
        self.state = zero_state_where(self.state, envs)
        self._fresh_noise |= envs

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Sampled motor powers (N, 2), clipped to the motor range; advances the state."""
        x = torch.as_tensor(self.norm(obs))
        mean, self.state = self.pi(x, self.state)
        xi = self.rng.standard_normal(mean.shape)
        beta = self.cfg.noise_correlation
        if beta:
            xi = np.where(self._fresh_noise[:, None], xi, beta * self._noise + np.sqrt(1.0 - beta * beta) * xi)
        self._noise, self._fresh_noise = xi, np.zeros(self.num_envs, bool)
        noise = torch.as_tensor(xi, dtype=torch.float32)
        a = mean + self.pi.std() * noise
        self._last = (x, a, self._log_prob(mean, a), self.vf(x)[0], np.asarray(obs, np.float64))
        return np.clip(a.numpy(), *self.pi.motor_range)

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated, ignore: np.ndarray) -> float | None:
        x, a, logp, v, raw = self._last
        rew = np.asarray(rewards, np.float64).copy()
        if truncated.any():  # bootstrap a time-limit cut from the final observation's value
            with torch.no_grad():
                fv = self.vf(torch.as_tensor(self.norm(next_obs)))[0].numpy()
            rew = np.where(truncated & ~terminated, rew + self.cfg.gamma * fv, rew)
        b = self.buf
        b["obs"].append(x)
        b["raw"].append(raw)
        b["act"].append(a)
        b["logp"].append(logp)
        b["val"].append(v.numpy())
        b["rew"].append(rew)
        b["done"].append((terminated | truncated | ignore).astype(np.float64))
        b["valid"].append(~ignore)
        b["start"].append(self._starts_next.copy())
        self._starts_next = np.zeros(self.num_envs, bool)
        if len(b["obs"]) < self.cfg.rollout:
            return None
        with torch.no_grad():
            last_v = self.vf(torch.as_tensor(self.norm(next_obs)))[0].numpy()
        loss = self.update(last_v)
        self.norm.update(np.stack(b["raw"]))
        self._clear()
        return loss

    def end_episodes(self, n: int) -> None:
        self.episodes += n

    def update(self, last_value: np.ndarray) -> float:
        c, b = self.cfg, self.buf
        adv, ret = gae(np.stack(b["rew"]), np.stack(b["val"]), np.stack(b["done"]), last_value, c.gamma,
                       c.gae_lambda)
        obs = torch.stack(b["obs"])  # (T, N, 17), already normalised
        act, logp_old = torch.stack(b["act"]), torch.stack(b["logp"])
        valid = torch.as_tensor(np.stack(b["valid"]), dtype=torch.float32)
        starts = torch.as_tensor(np.stack(b["start"]))
        adv_t = torch.as_tensor(adv, dtype=torch.float32)
        ret_t = torch.as_tensor(ret, dtype=torch.float32)
        m = valid.bool()
        adv_t = (adv_t - adv_t[m].mean()) / (adv_t[m].std() + 1e-8)
        T, N = valid.shape
        tgt = None  # the teacher's commands for the whole rollout, in one batch
        if self.teacher is not None:
            raw = np.stack(b["raw"])
            tgt = torch.as_tensor(self.teacher.commands(raw.reshape(T * N, -1))).reshape(T, N, 2)
        last = 0.0
        for _ in range(c.epochs):
            if self.state is None:
                perm = torch.as_tensor(self.rng.permutation(T * N))
                for k in range(0, T * N, c.minibatch):
                    idx = perm[k:k + c.minibatch]
                    t, e = idx // N, idx % N
                    mean, _ = self.pi(obs[t, e])
                    last = self._step(mean, obs[t, e], act[t, e], logp_old[t, e], adv_t[t, e], ret_t[t, e],
                                      valid[t, e], None if tgt is None else tgt[t, e])
            else:
                per = max(1, c.minibatch // T)
                perm = self.rng.permutation(N)
                for k in range(0, N, per):
                    e = torch.as_tensor(perm[k:k + per])
                    s0 = (self._start_state[0][e], self._start_state[1][e])
                    feats, _ = self.pi.body.sequence(obs[:, e], starts[:, e], s0)
                    mean = self.pi.head(feats)
                    last = self._step(mean, obs[:, e], act[:, e], logp_old[:, e], adv_t[:, e], ret_t[:, e],
                                      valid[:, e], None if tgt is None else tgt[:, e])
        self.updates += 1
        return last

    def _step(self, mean, obs, act, logp_old, adv, ret, valid, tgt=None) -> float:
        c = self.cfg
        w = valid / valid.sum().clamp(min=1.0)
        surrogate = clipped_surrogate(self._log_prob(mean, act), logp_old, adv, c.clip, w)
        v = self.vf(obs)[0]
        entropy = (self.pi.log_std + 0.5 * np.log(2 * np.pi * np.e)).sum()
        loss = surrogate + c.vf_coef * (w * (v - ret) ** 2).sum() - c.ent_coef * entropy
        if tgt is not None:
            loss = loss + c.teacher_weight * (w * ((mean - tgt) ** 2).sum(-1)).sum()
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_([*self.pi.parameters(), *self.vf.parameters()], c.max_grad_norm)
        self.opt.step()
        return float(loss.detach())

    def _log_prob(self, mean: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(mean, self.pi.log_std + np.log(self.pi.span), a)

    def policy_changed(self) -> None:
        """Called after the population blended a child into the policy. Adam's moments are
        kept: a fresh Adam's first steps move every weight by about the learning rate, a
        jolt on top of the crossover (measured: docs/results/training_ppo.md)."""

    def obs_normaliser(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) that the policy's input is normalised with (folded into the export)."""
        return self.norm.mean.copy(), self.norm.std.copy()

    def state_dict(self) -> dict:
        return {"pi": self.pi.state_dict(), "vf": self.vf.state_dict(), "opt": self.opt.state_dict(),
                "norm": (self.norm.mean, self.norm.var, self.norm.count), "rng": self.rng.bit_generator.state,
                "episodes": self.episodes, "updates": self.updates, "buf": self.buf,
                "start_state": self._start_state, "starts_next": self._starts_next, "state": self.state,
                "noise": (self._noise, self._fresh_noise)}

    def load_state_dict(self, d: dict) -> None:
        """Restores :meth:`state_dict`, the rollout in progress included."""
        self.pi.load_state_dict(d["pi"])
        self.vf.load_state_dict(d["vf"])
        self.opt.load_state_dict(d["opt"])
        self.norm.mean, self.norm.var, self.norm.count = d["norm"]
        self.rng.bit_generator.state = d["rng"]
        self.episodes, self.updates = d["episodes"], d["updates"]
        self.buf, self._start_state, self._starts_next, self.state = (d["buf"], d["start_state"], d["starts_next"],
                                                                      d["state"])
        self._noise, self._fresh_noise = d["noise"]
