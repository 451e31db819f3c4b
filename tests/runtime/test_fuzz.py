"""Fuzzing the daemon's MAVLink input path with random and mutated datagrams (hypothesis).

Datagrams go over a real loopback socket into the daemon's link; every datagram is
invalid (checked with a strict parser before sending), so none may crash the daemon,
change its state, or make it command the motors: every RC override it sends is trim.
"""

from __future__ import annotations

import os
import socket

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from aquashield.core.mavlink import free_udp_port
from aquashield.policies.reference import write_reference_policy
from aquashield.runtime.daemon import Daemon, RuntimeConfig


def _valid_packets() -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [mav.heartbeat_encode(11, 3, 129, 0, 4),
            mav.gps_raw_int_encode(0, 3, 454382000, 106971000, 0, 100, 65535, 200, 4500, 12),
            mav.scaled_imu_encode(0, 0, 0, -1000, 0, 0, 0, 140, -140, 400, 0),
            mav.obstacle_distance_encode(0, 0, [500] * 15 + [65535] * 57, 13, 10, 1000, 180 / 14, -90.0, 12),
            mav.command_int_encode(245, 191, 0, 192, 0, 0, -1, 0, 0, 0, 454000000, 106000000, 0),
            mav.home_position_encode(454382000, 106971000, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
            mav.timesync_encode(0, 12345)]
    return [bytes(m.pack(mav)) for m in msgs]


VALID = _valid_packets()


def _is_invalid(data: bytes) -> bool:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = parser.parse_buffer(data) or []
    return not any(m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN_") for m in msgs)


@st.composite
def mutated(draw):
    base = bytearray(draw(st.sampled_from(VALID)))
    kind = draw(st.sampled_from(["flip", "truncate", "insert", "splice"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(base) - 1))
            base[i] ^= draw(st.integers(1, 255))
    elif kind == "truncate":
        base = base[:draw(st.integers(0, len(base) - 1))]
    elif kind == "insert":
        i = draw(st.integers(1, len(base) - 1))
        base[i:i] = draw(st.binary(min_size=1, max_size=8))
    else:
        other = draw(st.sampled_from(VALID))
        base = base[:draw(st.integers(1, len(base) - 1))] + other[draw(st.integers(1, len(other) - 1)):]
    return bytes(base)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    port = free_udp_port()
    d = Daemon(f"udpin:127.0.0.1:{port}", write_reference_policy(tmp / "r.onnx"), None, RuntimeConfig(),
               mission=None, log_dir=None)
    d.targets = [(0, 45.4383, 10.6972)]
    sent = []
    original = d.link.send

    def capture(msg):
        sent.append(msg)
        original(msg)

    d.link.send = capture
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield d, sock, port, sent
    sock.close()
    d.close()


def _feed(d, sock, port, data: bytes) -> None:
    sock.sendto(data, ("127.0.0.1", port))
    import select

    select.select([d.link.fd], [], [], 0.2)
    for m in d.link.read():
        d.handle(m)
    d.cycle()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.filter_too_much])
@given(data=st.one_of(st.binary(min_size=1, max_size=300), mutated()))
def test_invalid_datagrams_never_crash_or_move_the_boat(daemon, data):
    d, sock, port, sent = daemon
    assume(_is_invalid(data))
    before = d.link.counters.as_dict()
    _feed(d, sock, port, data)
    assert d.origin is None and d.lidar is None and not d.est.has_position
    assert d.targets == [(0, 45.4383, 10.6972)]
    overrides = [m for m in sent if m.get_type() == "RC_CHANNELS_OVERRIDE"]
    assert overrides and all(m.chan1_raw == 1500 and m.chan3_raw == 1500 for m in overrides)
    after = d.link.counters.as_dict()
    assert after["received"] == before["received"]  # nothing invalid got through


def test_valid_packets_do_get_through(daemon):
    d, sock, port, _ = daemon
    n = d.link.counters.received
    for pkt in VALID[:4]:
        _feed(d, sock, port, pkt)
    assert d.link.counters.received == n + 4 and d.est.has_position and d.lidar is not None


@pytest.mark.parametrize("value", [float("inf"), float("-inf"), float("nan"), 1e30, 7.5, 0.0])
def test_a_pairing_parameter_that_is_no_system_id_refuses_to_drive(tmp_path, value):
    port = free_udp_port()
    d = Daemon(f"udpin:127.0.0.1:{port}", write_reference_policy(tmp_path / "r.onnx"), None, RuntimeConfig(),
               mission=None, log_dir=None)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        pkt = mav.param_value_encode(b"MAV_GCS_SYSID", value, mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)
        _feed(d, sock, port, bytes(pkt.pack(mav)))
        assert d.paired is False
        assert d.link.counters.invalid_reading == 1
        pkt = mav.param_value_encode(b"MAV_GCS_SYSID", float(d.cfg.sysid), mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)
        _feed(d, sock, port, bytes(pkt.pack(mav)))
        assert d.paired is True  # a valid answer afterwards pairs
    finally:
        sock.close()
        d.close()
