"""The shield at run time: the verifier's index decides whether the policy's action may pass.

For every property of the index, the observation's uncertainty box is checked against the
property's input boxes and, inside them, its violated and unknown leaves. Where it touches
one, the property is *in force*: its precondition can hold for the true observation, the
policy is not proven to obey it there, and the action must satisfy it. A precondition that
holds at the estimate only is not required: an estimate just outside a property's box whose
uncertainty box reaches into it puts the property in force.

* Discrete policies: an action in the property's forbidden set is replaced by the allowed
  action whose motor command (the policy's action table) is nearest the forbidden one's, ties
  going to the higher Q value: the least change that obeys, as for continuous policies below.
  ``repair="best-q"`` takes the allowed action with the highest Q value instead (the earlier
  rule: it can swap a turn one way for a pivot the other way, whose swinging stern meets the
  obstacle that the property was about).
* Continuous policies: the property's violation clauses are linear in the motor powers
  (``C y <= d``, every row of one clause holding = violated). A command inside a clause is
  moved to the nearest command in the policy's motor range (``motor_range``: [-1, 1] or
  [0, 1] per motor) that breaks the clause by ``margin`` (one row pushed past its
  bound); with several clauses, the nearest candidate that breaks all. With
  ``continuous_repair="ahead"`` (the default) that command is then moved ahead, the same on
  both motors, until its stronger motor is as far ahead as the policy's was, where that
  still obeys: the projection keeps the sum of the two commands, so a pivot the shield
  forbids (one motor ahead, one astern) becomes a near stop, and a boat stopped beside an
  obstacle drifts onto it with the current; moved ahead it is a turn the other way under
  way. A command that was astern on both motors is left as the projection made it.
  ``continuous_repair="nearest"`` keeps the projection alone (the earlier rule).

Where no command obeys every property in force (their forbidden sets cover every action, or
no motor command breaks every clause), the verdict is ``blocked`` and the control step stops
the boat (:mod:`aquashield.runtime.control`). The verdict also says what the index proves of
the uncertainty box (:class:`Coverage`). Where the index proves the region safe, nothing is
checked: the policy cannot break the property there. An observation outside every property
box is passed through.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from aquashield.core.index import ShieldIndex


class Coverage(StrEnum):
    """What the index says of a cycle's uncertainty box: the certificate's coverage."""

    OUTSIDE = "outside"
    """The box meets no property's input box: no property speaks of this observation."""
    PROVEN = "proven"
    """The box meets some property's input box, and every leaf it meets there is proven safe."""
    OPEN = "open"
    """The box meets a violated or unknown leaf of some property: that property is in force."""


@dataclass
class Verdict:
    in_force: list[str] = field(default_factory=list)
    """Properties whose precondition holds and whose region is violated or unknown."""
    coverage: Coverage = Coverage.OUTSIDE
    """Whether the uncertainty box lay inside proven leaves (:class:`Coverage`)."""
    replaced: bool = False
    """Whether the action was changed."""
    reason: str = ""
    blocked: bool = False
    """Whether every action (every motor command) breaks a property in force: the control step
    then stops the boat (:func:`~aquashield.core.contract.stop_powers`)."""
    forbidden: frozenset[int] = frozenset()
    """A discrete policy's actions that the properties in force forbid."""
    clauses: list = field(default_factory=list, repr=False)
    """A continuous policy's violation clauses of the properties in force."""

    def allows(self, command: int | np.ndarray) -> bool:
        """Whether the properties in force allow ``command`` (an action index or motor powers)."""
        if isinstance(command, int | np.integer):
            return int(command) not in self.forbidden
        return not self.clauses or not violates(self.clauses, np.asarray(command, float))


class Repair(StrEnum):
    """How a discrete policy's forbidden action is replaced (see the module docstring)."""

    NEAREST = "nearest"
    BEST_Q = "best-q"


class ContinuousRepair(StrEnum):
    """How a continuous policy's forbidden command is replaced (see the module docstring)."""

    AHEAD = "ahead"
    NEAREST = "nearest"


REPAIRS = tuple(r.value for r in Repair)
CONTINUOUS_REPAIRS = tuple(r.value for r in ContinuousRepair)


