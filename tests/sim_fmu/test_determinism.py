"""Same seed, same bits: envs, vector envs and the FMU state API."""

from __future__ import annotations

import numpy as np
import pytest

from aquashield.sim_fmu.env import AquaticNavEnv
from aquashield.sim_fmu.fmu import BatchFmu, FmuError
from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv
from tests.conftest import col, place

ACTIONS = np.random.default_rng(42).choice(7, size=400, p=[.1, .1, .15, .3, .15, .1, .1])


def rollout(seed: int, actions=ACTIONS) -> np.ndarray:
    env = AquaticNavEnv("test")  # waves, drift and current on
    try:
        rows = [env.reset(seed=seed)[0]]
        for a in actions:
            obs, r, term, trunc, _ = env.step(int(a))
            rows.append(np.concatenate([obs, [r, term, trunc, *env.unwrapped.position_m]]))
            if term or trunc:
                rows.append(env.reset()[0])
        return np.concatenate(rows)
    finally:
        env.close()


def test_same_seed_gives_bit_identical_trajectories():
    a, b = rollout(7), rollout(7)
    assert a.tobytes() == b.tobytes()


def test_different_seeds_give_different_trajectories():
    assert rollout(7).tobytes() != rollout(8).tobytes()


def test_vector_sub_env_i_matches_a_single_env_seeded_s_plus_i():
    vec = AquaticNavVectorEnv(4, "test")
    try:
        vobs, _ = vec.reset(seed=100)
        vtrace, done = [vobs.copy()], np.zeros(4, bool)
        for a in ACTIONS[:150]:
            obs, _, term, trunc, _ = vec.step(np.full(4, a))
            vtrace.append(obs.copy())
            done |= term | trunc
            if done.all():
                break
    finally:
        vec.close()
    for i in range(4):
        env = AquaticNavEnv("test")
        try:
            obs, _ = env.reset(seed=100 + i)
            assert obs.tobytes() == vtrace[0][i].tobytes()
            for t, a in enumerate(ACTIONS[:len(vtrace) - 1]):
                obs, _, term, trunc, _ = env.step(int(a))
                assert obs.tobytes() == vtrace[t + 1][i].tobytes(), f"sub-env {i}, step {t}"
                if term or trunc:
                    break
        finally:
            env.close()


def test_batch_position_does_not_change_a_boats_trajectory(open_fmu):
    single, batch = open_fmu(1, {}), open_fmu(5, {})
    place(single, [(3.0, -4.0, 20.0)], seed=9)
    place(batch, [(0.0, 0.0, 0.0)] * 3 + [(3.0, -4.0, 20.0), (5.0, 5.0, 90.0)], seed=6)  # boat 3: seed 9
    for _ in range(200):
        single.inputs[:] = (0.9, 0.6)
        batch.inputs[:] = (0.9, 0.6)
        single.step()
        batch.step()
    assert single.outputs[0].tobytes() == batch.outputs[3].tobytes()


def test_fmu_state_save_and_restore_is_bit_for_bit(open_fmu):
    fmu: BatchFmu = open_fmu(2, {})
    fmu.inputs[:] = (0.8, 0.5)
    for _ in range(20):
        fmu.step()
    snap = fmu.save_state()
    first = []
    for _ in range(30):
        fmu.step()
        first.append(fmu.outputs.copy())
    fmu.restore_state(snap)
    assert fmu.steps == 20
    for ref in first:
        fmu.step()
        assert fmu.outputs.tobytes() == ref.tobytes()
    fmu.free_state(snap)
    fmu.restore_state(snap)  # from the serialised bytes alone
    fmu.step()
    assert fmu.outputs.tobytes() == first[0].tobytes()
    assert col(fmu, "elapsed")[0] > 0


def test_a_corrupt_state_is_refused_with_a_message(open_fmu):
    fmu: BatchFmu = open_fmu(1, {})
    snap = fmu.save_state()
    bad = type(snap)(None, 0, snap.episode, b"x" * 10)
    with pytest.raises(FmuError, match="expects"):
        fmu.restore_state(bad)
    fmu.free_state(snap)
