"""A sound invariant box for the recurrent state of a policy.

For a recurrent policy the state (h, c) is an input of each step. Over an observation box
O, a box S of states with ``0 in S`` and ``step(O x S) subset S`` (a post-fixed point of the
one-step state bounds) contains every state the policy can reach from its zero initial
state while observations stay in O: by induction on the number of steps. We find S by
iterating ``S <- hull(S, bounds(step(O x S)))`` with the back-substituted bounds, widening
by 10 % per round, until the bounds fit inside S.

A trained LSTM's forget gate can come so close to 1 that no such S is found (the cell
state may drift without bound over unbounded time). A policy whose state is reset at
every episode start and whose episodes last at most N steps then gets the **horizon box**
instead: S_0 = {0}, S_(k+1) = hull(S_k, bounds(step(O x S_k))) for N steps, which
contains every state reachable within N steps of a reset (by induction on k).
"""

from __future__ import annotations

import numpy as np

from aquashield.shield.bounds import backsub_values
from aquashield.shield.network import Network, NetworkError


def state_invariant(net: Network, obs_lo: np.ndarray, obs_hi: np.ndarray, rounds: int = 60,
                    horizon: int | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """(lo, hi) of the state inputs (in the network's input order after the observation)
    and a sentence saying which box was used and why it is sound. ``horizon``: the longest
    episode in steps, for the horizon box when no post-fixed point is found."""
    n_obs = obs_lo.size
    state_inputs = net.inputs[1:]
    if sum(n for _, n in net.inputs[:1]) != n_obs:
        raise NetworkError(f"the property has {n_obs} inputs, the network's first input has {net.inputs[0][1]}")
    nxt = dict(net.recurrent)
    if {name for name, _ in state_inputs} != set(nxt):
        raise NetworkError(f"inputs {[n for n, _ in state_inputs]} beyond the observation are not all recurrent "
                           f"state; give the property a box for every network input")
    sizes = [n for _, n in state_inputs]
    lo = np.concatenate([np.full(n, -1.0) for n in sizes])
    hi = -lo
    for r in range(1, rounds + 1):
        vals = backsub_values(net, np.concatenate([obs_lo, lo])[None], np.concatenate([obs_hi, hi])[None])
        new_lo = np.concatenate([vals[nxt[name]][0][0] for name, _ in state_inputs])
        new_hi = np.concatenate([vals[nxt[name]][1][0] for name, _ in state_inputs])
        if (new_lo >= lo).all() and (new_hi <= hi).all():
            h = np.abs(np.concatenate([lo, hi])).max()
            return lo, hi, (f"state box from a post-fixed point after {r} round(s): step(O x S) lies in S, "
                            f"S contains the zero initial state; max |state| = {h:.3f}")
        span = np.maximum(hi - lo, 1e-6)
        lo = np.minimum(lo, new_lo) - 0.1 * span * (new_lo < lo)
        hi = np.maximum(hi, new_hi) + 0.1 * span * (new_hi > hi)
    if horizon is None:
        raise NetworkError(f"no invariant state box found in {rounds} rounds (the state bounds keep growing); "
                           "give the property an explicit box for the recurrent state, or the episode length "
                           "in steps (--state-horizon) for a bounded-horizon box")
    if horizon < 1:
        raise ValueError(f"state horizon {horizon} must be at least 1 step")
    lo = np.zeros(sum(sizes))
    hi = np.zeros(sum(sizes))
    steps = 0
    for _ in range(horizon):
        steps += 1
        vals = backsub_values(net, np.concatenate([obs_lo, lo])[None], np.concatenate([obs_hi, hi])[None])
        new_lo = np.minimum(lo, np.concatenate([vals[nxt[name]][0][0] for name, _ in state_inputs]))
        new_hi = np.maximum(hi, np.concatenate([vals[nxt[name]][1][0] for name, _ in state_inputs]))
        if (new_lo == lo).all() and (new_hi == hi).all():
            break  # a fixed point of the hull iteration: later steps add nothing
        lo, hi = new_lo, new_hi
    h = np.abs(np.concatenate([lo, hi])).max()
    return lo, hi, (f"no post-fixed point in {rounds} rounds; horizon box: every state reachable within {horizon} "
                    f"steps of a zero-state reset (hull iteration stopped after {steps} step(s)); "
                    f"max |state| = {h:.3f}")
