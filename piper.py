"""piper.py: drive a real AgileX PIPER arm over CAN with a trained AC-VLA policy, safely.

The paper's real-world runs (Sec. 4.4) use a 6-DoF PIPER with a wrist and a third-person camera.
This drives your own PIPER with numpy and python-can (no vendor SDK, no ROS); the wire format
follows AgileX's piper_sdk 0.6.2 (protocol "V2", firmware >= V1.5-2). Tests:
`python -m pytest -q test_acvla.py -k piper` (against a test arm with the sheet's joint limits).

    python piper.py ready --dry-run --ready 0 0.05 0.06        # no arm: print the frames only
    python piper.py run --dry-run --ckpt demo --steps 40 --ready 0 0.05 0.06  # a demo policy
    pip install python-can                                     # the real arm (+ pyserial: slcan)
    sudo ip link set can0 up type can bitrate 1000000          # socketcan, once per boot
    python piper.py status                                   # --interface socketcan --channel can0
    python piper.py ready --workspace 0.15 0.55 -0.22 0.22 0.01 0.30   # from the rest pose: MOVE J
    python piper.py run --workspace 0.15 0.55 -0.22 0.22 0.01 0.30 --ckpt CKPT \\
        --instruction "put the banana on the plate" --third-cam /dev/video0 --wrist-cam /dev/video2
    python piper.py estop                  # from a second terminal: THE ARM SINKS, no hold

One control step, at the checkpoint's rate (20 Hz):

    cameras + feedback -> obs: images, fingertip pose, gripper opening (the sim's world frame)
      -> policy.act(obs, instruction) -> a (7,) = [dx dy dz m, drx dry drz rad, g (> 0 closed)]
      -> held target: tip_w += a[:3], |step| <= max_speed / rate; rpy kept unless --free-rotation
      -> world -> base: tip_b = Rz(yaw) tip_w + origin, R_flange = Rz(yaw) R(rpy_w) Rx(pi)
      -> limit_target: within max_lead of the measured tip, in the box, wrist out of the keep-out
      -> refused (the arm holds) on stale feedback, a joint near its limit or turning faster than
         the motion needs, any fault bit, a bus error, drivers off, another commander, a frozen
         camera; the watchdog holds on the same and on a stalled policy
      -> one group Ctrl-C cannot cut: 0x151 mode, 0x152-0x154 flange = tip - R z tool, 0x159

Units: m, rad, N*m, s (time.monotonic()); the wire has 0.001 mm, 0.001 deg, 0.001 N*m, big-endian,
and a value out of range is an error, never a wrap. Poses are (x, y, z, rx, ry, rz), R = Rz Ry Rx.
Ctrl-C or `kill -INT PID` holds the measured pose, motors on, exit 130. A quick stop (0x150 01)
does NOT hold: the arm sinks under damping (piper_sdk issue 66). "Resume" (0x150 02) removes motor
power and drops the arm: never sent here.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import errno
import logging
import math
import os
import signal
import struct
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

log = logging.getLogger("piper")

# =================================================================================================
# 1. Constants
# =================================================================================================
PIPER_BITRATE = 1_000_000  # bit/s, classic CAN, 11-bit IDs, DLC always 8
ARPHRD_CAN, CAN_ERR_BUSOFF = 280, 0x40  # /sys/class/net/<if>/type of CAN; linux/can/error.h
ID_ESTOP, ID_MODE, ID_GRIPPER, ID_ENABLE = 0x150, 0x151, 0x159, 0x471  # host -> arm
ID_END_POSE = (0x152, 0x153, 0x154)  # flange target X,Y / Z,RX / RY,RZ
ID_JOINT_CTRL = (0x155, 0x156, 0x157)  # joint target J1,J2 / J3,J4 / J5,J6 (MOVE J)
ID_ARM_STATUS, ID_GRIPPER_FB = 0x2A1, 0x2A8  # arm -> host
ID_END_POSE_FB = (0x2A2, 0x2A3, 0x2A4)  # measured flange pose, the layout of 0x152-0x154
ID_JOINTS_FB = (0x2A5, 0x2A6, 0x2A7)  # measured J1,J2 / J3,J4 / J5,J6
ID_DRIVERS = tuple(range(0x261, 0x267))  # low-speed driver info of motor n = ID - 0x260
# Only a commander sends these: hearing one means a teach-input arm or another program.
COMMAND_IDS = frozenset(range(0x150, 0x160)) | {0x191, 0x470, ID_ENABLE}
# The frames of each kind of feedback: a kind is as old as its oldest frame.
FEEDBACK_IDS = {"status": (ID_ARM_STATUS,), "ee_pose": ID_END_POSE_FB, "joints": ID_JOINTS_FB,
                "drivers": ID_DRIVERS}

CTRL_STANDBY, CTRL_CAN, CTRL_LINKAGE_TEACH_INPUT = 0x00, 0x01, 0x06  # 0x151 B0 / 0x2A1 B0
MOVE_P, MOVE_J = 0x00, 0x01  # 0x151 B1 / 0x2A1 B2: to an end pose / to joint angles
ARM_NORMAL, ARM_ESTOP = 0x00, 0x01  # 0x2A1 B1
CTRL_MODE_NAMES = ("standby", "CAN command control", "teach", "Ethernet", "Wi-Fi", "remote",
                   "linkage teach-input (master arm)", "offline trajectory")
ARM_STATUS_NAMES = ("normal", "emergency stop", "no IK solution", "singularity",
                    "target beyond limit", "joint communication error", "joint brake not released",
                    "collision", "drag-teach over-speed", "joint status error", "other error")
ENABLED_BIT = 1 << 6  # 0x261-0x266 B5 and 0x2A8 B6: the driver is enabled
# Fault bits (piper_sdk's feedback classes): 0x2A1 err_code bits 0-5 joint communication error,
# 8-13 joint angle over limit; 0x261-0x266 and 0x2A8 status bits as named, bit 6 (enabled) aside.
DRIVER_FAULTS = {0: "voltage low", 1: "motor over-temperature", 2: "over-current",
                 3: "driver over-temperature", 4: "collision protection", 5: "driver error",
                 7: "stall protection"}
GRIPPER_FAULTS = {**{b: DRIVER_FAULTS[b] for b in (0, 1, 2, 3, 5)}, 4: "sensor error"}

M_TO_WIRE, RAD_TO_WIRE, NM_TO_WIRE = 1e6, 180_000.0 / math.pi, 1000.0  # 0.001 mm, deg, N*m
POSE_SCALES = (M_TO_WIRE,) * 3 + (RAD_TO_WIRE,) * 3  # x y z rx ry rz
# Largest |wire value| accepted; the SDK drops feedback beyond these as "abnormal data".
POSE_LIMITS = (1_000_000,) * 3 + (361_000,) * 3  # 1 m, 361 deg
WIRE_MAX_JOINT, WIRE_MAX_GRIPPER, WIRE_MAX_EFFORT = 360_000, 150_000, 5_000  # 1 turn, 150 mm, 5 N*m
JOINT_LIMITS_RAD = ((-2.6179, 2.6179), (0.0, 3.14), (-2.967, 0.0),
                    (-1.745, 1.745), (-1.22, 1.22), (-2.09439, 2.09439))  # J1..J6, SDK table
MAX_JOINT_SPEED = 3.0  # rad/s, the drivers' top speed (SDK: max_joint_spd <= 3000 0.001 rad/s)
# Modified DH (alpha, a m, theta offset, d m) of piper_sdk's C_PiperForwardKinematics, offset 1:
# T_i = Rx(alpha) Tx(a) Rz(theta + q_i) Tz(d); all joints 0 (the rest pose) puts the flange at
# (56.1, 0, 213.3) mm, pitched 85 deg: the wrist 35 mm behind the base axis.
DH = ((0.0, 0.0, 0.0, 0.123), (-math.pi / 2, 0.0, math.radians(-172.22), 0.0),
      (0.0, 0.28503, math.radians(-102.78), 0.0), (math.pi / 2, -0.02198, 0.0, 0.25075),
      (-math.pi / 2, 0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0, 0.091))

GRIPPER_OPEN_M = 0.07  # the standard gripper fully open; the simulator's range is the same
TOOL_M = 0.145  # flange -> fingertip point along the flange z axis (the SDK demo's gripper)
WRIST_TO_FLANGE_M = 0.091  # J5/J6 wrist centre -> flange (SDK DH d6): what the keep-out limits
HAND_TO_FLANGE = np.diag([1.0, -1.0, -1.0])  # Rx(pi): the sim's fingers point along -z, flange +z
SIM_HOME_W = (0.0, -0.02, 0.12)  # m, world: where the simulator's demos start, the ready point
SIM_BOX_B = (0.15, 0.55, -0.22, 0.22, 0.005, 0.30)  # the simulator's workspace, default base frame

READ_POLL_S = 0.05  # the reader wakes this often even on a silent bus
WATCHDOG_PERIOD_S = 0.02  # the watchdog checks 50 times a second
MIN_COMMAND_PERIOD_S = 0.02  # motion commands never closer together than this (50 Hz)
DRIVER_INFO_TIMEOUT_S = 1.0  # 0x261-0x266 come slower than the rest (~40 Hz)
FOREIGN_COMMAND_WINDOW_S = 1.0  # refuse to move this long after hearing another commander
JOINT_RATE_WINDOW_S = 0.05  # joint rates are measured over this window (~10 feedback frames)
READY_JOINT_PCT = 20  # MOVE J speed percent of `ready`: ~0.6 rad/s, slow enough to stop by hand
READY_SEED = (0.0, 1.5, -1.5, 0.0, 1.0, 0.0)  # rad: elbow up, gripper down, where IK starts


class PiperError(Exception):
    """Anything piper.py refuses or cannot do; the one-line message says what to check."""


class SafetyError(PiperError):
    """A safety check refused a command; the run holds the arm."""


class BusError(PiperError):
    """The CAN bus failed (link down, bus off, adapter gone); the run holds and exits."""


# =================================================================================================
# 2. Codec: pure functions between SI units and 8-byte frames
# =================================================================================================
class Frame(NamedTuple):
    """One classic CAN frame; str() gives cansend syntax: `cansend can0 151#0100320000000000`."""
    can_id: int
    data: bytes

    def __str__(self) -> str:
        return f"{self.can_id:03X}#{bytes(self.data).hex().upper()}"


def to_wire(value: float, scale: float, limit: int, what: str, low: int | None = None) -> int:
    """SI value -> round(value * scale), checked to lie in [low (default -limit), limit]."""
    v, low = float(value), -limit if low is None else low
    if not (math.isfinite(v) and low <= round(v * scale) <= limit):
        raise PiperError(f"{what} = {v:.6g} is outside [{low / scale:.6g}, {limit / scale:.6g}]")
    return round(v * scale)


def _pair_frames(ids, values, scales, limits, names: str) -> list[Frame]:
    """Six SI values -> three frames of two big-endian int32 each (end poses, joints)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.shape != (6,):
        raise PiperError(f"{names} needs 6 values, got {v.size}")
    raw = [to_wire(v[i], scales[i], limits[i], names.split()[i]) for i in range(6)]
    return [Frame(ids[i], struct.pack(">ii", *raw[2 * i:2 * i + 2])) for i in range(3)]


