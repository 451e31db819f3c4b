"""Rainbow for the 7 steering actions (Hessel et al., 2018), the parts that serve this task.

Double Q-learning targets, a dueling head, n-step returns and proportional prioritized
replay (buffer 50,000 as in the paper). Exploration is epsilon-greedy, decayed by 0.995
per finished episode down to 0.02 (the paper's schedule: the population's mutations
already add parameter noise, so noisy nets are left out). The distributional (C51) head
is left out (its measurement: docs/results/training_value_based.md).

With ``advantage_learning`` = alpha > 0 the target is the advantage-learning operator of
Baird (1999) and Bellemare et al. ("Increasing the action gap", AAAI 2016):
R + gamma^n Q'(s_n, a*) - alpha (max_b Q'(s, b) - Q'(s, a)), Q' the target network. It
lowers the values of the actions that are not greedy and leaves the greedy policy's
values alone, so the gap between the best action and the others grows from the O(dt)
of a fine control step (Tallec et al., ICML 2019): at 10 Hz one 0.1 s step of a boat
that needs seconds to turn changes little, and a plain Q-learner's action gaps drown in
its approximation error. The greedy policy is unchanged by the operator (it is
optimality-preserving); the exported ``q`` are these action-gap-widened values.

Recurrent policies store the LSTM state before and after each transition in the replay
("stored state", as R2D2 calls it): the Q function is learned as a function of
(observation, state), which is what the policy sees at run time. With ``history`` = 0
the gradient stops at the stored state, so the LSTM never learns what to remember; with
``history`` = K each replayed transition also carries the K observations before it in its
episode, and the learner re-runs the LSTM from the state stored K steps earlier through
the transition's next observation, back-propagating through the whole window
(truncated BPTT; R2D2's burn-in, with the gradient kept) for both the prediction and
the double-Q target.

The agent steps a vector of environments: :meth:`Rainbow.act` takes the batch of
observations, :meth:`Rainbow.observe` the batch of results, with a mask of the
environments whose step was an autoreset (ignored, Gymnasium NEXT_STEP semantics).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional

from aquashield.training.nets import LSTM_SIZE, N_ACTIONS, Arch, QNet, zero_state_where
from aquashield.training.replay import NStep, PrioritizedReplay, Transition


@dataclass(frozen=True)
class RainbowConfig:
    gamma: float = 0.99
    """Discount per control step (0.1 s)."""
    n_step: int = 3
    """Steps summed into one return before bootstrapping."""
    buffer: int = 50_000
    """Replay capacity (the paper's 50,000)."""
    batch: int = 64
    """Minibatch size per gradient step."""
    lr: float = 2.5e-4
    """Adam learning rate."""
    learning_starts: int = 1000
    """Transitions in the buffer before the first gradient step."""
    updates_per_step: float = 0.5
    """Gradient steps per transition collected (the replay ratio)."""
    target_every: int = 500
    """Gradient steps between target-network copies."""
    eps_start: float = 1.0
    eps_decay: float = 0.995
    """Factor applied to epsilon at the end of every episode."""
    eps_min: float = 0.02
    alpha: float = 0.6
    """Priority exponent."""
    beta_start: float = 0.4
    """Importance-weight exponent at the start, annealed linearly to 1."""
    beta_episodes: int = 2000
    """Episodes over which beta reaches 1."""
    grad_clip: float = 10.0
    advantage_learning: float = 0.9
    """alpha of the advantage-learning target (0: plain double Q-learning). 0.9 as Bellemare
    et al. (its effect: docs/results/training_value_based.md)."""
    history: int = 0
    """Recurrent policies: observations before each replayed transition that the learner
    re-runs the LSTM over with gradients (0: the stored state only)."""


def action_gap(q_target: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """max_b Q'(s, b) - Q'(s, a) for each row (>= 0): what advantage learning subtracts,
    scaled by alpha, from the target of a non-greedy action."""
    return q_target.max(dim=1).values - q_target.gather(1, action[:, None])[:, 0]


def double_q_target(reward: torch.Tensor, discount: torch.Tensor, q_next_online: torch.Tensor,
                    q_next_target: torch.Tensor) -> torch.Tensor:
    """R + discount * Q_target(s', argmax_a Q_online(s', a))."""
    a_star = q_next_online.argmax(dim=1, keepdim=True)
    return reward + discount * q_next_target.gather(1, a_star)[:, 0]


class Rainbow:
    def __init__(self, arch: Arch, num_envs: int, cfg: RainbowConfig = RainbowConfig(), seed: int = 0):
        self.cfg, self.arch, self.num_envs = cfg, arch, num_envs
        torch.manual_seed(seed)
        self.q = QNet(arch)
        self.target = QNet(arch)
        self.target.load_state_dict(self.q.state_dict())
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        if not 0.0 <= cfg.advantage_learning < 1.0:
            raise ValueError(f"advantage_learning={cfg.advantage_learning} must lie in [0, 1) (0: plain Q-learning)")
        if cfg.history < 0:
            raise ValueError(f"history={cfg.history} must be 0 (stored state only) or a positive number of steps")
        self.history = cfg.history if arch is Arch.LSTM else 0
        self.replay = PrioritizedReplay(cfg.buffer, self.q.body.fc1.in_features,
                                        LSTM_SIZE if arch is Arch.LSTM else 0, cfg.alpha, seed=seed,
                                        window=self.history + cfg.n_step + 1 if self.history else 0)
        self._past: list[deque] = [deque(maxlen=self.history) for _ in range(num_envs)]
        """Per environment, the (observation, state before it) of the episode's last steps."""
        self.nstep = NStep(num_envs, cfg.n_step, cfg.gamma)
        self.rng = np.random.default_rng(seed)
        self.epsilon = cfg.eps_start
        self.episodes = 0
        self.updates = 0
        self.collected = 0
        self._debt = 0.0
        self.state = self.q.body.initial_state(num_envs) if arch is Arch.LSTM else None

    @property
    def policy(self) -> QNet:
        """The network that is exported and mutated."""
        return self.q

    # ------------------------------------------------------------------ acting
    def begin_episodes(self, envs: np.ndarray) -> None:
        """Zeroes the recurrent state of the environments whose episode starts now."""
        self.state = zero_state_where(self.state, envs)
        for e in np.flatnonzero(envs):
            self._past[e].clear()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Epsilon-greedy actions (N,) for observations (N, 17); advances the state."""
        self._prev_state = self.state
        q, self.state = self.q(torch.as_tensor(obs, dtype=torch.float32), self.state)
        greedy = q.argmax(dim=1).numpy()
        explore = self.rng.random(len(obs)) < self.epsilon
        return np.where(explore, self.rng.integers(0, N_ACTIONS, len(obs)), greedy)

    def observe(self, obs, actions, rewards, next_obs, terminated, truncated, ignore: np.ndarray) -> float | None:
        """Stores the step's transitions and runs the gradient steps it pays for; returns
        the last loss (None without an update)."""
        for e in range(self.num_envs):
            if ignore[e]:
                continue
            s = ns = history = None
            if self.state is not None:
                s = (self._prev_state[0][e].numpy(), self._prev_state[1][e].numpy())
                ns = (self.state[0][e].numpy(), self.state[1][e].numpy())
            if self.history:
                past = self._past[e]
                history = ([o for o, _ in past], past[0][1] if past else s)
                past.append((obs[e].copy(), s))
            for t in self.nstep.push(e, obs[e], int(actions[e]), float(rewards[e]), next_obs[e],
                                     bool(terminated[e]), bool(truncated[e]), s, ns, history):
                self.replay.add(t)
                self.collected += 1
                self._debt += self.cfg.updates_per_step
        loss = None
        while self._debt >= 1.0 and len(self.replay) >= self.cfg.learning_starts:
            loss = self.update()
            self._debt -= 1.0
        if len(self.replay) < self.cfg.learning_starts:
            self._debt = 0.0
        return loss

    def end_episodes(self, n: int) -> None:
        """Epsilon decays once per finished episode."""
        for _ in range(n):
            self.episodes += 1
            self.epsilon = max(self.cfg.eps_min, self.epsilon * self.cfg.eps_decay)

    def add_transitions(self, transitions: list[Transition]) -> None:
        """Transitions from elsewhere (the population's evaluation runs)."""
        for t in transitions:
            self.replay.add(t)

    # ---------------------------------------------------------------- learning
    @property
    def beta(self) -> float:
        c = self.cfg
        return min(1.0, c.beta_start + (1.0 - c.beta_start) * self.episodes / max(c.beta_episodes, 1))

    def td_targets(self, reward: torch.Tensor, discount: torch.Tensor, next_obs: torch.Tensor, next_state,
                   q_next_online: torch.Tensor | None = None) -> torch.Tensor:
        """Double-Q n-step target: R + gamma^n Q_target(s', argmax_a Q_online(s', a));
        ``discount`` is gamma^n, or 0 after a terminal. ``q_next_online`` may pass the
        online network's Q(s', .) when it is already computed."""
        with torch.no_grad():
            if q_next_online is None:
                q_next_online = self.q(next_obs, next_state)[0]
            return double_q_target(reward, discount, q_next_online, self.target(next_obs, next_state)[0])

    def _window_q(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """For windowed replay: online Q at each transition's first step (with gradients
        through the window), online and target Q at its next observation, and target Q at
        its first step (no gradients)."""
        rb = self.replay
        obs = torch.as_tensor(rb.window_obs[idx]).transpose(0, 1)  # (W, B, obs)
        st = torch.as_tensor(rb.window_state[idx])
        state = (st[:, 0], st[:, 1])
        no_starts = torch.zeros(obs.shape[:2], dtype=torch.bool)
        rows = torch.arange(len(idx))
        first, last = torch.as_tensor(rb.window_first[idx]), torch.as_tensor(rb.window_last[idx])
        q_seq = self.q.head(self.q.body.sequence(obs, no_starts, state)[0])
        with torch.no_grad():
            q_target = self.target.head(self.target.body.sequence(obs, no_starts, state)[0])
        return q_seq[first, rows], q_seq[last, rows].detach(), q_target[last, rows], q_target[first, rows]

    def update(self) -> float:
        c, rb = self.cfg, self.replay
        idx, w = rb.sample(c.batch, self.beta)
        action = torch.as_tensor(rb.action[idx])
        if rb.window:
            q_all, q_next_online, q_next_target, q_target_now = self._window_q(idx)
            target = double_q_target(torch.as_tensor(rb.reward[idx]), torch.as_tensor(rb.discount[idx]),
                                     q_next_online, q_next_target)
            if c.advantage_learning:
                target = target - c.advantage_learning * action_gap(q_target_now, action)
            return self._step(idx, w, q_all, target)
        obs = torch.as_tensor(rb.obs[idx])
        next_obs = torch.as_tensor(rb.next_obs[idx])
        state = next_state = None
        if rb.state_dim:
            st, nst = torch.as_tensor(rb.state[idx]), torch.as_tensor(rb.next_state[idx])
            state, next_state = (st[:, 0], st[:, 1]), (nst[:, 0], nst[:, 1])
        # One online pass over (s, s') serves the prediction and the double-Q action choice.
        both = self.q(torch.cat([obs, next_obs]), None if state is None else
                      (torch.cat([state[0], next_state[0]]), torch.cat([state[1], next_state[1]])))[0]
        q_all = both[:c.batch]
        target = self.td_targets(torch.as_tensor(rb.reward[idx]), torch.as_tensor(rb.discount[idx]), next_obs,
                                 next_state, both[c.batch:].detach())
        if c.advantage_learning:
            with torch.no_grad():
                target = target - c.advantage_learning * action_gap(self.target(obs, state)[0], action)
        return self._step(idx, w, q_all, target)

    def _step(self, idx: np.ndarray, w: np.ndarray, q_all: torch.Tensor, target: torch.Tensor) -> float:
        """One gradient step on the importance-weighted Huber loss; refreshes the priorities."""
        c, rb = self.cfg, self.replay
        q = q_all.gather(1, torch.as_tensor(rb.action[idx])[:, None])[:, 0]
        td = target - q
        loss = (torch.as_tensor(w) * functional.smooth_l1_loss(q, target, reduction="none")).mean()
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.q.parameters(), c.grad_clip)
        self.opt.step()
        rb.update(idx, td.detach().numpy())
        self.updates += 1
        if self.updates % c.target_every == 0:
            self.sync_target()
        return float(loss.detach())

    def sync_target(self) -> None:
        self.target.load_state_dict(self.q.state_dict())

    def policy_changed(self) -> None:
        """Called after the population replaced or blended the policy's weights."""
        self.sync_target()
        self.opt = torch.optim.Adam(self.q.parameters(), lr=self.cfg.lr)

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {"q": self.q.state_dict(), "target": self.target.state_dict(), "opt": self.opt.state_dict(),
                "replay": self.replay.state_dict(), "nstep": [list(q) for q in self.nstep.queues],
                "rng": self.rng.bit_generator.state, "epsilon": self.epsilon, "episodes": self.episodes,
                "updates": self.updates, "collected": self.collected, "debt": self._debt,
                "state": None if self.state is None else [t.clone() for t in self.state],
                "past": [list(p) for p in self._past]}

    def load_state_dict(self, d: dict) -> None:
        self.q.load_state_dict(d["q"])
        self.target.load_state_dict(d["target"])
        self.opt.load_state_dict(d["opt"])
        self.replay.load_state_dict(d["replay"])
        for q, items in zip(self.nstep.queues, d["nstep"], strict=True):
            q.clear()
            q.extend(items)
        self.rng.bit_generator.state = d["rng"]
        self.epsilon, self.episodes, self.updates = d["epsilon"], d["episodes"], d["updates"]
        self.collected, self._debt = d["collected"], d["debt"]
        self.state = None if d["state"] is None else tuple(d["state"])
        for p, items in zip(self._past, d.get("past", [[]] * self.num_envs), strict=True):
            p.clear()
            p.extend(items)
