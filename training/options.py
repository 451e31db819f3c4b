"""The closed sets of training options, importable without torch (the CLI builds its choices from them)."""

from __future__ import annotations

from enum import Enum, StrEnum


class Arch(Enum):
    """Policy network: the paper's recurrent one or a feed-forward one."""

    LSTM = "lstm"
    """64 ReLU, LSTM 32, 64 ReLU (the paper's)."""
    MLP = "mlp"
    """2 x 64 ReLU."""


class Blend(Enum):
    """How a population phase's winning child reaches the learner."""

    REPLACE = "replace"
    """GDRL: the winning child replaces the policy."""
    CROSSOVER = "crossover"
    """PER / PEPPO: mean crossover with the winning child."""


class Algo(Enum):
    """Learner and population mode."""

    RAINBOW = "rainbow"
    PPO = "ppo"
    GRAINBOW = "grainbow"
    GPPO = "gppo"
    PER = "per"
    PEPPO = "peppo"
    DISTILL = "distill"
    """Not one of the paper's six: a student, continuous or discrete (``DistillConfig.student``),
    fitted to a discrete teacher by DAgger (:mod:`aquashield.training.distill`)."""

    @property
    def value_based(self) -> bool:
        return self in (Algo.RAINBOW, Algo.GRAINBOW, Algo.PER)

    @property
    def blend(self) -> Blend | None:
        return {Algo.GRAINBOW: Blend.REPLACE, Algo.GPPO: Blend.REPLACE, Algo.PER: Blend.CROSSOVER,
                Algo.PEPPO: Blend.CROSSOVER}.get(self)

    def replays_evaluation(self, arch: Arch) -> bool:
        """Whether a share of the population's evaluation transitions goes into the learner's
        replay: a feed-forward Rainbow's (the recurrent replay would need the state, which the
        evaluation does not record)."""
        return self.value_based and self.blend is not None and arch is Arch.MLP


PAPER_ALGOS = (Algo.RAINBOW, Algo.GRAINBOW, Algo.PER, Algo.PPO, Algo.GPPO, Algo.PEPPO)
"""The six algorithms the paper compares, in its order."""


class Student(StrEnum):
    """A distilled student's action space."""

    CONTINUOUS = "continuous"
    """(left, right) motor powers."""
    DISCRETE = "discrete"
    """The seven steering actions."""


class Candidates(StrEnum):
    """Which models of each training run compete when a policy is shipped."""

    BEST_K = "best-k"
    """Every model in the run's best/ and its policy.onnx."""
    POLICY = "policy"
    """The run's policy.onnx alone."""
    ENSEMBLE = "ensemble"
    """All of them together: one feed-forward model whose output is the mean of theirs."""


SHIPPED_NAMES = ("discrete", "continuous")
"""The shipped policies that ``aquashield ship`` and ``reshield`` replace."""