def encode_mode(speed_pct: float, move_mode: int = MOVE_P) -> Frame:
    """0x151: CAN control, MOVE P or MOVE J, speed_pct (0..100 %), position-velocity (not MIT),
    as the SDK's MotionCtrl_2(0x01, move_mode, speed_pct, 0x00) (B4, B5 residence, mount: 0).

    >>> str(encode_mode(50)), str(encode_mode(20, MOVE_J))
    ('151#0100320000000000', '151#0101140000000000')
    """
    speed = to_wire(speed_pct, 1.0, 100, "speed_pct", low=0)
    if move_mode not in (MOVE_P, MOVE_J):
        raise PiperError(f"move mode 0x{move_mode:02X} is not MOVE P (0x00) or MOVE J (0x01)")
    return Frame(ID_MODE, bytes([CTRL_CAN, move_mode, speed, 0, 0, 0, 0, 0]))


def encode_end_pose(pose, ids=ID_END_POSE) -> list[Frame]:
    """0x152-0x154: flange target (x y z m, rx ry rz rad), all three, in order; the test arm
    answers with ids=ID_END_POSE_FB (0x2A2-0x2A4), which has the same layout."""
    return _pair_frames(ids, pose, POSE_SCALES, POSE_LIMITS, "x y z rx ry rz")


def encode_joints(q, ids=ID_JOINTS_FB) -> list[Frame]:
    """0x2A5-0x2A7: joint feedback J1..J6 (rad), as the test arm reports it; ids=ID_JOINT_CTRL
    (0x155-0x157, the SDK's JointCtrl) is the MOVE J target, checked against JOINT_LIMITS_RAD."""
    v = np.asarray(q, dtype=float).reshape(-1)
    for j, (lo, hi) in enumerate(JOINT_LIMITS_RAD if ids == ID_JOINT_CTRL and v.size == 6 else ()):
        if not lo <= v[j] <= hi:
            raise PiperError(f"J{j + 1} target {math.degrees(v[j]):.1f} deg is beyond its limit "
                             f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}] deg")
    scales, limits = (RAD_TO_WIRE,) * 6, (WIRE_MAX_JOINT,) * 6
    return _pair_frames(ids, v, scales, limits, "J1 J2 J3 J4 J5 J6")


def encode_gripper(width_m: float, effort_nm: float) -> Frame:
    """0x159: opening (m, 0 closed; 0.001 mm as the SDK's API, not its table's 0.001 degree),
    effort limit (N*m), B6 0x01 enable.

    >>> str(encode_gripper(0.050, 1.0))
    '159#0000C35003E80100'
    """
    width = to_wire(width_m, M_TO_WIRE, WIRE_MAX_GRIPPER, "gripper width_m", low=0)
    effort = to_wire(effort_nm, NM_TO_WIRE, WIRE_MAX_EFFORT, "gripper effort_nm", low=0)
    return Frame(ID_GRIPPER, struct.pack(">iHBB", width, effort, 0x01, 0))


def encode_enable() -> Frame:
    """0x471 07 02: enable all motors (7 = all). Never sent here: 07 01, which drops the arm."""
    return Frame(ID_ENABLE, bytes([0x07, 0x02, 0, 0, 0, 0, 0, 0]))


def encode_estop() -> Frame:
    """0x150 01, quick stop: the motors stop holding and the arm SINKS slowly under damping."""
    return Frame(ID_ESTOP, bytes([0x01, 0, 0, 0, 0, 0, 0, 0]))


# --- arm -> host: the feedback types and decode()
def _name(names, code: int) -> str:
    return names[code] if code < len(names) else f"code 0x{code:02X}"


class ArmStatus(NamedTuple):
    """0x2A1: what the arm controller is doing."""
    ctrl_mode: int  # CTRL_MODE_NAMES
    arm_status: int  # ARM_STATUS_NAMES
    mode_feed: int  # move mode in force: 0 MOVE P, 1 MOVE J, 2 MOVE L, ...
    teach_status: int  # drag-teach state (0 off)
    motion_status: int  # 0 at target, 1 not yet at target
    trajectory_num: int  # offline-trajectory point index
    err_code: int  # u16: bits 8-13 J1-J6 angle over limit, bits 0-5 J1-J6 communication error

    def describe(self) -> str:
        mode = _name(CTRL_MODE_NAMES, self.ctrl_mode)
        status = _name(ARM_STATUS_NAMES, self.arm_status)
        moving = "moving" if self.motion_status else "at target"
        bad = [f"J{j + 1} {what}" for j in range(6) for bit, what in ((j, "no communication"),
               (j + 8, "over limit")) if self.err_code >> bit & 1]
        return (f"{mode}, {status}, move mode {self.mode_feed}, {moving}, "
                f"error bits 0x{self.err_code:04X}{' (' + ', '.join(bad) + ')' if bad else ''}")


class Part(NamedTuple):
    """0x2A2-0x2A4 (kind "ee_pose", flange m / rad) or 0x2A5-0x2A7 ("joints", rad): 2 of 6."""
    kind: str
    first: int  # index of values[0] in the six: 0, 2 or 4
    values: tuple[float, float]


class GripperFeedback(NamedTuple):
    """0x2A8: opening (m), effort (N*m, signed), status bits (bit 6 enabled, bits 0-5 faults)."""
    width_m: float
    effort_nm: float
    status_bits: int


class MotorLowSpeed(NamedTuple):
    """0x261-0x266: one joint driver's slow feedback (what the SDK's EnablePiper reads)."""
    motor: int  # 1..6
    bus_voltage_v: float
    driver_temp_c: float
    motor_temp_c: float
    status_bits: int  # bit 4 collision protection, bit 5 driver error, bit 6 enabled, bit 7 stall
    bus_current_a: float


def decode(frame: Frame):
    """A feedback frame -> ArmStatus / Part / GripperFeedback / MotorLowSpeed in SI units; None
    for an ID not read here; PiperError for a short frame or one the SDK would drop as abnormal.

    >>> decode(Frame(0x2A5, bytes.fromhex("00002710ffffb1e0")))  # J1 = 10 deg, J2 = -20 deg
    Part(kind='joints', first=0, values=(0.17453292519943295, -0.3490658503988659))
    """
    cid, data = frame.can_id, bytes(frame.data)
    pose, joints = cid in ID_END_POSE_FB, cid in ID_JOINTS_FB
    if not (pose or joints or cid in (ID_ARM_STATUS, ID_GRIPPER_FB, *ID_DRIVERS)):
        return None
    if len(data) != 8:
        raise PiperError(f"0x{cid:03X}: expected 8 data bytes, got {len(data)}")
    if cid == ID_ARM_STATUS:
        return ArmStatus(*struct.unpack(">6BH", data))
    if cid == ID_GRIPPER_FB:
        width, effort, bits = struct.unpack(">ihBx", data)
        if width > WIRE_MAX_GRIPPER:  # the SDK filters only the top end; slightly negative is real
            raise PiperError(f"0x2A8: gripper width raw value {width} is beyond {WIRE_MAX_GRIPPER}")
        return GripperFeedback(width / M_TO_WIRE, effort / NM_TO_WIRE, bits)
    if cid in ID_DRIVERS:  # volts u16 (0.1 V), temps i16 / i8 (C), status u8, current u16 (mA)
        volts, t_drv, t_mot, bits, amps = struct.unpack(">HhbBH", data)
        return MotorLowSpeed(cid - 0x260, volts / 10, float(t_drv), float(t_mot), bits, amps / 1000)
    first = 2 * (ID_END_POSE_FB if pose else ID_JOINTS_FB).index(cid)
    scales = POSE_SCALES[first:first + 2] if pose else (RAD_TO_WIRE,) * 2
    limits = POSE_LIMITS[first:first + 2] if pose else (WIRE_MAX_JOINT,) * 2
    raw = struct.unpack(">ii", data)
    if any(abs(r) > lim for r, lim in zip(raw, limits)):
        raise PiperError(f"0x{cid:03X}: raw values {raw} are beyond the plausible {limits}")
    return Part("ee_pose" if pose else "joints", first, (raw[0] / scales[0], raw[1] / scales[1]))


