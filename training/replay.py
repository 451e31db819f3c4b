"""Prioritized replay (Schaul et al., 2016) with n-step returns, for Rainbow.

* :class:`SumTree`: priorities in a complete binary tree stored in one array; sampling
  is stratified (one uniform draw per equal slice of the total) and each draw descends
  the tree in O(log N), all draws of a batch at once.
* :class:`NStep`: per-environment queues that turn 1-step transitions into n-step ones:
  R = sum_k gamma^k r_k up to the first terminal, with the bootstrap discount gamma^n
  (0 after a terminal); a truncation flushes the queue with bootstrapping.
* :class:`PrioritizedReplay`: a ring buffer of n-step transitions, new ones at the
  current maximum priority, importance weights (N P(i))^-beta / max.

Recurrent agents store the LSTM state before and after each transition with it, and
optionally a window of the episode's observations around it (:class:`Window`): the
``history`` observations before the transition's first one and the steps up to its next
observation, with the state stored before the window's first step, so that the learner
can re-run the LSTM over the window with gradients through it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


class SumTree:
    """Priorities p_i >= 0 of ``capacity`` slots; leaf i lives at ``tree[size + i]``."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"capacity={capacity} must be at least 1")
        self.size = 1 << (capacity - 1).bit_length()
        self.capacity = capacity
        self.tree = np.zeros(2 * self.size)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        return self.tree[self.size + np.asarray(idx)]

    def set(self, idx: np.ndarray, priority: np.ndarray) -> None:
        idx = np.asarray(idx, np.int64).ravel()
        priority = np.broadcast_to(np.asarray(priority, np.float64), idx.shape)
        if not np.isfinite(priority).all() or (priority < 0).any():
            bad = priority[~(np.isfinite(priority) & (priority >= 0))]
            raise ValueError(f"priorities must be finite and >= 0, got {bad[:3]}")
        # Duplicates: the last write wins, as for a plain array assignment; recomputing a
        # parent from its two children is idempotent, so repeated parents need no dedup.
        node = self.size + idx
        self.tree[node] = priority
        node = node // 2
        while node[0] >= 1:
            self.tree[node] = self.tree[2 * node] + self.tree[2 * node + 1]
            node = node // 2

    def find(self, mass: np.ndarray) -> np.ndarray:
        """Leaves where the prefix sums reach ``mass`` (values in [0, total))."""
        node = np.ones(len(mass), np.int64)
        mass = np.asarray(mass, np.float64).copy()
        while node[0] < self.size:
            left = 2 * node
            lval = self.tree[left]
            go_right = mass >= lval
            mass = np.where(go_right, mass - lval, mass)
            node = np.where(go_right, left + 1, left)
        leaf = node - self.size
        return np.minimum(leaf, self.capacity - 1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` leaves, stratified: draw k in [k T/n, (k+1) T/n)."""
        total = self.total
        if total <= 0:
            raise ValueError("cannot sample: every priority is 0")
        edges = (np.arange(n) + rng.random(n)) * (total / n)
        leaf = self.find(np.minimum(edges, np.nextafter(total, 0)))
        # A draw can land on a zero-priority leaf through rounding at a boundary: move it.
        bad = self.get(leaf) <= 0
        if bad.any():
            leaf[bad] = self.find(rng.random(int(bad.sum())) * total)
        return leaf


@dataclass
class Transition:
    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    discount: float
    """gamma^n for a bootstrapped n-step transition, 0 when it ends in a terminal state."""
    state: tuple[np.ndarray, np.ndarray] | None = None
    next_state: tuple[np.ndarray, np.ndarray] | None = None
    window: Window | None = None


@dataclass
class Window:
    """The observations (W, obs_dim) a recurrent learner re-runs for one transition: up to
    ``history`` earlier steps of the same episode, the transition's first observation at
    ``first``, the intermediate ones and its next observation at ``last`` (= W - 1);
    ``state`` is the LSTM state stored before ``obs[0]``."""

    obs: np.ndarray
    state: tuple[np.ndarray, np.ndarray]
    first: int

    @property
    def last(self) -> int:
        return len(self.obs) - 1


class NStep:
    """Builds n-step transitions for ``num_envs`` environments stepping in lockstep."""

    def __init__(self, num_envs: int, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n={n} must be at least 1")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma={gamma} must lie in [0, 1]")
        self.n, self.gamma = n, gamma
        self.queues: list[deque] = [deque() for _ in range(num_envs)]

    def _emit(self, q: deque, next_obs, next_state, terminal: bool) -> Transition:
        ret = 0.0
        for k, item in enumerate(q):
            ret += self.gamma**k * item[2]
        obs, action, _, state, history = q[0]
        discount = 0.0 if terminal else self.gamma ** len(q)
        window = None
        if history is not None:
            before, first_state = history
            steps = [*before, *(item[0] for item in q), next_obs]
            window = Window(np.stack(steps), first_state, len(before))
        return Transition(obs, action, ret, next_obs, discount, state, next_state, window)

    def push(self, env: int, obs, action: int, reward: float, next_obs, terminated: bool, truncated: bool,
             state=None, next_state=None, history=None) -> list[Transition]:
        """Adds one step of environment ``env``; returns the n-step transitions now complete.
        ``history``, for windowed replay: (the episode's observations before ``obs``, at most
        the window's history, and the LSTM state stored before the first of them, or before
        ``obs`` when there are none)."""
        q = self.queues[env]
        q.append((obs, action, reward, state, history))
        out = []
        if terminated or truncated:
            while q:  # every suffix of the episode's tail
                out.append(self._emit(q, next_obs, next_state, terminated))
                q.popleft()
        elif len(q) == self.n:
            out.append(self._emit(q, next_obs, next_state, False))
            q.popleft()
        return out


class PrioritizedReplay:
    """Ring buffer of n-step transitions with proportional prioritization."""

    def __init__(self, capacity: int, obs_dim: int, state_dim: int = 0, alpha: float = 0.6, eps: float = 1e-3,
                 seed: int = 0, window: int = 0):
        self.capacity, self.alpha, self.eps = capacity, alpha, eps
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.discount = np.zeros(capacity, np.float32)
        self.state_dim = state_dim
        if state_dim:
            self.state = np.zeros((capacity, 2, state_dim), np.float32)
            self.next_state = np.zeros((capacity, 2, state_dim), np.float32)
        self.window = window
        """Longest stored window (history + n-step + 1 observations); 0: none stored."""
        if window:
            if not state_dim:
                raise ValueError("a replay of observation windows needs the recurrent state (state_dim > 0)")
            self.window_obs = np.zeros((capacity, window, obs_dim), np.float32)
            self.window_state = np.zeros((capacity, 2, state_dim), np.float32)
            self.window_first = np.zeros(capacity, np.int64)
            self.window_last = np.zeros(capacity, np.int64)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0
        self.pos = 0
        self.count = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.count

    def add(self, t: Transition) -> None:
        i = self.pos
        self.obs[i], self.action[i], self.reward[i] = t.obs, t.action, t.reward
        self.next_obs[i], self.discount[i] = t.next_obs, t.discount
        if self.state_dim:
            self.state[i] = np.stack(t.state)
            self.next_state[i] = np.stack(t.next_state)
        if self.window:
            w = t.window
            if w is None or len(w.obs) > self.window:
                raise ValueError(f"transition window of {None if w is None else len(w.obs)} steps does not fit the "
                                 f"replay's {self.window}")
            self.window_obs[i, :len(w.obs)] = w.obs
            self.window_obs[i, len(w.obs):] = 0.0
            self.window_state[i] = np.stack(w.state)
            self.window_first[i], self.window_last[i] = w.first, w.last
        self.tree.set([i], self.max_priority**self.alpha)
        self.pos = (i + 1) % self.capacity
        self.count = min(self.count + 1, self.capacity)

    def sample(self, batch: int, beta: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices and importance weights (normalised by the largest possible weight)."""
        idx = self.tree.sample(batch, self.rng)
        p = self.tree.get(idx) / self.tree.total
        w = (self.count * p) ** (-beta)
        p_min = self.tree.tree[self.tree.size:self.tree.size + self.count].min() / self.tree.total
        w_max = (self.count * max(p_min, 1e-300)) ** (-beta)
        return idx, (w / w_max).astype(np.float32)

    def update(self, idx: np.ndarray, td_error: np.ndarray) -> None:
        pr = np.abs(np.asarray(td_error, np.float64)) + self.eps
        self.max_priority = max(self.max_priority, float(pr.max()))
        self.tree.set(idx, pr**self.alpha)

    _WINDOW = ("window_obs", "window_state", "window_first", "window_last")

    def state_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("obs", "next_obs", "action", "reward", "discount")}
        if self.state_dim:
            d["state"], d["next_state"] = self.state, self.next_state
        if self.window:
            d.update({k: getattr(self, k) for k in self._WINDOW})
        d.update(tree=self.tree.tree, max_priority=self.max_priority, pos=self.pos, count=self.count,
                 rng=self.rng.bit_generator.state)
        return d

    def load_state_dict(self, d: dict) -> None:
        names = ("obs", "next_obs", "action", "reward", "discount")
        names += ("state", "next_state") if self.state_dim else ()
        names += self._WINDOW if self.window else ()
        for k in names:
            getattr(self, k)[...] = d[k]
        self.tree.tree[...] = d["tree"]
        self.max_priority, self.pos, self.count = float(d["max_priority"]), int(d["pos"]), int(d["count"])
        self.rng.bit_generator.state = d["rng"]
