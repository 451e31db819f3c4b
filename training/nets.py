"""The policy networks: the paper's recurrent body and a feed-forward option.

* ``Arch.LSTM``: Dense 64 ReLU -> LSTM 32 -> Dense 64 ReLU -> head (the paper's network).
  The LSTM runs one control step per call; its state (h, c) is an explicit input and
  output, exactly as the exported ONNX policy and the verifier see it.
* ``Arch.MLP``: Dense 64 ReLU -> Dense 64 ReLU -> head (for comparison and the tightest
  verification).

Heads: a dueling Q head for the 7 discrete actions (``QNet``) and a Gaussian policy head
whose mean is ``sigmoid`` of the last layer scaled to the motor range, [-1, 1] (astern
allowed) or the paper's forward-only [0, 1] (``PolicyNet``); ``ValueNet`` is PPO's critic
(same body, scalar head, never exported).

Every network works on batches: ``obs`` (B, 17), state (B, 32) each, or sequences via
:meth:`Body.sequence` (T, B, 17) with per-step episode-start masks.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
from torch import nn

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, N_OBS
from aquashield.training.options import Arch

HIDDEN = 64
LSTM_SIZE = 32
N_ACTIONS = len(DISCRETE_MOTOR_TABLE)


State = tuple[torch.Tensor, torch.Tensor]


def zero_state_where(state: State | None, envs: np.ndarray) -> State | None:
    """The batch state with the rows of ``envs`` (bool (B,)) zeroed: those episodes start now."""
    if state is None or not envs.any():
        return state
    keep = torch.as_tensor(~envs, dtype=torch.float32)[:, None]
    return state[0] * keep, state[1] * keep


class Body(nn.Module):
    """The shared trunk: observation (and recurrent state) -> 64 features."""

    def __init__(self, arch: Arch):
        super().__init__()
        self.arch = arch
        self.fc1 = nn.Linear(N_OBS, HIDDEN)
        if arch is Arch.LSTM:
            self.lstm = nn.LSTM(HIDDEN, LSTM_SIZE)
            self.fc2 = nn.Linear(LSTM_SIZE, HIDDEN)
        else:
            self.fc2 = nn.Linear(HIDDEN, HIDDEN)

    @property
    def recurrent(self) -> bool:
        return self.arch is Arch.LSTM

    def initial_state(self, batch: int) -> State:
        z = torch.zeros(batch, LSTM_SIZE)
        return z, z.clone()

    def forward(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State | None]:
        """One step: obs (B, 17), state ((B, 32), (B, 32)) -> features (B, 64), next state."""
        x = torch.relu(self.fc1(obs))
        if self.arch is Arch.LSTM:
            if state is None:
                state = self.initial_state(obs.shape[0])
            h, c = state
            y, (h2, c2) = self.lstm(x[None], (h[None].contiguous(), c[None].contiguous()))
            return torch.relu(self.fc2(y[0])), (h2[0], c2[0])
        return torch.relu(self.fc2(x)), None

    def sequence(self, obs: torch.Tensor, starts: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        """Features of a sequence obs (T, B, 17) from ``state``; ``starts`` (T, B) marks the
        steps that begin an episode, where the state is zeroed first. The LSTM runs over
        whole runs between episode starts (``nn.LSTM`` on the longest common stretch), not
        step by step in Python, unless episodes start inside the sequence."""
        if self.arch is not Arch.LSTM:
            return self.forward(obs.reshape(-1, N_OBS))[0].reshape(*obs.shape[:2], HIDDEN), state
        x = torch.relu(self.fc1(obs))
        h, c = state[0][None], state[1][None]
        T = obs.shape[0]
        cuts = [0, *sorted({int(t) for t in torch.nonzero(starts.any(dim=1)).flatten().tolist() if t > 0}), T]
        outs = []
        for a, b in itertools.pairwise(cuts):
            keep = (~starts[a]).to(x.dtype)[None, :, None]
            h, c = h * keep, c * keep
            y, (h, c) = self.lstm(x[a:b], (h, c))
            outs.append(y)
        y = torch.cat(outs)
        return torch.relu(self.fc2(y)), (h[0], c[0])


class QNet(nn.Module):
    """Dueling Q network: Q = V + A - mean(A) over the 7 steering actions."""

    def __init__(self, arch: Arch):
        super().__init__()
        self.body = Body(arch)
        self.value = nn.Linear(HIDDEN, 1)
        self.advantage = nn.Linear(HIDDEN, N_ACTIONS)

    def head(self, f: torch.Tensor) -> torch.Tensor:
        a = self.advantage(f)
        return self.value(f) + a - a.mean(dim=-1, keepdim=True)

    def forward(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State | None]:
        f, state = self.body(obs, state)
        return self.head(f), state

    def folded_head(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The dueling head as one linear map (7, 64), (7,): V + A - mean(A) is linear."""
        wa, ba = self.advantage.weight, self.advantage.bias
        w = self.value.weight + wa - wa.mean(dim=0, keepdim=True)
        b = self.value.bias + ba - ba.mean()
        return w, b


MOTOR_RANGES = ((-1.0, 1.0), (0.0, 1.0))
"""The motor ranges a policy may command: astern allowed, or forward only (the paper's)."""


class PolicyNet(nn.Module):
    """Gaussian policy over the two motor powers in ``motor_range`` (low, high): mean
    low + (high - low) sigmoid(W f + b), standard deviation (high - low) exp(log_std) with
    a learned, state-free log_std (so log_std is in units of the range)."""

    def __init__(self, arch: Arch, log_std: float = -1.0, motor_range: tuple[float, float] = (-1.0, 1.0)):
        super().__init__()
        if tuple(motor_range) not in MOTOR_RANGES:
            raise ValueError(f"motor range {motor_range} is not one of {MOTOR_RANGES}")
        self.motor_range = tuple(float(v) for v in motor_range)
        self.body = Body(arch)
        self.mean = nn.Linear(HIDDEN, 2)
        self.log_std = nn.Parameter(torch.full((2,), float(log_std)))

    @property
    def span(self) -> float:
        return self.motor_range[1] - self.motor_range[0]

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Mean motor powers of body features (..., 64)."""
        return self.motor_range[0] + self.span * torch.sigmoid(self.mean(features))

    def std(self) -> torch.Tensor:
        return self.span * torch.exp(self.log_std)

    def forward(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State | None]:
        f, state = self.body(obs, state)
        return self.head(f), state


class ValueNet(nn.Module):
    """PPO's critic: same body shape, scalar output."""

    def __init__(self, arch: Arch):
        super().__init__()
        self.body = Body(arch)
        self.out = nn.Linear(HIDDEN, 1)

    def forward(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State | None]:
        f, state = self.body(obs, state)
        return self.out(f)[..., 0], state