# =================================================================================================
# 3. Transports: python-can (the arm), none (dry runs)
# =================================================================================================
# A transport has .name, send(frame), close() and recv(timeout_s) -> (frame, arrival time in
# time.monotonic() s) or None. The arrival time is the message's own (the kernel's, on SocketCAN),
# not when the reader got round to it, so a backlog behind a busy policy never passes for fresh.

def _wall_to_monotonic(t_wall: float) -> float:
    """A message's wall-clock stamp -> time.monotonic(); an old frame keeps its age, however old,
    and one stamped in the future (another clock) counts as arriving now."""
    return time.monotonic() - max(0.0, time.time() - t_wall)


def check_can_interface(channel: str, sysfs_net: str = "/sys/class/net") -> None:
    """PiperError with the fixing command unless `channel` is a CAN interface that is up (its
    bitrate is yours to check: `ip -details link show can0` must say 1000000)."""
    path = Path(sysfs_net, channel)
    up = f"`sudo ip link set {channel} up type can bitrate {PIPER_BITRATE}`"
    if not path.is_dir():
        raise PiperError(f"no network interface {channel!r}: plug in the adapter, then {up}")
    if int((path / "type").read_text()) != ARPHRD_CAN:
        raise PiperError(f"{channel!r} is not a CAN interface (see `ip link show {channel}`)")
    if not int((path / "flags").read_text(), 16) & 0x1:  # IFF_UP
        raise PiperError(f"CAN interface {channel!r} is down: {up}")


class PythonCanBus:
    """Any python-can interface at 1 Mbit/s: socketcan can0, slcan /dev/ttyACM0, pcan
    PCAN_USBBUS1, kvaser 0, ... A failing bus raises BusError, whatever python-can raised."""

    def __init__(self, interface: str = "socketcan", channel: str = "can0"):
        self.name, self.channel = f"{interface} {channel}", channel
        try:
            import can
        except ImportError as e:
            extra = " pyserial" if interface == "slcan" else ""
            raise PiperError(f"python-can is not installed: `pip install python-can{extra}`") from e
        if interface == "socketcan":
            check_can_interface(channel)
        self._can = can
        try:
            self._bus = can.Bus(interface=interface, channel=channel, bitrate=PIPER_BITRATE)
        except (can.CanError, OSError, ValueError, ImportError) as e:  # ImportError: pyserial
            raise PiperError(f"python-can cannot open {self.name}: {e}") from e

    def _error(self, e: Exception) -> BusError:
        code = getattr(e, "error_code", None) or getattr(e, "errno", None)
        hint = (f"the link is down, `sudo ip link set {self.channel} up type can bitrate "
                f"{PIPER_BITRATE}`" if code == errno.ENETDOWN else "check the power and wiring")
        return BusError(f"{self.name}: {e}: {hint}")

    def send(self, frame: Frame) -> None:
        msg = self._can.Message(arbitration_id=frame.can_id, data=bytes(frame.data),
                                is_extended_id=False)
        try:
            self._bus.send(msg, timeout=0.05)  # a full queue: nobody acknowledges our frames
        except (self._can.CanError, OSError) as e:
            raise self._error(e) from e

    def recv(self, timeout_s: float) -> tuple[Frame, float] | None:
        try:
            msg = self._bus.recv(timeout_s)
        except (self._can.CanError, OSError) as e:
            raise self._error(e) from e
        if (self._bus.state == self._can.BusState.ERROR if msg is None  # where the adapter says so
                else msg.is_error_frame and msg.arbitration_id & CAN_ERR_BUSOFF):  # an error frame
            raise BusError(f"{self.name}: bus off: check the wiring, termination and bitrate")
        if msg is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        return Frame(msg.arbitration_id, bytes(msg.data)), _wall_to_monotonic(msg.timestamp)

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a bus that failed must not hide why
            self._bus.shutdown()


class NoBus:
    """--dry-run's transport: no bus at all, so nothing arrives (PiperArm assumes the arm)."""
    name = "no bus"

    def recv(self, timeout_s: float) -> None:
        time.sleep(timeout_s)

    def send(self, frame: Frame) -> None:  # never called: a dry run prints its frames instead
        pass

    def close(self) -> None:
        pass


# =================================================================================================
# 4. Geometry: fingertip point, world frame <-> base frame
# =================================================================================================
# tip_b = Rz(yaw) @ tip_w + origin_b;  R_flange_b = Rz(yaw) @ R(rpy_w) @ Rx(pi)  (the hand's
# fingers point along its -z, the flange's tool axis is +z); README "Measuring the world-to-base
# transform" draws the defaults. The fingertip point is the flange + tool_m along the flange z, as
# the simulator's ee_pose is the point between the fingertips; every limit here is about it.

def wrap_angle(a):
    """Angle(s) in rad -> [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2 * math.pi) - math.pi


def euler_to_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) R = Rz(rz) @ Ry(ry) @ Rx(rx), the PIPER's and the simulator's convention."""
    cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    return np.array([[cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
                     [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
                     [-sy, cy * sx, cy * cx]])


def matrix_to_euler(r: np.ndarray) -> np.ndarray:
    """(3, 3) -> (3,) rx, ry, rz with ry in [-pi/2, pi/2] (at ry = +-90 deg, all in rx)."""
    ry = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-9:
        return np.array([math.atan2(-r[1, 2], r[1, 1]), ry, 0.0])
    return np.array([math.atan2(r[2, 1], r[2, 2]), ry, math.atan2(r[1, 0], r[0, 0])])


def tip_to_flange(pose, tool_m: float) -> np.ndarray:
    """(6,) fingertip pose -> (6,) flange pose (same angles): xyz - tool_m along the flange z;
    a negative tool_m goes the other way, from the flange to the fingertip."""
    p = np.asarray(pose, dtype=float).copy()
    p[:3] -= euler_to_matrix(*p[3:])[:, 2] * tool_m
    return p


def world_to_base(pose_w, yaw: float, origin) -> np.ndarray:
    """(6,) fingertip pose, world frame (rpy of the sim's hand) -> base frame (flange angles)."""
    rz = euler_to_matrix(0.0, 0.0, yaw)
    xyz = rz @ np.asarray(pose_w[:3], dtype=float) + origin
    return np.r_[xyz, matrix_to_euler(rz @ euler_to_matrix(*pose_w[3:6]) @ HAND_TO_FLANGE)]


def base_to_world(pose_b, yaw: float, origin) -> np.ndarray:
    """Inverse of world_to_base."""
    rz = euler_to_matrix(0.0, 0.0, yaw)
    xyz = rz.T @ (np.asarray(pose_b[:3], dtype=float) - origin)
    return np.r_[xyz, matrix_to_euler(rz.T @ euler_to_matrix(*pose_b[3:6]) @ HAND_TO_FLANGE.T)]


def wrist_radius(tip_pose_b, tool_m: float) -> float:
    """Distance (m) of the wrist centre from the base z axis, where the arm's IK flips J1."""
    wrist = tip_to_flange(tip_pose_b, tool_m + WRIST_TO_FLANGE_M)
    return float(math.hypot(wrist[0], wrist[1]))


def tool_tilt(pose_b) -> float:
    """Angle (rad) between the flange's tool axis (+z) and straight down: 0, the gripper down."""
    return float(math.acos(np.clip(-euler_to_matrix(*np.asarray(pose_b)[3:6])[2, 2], -1.0, 1.0)))


def forward_kinematics(q) -> np.ndarray:
    """(6,) joints J1..J6 rad -> (6,) flange pose, base frame (m, rad), by the SDK's DH."""
    t = np.eye(4)
    for (alpha, a, theta, d), qi in zip(DH, np.asarray(q, dtype=float)):
        ca, sa = math.cos(alpha), math.sin(alpha)
        ct, st = math.cos(theta + qi), math.sin(theta + qi)
        t = t @ np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d],
                          [st * sa, ct * sa, ca, ca * d], [0, 0, 0, 1]])
    return np.r_[t[:3, 3], matrix_to_euler(t[:3, :3])]


def _pose_error(goal, pose) -> np.ndarray:
    """(6,) from pose to goal: xyz (m) and the rotation vector (rad), base frame."""
    r = euler_to_matrix(*goal[3:]) @ euler_to_matrix(*pose[3:]).T
    angle = math.acos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    scale = 0.5 if angle < 1e-6 else angle / (2 * math.sin(angle))
    return np.r_[np.subtract(goal[:3], pose[:3]), axis * scale]


def inverse_kinematics(flange_b, seed, iterations: int = 50) -> tuple[np.ndarray, float]:
    """(6,) flange pose (base) -> (joints rad, residual m + rad) by damped least squares from
    seed, on the numerical Jacobian of forward_kinematics; the caller checks the limits."""
    q = np.array(seed, dtype=float)
    for _ in range(iterations):
        err = _pose_error(flange_b, forward_kinematics(q))
        if np.abs(err).max() < 1e-7:
            break
        jac = np.stack([_pose_error(forward_kinematics(q + dq), forward_kinematics(q)) / 1e-6
                        for dq in np.eye(6) * 1e-6], axis=1)  # (6, 6)
        q += np.linalg.solve(jac.T @ jac + 1e-4 * np.eye(6), jac.T @ err)
    return q, float(np.abs(_pose_error(flange_b, forward_kinematics(q))).max())


