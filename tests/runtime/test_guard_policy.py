"""The shield guard's replacements, the policy loader's contract checks, the config loader."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from aquashield.core.contract import DISCRETE_MOTOR_TABLE
from aquashield.core.index import IndexTree, ShieldIndex
from aquashield.policies.reference import write_reference_policy
from aquashield.runtime.daemon import RuntimeConfig, load_mission
from aquashield.runtime.guard import ShieldGuard, violates
from aquashield.runtime.policy import Policy, PolicyError

CONT = Path(__file__).resolve().parents[2] / "shield" / "properties" / "paper_continuous.toml"


def _tree(name, clauses, forbidden=(), n_outputs=2, bad=True, roots=None):
    # A one-leaf tree over the whole domain (or ``roots``), labelled violated or holds.
    from aquashield.core.index import Label

    label = int(Label.VIOLATED if bad else Label.HOLDS)
    types = {"i": np.int32, "d": np.float64, "B": np.uint8}

    def mv(fmt, vals):
        return memoryview(np.asarray(vals, types[fmt]).tobytes()).cast(fmt)

    roots = roots if roots is not None else [([0.0] * 16 + [-1.0], [1.0] * 17)]
    return IndexTree(name, clauses, n_outputs, tuple(forbidden), roots, "violated",
                     0.0, 1.0, mv("i", [-1]), mv("i", [-1]), mv("d", [0.0]), mv("B", [label]), mv("B", [int(bad)]))


def _discrete_guard(forbidden, repair):
    t = _tree("rule", [], forbidden=forbidden, n_outputs=7)
    g = ShieldGuard(ShieldIndex(Path("x"), "", "symbolic", [t]), discrete=True, motor_table=DISCRETE_MOTOR_TABLE,
                    repair=repair)
    obs = np.full(17, 0.5, np.float32)
    return g, g.in_force(obs, obs, obs)


def test_discrete_guard_best_q_takes_the_best_allowed_action():
    from aquashield.core.index import Label

    g, trees = _discrete_guard((4, 5, 6), "best-q")
    assert Label(trees[0].label[0]) is Label.VIOLATED
    q = np.array([0.1, 0.5, 0.2, 0.3, 0.9, 0.8, 0.0])
    a, v = g.check_discrete(q, 4, trees)
    assert (a, v.replaced, v.in_force) == (1, True, ["rule"])
    a, v = g.check_discrete(q, 3, trees)
    assert (a, v.replaced) == (3, False)


@pytest.mark.parametrize("forbidden", [(4, 5, 6), (0, 1, 2), (0, 1, 5, 6), (3,), (0, 6)])
def test_discrete_guard_takes_the_allowed_action_of_nearest_command(forbidden):
    # Every forbidden action, under random Q values: the replacement is allowed, no allowed action's
    # (left, right) command is nearer the forbidden one's, and among equally near ones Q decides.
    table = np.asarray(DISCRETE_MOTOR_TABLE, float)
    g, trees = _discrete_guard(forbidden, "nearest")
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=7)
        for action in range(7):
            a, v = g.check_discrete(q, action, trees)
            if action not in forbidden:
                assert (a, v.replaced) == (action, False)
                continue
            assert v.replaced and a not in forbidden
            gaps = {b: np.linalg.norm(table[b] - table[action]) for b in range(7) if b not in forbidden}
            nearest = [b for b in gaps if np.isclose(gaps[b], min(gaps.values()))]
            assert a == max(nearest, key=lambda b: q[b]), (action, a, gaps)
    # the case the rule is for: a strong right turn forbidden by an obstacle near the right becomes
    # straight ahead, not the pivot to the left (the pivot swings the stern into that obstacle)
    g, trees = _discrete_guard((0, 1, 2), "nearest")
    assert g.check_discrete(np.array([0.9, 0, 0, 0.1, 0.2, 0.3, 0.8]), 0, trees)[0] == 3


def test_discrete_guard_refuses_an_unknown_repair_or_a_missing_action_table():
    index = ShieldIndex(Path("x"), "", "symbolic", [_tree("rule", [], forbidden=(0,), n_outputs=7)])
    with pytest.raises(ValueError, match="shield repair 'closest' is not one of nearest, best-q"):
        ShieldGuard(index, discrete=True, motor_table=DISCRETE_MOTOR_TABLE, repair="closest")
    with pytest.raises(ValueError, match="needs the discrete policy's action table"):
        ShieldGuard(index, discrete=True)
    with pytest.raises(ValueError, match="property rule is over 7 actions, the action table has 5 rows"):
        ShieldGuard(index, discrete=True, motor_table=DISCRETE_MOTOR_TABLE[:5])


def test_a_property_is_in_force_where_its_precondition_can_hold_anywhere_in_the_uncertainty_box():
    lo, hi = [0.0] * 16 + [-1.0], [1.0] * 17
    lo[5], hi[5] = 0.0, 0.5  # the precondition: ray 5 (26 degrees to port) reads under half its range
    g = ShieldGuard(ShieldIndex(Path("x"), "", "symbolic", [_tree("near", [], (0,), 7, roots=[(lo, hi)])]),
                    discrete=True, motor_table=DISCRETE_MOTOR_TABLE)
    obs = np.full(17, 0.7, np.float32)
    obs[5] = 0.55  # the estimate lies just outside the box
    assert g.in_force(obs, obs, obs) == []
    box_lo, box_hi = obs.copy(), obs.copy()
    box_lo[5], box_hi[5] = 0.45, 0.65  # but the true reading can be inside it
    assert [t.property for t in g.in_force(obs, box_lo, box_hi)] == ["near"]
    box_lo[5] = 0.52  # an uncertainty box that stays outside leaves it out of force
    assert g.in_force(obs, box_lo, box_hi) == []


def test_proven_regions_are_not_in_force():
    t = _tree("p", [], forbidden=(0,), n_outputs=7, bad=False)
    g = ShieldGuard(ShieldIndex(Path("x"), "", "symbolic", [t]), discrete=True, repair="best-q")
    obs = np.full(17, 0.5, np.float32)
    assert g.in_force(obs, obs, obs) == []


def _paper_clauses() -> dict[str, list[dict]]:
    from aquashield.shield.spec import load_spec

    return {s.name: [{"C": c.C.tolist(), "d": c.d.tolist()} for c in s.clauses] for s in load_spec(CONT, None, 2)}


def _continuous_guard(name: str, low: float = -1.0, repair: str = "ahead") -> ShieldGuard:
    return ShieldGuard(ShieldIndex(Path("x"), "", "symbolic", [_tree(name, _paper_clauses()[name])]), discrete=False,
                       motor_range=(low, 1.0), continuous_repair=repair)


@pytest.mark.parametrize("low", [-1.0, 0.0])
def test_continuous_guard_moves_to_the_nearest_allowed_command(low):
    rng = np.random.default_rng(0)
    grid = np.array(list(itertools.product(np.linspace(low, 1, 201), repeat=2)))
    for name, clauses in _paper_clauses().items():
        g = _continuous_guard(name, low, "nearest")
        ok = ~np.array([violates(clauses, y) for y in grid])
        for _ in range(20):
            y = rng.uniform(low, 1, 2)
            out, v = g.check_continuous(y, g.index.trees)
            assert not violates(clauses, out) and np.all((out >= low) & (out <= 1))
            if v.replaced:
                best = np.min(np.linalg.norm(grid[ok] - y, axis=1))
                assert np.linalg.norm(out - y) <= best + 0.01, (name, y, out)
            else:
                assert np.array_equal(out, y)


@pytest.mark.parametrize("low", [-1.0, 0.0])
def test_the_ahead_repair_is_the_nearest_command_moved_ahead_to_the_policys_forward_power(low):
    rng = np.random.default_rng(1)
    for name, clauses in _paper_clauses().items():
        ahead, nearest = _continuous_guard(name, low), _continuous_guard(name, low, "nearest")
        for _ in range(200):
            y = rng.uniform(low, 1, 2)
            out, v = ahead.check_continuous(y, ahead.index.trees)
            base, _ = nearest.check_continuous(y, nearest.index.trees)
            assert not violates(clauses, out) and np.all((out >= low) & (out <= 1))
            shift = out - base
            assert shift[0] == pytest.approx(shift[1]) and shift[0] >= -1e-12  # the same, ahead, on both motors
            if v.replaced and max(base) < max(y):  # moved up to the policy's stronger forward motor, or not at all
                assert max(out) == pytest.approx(max(y)) or np.array_equal(out, base), (name, y, out, base)
            else:
                assert np.array_equal(out, base)


def test_a_forbidden_pivot_becomes_a_turn_the_other_way_under_way_not_a_stop():
    # theta1 (obstacle near on the right) forbids the pivot to starboard the policy asks for beside
    # it; the nearest obeying command nearly stops the boat, which the cross current then sets onto
    # the obstacle; moved ahead it is the turn to port at the pivot's forward power.
    pivot = np.array([0.99, -0.97])
    g, n = _continuous_guard("theta1"), _continuous_guard("theta1", repair="nearest")
    stop, _ = n.check_continuous(pivot, n.index.trees)
    np.testing.assert_allclose(stop, [-0.0905, 0.1105], atol=2e-3)
    turn, v = g.check_continuous(pivot, g.index.trees)
    assert v.replaced
    np.testing.assert_allclose(turn, [0.7895, 0.99], atol=2e-3)
    brake = np.array([-1.0, -0.9])  # astern on both motors: left as the projection makes it
    g0, n0 = _continuous_guard("theta0"), _continuous_guard("theta0", repair="nearest")
    assert np.array_equal(g0.check_continuous(brake, g0.index.trees)[0], n0.check_continuous(brake, n0.index.trees)[0])
    with pytest.raises(ValueError, match="continuous shield repair 'fast' is not one of ahead, nearest"):
        _continuous_guard("theta0", repair="fast")


def test_policy_contract_is_checked(tmp_path):
    with pytest.raises(PolicyError, match="does not exist"):
        Policy(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(PolicyError, match="not a loadable ONNX model"):
        Policy(bad)
    p = Policy(write_reference_policy(tmp_path / "r.onnx", True))
    assert p.discrete and not p.recurrent and p.observation_meta["lidar_range_m"] == 10.0
    d = p.decide(np.array([1.0] * 15 + [0.3, 0.25], np.float32))
    assert d.action in (0, 1, 2)  # target to starboard, nothing near: turn right
    assert np.array_equal(d.motors, p.motor_table[d.action])  # the table the metadata carries


def test_a_damaged_motor_table_in_the_metadata_is_refused(tmp_path):
    import json

    import onnx

    path = write_reference_policy(tmp_path / "r.onnx", True)
    model = onnx.load(path)
    for prop in model.metadata_props:
        if prop.key == "aquashield.action":
            action = json.loads(prop.value)
            action["motor_table"] = [[1.0, 2.0]] * 7
            prop.value = json.dumps(action)
    onnx.save(model, path)
    with pytest.raises(PolicyError, match=r"metadata aquashield.action: motor table .* powers in \[-1, 1\]"):
        Policy(path)


def test_a_continuous_policy_flies_the_motor_range_its_metadata_declares(tmp_path):
    import json

    import onnx

    path = write_reference_policy(tmp_path / "r.onnx", False)
    assert Policy(path).motor_range == (0.0, 1.0)  # the reference controller is forward only
    model = onnx.load(path)

    def declare(**fields):
        for prop in model.metadata_props:
            if prop.key == "aquashield.action":
                action = json.loads(prop.value)
                action.update(fields)
                for k in [k for k, v in fields.items() if v is None]:
                    del action[k]
                prop.value = json.dumps(action)
        onnx.save(model, path)
        return path

    assert Policy(declare(low=-1.0)).motor_range == (-1.0, 1.0)
    assert Policy(declare(low=None, high=None)).motor_range == (0.0, 1.0)  # undeclared: the old contract
    for low, high in ((-2.0, 1.0), (0.5, 0.5), ("0", 1.0), (0.0, float("nan"))):
        with pytest.raises(PolicyError, match=r"declares motor range low=.*-1 <= low < high <= 1"):
            Policy(declare(low=low, high=high))


def test_recurrent_policy_state_is_carried_and_reset(tmp_path):
    torch = pytest.importorskip("torch")
    from aquashield.training.export import export_policy, policy_metadata
    from aquashield.training.nets import Arch, QNet

    torch.manual_seed(0)
    net = QNet(Arch.LSTM)
    path = export_policy(net, tmp_path / "lstm.onnx", policy_metadata(net, "rainbow", 0, "test"))
    p = Policy(path)
    obs = np.random.default_rng(1).uniform(0, 1, (5, 17)).astype(np.float32)
    outs = [p.evaluate(o) for o in obs]
    state = None
    ref = []
    with torch.no_grad():
        for o in obs:
            y, state = net(torch.as_tensor(o[None]), state)
            ref.append(y[0].numpy())
    assert np.allclose(outs, ref, atol=1e-5)
    p.reset()
    assert np.allclose(p.evaluate(obs[0]), ref[0], atol=1e-5)


def test_config_and_mission_errors_name_the_problem(tmp_path):
    c = tmp_path / "c.toml"
    for text, message in [("sysid = 245\nbogus = 1\n", "unknown key"),
                          ("gps_max_age_s = -1\n", "gps_max_age_s"),
                          ('shield_repair = "closest"\n',
                           "shield_repair = 'closest' is not one of 'nearest', 'best-q'"),
                          ('shield_repair_continuous = "closest"\n',
                           "shield_repair_continuous = 'closest' is not one of 'ahead', 'nearest'"),
                          ("leg_brake_angle_deg = 200\n", r"leg_brake_angle_deg = 200.0 must be >= 0 and <= 180"),
                          ('leg_brake_max_s = "long"\n', "leg_brake_max_s")]:
        c.write_text(text)
        with pytest.raises(ValueError, match=message):
            RuntimeConfig.load(c)
    m = tmp_path / "m.json"
    m.write_text('{"targets": [[45.4, 10.7], [95.0, 1.0]]}')
    with pytest.raises(ValueError, match=r"targets\[1\]"):
        load_mission(m)


def test_link_converts_units_and_rejects_invalid_or_foreign_packets(tmp_path):
    import os
    import socket
    import time

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from aquashield.core.mavlink import free_udp_port
    from aquashield.runtime.link import RuntimeLink

    port = free_udp_port()
    link = RuntimeLink(f"udpin:127.0.0.1:{port}", 245, 1, (255,))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stranger = mavlink.MAVLink(None, srcSystem=77, srcComponent=1)
    msgs = [vehicle.gps_raw_int_encode(0, 3, 454382000, 106971000, 0, 100, 65535, 0, 0, 12),
            vehicle.scaled_imu_encode(0, 0, 0, -1000, 0, 0, 0, 0, -200, 400, 0),  # heading 90 deg
            vehicle.obstacle_distance_encode(0, 0, [250] * 14 + [1001] + [65535] * 57, 13, 10, 1000, 180 / 14,
                                             -90.0, 12),
            vehicle.gps_raw_int_encode(0, 3, 954382000, 106971000, 0, 100, 65535, 0, 0, 12),  # latitude 95.4
            vehicle.obstacle_distance_encode(0, 0, [250] * 72, 5, 10, 1000, 5.0, -90.0, 12),  # another layout
            ]
    packets = [bytes(m.pack(vehicle)) for m in msgs] + [bytes(stranger.heartbeat_encode(11, 3, 0, 0, 4).pack(stranger))]
    for data in packets:
        sock.sendto(data, ("127.0.0.1", port))
    time.sleep(0.2)
    got = link.read()
    assert link.counters.foreign_source == 1 and len(got) == 5
    gps, comp, lidar, bad_gps, bad_lidar = got
    assert link.gps(gps).lat_deg == pytest.approx(45.4382)
    assert link.compass(comp).heading_rad == pytest.approx(np.pi / 2)
    scan = link.lidar(lidar).ranges_m
    assert scan[0] == 2.5 and scan[14] == 10.0  # max_distance + 1 = nothing in range
    assert link.gps(bad_gps) is None and link.lidar(bad_lidar) is None
    assert link.counters.invalid_reading == 2
    sock.close()
    link.close()