class ShieldGuard:
    def __init__(self, index: ShieldIndex, discrete: bool, margin: float = 1e-3,
                 motor_range: tuple[float, float] = (-1.0, 1.0), motor_table: np.ndarray | None = None,
                 repair: Repair | str = Repair.NEAREST,
                 continuous_repair: ContinuousRepair | str = ContinuousRepair.AHEAD):
        self.index = index
        self.discrete = discrete
        self.margin = margin
        self.motor_range = motor_range
        if repair not in REPAIRS:
            raise ValueError(f"shield repair {repair!r} is not one of {', '.join(REPAIRS)}")
        self.repair = Repair(repair)
        if continuous_repair not in CONTINUOUS_REPAIRS:
            raise ValueError(f"continuous shield repair {continuous_repair!r} is not one of "
                             f"{', '.join(CONTINUOUS_REPAIRS)}")
        self.continuous_repair = ContinuousRepair(continuous_repair)
        self.motor_table = None if motor_table is None else np.asarray(motor_table, float)
        if discrete and repair == "nearest" and (self.motor_table is None or self.motor_table.ndim != 2):
            raise ValueError("the nearest-command repair needs the discrete policy's action table (motor_table, "
                             "one (left, right) row per action); pass Policy.motor_table or use repair='best-q'")
        self.interventions = 0
        self.checks = 0
        for t in index.trees:
            if discrete and not t.forbidden_actions:
                raise ValueError(f"{index.path}: property {t.property} has no forbidden actions; a discrete policy's "
                                 "index needs decision properties (verify with the discrete property file)")
            if not discrete and t.n_outputs != 2:
                raise ValueError(f"{index.path}: property {t.property} is over {t.n_outputs} outputs; a continuous "
                                 "policy's index needs properties over (left, right)")
            if discrete and repair == "nearest" and t.n_outputs != len(self.motor_table):
                raise ValueError(f"{index.path}: property {t.property} is over {t.n_outputs} actions, the action "
                                 f"table has {len(self.motor_table)} rows; was the index built for this policy?")

    @classmethod
    def for_policy(cls, index: ShieldIndex, policy, repair: Repair | str = Repair.NEAREST,
                   continuous_repair: ContinuousRepair | str = ContinuousRepair.AHEAD) -> ShieldGuard:
        """The guard of ``policy`` (a :class:`~aquashield.runtime.policy.Policy`): its action space,
        motor range and action table."""
        return cls(index, policy.discrete, motor_range=policy.motor_range or (-1.0, 1.0),
                   motor_table=policy.motor_table, repair=repair, continuous_repair=continuous_repair)

    def in_force(self, obs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> list:
        """Trees whose precondition can hold somewhere in the uncertainty box [``lo``, ``hi``] of
        ``obs`` (the box meets one of the property's input boxes) and whose leaves there are not
        all proven safe. For a recurrent policy ``obs``, ``lo`` and ``hi`` carry the state after
        the observation."""
        out = []
        x, a, b = obs.tolist(), lo.tolist(), hi.tolist()
        for t in self.index.trees:
            if len(t.roots[0][0]) != len(x):
                raise ValueError(f"{self.index.path}: property {t.property} is over {len(t.roots[0][0])} inputs, "
                                 f"the policy's query has {len(x)}; was the index built for this policy?")
            if t.box_touches_bad(a, b):  # meets a root box and, in it, a violated or unknown leaf
                out.append(t)
        return out

    def apply(self, decision, obs: np.ndarray, lo: np.ndarray, hi: np.ndarray, state: np.ndarray
              ) -> tuple[int | np.ndarray, Verdict]:
        """The command that may pass for the policy's ``decision`` (a :class:`aquashield.runtime.policy.Decision`)
        at ``obs``, whose uncertainty box is [lo, hi]; a recurrent policy's ``state`` (known
        exactly) extends all three. The action index for a discrete policy, the motor powers
        for a continuous one; the check and any intervention are counted."""
        x, a, b = np.concatenate([obs, state]), np.concatenate([lo, state]), np.concatenate([hi, state])
        trees = self.in_force(x, a, b)
        self.checks += 1
        if self.discrete:
            command, verdict = self.check_discrete(decision.q, decision.action, trees)
        else:
            command, verdict = self.check_continuous(decision.motors, trees)
        if trees:
            verdict.coverage = Coverage.OPEN
        elif any(t.box_meets(a.tolist(), b.tolist()) for t in self.index.trees):
            verdict.coverage = Coverage.PROVEN
        self.interventions += verdict.replaced or verdict.blocked
        return command, verdict

    def check_discrete(self, q: np.ndarray, action: int, trees: list) -> tuple[int, Verdict]:
        forbidden = frozenset().union(*(t.forbidden_actions for t in trees)) if trees else frozenset()
        v = Verdict([t.property for t in trees], forbidden=forbidden)
        if action not in forbidden:
            return action, v
        allowed = [a for a in range(len(q)) if a not in forbidden]
        if not allowed:  # no action obeys every property in force: the control step stops
            v.blocked, v.reason = True, "every action is forbidden by " + ", ".join(v.in_force) + "; stop"
            return action, v
        if self.repair == "nearest":  # the table's rows match the index's actions (checked at construction)
            best = nearest_allowed(action, q, allowed, self.motor_table)
        else:
            best = max(allowed, key=lambda a: q[a])
        v.replaced, v.reason = True, f"action {action} forbidden by {', '.join(v.in_force)}; took {best}"
        return best, v

    def check_continuous(self, motors: np.ndarray, trees: list) -> tuple[np.ndarray, Verdict]:
        clauses = [c for t in trees for c in t.clauses]
        v = Verdict([t.property for t in trees], clauses=clauses)
        if not clauses or not violates(clauses, motors):
            return motors, v
        best = repair_continuous(motors, clauses, self.motor_range, self.margin, self.continuous_repair)
        if best is None:
            v.blocked, v.reason = True, "no motor command satisfies " + ", ".join(v.in_force) + "; stop"
            return motors, v
        v.replaced = True
        v.reason = (f"motors {np.round(motors, 3).tolist()} break {', '.join(v.in_force)}; "
                    f"took {np.round(best, 3).tolist()}")
        return best, v


def nearest_allowed(action: int, q: np.ndarray, allowed: list[int], motor_table: np.ndarray) -> int:
    """The action of ``allowed`` whose motor command (a row of ``motor_table``) is nearest that of
    ``action``, ties going to the higher Q value ``q``: the discrete shield's repair."""
    gap = np.linalg.norm(motor_table[allowed] - motor_table[action], axis=1)
    return min(zip(allowed, gap, strict=True), key=lambda ag: (round(float(ag[1]), 9), -q[ag[0]]))[0]


def violates(clauses: list[dict], y: np.ndarray) -> bool:
    """Whether the command ``y`` lies inside one of the violation ``clauses`` (``C y <= d``, every row)."""
    return any(np.all(np.asarray(c["C"]) @ y <= np.asarray(c["d"])) for c in clauses)


def repair_continuous(motors: np.ndarray, clauses: list[dict], motor_range: tuple[float, float], margin: float,
                      rule: str = "ahead") -> np.ndarray | None:
    """The command that replaces ``motors`` where it breaks ``clauses`` (see the module
    docstring): the nearest command in ``motor_range`` that breaks every clause by ``margin``,
    then, with ``rule="ahead"``, moved ahead on both motors alike. None where no command obeys."""
    # Candidates: for each combination of one row per violated clause, the nearest point
    # of the box where each chosen row exceeds its bound by the margin (alternating
    # projections onto the half-planes and the box converge quickly in 2-D).
    rows = [[(np.asarray(r, float), float(d)) for r, d in zip(c["C"], c["d"], strict=True)] for c in clauses]
    best, best_d = None, np.inf
    for choice in itertools.product(*rows):
        y = motors.astype(float).copy()
        for _ in range(50):
            for r, d in choice:
                gap = d + margin - r @ y
                if gap > 0:
                    y = y + gap * r / (r @ r)
            y = np.clip(y, *motor_range)
        if not violates(clauses, y):
            dist = float(np.linalg.norm(y - motors))
            if dist < best_d:
                best, best_d = y, dist
    if best is not None and rule == "ahead":
        best = _ahead(best, motors, clauses, motor_range)
    return best


def _ahead(y: np.ndarray, motors: np.ndarray, clauses: list[dict], motor_range: tuple[float, float]) -> np.ndarray:
    """The repaired command ``y`` moved ahead on both motors alike until its stronger motor
    is as far ahead as the policy's stronger one, if that stays in range and obeys."""
    shift = float(np.max(motors)) - float(np.max(y))
    if shift <= 0.0:
        return y
    moved = y + shift
    if np.max(moved) > motor_range[1] or violates(clauses, moved):
        return y
    return moved