# =================================================================================================
# 5. Safety limits and PiperArm
# =================================================================================================
@dataclass
class SafetyLimits:
    """Limits every command passes through; all about the fingertip point in the base frame."""
    box_min_m: tuple = SIM_BOX_B[0::2]  # (x, y, z) lower corner of the fingertip box (--workspace)
    box_max_m: tuple = SIM_BOX_B[1::2]  # (x, y, z) upper corner
    tool_m: float = TOOL_M  # flange -> fingertip point, m
    keepout_m: float = 0.12  # the wrist centre stays this far from the base z axis (IK flips J1), m
    max_lead_m: float = 0.03  # a target at most this far from the measured fingertip, m
    max_lead_rad: float = 0.2  # and each angle at most this far from the measured one, rad
    max_tilt_rad: float = math.radians(30)  # the tool axis stays this close to straight down
    max_joint_rate: float = 2.0  # rad/s over JOINT_RATE_WINDOW_S: faster means an IK flip, hold
    joint_margin_rad: float = math.radians(3)  # Cartesian moves hold this close to a joint limit
    gripper_effort_nm: float = 1.0  # effort limit (0..5 N*m) sent with each gripper command
    feedback_timeout_s: float = 0.25  # feedback older than this is stale (as the SDK's ~0.25 s)
    policy_timeout_s: float = 1.0  # once moving, no new command for this long: the watchdog holds

    def __post_init__(self):
        self.box_min_m, self.box_max_m = tuple(self.box_min_m), tuple(self.box_max_m)
        if len(self.box_min_m) != 3 or any(a >= b for a, b in zip(self.box_min_m, self.box_max_m)):
            raise PiperError(f"workspace box is empty: min {self.box_min_m} must be below max "
                             f"{self.box_max_m}")
        for name in ("max_lead_m", "max_lead_rad", "max_tilt_rad", "max_joint_rate",
                     "feedback_timeout_s", "policy_timeout_s", "tool_m", "keepout_m"):
            if not getattr(self, name) >= (0 if name in ("tool_m", "keepout_m") else 1e-9):
                raise PiperError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.gripper_effort_nm <= 5:
            raise PiperError(f"gripper effort must be in [0, 5] N*m, got {self.gripper_effort_nm}")


def joint_rate_bound(speed_m_s: float, rot_rad_s: float, keepout_m: float) -> float:
    """rad/s no joint needs while the fingertip moves at speed_m_s (and turns at rot_rad_s) with
    the wrist outside the keep-out (J1: v / r), x1.5; never below what `ready`'s MOVE J uses."""
    need = speed_m_s / max(keepout_m, 0.1) + rot_rad_s
    return 1.5 * max(need, MAX_JOINT_SPEED * READY_JOINT_PCT / 100)


def _tool_ok(pose_b, limits: SafetyLimits) -> bool:
    """The tool axis within max_tilt of straight down, and the flange in the box (its top raised
    by tool_m: with the gripper down the flange rides that far above a fingertip at the top)."""
    flange = tip_to_flange(pose_b, limits.tool_m)[:3]
    top = np.add(limits.box_max_m, (0, 0, limits.tool_m))
    in_box = np.all(flange >= limits.box_min_m) and np.all(flange <= top)
    return bool(tool_tilt(pose_b) <= limits.max_tilt_rad + 1e-9 and in_box)


def limit_target(target, measured, previous, limits: SafetyLimits) -> tuple[np.ndarray, list[str]]:
    """(6,) fingertip pose target (base frame) -> (target to send, notes on what changed). In order:
    into the box, then at most max_lead from the measured fingertip (SafetyError if the measured
    one lies further than that outside the box); each angle at most max_lead_rad from the
    measured one; a tilt beyond max_tilt or a flange outside the box keeps the measured angles;
    a target whose wrist centre enters the keep-out is replaced by the previous target, if that
    is still within max_lead (else SafetyError: the arm holds rather than cross the base axis)."""
    t, m = np.array(target, dtype=float), np.asarray(measured, dtype=float)
    notes, xyz = [], np.clip(t[:3], limits.box_min_m, limits.box_max_m)
    if not np.array_equal(xyz, t[:3]):
        notes.append(f"fingertip {np.round(t[:3], 3).tolist()} m outside the box")
    step = xyz - m[:3]
    if np.linalg.norm(step) > limits.max_lead_m:
        notes.append(f"lead {np.linalg.norm(step):.3f} m > max_lead {limits.max_lead_m}")
        xyz = m[:3] + step * (limits.max_lead_m / np.linalg.norm(step))
    t[:3] = np.clip(xyz, limits.box_min_m, limits.box_max_m)  # a tip just outside comes back in
    if np.linalg.norm(t[:3] - m[:3]) > limits.max_lead_m + 1e-9:
        raise SafetyError(f"the fingertip {np.round(m[:3], 3).tolist()} m is more than max_lead "
                          "outside the box: run `python piper.py ready`")
    dang = wrap_angle(t[3:] - m[3:])
    if np.abs(dang).max() > limits.max_lead_rad:
        notes.append(f"angle lead {np.abs(dang).max():.2f} rad > max_lead {limits.max_lead_rad}")
        t[3:] = wrap_angle(m[3:] + np.clip(dang, -limits.max_lead_rad, limits.max_lead_rad))
    if not _tool_ok(t, limits):
        notes.append(f"tool {math.degrees(tool_tilt(t)):.0f} deg from vertical or flange outside "
                     "the box: measured angles kept")
        t[3:] = m[3:]
        if not _tool_ok(t, limits):
            raise SafetyError("the flange would leave the box or the tool tilt beyond "
                              f"{math.degrees(limits.max_tilt_rad):.0f} deg (--max-tilt-deg)")
    if wrist_radius(t, limits.tool_m) >= limits.keepout_m:
        return t, notes
    p = None if previous is None else np.asarray(previous, dtype=float)
    if p is None or (np.linalg.norm(p[:3] - m[:3]) > limits.max_lead_m + 1e-9
                     or np.abs(wrap_angle(p[3:] - m[3:])).max() > limits.max_lead_rad + 1e-9):
        raise SafetyError(f"the target puts the wrist within the {limits.keepout_m} m keep-out "
                          "around the base axis, where the arm's IK flips J1")
    return p.copy(), notes + [f"wrist inside the {limits.keepout_m} m keep-out, previous kept"]


@dataclass
class PiperState:
    """The latest decoded feedback, and when each frame arrived (time.monotonic(), by CAN ID)."""
    status: ArmStatus | None = None  # last 0x2A1
    ee_pose: np.ndarray = field(default_factory=lambda: np.zeros(6))  # (6,) flange, m and rad
    joints: np.ndarray = field(default_factory=lambda: np.zeros(6))  # (6,) J1..J6 rad
    gripper: GripperFeedback | None = None  # last 0x2A8
    drivers: list = field(default_factory=lambda: [None] * 6)  # last MotorLowSpeed per motor
    arrived: dict = field(default_factory=dict)  # CAN ID (or "foreign": a commander's) -> time
    joint_history: deque = field(default_factory=lambda: deque(maxlen=100))  # (t, (6,) joints)
    bus_error: str = ""  # set by the reader when the bus failed; the arm then holds
    counts: Counter = field(default_factory=Counter)  # frames, decoded, malformed, unknown, foreign

    def ages(self, now: float) -> dict[str, float]:
        """Seconds since each kind of FEEDBACK_IDS arrived, from its oldest frame (inf: never)."""
        return {kind: now - min(self.arrived.get(i, -math.inf) for i in ids)
                for kind, ids in FEEDBACK_IDS.items()}

    def drivers_enabled(self) -> bool:
        return all(m is not None and m.status_bits & ENABLED_BIT for m in self.drivers)


def _bits(bits: int, names: dict) -> str:
    return ", ".join(name for bit, name in names.items() if bits >> bit & 1)


def fault(st: PiperState) -> str:
    """'' or the fault the latest feedback reports: the arm's status and error bits (joint
    communication, joint over limit), a driver's status bits, the gripper's."""
    s = st.status
    if s.arm_status != ARM_NORMAL or s.err_code & 0x3F3F:
        return f"the arm reports {s.describe()}"
    for m in st.drivers:
        if m is not None and _bits(m.status_bits, DRIVER_FAULTS):
            return f"J{m.motor}'s driver reports {_bits(m.status_bits, DRIVER_FAULTS)}"
    if st.gripper and _bits(st.gripper.status_bits, GRIPPER_FAULTS):
        return f"the gripper reports {_bits(st.gripper.status_bits, GRIPPER_FAULTS)}"
    return ""


def joint_trouble(st: PiperState, limits: SafetyLimits, near_limits: bool) -> str:
    """'' or why the joints say hold: one turning faster than max_joint_rate over the last
    JOINT_RATE_WINDOW_S (an IK flip begins), or, if near_limits, one within joint_margin of a
    limit (J2 and J3 rest at theirs: a MOVE J from the rest pose skips that)."""
    hist = st.joint_history
    old = [(t, q) for t, q in hist if hist and t <= hist[-1][0] - JOINT_RATE_WINDOW_S]
    if old:
        (t0, q0), (t1, q1) = old[-1], hist[-1]
        rate = np.abs(q1 - q0) / (t1 - t0)
        j = int(np.argmax(rate))
        if rate[j] > limits.max_joint_rate:
            return (f"J{j + 1} turns at {rate[j]:.2f} rad/s, more than the "
                    f"{limits.max_joint_rate:.2f} rad/s the commanded motion can need (the IK "
                    "flipping J1?)")
    for j, ((lo, hi), q) in enumerate(zip(JOINT_LIMITS_RAD, st.joints)):
        margin = limits.joint_margin_rad if near_limits else -0.02  # 0.02 rad of feedback noise
        if not lo + margin <= q <= hi - margin:
            return (f"J{j + 1} reads {math.degrees(q):.1f} deg, at or beyond its limit "
                    f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}] deg")
    return ""


