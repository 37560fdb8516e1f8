"""Tests for piper.py (to be merged into test_acvla.py): codec vectors worked out by hand from the
PIPER protocol (AgileX piper_sdk 0.6.2), transports, the simulated arm end to end, every safety
limit, the watchdog, malformed frames, dry run and the CLI. Run: python -m pytest -q -k piper"""

import contextlib
import doctest
import math
import os
import select
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest

import piper

_PIPER_DIR = os.path.dirname(os.path.abspath(__file__))


def _piper_wait(predicate, timeout_s=2.0):
    """Poll predicate until true or timeout_s (tests never hang); returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(0.005)


@contextlib.contextmanager
def _piper_sim_arm(limits=None, dry_run=False, enable=True, mode=piper.MOVE_P, speed=100, **sim_kw):
    """A SimPiper and a connected PiperArm on one MemoryBus; everything is closed afterwards."""
    bus = piper.MemoryBus()
    sim = piper.SimPiper(bus.open("sim"), **sim_kw).start()
    echoed = []
    limits = limits or piper.SafetyLimits(feedback_timeout_s=0.5)  # generous: a loaded CI machine stalls threads
    arm = piper.PiperArm(bus.open("host"), limits, dry_run=dry_run, echo=echoed.append)
    try:
        arm.connect(timeout_s=2.0)
        if enable:
            arm.enable(timeout_s=2.0)
            arm.enter_can_control(mode, speed)
        yield bus, sim, arm, echoed
    finally:
        arm.close()
        sim.close()


def _piper_hex(frames):
    return [(f.can_id, f.data.hex()) for f in frames]


# --- codec: byte-exact vectors from the fact sheet


def test_piper_end_pose_vector():
    # X=150.5 mm, Y=-20 mm, Z=300 mm, RX=180 deg, RY=0, RZ=-90.25 deg
    frames = piper.encode_end_pose(0.1505, -0.020, 0.300, math.pi, 0.0, math.radians(-90.25))
    assert _piper_hex(frames) == [(0x152, "00024be4ffffb1e0"), (0x153, "000493e00002bf20"),
                                  (0x154, "00000000fffe9f76")]


def test_piper_joint_vector():
    q = np.radians([10, -20, 30, -40, 50, -60])
    assert _piper_hex(piper.encode_joints(q)) == [(0x155, "00002710ffffb1e0"), (0x156, "00007530ffff63c0"),
                                                  (0x157, "0000c350ffff15a0")]


def test_piper_mode_gripper_enable_stop_vectors():
    assert piper.encode_mode(piper.MOVE_P, 50) == piper.Frame(0x151, bytes.fromhex("0100320000000000"))
    assert piper.encode_mode(piper.MOVE_J, 100).data.hex() == "0101640000000000"
    assert piper.encode_mode(piper.MOVE_L, 0).data.hex() == "0102000000000000"
    assert piper.encode_gripper(0.050, 1.0) == piper.Frame(0x159, bytes.fromhex("0000c35003e80100"))
    assert piper.encode_gripper(0.0, 1.0, enable=False, clear_error=True).data.hex() == "0000000003e80200"
    assert piper.encode_gripper(0.07, 5.0, enable=True, clear_error=True).data.hex() == "0001117013880300"
    assert piper.encode_gripper(0.01, 0.0, enable=False).data.hex() == "0000271000000000"
    assert piper.encode_enable(True) == piper.Frame(0x471, bytes.fromhex("0702000000000000"))
    assert piper.encode_enable(False) == piper.Frame(0x471, bytes.fromhex("0701000000000000"))
    assert piper.encode_estop() == piper.Frame(0x150, bytes.fromhex("0100000000000000"))
    assert piper.encode_reset() == piper.Frame(0x150, bytes.fromhex("0200000000000000"))
    assert piper.encode_master_slave() == piper.Frame(0x470, bytes.fromhex("fc00000000000000"))
    assert piper.encode_master_slave(motion_output=False).data[0] == 0xFA
    assert str(piper.encode_mode(piper.MOVE_P, 50)) == "151#0100320000000000"  # cansend syntax


def test_piper_decode_feedback_vectors():
    # 0x2A1: CAN control, collision, MOVE J, teach off, moving, point 3, J2 over limit + J6 comm error
    s = piper.decode(piper.Frame(0x2A1, bytes.fromhex("0107010001030220")))
    assert (s.ctrl_mode, s.arm_status, s.mode_feed, s.motion_status, s.trajectory_num) == (1, 7, 1, 1, 3)
    assert s.angle_limit_joints == [2] and s.comm_error_joints == [6]
    # 0x2A3: Z = 300 mm, RX = 180 deg
    p = piper.decode(piper.Frame(0x2A3, bytes.fromhex("000493e00002bf20")))
    assert p.first_axis == 2 and p.feedback and p.values == pytest.approx((0.3, math.pi))
    # 0x2A8: 50 mm, effort -1 N*m (signed i16 0xFC18), enabled (bit 6) + driver error (bit 5)
    g = piper.decode(piper.Frame(0x2A8, bytes.fromhex("0000c350fc186000")))
    assert g.width_m == pytest.approx(0.05) and g.effort_nm == pytest.approx(-1.0)
    assert g.enabled and g.faults == ["driver error"]
    # 0x251: motor 1, speed -1.5 rad/s (0xFA24), current 2 A (0x07D0), position raw 1234
    h = piper.decode(piper.Frame(0x251, bytes.fromhex("fa2407d0000004d2")))
    assert (h.motor, h.speed_rad_s, h.current_a, h.position_raw) == (1, -1.5, 2.0, 1234)
    assert h.effort_nm == pytest.approx(2 * 1.18125)
    h4 = piper.decode(piper.Frame(0x254, bytes.fromhex("000003e800000000")))
    assert h4.motor == 4 and h4.effort_nm == pytest.approx(0.95844)
    # 0x263: motor 3, 24.5 V (245), driver 41 C, motor -5 C (0xFB), enabled + collision, 0.5 A
    m = piper.decode(piper.Frame(0x263, bytes.fromhex("00f50029fb5001f4")))
    assert (m.motor, m.bus_voltage_v, m.driver_temp_c, m.motor_temp_c) == (3, 24.5, 41.0, -5.0)
    assert m.enabled and m.faults == ["collision protection tripped"] and m.bus_current_a == 0.5


def test_piper_round_trip_every_frame_type():
    pose = (0.1234567, -0.2, 0.31, 3.0, -1.2, 0.5)
    parts = [piper.decode(f) for f in piper.encode_end_pose(*pose)] + \
            [piper.decode(f) for f in piper.encode_end_pose_feedback(pose)]
    half_lsb = [0.5e-6] * 3 + [0.5 / piper.RAD_TO_WIRE] * 3  # rounding error bound: 0.0005 mm, 0.0005 deg
    for p in parts:
        for k in range(2):
            assert abs(p.values[k] - pose[p.first_axis + k]) <= half_lsb[p.first_axis + k] + 1e-12
    assert [p.feedback for p in parts] == [False] * 3 + [True] * 3
    q = (0.1, 1.5, -2.0, 0.3, -1.0, 2.0)
    for frames, fb in ((piper.encode_joints(q), False), (piper.encode_joint_feedback(q), True)):
        for f in frames:
            j = piper.decode(f)
            assert j.feedback == fb
            assert np.abs(np.subtract(j.values, q[j.first_joint:j.first_joint + 2])).max() <= 0.5 / piper.RAD_TO_WIRE
    mode = piper.decode(piper.encode_mode(piper.MOVE_L, 42))
    assert mode == piper.ModeCommand(piper.CTRL_CAN, piper.MOVE_L, 42, 0, 0)
    grip = piper.decode(piper.encode_gripper(0.0333, 2.5, enable=True, clear_error=True))
    assert grip == piper.GripperCommand(0.0333, 2.5, True, True, False)
    assert piper.decode(piper.encode_enable(True)) == piper.EnableCommand(7, True)
    assert piper.decode(piper.encode_enable(False)) == piper.EnableCommand(7, False)
    assert piper.decode(piper.encode_estop()).emergency_stop == 1
    assert piper.decode(piper.encode_reset()).emergency_stop == 2
    assert piper.decode(piper.encode_master_slave()) == piper.MasterSlaveConfig(0xFC, 0, 0, 0)
    status = piper.ArmStatus(1, 0, 2, 0, 1, 7, 0x2101)
    assert piper.decode(piper.encode_arm_status(status)) == status
    grip_fb = piper.decode(piper.encode_gripper_feedback(0.0421, -0.75, 0x40))
    assert grip_fb == piper.GripperFeedback(0.0421, -0.75, 0x40)
    assert piper.decode(piper.encode_motor_high_speed(5, -2.25, 1.5, -77)) == piper.MotorHighSpeed(5, -2.25, 1.5, -77)
    assert piper.decode(piper.encode_motor_low_speed(6, 24.1, 35, -3, 0x40, 0.123)) == \
        piper.MotorLowSpeed(6, 24.1, 35.0, -3.0, 0x40, 0.123)


def test_piper_rounding_and_range_errors():
    # explicit rounding to the nearest 0.001 mm / 0.001 deg, not truncation
    assert piper.encode_end_pose(0.0000006, 0.0000004, 0, 0, 0, 0)[0].data.hex() == "0000000100000000"
    assert piper.encode_joints(np.radians([0.0006, -0.0006, 0, 0, 0, 0]))[0].data.hex() == "00000001ffffffff"
    bad = [lambda: piper.encode_end_pose(1.5, 0, 0, 0, 0, 0),  # beyond 1 m
           lambda: piper.encode_end_pose(0, 0, 0, math.radians(362), 0, 0),
           lambda: piper.encode_end_pose(float("nan"), 0, 0, 0, 0, 0),
           lambda: piper.encode_joints([7.0, 0, 0, 0, 0, 0]),  # more than a turn
           lambda: piper.encode_joints([0, 0, 0, 0, 0]),  # five values
           lambda: piper.encode_gripper(-0.001, 1.0),
           lambda: piper.encode_gripper(0.2, 1.0),
           lambda: piper.encode_gripper(0.05, 5.1),
           lambda: piper.encode_mode(piper.MOVE_P, 101),
           lambda: piper.encode_mode(piper.MOVE_P, -1),
           lambda: piper.encode_mode(3, 50)]  # MOVE C is not supported
    for make in bad:
        with pytest.raises(piper.WireRangeError):
            make()


def test_piper_decode_malformed_and_unknown():
    with pytest.raises(piper.DecodeError):
        piper.decode(piper.Frame(0x2A1, b"\x00\x01"))  # short
    with pytest.raises(piper.DecodeError):
        piper.decode(piper.Frame(0x2A2, bytes.fromhex("7fffffff00000000")))  # 2147 m: abnormal
    with pytest.raises(piper.DecodeError):
        piper.decode(piper.Frame(0x2A5, bytes.fromhex("0098968000000000")))  # 10000 deg
    with pytest.raises(piper.DecodeError):
        piper.decode(piper.Frame(0x471, bytes.fromhex("0705000000000000")))  # neither enable nor disable
    assert piper.decode(piper.Frame(0x476, bytes(8))) is None  # an ack this shim does not decode
    assert piper.decode(piper.Frame(0x2B1, bytes(8))) is None  # a shifted feedback ID


def test_piper_doctests_and_fk_rest_pose():
    assert doctest.testmod(piper).failed == 0
    # the SDK's zero-joint pose: x 56.128 mm, y 0, z 213.266 mm, rx 0, ry 85 deg, rz 0
    pose = piper.forward_kinematics(np.zeros(6))
    assert pose == pytest.approx([0.056128, 0.0, 0.213266, 0.0, math.radians(85), 0.0], abs=1e-6)
    r = piper.euler_to_matrix(0.3, -0.4, 2.0)
    assert piper.matrix_to_euler(r) == pytest.approx((0.3, -0.4, 2.0))


# --- transports


def test_piper_slcan_format_and_parse():
    assert piper.format_slcan(piper.encode_enable(True)) == b"t47180702000000000000\r"
    assert piper.parse_slcan(b"t2A1801000000000000000") == piper.Frame(0x2A1, bytes.fromhex("0100000000000000"))
    assert piper.parse_slcan(b"t1233aabbcc1a2b") == piper.Frame(0x123, b"\xaa\xbb\xcc")  # with timestamp
    assert piper.parse_slcan(b"T000002A120102") == piper.Frame(0x2A1, b"\x01\x02")  # extended
    assert piper.parse_slcan(b"z") is None and piper.parse_slcan(b"") is None and piper.parse_slcan(b"r1230") is None
    for bad in (b"t2A18010203", b"t2A1", b"tXYZ8", b"t2A19" + b"00" * 9):
        with pytest.raises(piper.DecodeError):
            piper.parse_slcan(bad)


def test_piper_slcan_over_a_pty():
    master, slave = os.openpty()
    bus = piper.SlcanBus(os.ttyname(slave), open_delay_s=0.0)
    try:
        init = b""
        while b"O\r" not in init:
            assert _piper_wait(lambda: select.select([master], [], [], 0.05)[0], 2.0)
            init += os.read(master, 100)
        assert b"C\r" in init and b"S8\r" in init and init.index(b"S8\r") < init.index(b"O\r")
        bus.send(piper.encode_enable(True))
        assert os.read(master, 100) == b"t47180702000000000000\r"
        # an ack, a garbled line, then one frame split across two writes
        os.write(master, b"z\rt2A1XX\rt2A18010000")
        assert bus.recv(0.05) is None
        os.write(master, b"00000000000\r")
        assert bus.recv(1.0) == piper.Frame(0x2A1, bytes.fromhex("0100000000000000"))
        assert bus.bad_lines == 1
    finally:
        bus.close()
        os.close(master)
        os.close(slave)


def test_piper_slcan_busy_and_missing_port():
    import fcntl
    master, slave = os.openpty()
    path = os.ttyname(slave)
    holder = os.open(path, os.O_RDWR | os.O_NOCTTY)
    fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another program owns the port
    try:
        with pytest.raises(piper.PiperConnectionError, match="busy"):
            piper.SlcanBus(path, open_delay_s=0.0)
    finally:
        os.close(holder)
        os.close(master)
        os.close(slave)
    with pytest.raises(piper.PiperConnectionError, match="no serial port"):
        piper.SlcanBus("/dev/piper-test-no-such-port", open_delay_s=0.0)
    with pytest.raises(piper.PiperConnectionError, match="bit/s"):
        piper.SlcanBus("/dev/null", bitrate=33_333, open_delay_s=0.0)


def test_piper_socketcan_pack_and_interface_checks(tmp_path, monkeypatch):
    raw = piper.pack_socketcan(piper.encode_enable(True))
    assert raw == (0x471).to_bytes(4, sys.byteorder) + bytes.fromhex("08000000" "0702000000000000")
    assert piper.unpack_socketcan(raw) == piper.encode_enable(True)
    ext = piper._CAN_FRAME.pack(0x2A1 | piper.CAN_EFF_FLAG, 2, b"\x01\x02".ljust(8, b"\0"))
    assert piper.unpack_socketcan(ext) == piper.Frame(0x2A1, b"\x01\x02")
    assert piper.unpack_socketcan(piper._CAN_FRAME.pack(0x20000004, 8, bytes(8))) is None  # error frame
    with pytest.raises(piper.PiperConnectionError, match="no network interface"):
        piper.check_can_interface("can9", sysfs_net=str(tmp_path))
    can0 = tmp_path / "can0"
    can0.mkdir()
    (can0 / "type").write_text("280\n")
    (can0 / "flags").write_text("0x80\n")
    with pytest.raises(piper.PiperConnectionError, match="is down"):
        piper.check_can_interface("can0", sysfs_net=str(tmp_path))
    (can0 / "flags").write_text("0x1\n")
    monkeypatch.setattr(piper, "_read_can_bitrate", lambda channel: 500_000)
    with pytest.raises(piper.PiperConnectionError, match="runs at 500000 bit/s"):
        piper.check_can_interface("can0", sysfs_net=str(tmp_path))
    monkeypatch.setattr(piper, "_read_can_bitrate", lambda channel: 1_000_000)
    piper.check_can_interface("can0", sysfs_net=str(tmp_path))  # fine now
    (can0 / "type").write_text("1\n")
    with pytest.raises(piper.PiperConnectionError, match="not a CAN interface"):
        piper.check_can_interface("can0", sysfs_net=str(tmp_path))


def test_piper_python_can_adapter(monkeypatch):
    sent = []

    class _PiperFakeMessage:
        def __init__(self, arbitration_id=0, data=b"", is_extended_id=False, is_error_frame=False,
                     is_remote_frame=False):
            self.arbitration_id, self.data, self.is_extended_id = arbitration_id, data, is_extended_id
            self.is_error_frame, self.is_remote_frame = is_error_frame, is_remote_frame

    class _PiperFakeBus:
        def __init__(self, interface, channel, bitrate):
            assert (interface, channel, bitrate) == ("pcan", "PCAN_USBBUS1", 1_000_000)
            self.inbox = [_PiperFakeMessage(0x2A8, bytes(8)), _PiperFakeMessage(0, b"", is_error_frame=True)]

        def send(self, msg):
            sent.append(msg)

        def recv(self, timeout):
            return self.inbox.pop(0) if self.inbox else None

        def shutdown(self):
            pass

    monkeypatch.setitem(sys.modules, "can", types.SimpleNamespace(Bus=_PiperFakeBus, Message=_PiperFakeMessage))
    bus = piper.PythonCanBus("pcan", "PCAN_USBBUS1")
    bus.send(piper.encode_estop())
    assert sent[0].arbitration_id == 0x150 and sent[0].data == bytes.fromhex("0100000000000000")
    assert not sent[0].is_extended_id
    assert bus.recv(0.1) == piper.Frame(0x2A8, bytes(8))
    assert bus.recv(0.1) is None and bus.recv(0.1) is None
    bus.close()


def test_piper_memory_bus_does_not_echo():
    bus = piper.MemoryBus()
    a, b = bus.open("a"), bus.open("b")
    a.send(piper.encode_estop())
    assert b.recv(0.5) == piper.encode_estop() and a.recv(0) is None
    with pytest.raises(ValueError):
        a.send(piper.Frame(0x800, bytes(8)))


# --- the simulated arm through PiperArm


def test_piper_sim_end_to_end():
    with _piper_sim_arm(mode=piper.MOVE_J) as (bus, sim, arm, _):
        assert _piper_wait(lambda: arm.state().status.ctrl_mode == piper.CTRL_CAN)
        st = arm.state()
        assert all(st.motors_enabled)
        q = st.joints + np.array([0.05, 0.05, -0.05, 0.05, 0.05, 0.05])
        sent = arm.move_to_joints(q)
        assert sent == pytest.approx(q)
        assert _piper_wait(lambda: np.abs(arm.state().joints - q).max() < 1e-4)
        arm.enter_can_control(piper.MOVE_P, 100)
        target = arm.state().ee_pose + np.array([0.01, -0.01, 0.005, 0, 0, 0])
        arm.move_to_pose(target)
        assert _piper_wait(lambda: np.abs(arm.state().ee_pose[:3] - target[:3]).max() < 5e-4)
        arm.set_gripper(0.03)
        assert _piper_wait(lambda: abs(arm.state().gripper.width_m - 0.03) < 1e-4)
        assert arm.state().gripper.enabled
        arm.stop()  # hold: the measured pose goes out as the target, then moves are refused
        assert arm.hold_reason == "stop() called"
        with pytest.raises(piper.SafetyError, match="holding"):
            arm.move_to_pose(target)
        arm.disable(timeout_s=2.0)
        assert not any(arm.state().motors_enabled)
        sent_ids = [f.can_id for _, name, f in bus.log if name == "memory:host"]
        assert sent_ids[:1] == [0x471] and 0x151 in sent_ids and 0x159 in sent_ids and sent_ids[-1] == 0x471


def test_piper_enable_timeout_and_master_arm():
    with _piper_sim_arm(enable=False, enable_delay_s=60.0) as (_, sim, arm, _e):
        with pytest.raises(piper.PiperTimeout, match="did not report enabled"):
            arm.enable(timeout_s=0.2)
    with _piper_sim_arm(enable=False) as (_, sim, arm, _e):
        sim.teach_input = True
        assert _piper_wait(lambda: arm.state().status.ctrl_mode == piper.CTRL_LINKAGE_TEACH_INPUT)
        with pytest.raises(piper.SafetyError, match="teach-input"):
            arm.enable(timeout_s=0.5)


def test_piper_refuses_disabled_error_state_master_and_foreign_commander():
    with _piper_sim_arm(enable=False) as (bus, sim, arm, _):
        with pytest.raises(piper.SafetyError, match="not reported enabled"):
            arm.enter_can_control(piper.MOVE_P, 50)
    with _piper_sim_arm() as (bus, sim, arm, _):
        pose = arm.state().ee_pose
        sim.arm_status = 0x07
        assert _piper_wait(lambda: arm.state().status.arm_status == 0x07)
        with pytest.raises(piper.SafetyError, match="collision"):
            arm.move_to_pose(pose)
        sim.arm_status = piper.ARM_NORMAL
        sim.teach_input = True
        assert _piper_wait(lambda: arm.state().status.ctrl_mode == piper.CTRL_LINKAGE_TEACH_INPUT)
        with pytest.raises(piper.SafetyError, match="teach-input"):
            arm.move_to_pose(pose)
        sim.teach_input = False
        assert _piper_wait(lambda: arm.state().status.ctrl_mode == piper.CTRL_CAN)
        arm.move_to_pose(pose)  # fine again
        bus.open("master").send(piper.encode_joints(np.zeros(6))[0])  # a teach arm sends 0x155
        assert _piper_wait(lambda: arm.state().counts["foreign_commands"] == 1)
        with pytest.raises(piper.SafetyError, match="another node"):
            arm.move_to_pose(pose)


def test_piper_emergency_stop():
    with _piper_sim_arm() as (bus, sim, arm, _):
        arm.emergency_stop()
        assert _piper_wait(lambda: arm.state().status.arm_status == 0x01)
        assert piper.encode_estop() in [f for _, name, f in bus.log if name == "memory:host"]
        with pytest.raises(piper.SafetyError):
            arm.move_to_pose(arm.state().ee_pose)
        arm.resume()
        with pytest.raises(piper.SafetyError, match="emergency stop"):  # the arm itself still reports it
            arm.move_to_pose(arm.state().ee_pose)


# --- safety limits


def test_piper_workspace_and_step_limits():
    lim = piper.SafetyLimits(workspace_min_m=(0.1, -0.2, 0.1), workspace_max_m=(0.4, 0.2, 0.5),
                             max_step_m=0.02, max_step_rad=0.1)
    measured = np.array([0.39, 0.0, 0.3, 3.1, 0.0, 0.0])
    out, notes = piper.limit_pose_target([0.45, 0.0, 0.3, 3.1, 0.0, 0.0], measured, lim)
    assert out[0] == pytest.approx(0.4) and "workspace" in notes[0] and len(notes) == 1  # box, 1 cm step is fine
    out, notes = piper.limit_pose_target([0.30, 0.0, 0.3, 3.1, 0.0, 0.0], measured, lim)
    assert out[0] == pytest.approx(0.37) and "position step" in notes[0]  # 9 cm asked, 2 cm given
    out, notes = piper.limit_pose_target([0.39, 0.0, 0.3, -3.1, 0.0, 0.5], measured, lim)
    # rx 3.1 -> -3.1 is a 0.08 rad step (wrapped), rz 0 -> 0.5 is clipped to 0.1
    assert _piper_wrap_close(out[3], -3.1) and out[5] == pytest.approx(0.1) and len(notes) == 1
    out, notes = piper.limit_pose_target(measured, measured, lim)
    assert out == pytest.approx(measured) and notes == []
    with pytest.raises(piper.SafetyError):
        piper.limit_pose_target([np.nan] * 6, measured, lim)
    width, notes = piper.limit_gripper(0.09, lim)
    assert width == pytest.approx(0.07) and notes


def _piper_wrap_close(a, b):
    return abs(float(piper.wrap_angle(a - b))) < 1e-9


def test_piper_joint_limits():
    lim = piper.SafetyLimits(max_step_rad=0.1)
    measured = np.array([2.6, 0.05, -0.05, 0.0, 0.0, 0.0])
    q, notes = piper.limit_joint_target([2.7, -0.2, 0.1, 0.05, 0.0, 0.0], measured, lim)
    assert q == pytest.approx([2.6179, 0.0, 0.0, 0.05, 0.0, 0.0]) and len(notes) == 3
    q, notes = piper.limit_joint_target([0.0, 0.05, -0.05, 0.0, 0.0, 0.0], measured, lim)
    assert q[0] == pytest.approx(2.5) and "joint step" in notes[0]
    with pytest.raises(ValueError):
        piper.SafetyLimits(workspace_min_m=(0.5, 0, 0), workspace_max_m=(0.1, 1, 1))


def test_piper_limits_through_the_arm():
    lim = piper.SafetyLimits(on_violation="raise", max_step_m=0.01)
    with _piper_sim_arm(limits=lim) as (bus, sim, arm, _):
        pose = arm.state().ee_pose
        with pytest.raises(piper.SafetyError, match="position step"):
            arm.move_to_pose(pose + np.array([0.05, 0, 0, 0, 0, 0]))
        with pytest.raises(piper.SafetyError, match="workspace"):
            arm.move_to_pose(np.r_[pose[0], pose[1], 0.05, pose[3:]])
        n = len(sim.received)
        arm.move_to_pose(pose + np.array([0.005, 0, 0, 0, 0, 0]))  # within the limits: goes out
        assert _piper_wait(lambda: len(sim.received) >= n + 4)
    with _piper_sim_arm(mode=piper.MOVE_J) as (bus, sim, arm, _):
        arm.limits.max_step_rad = 3.0
        with pytest.raises(piper.SafetyError, match="outside the workspace box"):
            arm.move_to_joints([0.0, 2.0, -0.3, 0.0, 0.5, 0.0])  # flange at z = 0.034 m, below the box
    with _piper_sim_arm() as (bus, sim, arm, _):  # clip mode (the default) brings it in instead
        pose = arm.state().ee_pose
        sent = arm.move_to_pose(pose + np.array([0.05, 0, 0, 0, 0, 0]))
        assert sent[0] - pose[0] == pytest.approx(0.02) and arm.clipped == 1


def test_piper_rate_limit():
    with _piper_sim_arm(limits=piper.SafetyLimits(max_rate_hz=20.0)) as (bus, sim, arm, _):
        t0 = time.monotonic()
        for _ in range(5):
            arm.set_gripper(0.02)
        assert time.monotonic() - t0 >= 4 / 20.0 - 0.01
        times = [t for t, name, f in bus.log if name == "memory:host" and f.can_id == 0x159][-5:]
        assert min(np.diff(times)) >= 1 / 20.0  # spacing is measured send to send


def test_piper_watchdog_policy_stall_holds_measured_pose():
    with _piper_sim_arm(limits=piper.SafetyLimits(policy_timeout_s=0.2)) as (bus, sim, arm, _):
        pose = arm.state().ee_pose
        arm.move_to_pose(pose + np.array([0.01, 0, 0, 0, 0, 0]))
        assert _piper_wait(lambda: arm.hold_reason, 2.0)
        assert "no command" in arm.hold_reason
        # the hold is a second pose group: the measured pose at the moment of the trip
        xy = [piper.decode(f).values for _, name, f in bus.log if name == "memory:host" and f.can_id == 0x152]
        assert len(xy) == 2 and xy[1] == pytest.approx(tuple(arm.state().ee_pose[:2]), abs=1e-3)
        with pytest.raises(piper.SafetyError, match="holding"):
            arm.move_to_pose(pose)
        arm.resume()
        arm.move_to_pose(arm.state().ee_pose)


def test_piper_watchdog_stale_feedback():
    with _piper_sim_arm(limits=piper.SafetyLimits(feedback_timeout_s=0.2, policy_timeout_s=5.0)) as (bus, sim, arm, _):
        arm.move_to_pose(arm.state().ee_pose)
        n_sent = sum(1 for _, name, _f in bus.log if name == "memory:host")
        sim.mute = True
        assert _piper_wait(lambda: arm.hold_reason, 2.0)
        assert "stale" in arm.hold_reason
        assert sum(1 for _, name, _f in bus.log if name == "memory:host") == n_sent  # nothing sent blind
        arm.resume()
        with pytest.raises(piper.SafetyError, match="stale"):
            arm.move_to_pose(arm.state().ee_pose)


def test_piper_reader_survives_malformed_frames():
    with _piper_sim_arm(enable=False) as (bus, sim, arm, _):
        noise = bus.open("noise")
        for frame in (piper.Frame(0x2A1, b"\x00"), piper.Frame(0x2A5, bytes.fromhex("7fffffff00000000")),
                      piper.Frame(0x2A8, b""), piper.Frame(0x123, bytes(8)), piper.Frame(0x2B1, bytes(8))):
            noise.send(frame)
        assert _piper_wait(lambda: arm.state().counts["malformed"] == 3 and arm.state().counts["unknown"] == 2)
        assert arm.state().unknown_ids[0x2B1] == 1
        n = arm.state().counts["decoded"]
        assert _piper_wait(lambda: arm.state().counts["decoded"] > n + 20)  # still reading
        assert all(t.is_alive() for t in arm._threads)


def test_piper_connect_timeout_says_what_to_check():
    bus = piper.MemoryBus()
    arm = piper.PiperArm(bus.open("host"))
    try:
        with pytest.raises(piper.PiperTimeout, match="powered on.*1000000"):
            arm.connect(timeout_s=0.2)
        bus.open("shifted").send(piper.Frame(0x2B1, bytes(8)))
        with pytest.raises(piper.PiperTimeout, match="0x470"):
            arm.connect(timeout_s=0.2)
    finally:
        arm.close()


def test_piper_dry_run_prints_instead_of_sending():
    with _piper_sim_arm(dry_run=True) as (bus, sim, arm, echoed):
        pose = arm.state().ee_pose
        arm.move_to_pose(pose + np.array([0.005, 0, 0, 0, 0, 0]), gripper_m=0.05)
        time.sleep(0.05)
        assert not any(name == "memory:host" for _, name, _f in bus.log)  # nothing reached the bus
        assert len(sim.received) == 0
        ids = [f.can_id for f in arm.dry_run_frames]
        assert ids[0] == 0x471 and ids[-5:] == [0x151, 0x152, 0x153, 0x154, 0x159]
        assert any(line.startswith("dry-run  152#") for line in echoed)


def test_piper_ctrl_c_never_cuts_a_frame_group():
    class _PiperInterruptingBus(piper.MemoryPort):
        def send(self, frame):
            if frame.can_id == 0x153:  # Ctrl-C arrives mid-pose
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)
            super().send(frame)

    bus = piper.MemoryBus()
    sim = piper.SimPiper(bus.open("sim")).start()
    host = _PiperInterruptingBus(bus, "host", 10_000)
    bus._ports.append(host)
    arm = piper.PiperArm(host)
    before = signal.getsignal(signal.SIGINT)
    try:
        arm.connect()
        arm.enable()
        arm.enter_can_control(piper.MOVE_P, 50)
        with pytest.raises(KeyboardInterrupt):
            arm.move_to_pose(arm.state().ee_pose)
        ids = [f.can_id for _, name, f in bus.log if name == "memory:host"]
        assert ids[-4:] == [0x151, 0x152, 0x153, 0x154]  # the whole group went out first
        assert signal.getsignal(signal.SIGINT) is before  # the handler is put back
    finally:
        arm.close()
        sim.close()


# --- policy glue and CLI


def test_piper_action_to_targets():
    pose = np.array([0.2, 0.0, 0.3, 3.1, 0.5, 0.0])
    target, width = piper.action_to_targets([0.01, -0.02, 0.0, 0.1, 0.0, -0.1, -1.0], pose)
    assert target == pytest.approx([0.21, -0.02, 0.3, 3.2 - 2 * math.pi, 0.5, -0.1]) and width == pytest.approx(0.07)
    assert piper.action_to_targets(np.zeros(7), pose)[1] == pytest.approx(0.035)
    assert piper.action_to_targets([0, 0, 0, 0, 0, 0, 1.0], pose)[1] == 0.0
    assert piper.action_to_targets([0, 0, 0, 0, 0, 0, 3.0], pose)[1] == 0.0  # clipped to +1
    with pytest.raises(piper.PiperError, match="shape"):
        piper.action_to_targets(np.zeros(6), pose)
    with pytest.raises(piper.SafetyError):
        piper.action_to_targets([np.inf] + [0] * 6, pose)


def test_piper_run_policy_on_the_sim():
    class _PiperFakePolicy:
        image_size = 32

        def __init__(self):
            self.obs = []

        def act(self, obs, instruction):
            assert instruction == "pick up the cup"
            self.obs.append(obs)
            return np.array([0.004, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])

    policy = _PiperFakePolicy()
    with _piper_sim_arm(enable=False) as (bus, sim, arm, _):
        x0 = arm.state().ee_pose[0]
        steps = piper.run_policy(arm, policy, "pick up the cup", piper.BlankCamera(), piper.BlankCamera(),
                                 rate_hz=20.0, max_steps=5, speed_pct=100, echo=lambda *a: None)
        assert steps == 5 and arm.hold_reason == "stop() called"
        o = policy.obs[0]
        assert o["third"].shape == (32, 32, 3) and o["third"].dtype == np.uint8 and o["wrist"].shape == (32, 32, 3)
        assert o["ee_pose"].shape == (6,) and o["ee_pose"].dtype == np.float32
        assert o["gripper"].shape == () and o["gripper"].dtype == np.float32
        assert _piper_wait(lambda: arm.state().ee_pose[0] - x0 > 0.008)  # moved +x (up to 5 x 4 mm)
        assert _piper_wait(lambda: arm.state().gripper.width_m > 0.06)  # -1 = open, 0.07 m


def test_piper_load_policy_errors(monkeypatch):
    monkeypatch.setitem(sys.modules, "acvla", types.ModuleType("acvla"))
    with pytest.raises(piper.PiperError, match="load_policy"):
        piper.load_policy("ckpt.pt")
    assert isinstance(piper.load_policy("demo"), piper.DemoPolicy)
    img = piper.square_resize(np.arange(480 * 640 * 3, dtype=np.uint32).reshape(480, 640, 3).astype(np.uint8), 64)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8


def test_piper_cli_help_status_and_dry_run():
    def _run(*args):
        return subprocess.run([sys.executable, "piper.py", *args], cwd=_PIPER_DIR, capture_output=True, text=True,
                              timeout=30)

    out = _run("--help")
    assert out.returncode == 0 and "status" in out.stdout and "run" in out.stdout
    out = _run("status", "--sim")
    assert out.returncode == 0, out.stderr
    assert "standby, normal" in out.stdout and "pose:" in out.stdout and "drivers: J1 off" in out.stdout
    out = _run("run", "--sim", "--ckpt", "demo", "--steps", "2", "--rate", "20", "--dry-run")
    assert out.returncode == 0, out.stderr
    assert "dry-run  471#0702000000000000" in out.stdout and "dry-run  152#" in out.stdout
    out = _run("status", "--can", "piper-test-none0")
    assert out.returncode == 2 and "no network interface" in out.stderr


def test_piper_cli_ctrl_c_holds_and_exits(tmp_path):
    log_path = tmp_path / "run.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen([sys.executable, "piper.py", "run", "--sim", "--ckpt", "demo", "--rate", "20"],
                                cwd=_PIPER_DIR, stdout=log_file, stderr=subprocess.STDOUT,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            assert _piper_wait(lambda: "step     1" in log_path.read_text(), 15.0), log_path.read_text()
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
    out = log_path.read_text()
    assert "holding: stop() called" in out and "Ctrl-C: stopped" in out
