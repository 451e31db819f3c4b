"""ArduPilot's JSON physics protocol, spoken by a peer over loopback UDP as ArduPilot's SIM_JSON does."""

from __future__ import annotations

import json
import math
import socket
import struct
import threading

import pytest

from aquashield.sim_fmu.sitl.json_backend import MAGIC_16, MAGIC_32, JsonBackend, JsonBackendConfig, parse_servo_packet


def servo_packet(count: int, left: int, right: int, rate: int = 100, magic: int = MAGIC_16) -> bytes:
    pwm = [1500] * (16 if magic == MAGIC_16 else 32)
    pwm[0], pwm[2] = left, right  # SERVO1 throttle left, SERVO3 throttle right
    return struct.pack(f"<HHI{len(pwm)}H", magic, rate, count, *pwm)


@pytest.fixture
def backend():
    b = JsonBackend(JsonBackendConfig(port=0, host="127.0.0.1", duration_s=None))
    t = threading.Thread(target=b.serve, daemon=True)
    t.start()
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.settimeout(5.0)
    yield b, peer
    b.stop()
    t.join(timeout=5)
    peer.close()
    b.close()


def exchange(peer, b, data: bytes) -> dict:
    peer.sendto(data, ("127.0.0.1", b.address[1]))
    reply, _ = peer.recvfrom(65536)
    return json.loads(reply.decode())


def test_servo_packets_step_the_boat_and_json_describes_it(backend):
    b, peer = backend
    first = exchange(peer, b, servo_packet(1, 1500, 1500))
    assert set(first) >= {"timestamp", "imu", "position", "attitude", "velocity"}
    assert math.isclose(first["timestamp"], 0.01, abs_tol=1e-9)
    yaw0 = first["attitude"][2]
    n0, e0 = first["position"][:2]
    state = first
    for k in range(2, 302):  # 3 s full ahead at 100 Hz
        state = exchange(peer, b, servo_packet(k, 1900, 1900))
    assert math.isclose(state["timestamp"], 3.01, abs_tol=1e-6)
    dn, de = state["position"][0] - n0, state["position"][1] - e0
    assert math.hypot(dn, de) > 3.0
    assert abs(math.remainder(math.atan2(de, dn) - yaw0, 2 * math.pi)) < math.radians(20)
    vn, ve, _ = state["velocity"]
    assert 1.5 < math.hypot(vn, ve) < 3.2
    assert state["imu"]["accel_body"][2] == pytest.approx(-9.80665)
    # A repeated frame is answered without stepping; a frame count going back restarts.
    again = exchange(peer, b, servo_packet(301, 1900, 1900))
    assert again == state
    restart = exchange(peer, b, servo_packet(1, 1500, 1500))
    assert restart["position"] == first["position"] and restart["timestamp"] == first["timestamp"]


def test_turning_and_32_channel_packets(backend):
    b, peer = backend
    yaw0 = exchange(peer, b, servo_packet(1, 1500, 1500, magic=MAGIC_32))["attitude"][2]
    for k in range(2, 202):
        s = exchange(peer, b, servo_packet(k, 1900, 1100, magic=MAGIC_32))
    assert math.remainder(s["attitude"][2] - yaw0, 2 * math.pi) > math.radians(20)  # to starboard
    assert s["imu"]["gyro"][2] > 0


def test_malformed_packets_are_ignored_and_counted(backend):
    b, peer = backend
    for data in (b"", b"\x01\x02", struct.pack("<HHI", 1234, 100, 1) + bytes(32),
                 servo_packet(1, 1500, 1500)[:-2], struct.pack("<HHI16H", MAGIC_16, 0, 1, *([1500] * 16))):
        peer.sendto(data, ("127.0.0.1", b.address[1]))
    assert exchange(peer, b, servo_packet(1, 1500, 1500))["timestamp"] > 0
    assert b.bad_packets == 5


def test_parse_servo_packet_names_the_problem():
    with pytest.raises(ValueError, match="magic 7"):
        parse_servo_packet(struct.pack("<HHI", 7, 100, 1) + bytes(32))
    rate, count, pwm = parse_servo_packet(servo_packet(9, 1900, 1100, rate=400))
    assert (rate, count, pwm[0], pwm[2]) == (400, 9, 1900, 1100)