@contextlib.contextmanager
def _ctrl_c_deferred():
    """Hold back Ctrl-C until the block is done, so a frame group goes out whole (main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
        if caught and callable(previous):  # Python's own handler raises KeyboardInterrupt
            previous(signal.SIGINT, None)
        elif caught and previous != signal.SIG_IGN:
            raise KeyboardInterrupt


class PiperArm:
    """A PIPER behind a transport, safety on: connect() starts the reader and the watchdog;
    enable(); enter_can_control() (confirmed from 0x2A1); move_to_pose() or move_joints() each
    step; stop() holds. A dry run has no arm: it sends nothing and takes every target as reached
    from the rest pose on, so the loop can be tried without an arm."""

    def __init__(self, transport, limits: SafetyLimits | None = None, dry_run: bool = False,
                 echo=print):
        self.transport, self.dry_run, self._echo = transport, dry_run, echo
        self.limits = limits or SafetyLimits()
        self.clipped, self.last_clip = 0, ""  # how many commands a limit changed, and why the last
        self.hold_reason: str | None = None  # set once the arm holds; moves are refused from then
        self._state, self._state_lock = PiperState(), threading.Lock()
        self._send_lock = threading.RLock()  # one frame group at a time (main thread vs watchdog)
        self._speed_pct, self._target, self._last_command_t = 0, None, -math.inf
        self._move_mode = MOVE_P  # the mode of the last move: MOVE P or MOVE J
        self._stop, self._threads = threading.Event(), []

    def state(self) -> PiperState:
        with self._state_lock:
            return copy.deepcopy(self._state)

    def tip(self, st: PiperState | None = None) -> np.ndarray:
        """(6,) measured fingertip pose, base frame."""
        return tip_to_flange((st or self.state()).ee_pose, -self.limits.tool_m)

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                got = self.transport.recv(READ_POLL_S)
            except Exception as e:  # a failed bus holds the arm; keep trying, say it once
                with self._state_lock:
                    first, self._state.bus_error = not self._state.bus_error, str(e)
                if first:
                    log.warning("piper: %s", e)
                self._stop.wait(READ_POLL_S)
                continue
            if got is not None:
                self._ingest(*got)

    def _ingest(self, frame: Frame, t: float) -> None:
        """Fold one frame that arrived at t into the state. Never raises: bad frames are counted."""
        with self._state_lock:
            st = self._state
            st.counts["frames"] += 1
            if frame.can_id in COMMAND_IDS:
                st.counts["foreign_commands"] += 1
                st.arrived["foreign"] = t
                return
            try:
                msg = decode(frame)
            except Exception:  # PiperError, and anything unforeseen: the reader must never die
                st.counts["malformed"] += 1
                return
            st.counts["decoded" if msg else "unknown"] += 1
            if msg is not None:
                st.arrived[frame.can_id] = t
            if isinstance(msg, ArmStatus):
                st.status = msg
            elif isinstance(msg, Part):
                values = st.ee_pose if msg.kind == "ee_pose" else st.joints
                values[msg.first:msg.first + 2] = msg.values
                if msg.kind == "joints" and msg.first == 4:  # 0x2A7 ends a joint group
                    st.joint_history.append((t, st.joints.copy()))
            elif isinstance(msg, GripperFeedback):
                st.gripper = msg
            elif msg is not None:
                st.drivers[msg.motor - 1] = msg

    def connect(self, timeout_s: float = 2.0) -> PiperState:
        """Start the reader and watchdog threads; wait for status, pose and joint feedback (a
        dry run starts from the rest pose instead)."""
        for target in (self._reader, self._watchdog) if not self._threads else ():
            self._threads.append(threading.Thread(target=target, daemon=True))
            self._threads[-1].start()
        if self.dry_run:
            self._assume([encode_mode(0), *encode_joints(np.zeros(6), ID_JOINT_CTRL)])
            self._echo("dry run, no arm: it is assumed at rest and at every target")
            return self.state()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.state()
            ages = st.ages(time.monotonic())
            missing = [k for k in ("status", "ee_pose", "joints") if ages[k] == math.inf]
            if not missing:
                return st
            time.sleep(0.005)
        raise PiperError(f"no {', '.join(missing)} feedback on {self.transport.name} within "
                         f"{timeout_s} s ({st.counts['frames']} frames): check the arm's power, "
                         "the CAN-H/CAN-L wiring and the bitrate (1000000); a teach-input arm or "
                         "a 0x470 ID offset: `cansend can0 470#FC00000000000000`")

    def _assume(self, frames: list[Frame]) -> None:
        """Dry run: feed each frame group back as if the arm were there at once (the
        target frames share their feedback's layout)."""
        now = time.monotonic()
        fed = dict(zip(ID_END_POSE + ID_JOINT_CTRL, ID_END_POSE_FB + ID_JOINTS_FB))
        for f in frames:
            if f.can_id == ID_MODE:  # 0x2A1: the control and move modes asked for, status normal
                status = bytes([f.data[0], ARM_NORMAL, f.data[1], 0, 0, 0, 0, 0])
                self._ingest(Frame(ID_ARM_STATUS, status), now)
            elif f.can_id in fed:
                self._ingest(Frame(fed[f.can_id], f.data), now)
        q, driver = self.state().joints, struct.pack(">HhbBH", 240, 30, 30, ENABLED_BIT, 0)  # 24 V
        fresh = [*encode_joints(q), *(Frame(i, driver) for i in ID_DRIVERS)]  # every kind is fresh
        if any(f.can_id in ID_JOINT_CTRL for f in frames):  # a MOVE J: the flange where FK puts it
            fresh += encode_end_pose(forward_kinematics(q), ID_END_POSE_FB)
        for f in fresh:
            self._ingest(f, now)

    def _send_group(self, frames: list[Frame]) -> None:
        """Send frames back to back: no other group in between, no Ctrl-C in the middle."""
        with self._send_lock, _ctrl_c_deferred():
            for frame in frames:
                if self.dry_run:
                    self._echo(f"dry-run  {frame}")
                else:
                    self.transport.send(frame)
            if self.dry_run:
                self._assume(frames)

    def _check_ready(self, near_limits: bool = True) -> PiperState:
        """SafetyError unless it is safe to command the arm now; returns the state checked.
        near_limits=False (a MOVE J from the rest pose) allows joints at their limits."""
        if self.hold_reason:
            raise SafetyError(f"holding ({self.hold_reason})")
        st, now = self.state(), time.monotonic()
        ages, s = st.ages(now), st.status
        if st.bus_error:
            raise SafetyError(st.bus_error)
        for key in ("status", "ee_pose", "joints"):
            if ages[key] > self.limits.feedback_timeout_s:
                raise SafetyError(f"{key} feedback is stale ({ages[key]:.2f} s): check the cable")
        trouble = joint_trouble(st, self.limits, near_limits and not self.dry_run)
        if trouble and not (self.dry_run and "turns" in trouble):  # assumed joints jump
            raise SafetyError(trouble)
        if s.ctrl_mode not in (CTRL_STANDBY, CTRL_CAN):
            raise SafetyError(f"the arm is under {_name(CTRL_MODE_NAMES, s.ctrl_mode)} control, "
                              "deaf to CAN (teach-input: `cansend can0 470#FC00000000000000`)")
        if now - st.arrived.get("foreign", -math.inf) < FOREIGN_COMMAND_WINDOW_S:
            raise SafetyError("another node sends motion commands on this bus: stop it")
        if fault(st):
            raise SafetyError(f"{fault(st)} (README: Stopping)")
        drivers_on = ages["drivers"] <= DRIVER_INFO_TIMEOUT_S and st.drivers_enabled()
        if not (drivers_on or self.dry_run):
            raise SafetyError("the drivers are not all reported enabled: enable() first")
        return st

    def _confirm(self, frame: Frame, period_s: float, timeout_s: float, done) -> bool:
        """Send frame every period_s until done(state, t0) holds, t0 the first send (a dry run
        confirms at once); False after timeout_s."""
        t0 = time.monotonic()
        while time.monotonic() - t0 <= timeout_s:
            self._send_group([frame])
            time.sleep(period_s)
            if self.dry_run or done(self.state(), t0):
                return True
        return False

    def enable(self, timeout_s: float = 5.0) -> None:
        """0x471 07 02 every 10 ms (as the SDK's EnablePiper) until all six drivers report enabled
        in frames newer than the first. The gripper is left alone: it may hold something."""
        def done(st, t0):
            return st.ages(t0)["drivers"] < 0 and st.drivers_enabled()
        if not self._confirm(encode_enable(), 0.01, timeout_s, done):
            raise PiperError(f"the drivers did not report enabled within {timeout_s} s: check the "
                             "stop button, the 24 V supply and `python piper.py status`")

    def enter_can_control(self, speed_pct: float = 30.0, timeout_s: float = 1.0,
                          move_mode: int = MOVE_P) -> None:
        """0x151 CAN control in MOVE P (or MOVE J), re-sent every 50 ms until 0x2A1 confirms."""
        def done(st, t0):
            mode = (st.status.ctrl_mode, st.status.mode_feed)
            return st.ages(t0)["status"] < 0 and mode == (CTRL_CAN, move_mode)
        self._check_ready(near_limits=move_mode == MOVE_P)
        frame = encode_mode(speed_pct, move_mode)
        name = "MOVE J" if move_mode == MOVE_J else "MOVE P"
        if not self._confirm(frame, 0.05, timeout_s, done):
            raise PiperError(f"the arm did not confirm CAN control in {name} within {timeout_s} s "
                             f"(it reports {self.state().status.describe()}): check the teach "
                             "pendant and `python piper.py status`")
        self._speed_pct, self._move_mode = frame.data[2], move_mode

    def _wait_period(self, period_s: float) -> None:
        """No command sooner than period_s after the last (so a per-step cap is a speed cap)."""
        period_s = max(period_s, MIN_COMMAND_PERIOD_S)
        time.sleep(max(0.0, self._last_command_t + period_s - time.monotonic()))

    def move_to_pose(self, pose, gripper_m: float | None = None,
                     period_s: float = MIN_COMMAND_PERIOD_S) -> np.ndarray:
        """Target the fingertip pose (base frame: xyz m, flange rx ry rz rad) and optionally a
        gripper opening (m), no sooner than period_s after the last target. Returns the pose
        sent, after every check and limit_target."""
        self._wait_period(period_s)
        with self._send_lock:
            if self._move_mode != MOVE_P:
                raise PiperError("move_to_pose needs MOVE P: enter_can_control() first")
            st = self._check_ready()
            target, notes = limit_target(pose, self.tip(st), self._target, self.limits)
            frames = [encode_mode(self._speed_pct),
                      *encode_end_pose(tip_to_flange(target, self.limits.tool_m))]
            if gripper_m is not None:
                width = min(max(gripper_m, 0.0), GRIPPER_OPEN_M)
                frames.append(encode_gripper(width, self.limits.gripper_effort_nm))
            if notes:
                self.clipped, self.last_clip = self.clipped + 1, "; ".join(notes)
                level = logging.INFO if self.clipped == 1 else logging.DEBUG
                log.log(level, "piper: clipped: %s", self.last_clip)
            self._command(frames, target)
        return target

    def move_joints(self, q, period_s: float = 0.05) -> None:
        """MOVE J to joints q (rad, within JOINT_LIMITS_RAD): 0x151 MOVE J and 0x155-0x157, no
        sooner than period_s after the last; the arm's planner moves every joint at once."""
        self._wait_period(period_s)
        with self._send_lock:
            if self._move_mode != MOVE_J:
                raise PiperError("move_joints needs MOVE J: enter_can_control(move_mode=MOVE_J)")
            self._check_ready(near_limits=False)
            frames = [encode_mode(self._speed_pct, MOVE_J), *encode_joints(q, ID_JOINT_CTRL)]
            self._command(frames, np.asarray(q, float))

    def _command(self, frames: list[Frame], target: np.ndarray) -> None:
        try:
            self._send_group(frames)
        finally:  # even if Ctrl-C follows the (whole) group, the watchdog must know of it
            self._last_command_t, self._target = time.monotonic(), target

    def _hold(self, reason: str) -> None:
        """Take no more targets; with fresh feedback, target the measured pose (or, in MOVE J, the
        measured joints) so the arm stops there (the one target that skips limit_target: it is
        where the arm already is); with stale feedback send nothing, blind."""
        with self._send_lock:
            if self.hold_reason:
                return
            self.hold_reason = reason
            log.warning("piper: holding: %s", reason)
            st = self.state()
            ages = st.ages(time.monotonic())
            fresh = max(ages["status"], ages["ee_pose"]) <= self.limits.feedback_timeout_s
            if fresh and self._target is not None and not st.status.arm_status:
                try:
                    self._send_group(self._hold_group(st))
                except Exception as e:
                    log.error("piper: could not send the hold target: %s", e)

    def _hold_group(self, st: PiperState) -> list[Frame]:
        if self._move_mode == MOVE_P:
            return [encode_mode(self._speed_pct), *encode_end_pose(st.ee_pose)]
        q = np.clip(st.joints, *np.transpose(JOINT_LIMITS_RAD))  # J2, J3 rest a hair beyond theirs
        return [encode_mode(self._speed_pct, MOVE_J), *encode_joints(q, ID_JOINT_CTRL)]

    def _watchdog(self) -> None:
        """Once moving, hold on whatever move_to_pose would refuse, and on a stalled policy."""
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            if self._target is None or self.hold_reason:  # not moving yet, or holding
                continue
            try:
                self._check_ready(near_limits=self._move_mode == MOVE_P)
                idle = time.monotonic() - self._last_command_t
                if idle > self.limits.policy_timeout_s:
                    self._hold(f"watchdog: no command for {idle:.2f} s (policy stalled?)")
            except Exception as e:  # a refusal, or a bug: the watchdog must outlive it
                self._hold(f"watchdog: {e}")

    def stop(self) -> None:
        """Hold: the measured pose becomes the target (motors stay on); moves are refused."""
        self._hold("stop() called")

    def close(self) -> None:
        """Stop the threads and close the transport. Never disables: the motors stay on."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=1.0)
        self.transport.close()


def format_state(st: PiperState, tool_m: float = TOOL_M) -> str:
    """The decoded feedback, as `python piper.py status` prints it (mm and deg)."""
    mm_deg = np.r_[1e3, 1e3, 1e3, np.degrees([1, 1, 1])]
    tip = tip_to_flange(st.ee_pose, -tool_m)
    return "\n".join([f"arm:     {st.status.describe()}",
                      f"joints:  {np.round(np.degrees(st.joints), 2).tolist()} deg",
                      f"flange:  x y z rx ry rz {np.round(st.ee_pose * mm_deg, 1).tolist()}",
                      f"tip:     x y z rx ry rz {np.round(tip * mm_deg, 1).tolist()}",
                      f"gripper: {st.gripper}", *(f"driver:  {m}" for m in st.drivers),
                      f"frames:  {dict(st.counts)}"])


# =================================================================================================
# 6. Cameras, policy glue, the control loop
# =================================================================================================
class Camera:
    """read() -> (H, W, 3) uint8 RGB from a V4L2 / OpenCV capture, its mode set and checked:
    width x height, FOURCC, a one-frame buffer (the default ~4 frames add ~100 ms of lag).
    Camera(None) gives black frames, for dry runs; frozen_after repeats of one frame raise."""

    def __init__(self, source: str | None, width: int = 640, height: int = 480,
                 fourcc: str = "MJPG", frozen_after: int = 20):
        self.name, self.shape, self._cap = source, (height, width, 3), None
        self.frozen_after, self._last, self._repeats = frozen_after, None, 0
        if source is None:
            return
        try:
            import cv2
        except ImportError as e:
            raise PiperError("OpenCV is not installed: `pip install opencv-python`") from e
        self._cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self._cap.isOpened():
            raise PiperError(f"cannot open camera {source!r}: check `v4l2-ctl --list-devices`")
        self._cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if self._cap.get(cv2.CAP_PROP_BUFFERSIZE) != 1:
            log.warning("piper: camera %s keeps its own frame queue (lag up to ~100 ms)", source)
        ok, bgr = self._cap.read()
        if not ok or bgr is None:  # /dev/video1, /dev/video3 ... are often metadata nodes
            raise PiperError(f"camera {source!r} delivers no frames (a metadata node? "
                             "`v4l2-ctl --list-devices` lists each camera's capture node first)")
        if bgr.shape != self.shape:
            raise PiperError(f"camera {source!r} gives {bgr.shape[1]}x{bgr.shape[0]}, not {width}x"
                             f"{height} {fourcc}: see `v4l2-ctl -d {source} --list-formats-ext`")

    def read(self) -> np.ndarray:
        if self._cap is None:
            return np.zeros(self.shape, np.uint8)
        ok, bgr = self._cap.read()
        if not ok:
            raise PiperError(f"camera {self.name!r} stopped delivering frames")
        same = self._last is not None and np.array_equal(bgr, self._last)
        self._last, self._repeats = bgr, self._repeats + 1 if same else 0
        if self._repeats >= self.frozen_after:  # a live sensor's noise changes every frame
            raise SafetyError(f"camera {self.name!r} repeated one frame {self._repeats} times: "
                              "frozen (a loose cable, a stalled driver?)")
        return np.ascontiguousarray(bgr[..., ::-1])  # OpenCV is BGR; the policy wants RGB

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


def square_resize(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) uint8: centre square crop, nearest-neighbour resize."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise PiperError(f"camera frame must be (H, W, 3), got {img.shape}")
    h, w = img.shape[:2]
    s = min(h, w)
    idx = ((np.arange(size) + 0.5) * s / size).astype(int)  # centre of each output pixel
    return np.ascontiguousarray(img[(h - s) // 2 + idx][:, (w - s) // 2 + idx]).astype(np.uint8)


def load_policy(ckpt: str, device: str = "cpu"):
    """acvla.load_policy(ckpt, device): .image_size, .control_hz, .act(obs, instruction) -> (7,)."""
    if ckpt == "demo":
        return DemoPolicy()
    try:
        import acvla  # lazily: status, ready and estop need no torch
    except ImportError as e:
        raise PiperError(f"cannot import acvla.py ({e}): run from the repository root") from e
    if not hasattr(acvla, "load_policy"):
        raise PiperError("acvla.py has no load_policy(ckpt, device): update your checkout")
    return acvla.load_policy(ckpt, device=device)


class DemoPolicy:
    """--ckpt demo: a 1 cm circle in the table plane, 40 steps a turn, open, then closed."""
    image_size, control_hz, k = 64, 20, 0  # k: steps taken

    def act(self, obs: dict, instruction: str) -> np.ndarray:
        a0, a1 = 2 * math.pi * self.k / 40, 2 * math.pi * (self.k + 1) / 40
        grip = -1.0 if self.k % 40 < 20 else 1.0
        self.k += 1
        dx, dy = 0.01 * (math.cos(a1) - math.cos(a0)), 0.01 * (math.sin(a1) - math.sin(a0))
        return np.array([dx, dy, 0, 0, 0, 0, grip], np.float32)


def step_target(target, action, rate_hz: float, max_speed_m_s: float, max_rot_speed: float,
                free_rotation: bool) -> tuple[np.ndarray, float]:
    """Held target (6,) + action (7,) -> (next held target, gripper opening m), as the simulator's
    step: target += delta, at most max_speed / rate (m) and max_rot_speed / rate (rad, per angle;
    none unless free_rotation: the demos keep the gripper down); grip > 0 closes, else opens."""
    a = np.asarray(action, dtype=float).reshape(-1)
    if a.shape != (7,) or not np.all(np.isfinite(a)):
        raise SafetyError(f"the policy returned {a.tolist()}, not 7 finite numbers")
    cap = max_speed_m_s / rate_hz
    d = a[:3] * min(1.0, cap / max(float(np.linalg.norm(a[:3])), 1e-12))
    rot = np.clip(a[3:6], -max_rot_speed / rate_hz, max_rot_speed / rate_hz) * free_rotation
    return np.r_[target[:3] + d, wrap_angle(target[3:] + rot)], 0.0 if a[6] > 0 else GRIPPER_OPEN_M


@dataclass
class RunConfig:
    """How the loop maps the policy onto the arm (validated by the CLI)."""
    world_yaw_rad: float = math.pi / 2  # rotation about z from the world frame to the base frame
    world_origin_m: tuple = (0.35, 0.0, 0.0)  # the world origin in the base frame (z = table top)
    ready_w: tuple = SIM_HOME_W  # fingertip ready point, world frame, gripper pointing down
    rate_hz: float = 20.0  # steps per second: the checkpoint's control rate
    max_speed_m_s: float = 0.15  # fingertip speed cap (the demos cruise at 0.3-0.4 m/s)
    max_rot_speed: float = 0.5  # rad/s, with free_rotation
    free_rotation: bool = False  # apply the policy's rotation outputs (noise for demos without)
    speed_pct: float = 30.0  # the PIPER's own speed percent in MOVE P


def ready_pose_b(cfg: RunConfig) -> np.ndarray:
    origin = np.asarray(cfg.world_origin_m)
    return world_to_base([*cfg.ready_w, 0.0, 0.0, 0.0], cfg.world_yaw_rad, origin)


def at_pose(arm: PiperArm, pose_b, tol_m: float = 0.005, tol_rad: float = 0.05) -> bool:
    d = arm.tip() - pose_b
    return bool(np.linalg.norm(d[:3]) <= tol_m and np.abs(wrap_angle(d[3:])).max() <= tol_rad)


def ready_joints(goal_b, limits: SafetyLimits) -> np.ndarray:
    """(6,) joints (rad) that put the fingertip at goal_b (base frame) clear of every joint
    limit by joint_margin; PiperError, with what to change, if there are none."""
    flange = tip_to_flange(goal_b, limits.tool_m)
    q, residual = inverse_kinematics(flange, READY_SEED)
    q = wrap_angle(q)
    where = f"the ready fingertip {np.round(np.asarray(goal_b[:3]) * 1e3).tolist()} mm (base)"
    if residual > 1e-4:
        raise PiperError(f"{where} is out of the arm's reach: move --ready or --world-xy")
    for j, ((lo, hi), v) in enumerate(zip(JOINT_LIMITS_RAD, q)):
        if not lo + limits.joint_margin_rad <= v <= hi - limits.joint_margin_rad:
            raise PiperError(f"{where} needs J{j + 1} = {math.degrees(v):.0f} deg, too near its "
                             f"limit [{math.degrees(lo):.0f}, {math.degrees(hi):.0f}]: lower "
                             "--ready Z, or set the arm higher than the table (--table-z < 0)")
    return q


def check_joint_path(q0, q1, limits: SafetyLimits) -> None:
    """PiperError unless the fingertip and the flange stay above the box floor all along the
    joint-space line from q0 to q1 (the path of a MOVE J: every joint interpolated at once)."""
    for s in np.linspace(0.0, 1.0, 21):
        flange = forward_kinematics(np.asarray(q0) + s * np.subtract(q1, q0))
        low = min(flange[2], tip_to_flange(flange, -limits.tool_m)[2])
        if low < limits.box_min_m[2]:
            raise PiperError(f"the joint-space move to the ready pose would dip to z = {low:.3f} m,"
                             " below the box: jog the arm up (teach mode) and retry")


def go_ready(arm: PiperArm, cfg: RunConfig, speed_m_s: float = 0.05, timeout_s: float = 30.0,
             echo=print) -> None:
    """From the rest pose (or wherever a straight line cannot start: the wrist in the keep-out,
    the tool off vertical, the tip outside the box) a MOVE J at READY_JOINT_PCT % to the ready
    joints, its path checked above the box floor. Then a straight line, every guard on, at
    speed_m_s (and speed_m_s / tool_m rad/s) to the ready pose, and a wait until the arm reports
    it there (5 mm, 3 deg) and at target. One far MOVE P target instead would leave the path to
    the arm's planner, unchecked against the box and the keep-out."""
    goal = ready_pose_b(cfg)
    if limit_target(goal, goal, None, arm.limits)[1]:  # (the keep-out raises)
        raise PiperError(f"the ready point {np.round(goal[:3], 3).tolist()} m is outside the box")
    q_goal, deadline = ready_joints(goal, arm.limits), time.monotonic() + timeout_s
    arm.enable()
    try:  # can a straight fingertip line start here (near the box, tool down, wrist out)?
        limit_target(arm.tip(), arm.tip(), None, arm.limits)
        move_j = False
    except SafetyError:
        move_j = True
    if move_j:
        check_joint_path(arm.state().joints, q_goal, arm.limits)
        arm.enter_can_control(READY_JOINT_PCT, move_mode=MOVE_J)
        echo(f"ready: MOVE J to {np.round(np.degrees(q_goal), 1).tolist()} deg "
             f"at {READY_JOINT_PCT} %")
        while True:
            arm.move_joints(q_goal)  # streamed at 20 Hz, as the SDK's demos do: feeds the watchdog
            st = arm.state()
            there = np.abs(st.joints - q_goal).max() < 0.01 and not st.status.motion_status
            if arm.dry_run or there:
                break
            if time.monotonic() > deadline:
                raise PiperError(f"the arm did not reach the ready joints within {timeout_s} s")
    arm.enter_can_control(cfg.speed_pct)
    target = arm.tip()
    echo(f"ready: {np.linalg.norm(goal[:3] - target[:3]) * 1e3:.0f} mm to go at {speed_m_s} m/s")
    while True:
        delta = np.r_[goal[:3] - target[:3], wrap_angle(goal[3:] - target[3:])]
        there = not arm.dry_run and at_pose(arm, goal) and arm.state().status.motion_status == 0
        if np.abs(delta).max() < 1e-9 and (arm.dry_run or there):
            break
        if time.monotonic() > deadline:
            raise PiperError(f"the arm did not reach the ready pose within {timeout_s} s")
        rot_speed = speed_m_s / max(arm.limits.tool_m, 0.05)
        target = step_target(target, [*delta, 0.0], 20.0, speed_m_s, rot_speed, True)[0]
        arm.move_to_pose(target, period_s=0.05)  # 20 Hz; once there, it feeds the watchdog
    echo(f"ready: fingertip at {np.round(goal[:3] * 1e3, 1).tolist()} mm (base frame), "
         + ("not confirmed: a dry run moves nothing" if arm.dry_run else "confirmed"))


def run_policy(arm: PiperArm, policy, instruction: str, third_cam, wrist_cam, cfg: RunConfig,
               max_steps: int | None = None, echo=print) -> int:
    """From the ready pose, at cfg.rate_hz: observe, act, step the held target, send it. Returns
    the steps done; any exit (the end, an error, Ctrl-C) holds the arm; it stays enabled."""
    origin, yaw, size = np.asarray(cfg.world_origin_m), cfg.world_yaw_rad, int(policy.image_size)
    if not arm.dry_run and not at_pose(arm, ready_pose_b(cfg)):
        raise PiperError("the arm is not at the ready pose: run `python piper.py ready` first")
    arm.enable()
    arm.enter_can_control(cfg.speed_pct)
    target_w = base_to_world(arm.tip(), yaw, origin)  # the held target starts at the measured pose
    period, step, next_t = 1.0 / cfg.rate_hz, 0, time.monotonic()
    try:
        while max_steps is None or step < max_steps:
            st = arm.state()
            obs = {"third": square_resize(third_cam.read(), size),
                   "wrist": square_resize(wrist_cam.read(), size),
                   "ee_pose": base_to_world(arm.tip(st), yaw, origin).astype(np.float32),
                   "gripper": np.float32(st.gripper.width_m if st.gripper else 0.0)}
            target_w, width = step_target(target_w, policy.act(obs, instruction), cfg.rate_hz,
                                          cfg.max_speed_m_s, cfg.max_rot_speed, cfg.free_rotation)
            # period_s: a late step never follows its predecessor sooner than a period (speed cap)
            sent = arm.move_to_pose(world_to_base(target_w, yaw, origin), width, period_s=period)
            target_w = np.r_[base_to_world(sent, yaw, origin)[:3], target_w[3:]]  # a clip sticks
            step += 1
            if step == 1 or step % max(1, round(cfg.rate_hz)) == 0:
                clip = f" (last: {arm.last_clip})" if arm.clipped else ""
                echo(f"step {step:5d}  tip {np.round(sent[:3] * 1e3, 1).tolist()} mm  gripper "
                     f"{width * 1e3:.0f} mm  clipped {arm.clipped}{clip}")
            next_t = max(next_t + period, time.monotonic())  # late: do not catch up
            time.sleep(max(0.0, next_t - time.monotonic()))
    finally:
        arm.stop()
    return step


# =================================================================================================
# 7. CLI: status, ready, run, estop
# =================================================================================================
def open_bus(args):
    """The python-can bus the flags name; a dry run opens none (and so needs no arm)."""
    if args.dry_run:
        return NoBus()
    return PythonCanBus(args.interface, args.channel)


def limits_and_config(args) -> tuple[SafetyLimits, RunConfig | None]:
    """Flags -> validated limits and run config; a real move needs a box above the table."""
    if args.command == "status":
        return SafetyLimits(tool_m=args.tool_m), None
    if not (args.dry_run or args.workspace):
        raise PiperError("a real run needs --workspace XMIN XMAX YMIN YMAX ZMIN ZMAX (base, m)")
    box = args.workspace or SIM_BOX_B
    if box[4] < args.table_z:
        raise PiperError(f"--workspace ZMIN {box[4]} is below the table plane (--table-z)")
    speed, rot = getattr(args, "max_speed", args.ready_speed), getattr(args, "max_rot_speed", 0)
    rate = joint_rate_bound(speed, rot * getattr(args, "free_rotation", False), args.keepout_m)
    limits = SafetyLimits(box[0::2], box[1::2], tool_m=args.tool_m, keepout_m=args.keepout_m,
                          max_tilt_rad=math.radians(args.max_tilt_deg), max_joint_rate=rate,
                          policy_timeout_s=args.policy_timeout,
                          gripper_effort_nm=args.gripper_effort)
    cfg = RunConfig(math.radians(args.world_yaw_deg), (*args.world_xy, args.table_z),
                    tuple(args.ready), speed_pct=args.speed)
    return limits, cfg


def _with_arm(args, body) -> int:
    """Open the bus and a PiperArm, run body(arm, cfg), close everything; Ctrl-C or SIGTERM holds
    the arm and returns 130."""
    limits, cfg = limits_and_config(args)
    arm = PiperArm(open_bus(args), limits, dry_run=args.dry_run)
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # `kill PID` holds too
    try:
        arm.connect(timeout_s=args.timeout)
        return body(arm, cfg) or 0
    except KeyboardInterrupt:
        arm.stop()
        print("interrupted: the arm holds its pose, motors on.")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        arm.close()


def cmd_status(args) -> int:
    def body(arm, cfg):
        deadline = time.monotonic() + DRIVER_INFO_TIMEOUT_S  # the slow driver frames may lag
        while None in arm.state().drivers and time.monotonic() < deadline:
            time.sleep(0.01)
        print(f"PIPER on {arm.transport.name}\n{format_state(arm.state(), args.tool_m)}")
    return _with_arm(args, body)


def cmd_ready(args) -> int:
    def body(arm, cfg):
        try:
            go_ready(arm, cfg, speed_m_s=args.ready_speed)
        finally:
            arm.stop()
    return _with_arm(args, body)


def cmd_run(args) -> int:
    if args.steps < 0:
        raise PiperError(f"--steps must be >= 0 (0: until Ctrl-C), got {args.steps}")
    if not (0 < args.max_speed <= 0.5 and 0 < args.max_rot_speed <= 2.0):
        raise PiperError("--max-speed must be in (0, 0.5] m/s and --max-rot-speed in (0, 2] rad/s")
    limits_and_config(args)  # the box and frame flags first, before a checkpoint or camera opens
    policy = load_policy(args.ckpt, args.device)  # before touching the arm: a bad one fails fast
    trained_hz = getattr(policy, "control_hz", 20)
    rate = float(trained_hz if args.rate is None else args.rate)
    if not 0 < rate <= 50:
        raise PiperError(f"--rate must be in (0, 50] Hz, got {rate:g} (trained: {trained_hz} Hz)")
    if rate != trained_hz:
        log.warning("piper: --rate %g Hz is not the %g Hz the policy was trained at: its steps "
                    "will come faster or slower than in training", rate, trained_hz)
    cams = []
    for flag, src in (("--third-cam", args.third_cam), ("--wrist-cam", args.wrist_cam)):
        if src is None and not args.dry_run:
            raise PiperError(f"a real run needs {flag} (`v4l2-ctl --list-devices`)")
        cams.append(Camera(src, args.cam_width, args.cam_height, args.cam_format,
                           frozen_after=args.cam_frozen))

    def body(arm, cfg):
        cfg.rate_hz, cfg.max_speed_m_s, cfg.max_rot_speed = rate, args.max_speed, args.max_rot_speed
        cfg.free_rotation = args.free_rotation
        dry = " (dry run: frames are printed, not sent)" if args.dry_run else ""
        if arm.dry_run:  # no arm: start where `ready` would leave it
            go_ready(arm, cfg, speed_m_s=args.ready_speed)
        print(f"PIPER on {arm.transport.name}{dry}; {rate:g} Hz, tip <= {args.max_speed} m/s, "
              f"box {arm.limits.box_min_m}..{arm.limits.box_max_m} m.\nStop: Ctrl-C here or "
              f"`kill -INT {os.getpid()}` (holds); `piper.py estop` on socketcan (the arm sinks).")
        steps = run_policy(arm, policy, args.instruction, cams[0], cams[1], cfg,
                           max_steps=args.steps or None)
        print(f"done after {steps} steps; the arm holds its pose, motors on.")
    try:
        return _with_arm(args, body)
    finally:
        for cam in cams:
            cam.close()


def cmd_estop(args) -> int:
    if args.dry_run:
        print(f"dry-run  {encode_estop()}")
        return 0
    transport = open_bus(args)
    try:
        transport.send(encode_estop())
        print(f"sent quick stop {encode_estop()} on {transport.name}: the arm SINKS slowly, "
              "support it (README: Stopping).")
    finally:
        transport.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piper.py", description=__doc__.split("\n")[0],
                                     epilog="Try --dry-run first: no arm needed, nothing sent.")
    sub = parser.add_subparsers(dest="command", required=True)
    F = float
    common = [("--interface", str, "socketcan", "python-can interface: socketcan, slcan, pcan, "
                                                "kvaser, ... (`pip install python-can`)"),
              ("--channel", str, "can0", "python-can channel: can0, /dev/ttyACM0, PCAN_USBBUS1..."),
              ("--timeout", F, 2.0, "s to wait for feedback"),
              ("--tool-m", F, TOOL_M, "flange -> fingertip point along the flange z axis, m")]
    arm = [("--table-z", F, 0.0, "table top in the base frame, m (0: the arm stands on it); the "
                                 "box may not reach below it; the world frame's z = 0"),
           ("--world-yaw-deg", F, 90.0, "rotation about z from the world frame to the base, deg"),
           ("--keepout-m", F, 0.12, "keep the wrist centre this far from the base axis, m"),
           ("--max-tilt-deg", F, 30.0, "keep the tool axis this close to straight down, deg"),
           ("--speed", F, 30.0, "PIPER speed percent in MOVE P, 0..100"),
           ("--policy-timeout", F, 1.0, "watchdog: hold if no command for this long, s"),
           ("--gripper-effort", F, 1.0, "gripper effort limit, N*m (0..5)"),
           ("--ready-speed", F, 0.05, "fingertip speed of the move to the ready pose, m/s")]
    run = [("--device", str, "cpu", "torch device for the policy"),
           ("--instruction", str, "", "the language instruction given to the policy"),
           ("--rate", F, None, "control rate, Hz (default: the checkpoint's, 20)"),
           ("--steps", int, 0, "stop after this many steps (0: until Ctrl-C)"),
           ("--max-speed", F, 0.15, "fingertip speed cap, m/s, at any --rate"),
           ("--max-rot-speed", F, 0.5, "rotation speed cap with --free-rotation, rad/s"),
           ("--third-cam", str, None, "third-person camera: index or path (needed on the arm)"),
           ("--wrist-cam", str, None, "wrist camera: index or path (needed on the arm)"),
           ("--cam-width", int, 640, "camera frame width, pixels"),
           ("--cam-height", int, 480, "camera frame height, pixels"),
           ("--cam-format", str, "MJPG", "camera FOURCC, e.g. MJPG or YUYV"),
           ("--cam-frozen", int, 20, "hold when a camera repeats one frame this many times")]
    for name, func, text, flags in (
            ("status", cmd_status, "print the decoded feedback once", common),
            ("ready", cmd_ready, "move slowly to the ready pose and confirm it", common + arm),
            ("run", cmd_run, "run a trained policy from the ready pose", common + arm + run),
            ("estop", cmd_estop, "quick stop (0x150 01): the arm sinks, it does not hold", common)):
        p = sub.add_parser(name, help=text, description=text)
        p.set_defaults(func=func)
        p.add_argument("--dry-run", action="store_true",
                       help="open no bus: print the frames, send nothing, assume the arm follows")
        for flag, kind, default, help_text in flags:
            p.add_argument(flag, type=kind, default=default, help=help_text)
        if flags is common:
            continue
        p.add_argument("--workspace", type=F, nargs=6, metavar=("XMIN", "XMAX", "YMIN", "YMAX",
                                                                 "ZMIN", "ZMAX"),
                       help=f"fingertip box, base frame, m; needed on the arm (else {SIM_BOX_B})")
        p.add_argument("--world-xy", type=F, nargs=2, default=(0.35, 0.0), metavar=("X", "Y"),
                       help="the world origin (the simulator's table centre) in the base frame, m")
        p.add_argument("--ready", type=F, nargs=3, default=SIM_HOME_W, metavar=("X", "Y", "Z"),
                       help="ready fingertip point, world frame, m, gripper down (default: the "
                            "demos' start)")
        if name == "run":
            p.add_argument("--ckpt", required=True,
                           help="checkpoint for acvla.load_policy, or 'demo' (a 1 cm circle)")
            p.add_argument("--free-rotation", action="store_true",
                           help="apply the policy's rotations (default: keep the ready one)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        return args.func(args)
    except (PiperError, OSError) as e:  # a bus error included: the arm holds, one line
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
