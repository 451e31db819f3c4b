"""A trained discrete policy as the teacher of a continuous learner (kickstarting).

Kickstarting (Schmitt et al., 2018, "Kickstarting Deep Reinforcement Learning") adds to the
student's own objective a term that pulls it towards a teacher's actions on the states the
student visits. Here the teacher is a feed-forward discrete policy of the ONNX contract
(output ``q`` [N, 7]); its action on an observation is the motor command of its argmax in
its own motor table, which is a point of the continuous learner's action space. The
continuous learner (PPO, GPPO, PEPPO) adds ``teacher_weight`` times the squared distance of
its mean command to that point (see :class:`aquashield.training.ppo.PPO`).

The teacher is checked through the runtime's own reading of the contract
(:class:`aquashield.runtime.policy.Policy`), so a file the runtime would refuse is refused here with
the same reason.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aquashield.core.contract import N_OBS
from aquashield.training.errors import TrainError


class Teacher:
    """Motor commands of a discrete policy for batches of observations."""

    def __init__(self, path: str | Path, motor_range: tuple[float, float] = (-1.0, 1.0)):
        from aquashield.runtime.policy import Policy, PolicyError

        self.path = Path(path)
        if not self.path.is_file():
            raise TrainError(f"--teacher {self.path}: no such file; give a discrete policy ONNX "
                             "(a policy.onnx of a per, rainbow or grainbow run, or policies/teacher/discrete.onnx)")
        try:
            policy = Policy(self.path, warmup=0)
        except PolicyError as e:
            raise TrainError(f"--teacher: {e}") from None
        if not policy.discrete:
            raise TrainError(f"--teacher {self.path} is a continuous policy (output 'motors'); the teacher must "
                             "be a discrete one (output 'q'), whose argmax command the learner is pulled towards")
        if policy.recurrent:
            raise TrainError(f"--teacher {self.path} is recurrent; the teacher must be feed-forward (its action "
                             "depends on the observation alone)")
        table = np.asarray(policy.motor_table, np.float32)
        low, high = motor_range
        if table.min() < low or table.max() > high:
            raise TrainError(f"--teacher {self.path}: its motor table spans [{table.min():g}, {table.max():g}], "
                             f"outside the learner's motor range [{low:g}, {high:g}]; train the learner with "
                             "astern thrust")
        self._session, self.motor_table = policy.session, table
        self.sha256 = policy.sha256

    def decide(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The teacher's Q values (B, 7) and actions (B,) for observations (B, 17)."""
        q = self._session.run(["q"], {"obs": np.asarray(obs, np.float32).reshape(-1, N_OBS)})[0]
        return q, q.argmax(axis=1)

    def commands(self, obs: np.ndarray) -> np.ndarray:
        """(left, right) command of the teacher's action for each observation (B, 17) -> (B, 2)."""
        return self.motor_table[self.decide(obs)[1]]

    def describe(self) -> dict[str, str]:
        return {"file": str(self.path), "sha256": self.sha256}
