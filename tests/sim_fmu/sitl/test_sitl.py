"""The SITL over real UDP sockets on 127.0.0.1, driven by a pymavlink client."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from aquashield.sim_fmu.scenario import Faults
from aquashield.sim_fmu.sitl.params import PARAMS
from aquashield.sim_fmu.sitl.vehicle import Mode

from .conftest import Client


def _arm(client: Client) -> None:
    client.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = client.wait("COMMAND_ACK", cond=lambda m: m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                      advance=False)  # the SITL answers within the frame
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


def _drive(client: Client, left: int, right: int, frames: int) -> None:
    for _ in range(frames):
        client.mav.rc_channels_override_send(1, 1, left, 0, right, 0, 0, 0, 0, 0)
        client.run_frames(1)


def test_vehicle_identifies_as_an_ardupilot_rover_boat(sitl_factory):
    _, client = sitl_factory()
    hb = client.wait("HEARTBEAT")
    assert hb.type == mavlink.MAV_TYPE_SURFACE_BOAT
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == Mode.MANUAL
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert mavutil.mode_string_v10(hb) == "MANUAL"  # what MAVProxy and other tools display
    client.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                 mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    ver = client.wait("AUTOPILOT_VERSION")
    assert ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert client.wait("HOME_POSITION", timeout=10).latitude != 0


def test_telemetry_and_lidar_match_the_fmu_state(sitl_factory):
    run, client = sitl_factory()
    v = run.sitl.vehicle
    checked = {"lidar": 0, "gps": 0, "attitude": 0}
    latest: dict = {}

    def on_frame(_m):
        od, gpi, att = latest.get("OBSTACLE_DISTANCE"), latest.get("GLOBAL_POSITION_INT"), latest.get("ATTITUDE")
        rng = run.sitl.scenario.sensors.lidar_range_m
        if od is not None and od.time_usec == run.sitl.frame * 100_000:
            expect = [round(r * 100) if r < rng else round(rng * 100) + 1 for r in v.lidar_m()]
            assert list(od.distances[:15]) == expect
            assert set(od.distances[15:]) == {65535}
            assert od.angle_offset == -90.0 and math.isclose(od.increment_f, 180 / 14, rel_tol=1e-6)
            checked["lidar"] += 1
        if gpi is not None and gpi.time_boot_ms == run.sitl.boot_ms:
            lat, lon, _ = v.gps_fix()
            assert gpi.lat == round(lat * 1e7) and gpi.lon == round(lon * 1e7)
            checked["gps"] += 1
        if att is not None and att.time_boot_ms == run.sitl.boot_ms:
            assert math.isclose(att.yaw, math.remainder(v.out("heading"), 2 * math.pi), abs_tol=1e-6)
            checked["attitude"] += 1

    client.on_frame = on_frame
    orig_recv = client.recv

    def recv(timeout=5.0, advance=True):
        m = orig_recv(timeout, advance)
        if m is not None:
            latest[m.get_type()] = m
        return m

    client.recv = recv
    client.wait("HEARTBEAT")
    _arm(client)
    _drive(client, 1900, 1700, 40)
    assert checked["lidar"] >= 30 and checked["attitude"] >= 30 and checked["gps"] >= 5, checked
    # The lidar sees the obstacles of the scenario: some ray is shorter than the range.
    assert any(min(m.distances[:15]) <= 1000 for m in client.log if m.get_type() == "OBSTACLE_DISTANCE")


def test_rc_override_moves_the_boat_the_expected_way(sitl_factory):
    run, client = sitl_factory()
    v = run.sitl.vehicle
    client.wait("HEARTBEAT")
    _arm(client)
    n0, e0 = v.position
    h0 = v.out("heading")
    _drive(client, 1900, 1900, 30)  # both ahead: along the heading
    n1, e1 = v.position
    moved = math.hypot(n1 - n0, e1 - e0)
    assert moved > 2.0
    along = math.atan2(e1 - e0, n1 - n0)
    assert abs(math.remainder(along - h0, 2 * math.pi)) < math.radians(20)
    h1 = v.out("heading")
    _drive(client, 1900, 1300, 20)  # port ahead, starboard astern: turn to starboard (heading grows)
    assert math.remainder(v.out("heading") - h1, 2 * math.pi) > math.radians(20)
    servo = client.wait("SERVO_OUTPUT_RAW")
    assert (servo.servo1_raw, servo.servo3_raw) == (1900, 1300)


def test_rc_override_from_another_system_is_ignored_and_counted(sitl_factory):
    run, client = sitl_factory(client_sysid=42)
    client.wait("HEARTBEAT")
    _arm(client)
    n0, e0 = run.sitl.vehicle.position
    _drive(client, 1900, 1900, 20)
    client.run_frames(1)  # the last override is handled in the next frame
    assert math.hypot(*np.subtract(run.sitl.vehicle.position, (n0, e0))) < 0.5
    assert run.sitl.link.stats.unauthorised >= 20


def test_companion_allowed_by_mav_gcs_sysid(sitl_factory):
    run, client = sitl_factory(client_sysid=42, params={"MAV_GCS_SYSID": 42})
    client.wait("HEARTBEAT")
    _arm(client)
    n0, e0 = run.sitl.vehicle.position
    _drive(client, 1900, 1900, 20)
    assert math.hypot(*np.subtract(run.sitl.vehicle.position, (n0, e0))) > 1.0


def _upload(client: Client, points: list[tuple[float, float]]) -> None:
    items = [(0.0, 0.0), *points]  # item 0: home, as ArduPilot stores it
    client.mav.mission_count_send(1, 1, len(items), 0)
    for _ in items:
        req = client.wait("MISSION_REQUEST_INT")
        lat, lon = items[req.seq]
        client.mav.mission_item_int_send(1, 1, req.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                         mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                         round(lat * 1e7), round(lon * 1e7), 0, 0)
    ack = client.wait("MISSION_ACK")
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED


def test_mission_upload_is_stored_reported_and_flown(sitl_factory):
    run, client = sitl_factory()
    v = run.sitl.vehicle
    client.wait("HEARTBEAT")
    n, e = v.position
    h = v.out("heading")
    wps = [v.geodetic(n + d * math.cos(h), e + d * math.sin(h)) for d in (6.0, 12.0)]
    _upload(client, wps)
    assert len(v.mission) == 3
    # Download it back with the mission protocol.
    client.mav.mission_request_list_send(1, 1, 0)
    count = client.wait("MISSION_COUNT")
    assert count.count == 3
    got = []
    for seq in range(3):
        client.mav.mission_request_int_send(1, 1, seq, 0)
        got.append(client.wait("MISSION_ITEM_INT", cond=lambda m, s=seq: m.seq == s))
    assert [(m.x, m.y) for m in got[1:]] == [(round(a * 1e7), round(b * 1e7)) for a, b in wps]
    client.mav.mission_ack_send(1, 1, 0, 0)
    # Auto flies it and reports each waypoint.
    _arm(client)
    client.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.AUTO, 0, 0, 0, 0, 0)
    assert client.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
    reached = [client.wait("MISSION_ITEM_REACHED", timeout=30).seq for _ in range(2)]
    assert reached == [1, 2]
    client.wait("HEARTBEAT", cond=lambda m: m.custom_mode == Mode.HOLD)


def test_parameters_round_trip(sitl_factory):
    run, client = sitl_factory()
    client.wait("HEARTBEAT")
    client.mav.param_request_list_send(1, 1)
    names = {client.wait("PARAM_VALUE").param_id for _ in PARAMS}
    assert names == {p.name for p in PARAMS}
    client.mav.param_set_send(1, 1, b"WP_RADIUS", 3.5, mavlink.MAV_PARAM_TYPE_REAL32)
    assert client.wait("PARAM_VALUE", cond=lambda m: m.param_id == "WP_RADIUS").param_value == 3.5
    client.mav.param_request_read_send(1, 1, b"WP_RADIUS", -1)
    assert client.wait("PARAM_VALUE", cond=lambda m: m.param_id == "WP_RADIUS").param_value == 3.5
    # Out of range and read-only writes keep the old value and say why.
    client.mav.param_set_send(1, 1, b"WP_RADIUS", -4.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert client.wait("PARAM_VALUE", cond=lambda m: m.param_id == "WP_RADIUS").param_value == 3.5
    assert any("outside" in m.text for m in client.log if m.get_type() == "STATUSTEXT")
    client.mav.param_set_send(1, 1, b"FRAME_CLASS", 1, mavlink.MAV_PARAM_TYPE_INT8)
    assert client.wait("PARAM_VALUE", cond=lambda m: m.param_id == "FRAME_CLASS").param_value == 2
    assert run.sitl.params["WP_RADIUS"] == 3.5


def test_failsafe_stops_the_motors_and_holds(sitl_factory):
    run, client = sitl_factory()
    client.wait("HEARTBEAT")
    _arm(client)
    _drive(client, 1900, 1900, 10)
    client.run_frames(20)  # 2 s without a command > FS_TIMEOUT 1.5 s
    hb = client.wait("HEARTBEAT", cond=lambda m: m.custom_mode == Mode.HOLD)
    assert hb.system_status == mavlink.MAV_STATE_CRITICAL
    assert list(run.sitl.vehicle.motors) == [0.0, 0.0]
    assert any("Failsafe" in m.text for m in client.log if m.get_type() == "STATUSTEXT")


def test_unsupported_requests_get_a_clean_nak(sitl_factory):
    run, client = sitl_factory()
    client.wait("HEARTBEAT")
    client.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0)
    assert client.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_UNSUPPORTED
    # MAVFTP: opcode 3 (ListDirectory) answered by NAK (129) with "unknown command".
    req = (7).to_bytes(2, "little") + bytes([0, 3, 0, 0, 0, 0]) + bytes(4)
    client.mav.file_transfer_protocol_send(0, 1, 1, list(req.ljust(251, b"\0")))
    nak = bytes(client.wait("FILE_TRANSFER_PROTOCOL").payload)
    assert int.from_bytes(nak[0:2], "little") == 8 and nak[3] == 129 and nak[5] == 3
    client.mav.mission_count_send(1, 1, 2, mavlink.MAV_MISSION_TYPE_FENCE)
    assert client.wait("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED


def _frame(mav, msg) -> bytes:
    return bytes(msg.pack(mav))


def test_bad_datagrams_are_dropped_counted_and_survived(sitl_factory):
    run, client = sitl_factory()
    client.wait("HEARTBEAT")
    sock, addr = client.conn.port, next(iter(client.conn.clients))
    mav = client.mav
    good = _frame(mav, mav.param_request_read_encode(1, 1, b"WP_SPEED", -1))
    wrong_crc = bytearray(good)
    wrong_crc[-1] ^= 0xFF
    # A well-formed MAVLink 2 frame with a message id no dialect defines (CRC over an unknown id).
    unknown = bytes([0xFD, 1, 0, 0, 0, 255, 190, 0x0F, 0x27, 0x00, 0x00, 0x12, 0x34])
    for data in (b"\x00garbage\xffgarbage", good[:7], bytes(wrong_crc), unknown,
                 _frame(mav, mav.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))):
        sock.sendto(data, addr)
    client.run_frames(3)
    sock.sendto(good, addr)  # and it still answers
    assert client.wait("PARAM_VALUE", cond=lambda m: m.param_id == "WP_SPEED").param_value == 2.0
    st = run.sitl.link.stats
    assert st.bad_data >= 1 and st.truncated == 1 and st.bad_crc == 1 and st.unknown_id == 1
    assert st.wrong_target == 1
    assert not run.sitl.vehicle.armed  # the misaddressed arm command was not acted on
    status = run.sitl.status()
    assert status["link"]["truncated"] == 1


def test_lockstep_runs_are_reproducible(sitl_factory):
    def trace(seed: int) -> list:
        run, client = sitl_factory(seed=seed)
        client.wait("HEARTBEAT")
        _arm(client)
        for k in range(60):
            client.mav.rc_channels_override_send(1, 1, 1900, 0, 1500 + 10 * (k % 40), 0, 0, 0, 0, 0)
            client.run_frames(1)
        run.stop()
        return [m.to_dict() for m in client.log if m.get_type() in
                ("GLOBAL_POSITION_INT", "ATTITUDE", "OBSTACLE_DISTANCE", "SCALED_IMU", "GPS_RAW_INT")]

    a, b, c = trace(3), trace(3), trace(4)
    assert len(a) > 200
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        assert x == y, (i, x, y)
    assert a == b
    assert a != c


def test_fault_injection(sitl_factory):
    faults = Faults(gps_dropouts=((1.0, 2.0),), lidar_dropouts=((1.0, 2.0),), packet_loss=0.3)
    run, client = sitl_factory(faults=faults, seed=1)
    client.wait("HEARTBEAT")
    client.run_frames(30)
    gps = [m for m in client.log if m.get_type() == "GPS_RAW_INT"]
    in_window = [m for m in gps if 1.0 <= m.time_usec * 1e-6 < 2.0]
    assert in_window and all(m.fix_type == mavlink.GPS_FIX_TYPE_NO_FIX for m in in_window)
    assert any(m.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX for m in gps)
    lidar_t = [m.time_usec * 1e-6 for m in client.log if m.get_type() == "OBSTACLE_DISTANCE"]
    assert lidar_t and not any(1.0 <= t < 2.0 for t in lidar_t)
    st = run.sitl.link.stats
    assert 0.15 < st.lost_tx / (st.lost_tx + st.tx_packets) < 0.45


def test_tlog_holds_sent_and_received_packets(sitl_factory, tmp_path):
    tlog = tmp_path / "run.tlog"
    run, client = sitl_factory(tlog=tlog)
    client.wait("HEARTBEAT")
    _arm(client)
    client.run_frames(12)
    run.stop()
    data = tlog.read_bytes()
    usec = struct.unpack(">Q", data[:8])[0]
    assert usec > 1.6e15  # a UNIX time in microseconds
    log = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "OBSTACLE_DISTANCE", "COMMAND_ACK", "COMMAND_LONG", "TIMESYNC"} <= kinds


def test_bad_configuration_is_refused():
    from aquashield.sim_fmu.sitl.server import SitlConfig

    with pytest.raises(ValueError, match="speed"):
        SitlConfig(speed="fast").validate()
    with pytest.raises(ValueError, match="sysid"):
        SitlConfig(sysid=0).validate()


def test_do_reposition_by_command_int_sails_there_in_guided(sitl_factory):
    run, client = sitl_factory()
    v = run.sitl.vehicle
    client.wait("HEARTBEAT")
    _arm(client)
    n, e = v.position
    h = v.out("heading")
    goal = (n + 8 * math.cos(h), e + 8 * math.sin(h))
    lat, lon = v.geodetic(*goal)
    client.mav.command_int_send(1, 1, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                round(lat * 1e7), round(lon * 1e7), 0)
    assert client.wait("COMMAND_ACK", advance=False).result == mavlink.MAV_RESULT_ACCEPTED
    closest = []
    client.on_frame = lambda _m: closest.append(math.hypot(v.position[0] - goal[0], v.position[1] - goal[1]))
    client.run_frames(150)
    assert v.mode is Mode.GUIDED
    assert min(closest) <= run.sitl.params["WP_RADIUS"]


def test_injected_delay_holds_packets_back_in_simulated_time(sitl_factory):
    run, client = sitl_factory(faults=Faults(delay_s=0.5))
    client.wait("HEARTBEAT")
    frame = client.frames
    client.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)
    client.wait("PARAM_VALUE")
    # 0.5 s in, 0.5 s out: about ten frames pass before the answer arrives.
    assert client.frames - frame >= 9


def test_tcpin_url_serves_a_tcp_client(tmp_path):
    import threading

    from aquashield.core.mavlink import free_udp_port
    from aquashield.sim_fmu.sitl.server import Sitl, SitlConfig

    port = free_udp_port()
    sitl = Sitl(SitlConfig(mavlink=f"tcpin:127.0.0.1:{port}", speed="10", tlog=None, status_every_s=0))
    t = threading.Thread(target=sitl.run, daemon=True)
    t.start()
    try:
        client = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
        assert client.wait_heartbeat(timeout=10).type == mavlink.MAV_TYPE_SURFACE_BOAT
        client.mav.param_request_read_send(1, 1, b"WP_RADIUS", -1)
        assert client.recv_match(type="PARAM_VALUE", blocking=True, timeout=5).param_value == 2.0
        client.close()
    finally:
        sitl.stop()
        t.join(timeout=10)
        sitl.close()


def test_manual_control_drives_the_paddles(sitl_factory):
    run, client = sitl_factory()
    client.wait("HEARTBEAT")
    _arm(client)
    for _ in range(15):  # y = left paddle, z = right paddle, -1000..1000
        client.mav.manual_control_send(1, 0, 1000, 250, 0, 0)
        client.run_frames(1)
    assert run.sitl.vehicle.motors == pytest.approx([1.0, 0.25])


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 2.5])
def test_commands_with_non_integral_parameters_are_denied_and_survived(sitl_factory, value):
    run, client = sitl_factory()
    client.wait("HEARTBEAT")
    mav = client.mav
    for command, params in ((mavlink.MAV_CMD_DO_SET_MODE, (1, value)),
                            (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (value, 1e5)),
                            (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (mavlink.MAVLINK_MSG_ID_ATTITUDE, value)),
                            (mavlink.MAV_CMD_REQUEST_MESSAGE, (value, 0))):
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and params[1] == 2.5:
            continue  # a fractional interval in microseconds is a valid interval
        mav.command_long_send(1, 1, command, 0, *params, 0, 0, 0, 0, 0)
        ack = client.wait("COMMAND_ACK", cond=lambda m, c=command: m.command == c)
        assert ack.result == mavlink.MAV_RESULT_DENIED, (command, params)
    assert run.sitl.vehicle.mode is Mode.MANUAL
    client.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, int(Mode.HOLD), 0, 0, 0, 0, 0)
    assert client.wait("COMMAND_ACK", cond=lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE).result == \
        mavlink.MAV_RESULT_ACCEPTED  # and it still obeys a valid one
    assert run.sitl.vehicle.mode is Mode.HOLD
