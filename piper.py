"""piper.py: drive a real AgileX PIPER arm over CAN with a trained AC-VLA policy, safely.

The paper's real-world results (Sec. 4.4, "Evaluation on Real-World Scene") run on a 6-DoF PIPER arm
with a wrist camera and a third-person camera. This file runs a policy trained in this repository on
your own PIPER with nothing but the standard library and numpy: no vendor SDK, no ROS. Everything
about the wire format comes from AgileX's official SDK (piper_sdk 0.6.2, protocol "V2", firmware
>= V1.5-2) and its upstream docs; where those contradict each other the comment says which reading
this file follows.

Try it without hardware first (CPU only, a few seconds each):

    python piper.py status --sim                                  # a simulated PIPER on an in-memory bus
    python piper.py run --sim --ckpt demo --steps 40              # the control loop, built-in demo policy
    python piper.py run --sim --ckpt demo --steps 3 --dry-run     # print the frames instead of sending

Then on the arm (bring the CAN interface up once per boot; the PIPER talks at 1 Mbit/s):

    sudo ip link set can0 up type can bitrate 1000000
    python piper.py status --can can0                             # decoded feedback, printed once
    python piper.py run --can can0 --ckpt CKPT --instruction "put the banana on the plate" --dry-run
    python piper.py run --can can0 --ckpt CKPT --instruction "put the banana on the plate"
    python piper.py run --slcan /dev/ttyACM0 --ckpt CKPT --instruction "..."   # serial (slcan) adapter
    python piper.py estop --can can0                              # quick stop (0x150 01)

Tests: python -m pytest -q test_acvla.py -k piper

The pipeline, one control step (default 10 Hz):

    cameras (third, wrist) + feedback (ee_pose, gripper)
        -> policy.act(obs, instruction) -> action (7,) = [dx dy dz (m), drx dry drz (rad), g (-1 open .. +1 close)]
        -> action_to_targets: pose = measured pose + delta, gripper width = 0.07 m * (1 - g) / 2
        -> limit_pose_target: clip into the workspace box, then to max_step_m / max_step_rad from the measured pose
        -> PiperArm refuses if: disabled, error state, teach-input (master) arm, stale feedback, watchdog hold
        -> rate limit -> one frame group, never cut by Ctrl-C: 0x151 (mode), 0x152-0x154 (pose), 0x159 (gripper)

Units everywhere: metres, radians, N*m, seconds (time.monotonic()). The wire uses 0.001 mm,
0.001 degree and 0.001 N*m in big-endian int32/int16 fields; the codec converts, with explicit
rounding, and an out-of-range value is an error, never a silent wrap.

Pose convention: the pose is the J6 flange in the base frame, (x, y, z, rx, ry, rz) with
R = Rz(rz) @ Ry(ry) @ Rx(rx) (fixed-axis XYZ, as the SDK). The PIPER's rest pose (all joints 0) is
x 56.1 mm, z 213.3 mm, ry 85 deg: close to the Euler singularity at ry = 90 deg, where rx and rz
trade places. That is why steps are measured on the delta we add, not between two readings.

Power notes that the SDK documents and this file respects: disabling (0x471 07 01) and resetting
(0x150 02) remove motor power at once, so the arm falls. Neither ever happens implicitly here: a
stop, a watchdog trip or Ctrl-C all *hold* the measured pose with the motors on.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import errno
import json
import logging
import math
import os
import queue
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, Sequence

import numpy as np

log = logging.getLogger("piper")


# =================================================================================================
# 1. Constants and limits
# =================================================================================================

PIPER_BITRATE = 1_000_000  # bit/s, classic CAN (no FD), 11-bit IDs, DLC always 8, big-endian fields

# --- CAN IDs, host -> arm (protocol V2, un-shifted; see 0x470 for the ID offsets this file rejects)
ID_MOTION_CTRL_1 = 0x150  # B0: 0x01 quick stop, 0x02 "resume" (= reset: motors lose power)
ID_MODE = 0x151  # control mode, move mode, speed %, MIT flag
ID_END_POSE = (0x152, 0x153, 0x154)  # Cartesian target X,Y / Z,RX / RY,RZ
ID_JOINTS = (0x155, 0x156, 0x157)  # joint target J1,J2 / J3,J4 / J5,J6
ID_GRIPPER = 0x159  # gripper width, effort, enable / clear error
ID_MASTER_SLAVE = 0x470  # teach-input (master) vs motion-output (slave) arm, ID offsets
ID_ENABLE = 0x471  # motor enable / disable
# --- CAN IDs, arm -> host
ID_ARM_STATUS = 0x2A1
ID_END_POSE_FB = (0x2A2, 0x2A3, 0x2A4)  # same layout as 0x152-0x154
ID_JOINTS_FB = (0x2A5, 0x2A6, 0x2A7)  # same layout as 0x155-0x157
ID_GRIPPER_FB = 0x2A8
ID_MOTOR_HIGH_SPEED = tuple(range(0x251, 0x257))  # motor n = ID - 0x250: speed, current, position
ID_MOTOR_LOW_SPEED = tuple(range(0x261, 0x267))  # motor n = ID - 0x260: voltage, temps, enabled bit

# Only a commander sends these. Hearing one means a second commander shares the bus (a teach-input
# arm still cabled in, or another program), which would fight our targets.
COMMAND_IDS = frozenset(range(0x150, 0x160)) | {0x191, ID_MASTER_SLAVE, ID_ENABLE}
# The feedback block moved by a 0x470 offset (0x2Ax -> 0x2Bx / 0x2Cx); the SDK decodes none of it.
SHIFTED_FEEDBACK_IDS = frozenset(range(0x2B1, 0x2B9)) | frozenset(range(0x2C1, 0x2C9))

# --- 0x151 / 0x2A1 codes
CTRL_STANDBY, CTRL_CAN, CTRL_LINKAGE_TEACH_INPUT = 0x00, 0x01, 0x06
MOVE_P, MOVE_J, MOVE_L = 0x00, 0x01, 0x02  # point-to-point (Cartesian), joint, Cartesian straight line
MIT_OFF = 0x00  # 0x151 B3: position-velocity control (0xAD would be MIT / "high-follow")
ARM_NORMAL = 0x00
CTRL_MODE_NAMES = {0: "standby", 1: "CAN command control", 2: "teach", 3: "Ethernet", 4: "Wi-Fi",
                   5: "remote controller", 6: "linkage teach-input (master arm)", 7: "offline trajectory"}
MOVE_MODE_NAMES = {0: "MOVE P", 1: "MOVE J", 2: "MOVE L", 3: "MOVE C", 4: "MOVE M", 5: "MOVE CPV"}
ARM_STATUS_NAMES = {
    0x00: "normal", 0x01: "emergency stop", 0x02: "no IK solution", 0x03: "singularity",
    0x04: "target beyond limit", 0x05: "joint communication error", 0x06: "joint brake not released",
    0x07: "collision", 0x08: "over-speed while drag-teaching", 0x09: "joint status error",
    0x0A: "other error", 0x0B: "teach recording", 0x0C: "teach executing", 0x0D: "teach paused",
    0x0E: "main-board NTC over-temperature", 0x0F: "brake-resistor NTC over-temperature"}
GRIPPER_STATUS_BITS = ("low supply voltage", "motor over-temperature", "driver over-current",
                       "driver over-temperature", "sensor fault", "driver error", "driver enabled", "homed")
MOTOR_STATUS_BITS = ("low voltage", "motor over-temperature", "over-current", "driver over-temperature",
                     "collision protection tripped", "driver error", "driver enabled",
                     "stall protection tripped")
ENABLED_BIT = 1 << 6  # bit 6 of 0x2A8 B6 and of 0x261-0x266 B5: driver enabled

# --- SI <-> wire scales: wire = round(SI * scale)
M_TO_WIRE = 1e6  # metres -> 0.001 mm (positions, gripper width)
RAD_TO_WIRE = 180_000.0 / math.pi  # radians -> 0.001 degree (the SDK demos' x 57295.7795)
NM_TO_WIRE = 1000.0  # N*m -> 0.001 N*m (gripper effort)

# --- Largest |wire value| the codec accepts. The SDK drops feedback beyond the first four as
# "abnormal data", so a command beyond them is certainly a bug.
WIRE_MAX_POSITION = 1_000_000  # 0.001 mm -> 1 m (the PIPER reaches about 0.63 m)
WIRE_MAX_POSE_ANGLE = 361_000  # 0.001 deg -> 361 deg
WIRE_MAX_JOINT = 360_000  # 0.001 deg -> one turn (the SDK filter is a loose 3000 deg; no joint passes 170)
WIRE_MAX_GRIPPER = 150_000  # 0.001 mm -> 150 mm (the large gripper strokes 100 mm)
WIRE_MAX_EFFORT = 5_000  # 0.001 N*m -> 5 N*m (the SDK validates 0x159 effort to 0..5000)

# --- Mechanical limits documented in the SDK (piper_param_manager.py)
JOINT_LIMITS_RAD = ((-2.6179, 2.6179), (0.0, 3.14), (-2.967, 0.0),
                    (-1.745, 1.745), (-1.22, 1.22), (-2.09439, 2.09439))  # J1..J6, (low, high)
GRIPPER_OPEN_M = 0.07  # width of the standard (small) gripper fully open; the policy's -1
MAX_JOINT_SPEED_RAD_S = 3.0  # ceiling of 0x474
MOTOR_NM_PER_A = (1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844)  # SDK cal_effort, motors 1-6

# --- Timing
READ_POLL_S = 0.05  # the reader wakes this often even on a silent bus
WATCHDOG_PERIOD_S = 0.02  # the watchdog checks 50 times a second
ENABLE_RETRY_S = 0.01  # the SDK demo re-sends 0x471 every 10 ms until all drivers report enabled
DRIVER_INFO_TIMEOUT_S = 1.0  # 0x261-0x266 come slower than the rest (rate undocumented; ~40 Hz inferred)
FOREIGN_COMMAND_WINDOW_S = 1.0  # refuse to move this long after hearing another commander


class PiperError(Exception):
    """Anything piper.py refuses or cannot do; the message says what to check."""


class PiperConnectionError(PiperError):
    """The interface, port or adapter is missing, misconfigured or busy."""


class PiperTimeout(PiperError):
    """The arm did not answer (feedback, enable, disable) in time."""


class SafetyError(PiperError):
    """A command was refused by a safety check."""


class WireRangeError(PiperError, ValueError):
    """An SI value does not fit its wire field; raised instead of wrapping silently."""


class DecodeError(PiperError, ValueError):
    """A frame with a known ID is short or carries abnormal values."""


# =================================================================================================
# 2. Codec: pure functions between SI units and 8-byte frames
# =================================================================================================


class Frame(NamedTuple):
    """One classic CAN frame. str() gives cansend syntax: `cansend can0 151#0100320000000000`."""

    can_id: int
    """11-bit identifier, 0x000..0x7FF"""
    data: bytes
    """payload, up to 8 bytes (every PIPER frame carries 8)"""

    def __str__(self) -> str:
        return f"{self.can_id:03X}#{bytes(self.data).hex().upper()}"


def to_wire(value: float, scale: float, limit: int, what: str, low: int | None = None) -> int:
    """SI value -> wire integer: round(value * scale) (Python's round: nearest, ties to even), checked
    to lie in [low, limit] (low defaults to -limit). Raises WireRangeError, never wraps."""
    v = float(value)
    if not math.isfinite(v):
        raise WireRangeError(f"{what} = {value!r} is not a finite number")
    raw = round(v * scale)
    low = -limit if low is None else low
    if not low <= raw <= limit:
        raise WireRangeError(f"{what} = {v:.6g} is outside its wire range [{low / scale:.6g}, {limit / scale:.6g}]")
    return raw


def _from_wire(raw: int, scale: float, limit: int, what: str, frame_id: int) -> float:
    """Wire integer -> SI value; beyond the SDK's "abnormal data" threshold it is a DecodeError."""
    if abs(raw) > limit:
        raise DecodeError(f"0x{frame_id:03X}: {what} raw value {raw} is beyond the plausible {limit}")
    return raw / scale


def _six(values: Sequence[float], what: str) -> list[float]:
    v = [float(x) for x in np.asarray(values, dtype=float).reshape(-1)]
    if len(v) != 6:
        raise WireRangeError(f"{what} needs 6 values, got {len(v)}")
    return v


# --- host -> arm


def encode_mode(move_mode: int, speed_pct: float) -> Frame:
    """0x151: CAN command control in move mode MOVE_P / MOVE_J / MOVE_L at speed_pct (0..100 %).

    >>> str(encode_mode(MOVE_P, 50))
    '151#0100320000000000'
    """
    if move_mode not in (MOVE_P, MOVE_J, MOVE_L):
        raise WireRangeError(f"move_mode {move_mode!r} is not MOVE_P (0), MOVE_J (1) or MOVE_L (2); "
                             "MOVE C / M / CPV need extra frames this shim does not send")
    speed = to_wire(speed_pct, 1.0, 100, "speed_pct", low=0)
    # B3 = 0x00 position-velocity mode, B4 dwell 0, B5 installation 0x00 = "not set" (as every SDK call).
    return Frame(ID_MODE, bytes([CTRL_CAN, move_mode, speed, MIT_OFF, 0, 0, 0, 0]))


def _pose_frames(ids: Sequence[int], pose: Sequence[float]) -> list[Frame]:
    """Six pose values (x y z in m, rx ry rz in rad) -> three frames of two int32 each."""
    v = _six(pose, "pose")
    raw = [to_wire(v[i], M_TO_WIRE, WIRE_MAX_POSITION, name) for i, name in enumerate(("x", "y", "z"))]
    raw += [to_wire(v[3 + i], RAD_TO_WIRE, WIRE_MAX_POSE_ANGLE, name) for i, name in enumerate(("rx", "ry", "rz"))]
    return [Frame(ids[i], struct.pack(">ii", raw[2 * i], raw[2 * i + 1])) for i in range(3)]


def _joint_frames(ids: Sequence[int], q: Sequence[float]) -> list[Frame]:
    """Six joint angles (rad) -> three frames of two int32 (0.001 degree) each."""
    v = _six(q, "joints")
    raw = [to_wire(v[i], RAD_TO_WIRE, WIRE_MAX_JOINT, f"J{i + 1}") for i in range(6)]
    return [Frame(ids[i], struct.pack(">ii", raw[2 * i], raw[2 * i + 1])) for i in range(3)]


def encode_end_pose(x: float, y: float, z: float, rx: float, ry: float, rz: float) -> list[Frame]:
    """0x152-0x154: Cartesian target of the J6 flange (m, rad; R = Rz(rz) Ry(ry) Rx(rx)).
    Acted on only in MOVE P / MOVE L after 0x151; always send all three, in this order."""
    return _pose_frames(ID_END_POSE, (x, y, z, rx, ry, rz))


def encode_joints(q: Sequence[float]) -> list[Frame]:
    """0x155-0x157: joint target J1..J6 in rad (acted on only in MOVE J after 0x151)."""
    return _joint_frames(ID_JOINTS, q)


def encode_gripper(width_m: float, effort_nm: float, enable: bool = True, clear_error: bool = False) -> Frame:
    """0x159: gripper opening (m, 0 = closed) with an effort limit (N*m, 0..5).

    B6 code: 0x00 disable, 0x01 enable, 0x02 disable + clear error, 0x03 enable + clear error.
    The SDK's English byte table says 0.001 degree; its API and Chinese docs say 0.001 mm (used here).

    >>> str(encode_gripper(0.050, 1.0))
    '159#0000C35003E80100'
    """
    width = to_wire(width_m, M_TO_WIRE, WIRE_MAX_GRIPPER, "gripper width_m", low=0)
    effort = to_wire(effort_nm, NM_TO_WIRE, WIRE_MAX_EFFORT, "gripper effort_nm", low=0)
    code = (0x01 if enable else 0x00) | (0x02 if clear_error else 0x00)
    return Frame(ID_GRIPPER, struct.pack(">iHBB", width, effort, code, 0x00))  # B7 0xAE would set zero


def encode_enable(on: bool) -> Frame:
    """0x471: enable (07 02) or disable (07 01) all motors. Disabling removes power: the arm falls.

    Motor byte 7: the byte table calls it "gripper", the SDK's API and every SDK call use it as
    "all motors" (0xFF would be joints + gripper); this file sends 7, like the SDK.
    """
    return Frame(ID_ENABLE, bytes([0x07, 0x02 if on else 0x01, 0, 0, 0, 0, 0, 0]))


def encode_estop() -> Frame:
    """0x150 B0 = 0x01: quick stop. To move again the SDK needs a reset and two enables."""
    return Frame(ID_MOTION_CTRL_1, bytes([0x01, 0, 0, 0, 0, 0, 0, 0]))


def encode_reset() -> Frame:
    """0x150 B0 = 0x02, the SDK's "resume" and ResetPiper: clears errors, and the motors lose power at
    once, so THE ARM FALLS. Support it first. Also needed after teach, MIT or master/slave modes."""
    return Frame(ID_MOTION_CTRL_1, bytes([0x02, 0, 0, 0, 0, 0, 0, 0]))


def encode_master_slave(motion_output: bool = True) -> Frame:
    """0x470: make the arm a motion-output (slave, normal: 0xFC) or teach-input (master: 0xFA) arm,
    with no ID offsets. A policy needs a motion-output arm; a teach-input arm ignores commands."""
    return Frame(ID_MASTER_SLAVE, bytes([0xFC if motion_output else 0xFA, 0, 0, 0, 0, 0, 0, 0]))


# --- arm -> host (the simulated arm and the tests need these; a real arm produces them)


@dataclass(frozen=True)
class ArmStatus:
    """0x2A1: what the arm controller is doing."""

    ctrl_mode: int
    """0 standby, 1 CAN command control, 2 teach, ..., 6 linkage teach-input (master), 7 offline trajectory"""
    arm_status: int
    """0x00 normal; 0x01 e-stop, 0x07 collision, ... (ARM_STATUS_NAMES)"""
    mode_feed: int
    """current move mode: 0 MOVE P, 1 MOVE J, 2 MOVE L, 3 MOVE C, 4 MOVE M, 5 MOVE CPV"""
    teach_status: int
    """drag-teach state, the codes of 0x150 B2 (0 off)"""
    motion_status: int
    """0 at target, 1 not yet at target (the SDK's enum name for 1, "failed", is misleading)"""
    trajectory_num: int
    """index of the current offline-trajectory point"""
    err_code: int
    """u16: bits 8-13 = J1-J6 angle over limit, bits 0-5 = J1-J6 communication error"""

    @property
    def angle_limit_joints(self) -> list[int]:
        """Joints (1..6) that report their angle over the limit."""
        return [j + 1 for j in range(6) if self.err_code >> (8 + j) & 1]

    @property
    def comm_error_joints(self) -> list[int]:
        """Joints (1..6) that report a communication error."""
        return [j + 1 for j in range(6) if self.err_code >> j & 1]

    def describe(self) -> str:
        return (f"{CTRL_MODE_NAMES.get(self.ctrl_mode, f'ctrl_mode {self.ctrl_mode}')}, "
                f"{ARM_STATUS_NAMES.get(self.arm_status, f'arm_status 0x{self.arm_status:02X}')}, "
                f"{MOVE_MODE_NAMES.get(self.mode_feed, f'mode {self.mode_feed}')}, "
                f"{'at target' if self.motion_status == 0 else 'moving'}")


@dataclass(frozen=True)
class EndPosePart:
    """0x152-0x154 (command) or 0x2A2-0x2A4 (feedback): two of the six pose values."""

    first_axis: int
    """index of values[0] in (x, y, z, rx, ry, rz): 0, 2 or 4"""
    values: tuple[float, float]
    """metres for x/y/z, radians for rx/ry/rz"""
    feedback: bool
    """True for 0x2A2-0x2A4 (arm -> host), False for 0x152-0x154 (a command)"""


@dataclass(frozen=True)
class JointPart:
    """0x155-0x157 (command) or 0x2A5-0x2A7 (feedback): two of the six joint angles."""

    first_joint: int
    """index of values[0] in J1..J6: 0, 2 or 4"""
    values: tuple[float, float]
    """radians"""
    feedback: bool
    """True for 0x2A5-0x2A7 (arm -> host), False for 0x155-0x157 (a command)"""


@dataclass(frozen=True)
class ModeCommand:
    """0x151 as decoded (a teach-input arm sends it; so do we)."""

    ctrl_mode: int
    """0x01 CAN command control"""
    move_mode: int
    """MOVE_P, MOVE_J, MOVE_L, ..."""
    speed_pct: int
    """0..100"""
    mit_mode: int
    """0x00 position-velocity, 0xAD MIT / high-follow"""
    installation: int
    """0x00 not set, 0x01 upright, 0x02 / 0x03 side-mounted"""


@dataclass(frozen=True)
class MotionCtrl1:
    """0x150 as decoded."""

    emergency_stop: int
    """0x00 no-op, 0x01 quick stop, 0x02 resume (= reset, motors lose power)"""
    trajectory: int
    """trajectory command (0 off)"""
    drag_teach: int
    """drag-teach command (0 off)"""


@dataclass(frozen=True)
class GripperCommand:
    """0x159 as decoded."""

    width_m: float
    """target opening, metres"""
    effort_nm: float
    """effort limit, N*m"""
    enable: bool
    """B6 bit 0"""
    clear_error: bool
    """B6 bit 1"""
    set_zero: bool
    """B7 == 0xAE: take the current position as zero"""


@dataclass(frozen=True)
class EnableCommand:
    """0x471 as decoded."""

    motor: int
    """1..6 one joint, 7 all (as the SDK uses it), 0xFF all + gripper"""
    enable: bool
    """True for 0x02 (enable), False for 0x01 (disable)"""


@dataclass(frozen=True)
class MasterSlaveConfig:
    """0x470 as decoded."""

    role: int
    """0xFA teach-input (master), 0xFC motion-output (slave), 0x00 no-op"""
    feedback_offset: int
    """0x00, 0x10 (0x2Ax -> 0x2Bx) or 0x20 (-> 0x2Cx)"""
    ctrl_offset: int
    """0x00, 0x10 (0x15x -> 0x16x) or 0x20 (-> 0x17x)"""
    target_offset: int
    """offset of the target IDs a master sends in linkage mode"""


@dataclass(frozen=True)
class GripperFeedback:
    """0x2A8: gripper opening, effort and driver status."""

    width_m: float
    """opening, metres"""
    effort_nm: float
    """effort, N*m (signed in feedback, unsigned in the command)"""
    status_bits: int
    """GRIPPER_STATUS_BITS; bit 6 = driver enabled"""

    @property
    def enabled(self) -> bool:
        return bool(self.status_bits & ENABLED_BIT)

    @property
    def faults(self) -> list[str]:
        return [name for bit, name in enumerate(GRIPPER_STATUS_BITS) if bit < 6 and self.status_bits >> bit & 1]


@dataclass(frozen=True)
class MotorHighSpeed:
    """0x251-0x256: one joint driver's fast feedback."""

    motor: int
    """1..6"""
    speed_rad_s: float
    """motor speed, rad/s"""
    current_a: float
    """motor current, A (decoded signed, as the SDK does, though documented u16)"""
    position_raw: int
    """motor position as sent; the SDK gives its unit as "rad" on an int32 (probably 0.001 rad), so it stays raw"""

    @property
    def effort_nm(self) -> float:
        """Joint torque estimate, N*m (SDK cal_effort). Firmware <= 1.8-2 needs x4 on J1-J3, not applied."""
        return self.current_a * MOTOR_NM_PER_A[self.motor - 1]


@dataclass(frozen=True)
class MotorLowSpeed:
    """0x261-0x266: one joint driver's slow feedback."""

    motor: int
    """1..6"""
    bus_voltage_v: float
    """driver supply voltage, V"""
    driver_temp_c: float
    """driver temperature, deg C"""
    motor_temp_c: float
    """motor temperature, deg C"""
    status_bits: int
    """MOTOR_STATUS_BITS; bit 6 = driver enabled (what the SDK's EnablePiper reads)"""
    bus_current_a: float
    """bus current, A (0 on the joints without a sensor)"""

    @property
    def enabled(self) -> bool:
        return bool(self.status_bits & ENABLED_BIT)

    @property
    def faults(self) -> list[str]:
        return [name for bit, name in enumerate(MOTOR_STATUS_BITS) if bit != 6 and self.status_bits >> bit & 1]


def encode_arm_status(s: ArmStatus) -> Frame:
    """0x2A1 from an ArmStatus (six u8, then err_code as u16)."""
    return Frame(ID_ARM_STATUS, struct.pack(">6BH", s.ctrl_mode, s.arm_status, s.mode_feed, s.teach_status,
                                            s.motion_status, s.trajectory_num, s.err_code))


def encode_end_pose_feedback(pose: Sequence[float]) -> list[Frame]:
    """0x2A2-0x2A4 from a pose (x y z m, rx ry rz rad)."""
    return _pose_frames(ID_END_POSE_FB, pose)


def encode_joint_feedback(q: Sequence[float]) -> list[Frame]:
    """0x2A5-0x2A7 from six joint angles (rad)."""
    return _joint_frames(ID_JOINTS_FB, q)


def encode_gripper_feedback(width_m: float, effort_nm: float, status_bits: int) -> Frame:
    """0x2A8: opening i32 (0.001 mm), effort i16 (0.001 N*m), status u8, one reserved byte."""
    width = to_wire(width_m, M_TO_WIRE, WIRE_MAX_GRIPPER, "gripper width_m")
    effort = to_wire(effort_nm, NM_TO_WIRE, 32767, "gripper effort_nm")
    return Frame(ID_GRIPPER_FB, struct.pack(">ihBx", width, effort, status_bits))


def encode_motor_high_speed(motor: int, speed_rad_s: float, current_a: float, position_raw: int) -> Frame:
    """0x250 + motor: speed i16 (0.001 rad/s), current i16 (0.001 A), position i32 (raw)."""
    speed = to_wire(speed_rad_s, 1000.0, 32767, "motor speed_rad_s")
    current = to_wire(current_a, 1000.0, 32767, "motor current_a")
    return Frame(0x250 + motor, struct.pack(">hhi", speed, current, int(position_raw)))


def encode_motor_low_speed(motor: int, bus_voltage_v: float, driver_temp_c: float, motor_temp_c: float,
                           status_bits: int, bus_current_a: float) -> Frame:
    """0x260 + motor: voltage u16 (0.1 V), driver temp i16 (1 C), motor temp i8 (1 C), status u8,
    bus current u16 (0.001 A)."""
    volts = to_wire(bus_voltage_v, 10.0, 65535, "bus_voltage_v", low=0)
    t_drv = to_wire(driver_temp_c, 1.0, 32767, "driver_temp_c")
    t_mot = to_wire(motor_temp_c, 1.0, 127, "motor_temp_c")
    amps = to_wire(bus_current_a, 1000.0, 65535, "bus_current_a", low=0)
    return Frame(0x260 + motor, struct.pack(">HhbBH", volts, t_drv, t_mot, status_bits, amps))


KNOWN_IDS = (frozenset((ID_MOTION_CTRL_1, ID_MODE, *ID_END_POSE, *ID_JOINTS, ID_GRIPPER, ID_MASTER_SLAVE,
                        ID_ENABLE, ID_ARM_STATUS, *ID_END_POSE_FB, *ID_JOINTS_FB, ID_GRIPPER_FB))
             | frozenset(ID_MOTOR_HIGH_SPEED) | frozenset(ID_MOTOR_LOW_SPEED))


def decode(frame: Frame):
    """One frame -> its dataclass, in SI units. None for an ID this file does not know (0x476
    acknowledgements, 0x4AF firmware replies, shifted IDs, other devices). DecodeError for a known
    ID that is short or carries values the SDK would drop as abnormal.

    >>> decode(Frame(0x2A5, bytes.fromhex("00002710ffffb1e0")))  # J1 = 10 deg, J2 = -20 deg
    JointPart(first_joint=0, values=(0.17453292519943295, -0.3490658503988659), feedback=True)
    """
    cid, data = frame.can_id, bytes(frame.data)
    if cid not in KNOWN_IDS:
        return None
    if len(data) != 8:
        raise DecodeError(f"0x{cid:03X}: expected 8 data bytes, got {len(data)}")
    if cid == ID_ARM_STATUS:
        return ArmStatus(*struct.unpack(">6BH", data))
    if cid in ID_END_POSE or cid in ID_END_POSE_FB:
        part = (ID_END_POSE.index(cid) if cid in ID_END_POSE else ID_END_POSE_FB.index(cid))
        a, b = struct.unpack(">ii", data)
        if part == 0:  # x, y
            values = (_from_wire(a, M_TO_WIRE, WIRE_MAX_POSITION, "x", cid),
                      _from_wire(b, M_TO_WIRE, WIRE_MAX_POSITION, "y", cid))
        elif part == 1:  # z, rx
            values = (_from_wire(a, M_TO_WIRE, WIRE_MAX_POSITION, "z", cid),
                      _from_wire(b, RAD_TO_WIRE, WIRE_MAX_POSE_ANGLE, "rx", cid))
        else:  # ry, rz
            values = (_from_wire(a, RAD_TO_WIRE, WIRE_MAX_POSE_ANGLE, "ry", cid),
                      _from_wire(b, RAD_TO_WIRE, WIRE_MAX_POSE_ANGLE, "rz", cid))
        return EndPosePart(2 * part, values, feedback=cid in ID_END_POSE_FB)
    if cid in ID_JOINTS or cid in ID_JOINTS_FB:
        part = (ID_JOINTS.index(cid) if cid in ID_JOINTS else ID_JOINTS_FB.index(cid))
        a, b = struct.unpack(">ii", data)
        values = (_from_wire(a, RAD_TO_WIRE, WIRE_MAX_JOINT, f"J{2 * part + 1}", cid),
                  _from_wire(b, RAD_TO_WIRE, WIRE_MAX_JOINT, f"J{2 * part + 2}", cid))
        return JointPart(2 * part, values, feedback=cid in ID_JOINTS_FB)
    if cid == ID_GRIPPER_FB:
        width, effort, bits = struct.unpack(">ihBx", data)
        if width > WIRE_MAX_GRIPPER:  # the SDK filters only the top end; a slightly negative width is real
            raise DecodeError(f"0x2A8: gripper width raw value {width} is beyond the plausible {WIRE_MAX_GRIPPER}")
        return GripperFeedback(width / M_TO_WIRE, effort / NM_TO_WIRE, bits)
    if cid in ID_MOTOR_HIGH_SPEED:
        speed, current, position = struct.unpack(">hhi", data)
        return MotorHighSpeed(cid - 0x250, speed / 1000.0, current / 1000.0, position)
    if cid in ID_MOTOR_LOW_SPEED:
        volts, t_drv, t_mot, bits, amps = struct.unpack(">HhbBH", data)
        return MotorLowSpeed(cid - 0x260, volts / 10.0, float(t_drv), float(t_mot), bits, amps / 1000.0)
    if cid == ID_MODE:
        return ModeCommand(*data[:5])  # B5 installation is read too (the SDK's decoder skips it)
    if cid == ID_MOTION_CTRL_1:
        return MotionCtrl1(*data[:3])
    if cid == ID_GRIPPER:
        width, effort, code, zero = struct.unpack(">iHBB", data)
        return GripperCommand(width / M_TO_WIRE, effort / NM_TO_WIRE, bool(code & 1), bool(code & 2), zero == 0xAE)
    if cid == ID_ENABLE:
        if data[1] not in (0x01, 0x02):
            raise DecodeError(f"0x471: B1 must be 0x01 (disable) or 0x02 (enable), got 0x{data[1]:02X}")
        return EnableCommand(data[0], data[1] == 0x02)
    if cid == ID_MASTER_SLAVE:
        return MasterSlaveConfig(*data[:4])
    raise AssertionError(f"0x{cid:03X} is in KNOWN_IDS but has no decoder")  # pragma: no cover


# =================================================================================================
# 3. Transports: SocketCAN, slcan serial, python-can (optional), in-memory
# =================================================================================================
# Every transport has the same three methods, and `name` for messages. recv() returns None when
# nothing arrived within timeout_s (or when it read something that is not a data frame).


class Transport(Protocol):
    name: str

    def send(self, frame: Frame) -> None: ...

    def recv(self, timeout_s: float) -> Frame | None: ...

    def close(self) -> None: ...


def _check_frame(frame: Frame) -> None:
    if not 0 <= frame.can_id <= 0x7FF or len(frame.data) > 8:
        raise ValueError(f"not a classic 11-bit CAN frame: id 0x{frame.can_id:X}, {len(frame.data)} bytes")


# --- SocketCAN (Linux kernel CAN, standard library only)

_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: u32 can_id, u8 dlc, 3 pad bytes, 8 data bytes
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK, CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF
ARPHRD_CAN = 280  # /sys/class/net/<if>/type of a CAN (or vcan) interface


def pack_socketcan(frame: Frame) -> bytes:
    """Frame -> the 16-byte struct can_frame the kernel expects (standard ID)."""
    _check_frame(frame)
    data = bytes(frame.data)
    return _CAN_FRAME.pack(frame.can_id, len(data), data.ljust(8, b"\x00"))


def unpack_socketcan(raw: bytes) -> Frame | None:
    """16-byte struct can_frame -> Frame; None for error and remote frames. An extended ID keeps its
    29 bits (the SDK decodes on the ID alone, ignoring the flag)."""
    can_id, dlc, data = _CAN_FRAME.unpack(raw[:_CAN_FRAME.size])
    if can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG):
        return None
    can_id &= CAN_EFF_MASK if can_id & CAN_EFF_FLAG else CAN_SFF_MASK
    return Frame(can_id, data[:min(dlc, 8)])


def _read_can_bitrate(channel: str) -> int | None:
    """Bitrate of a SocketCAN interface from `ip -details -json link show`; None when unknown (no `ip`, vcan)."""
    try:
        out = subprocess.run(["ip", "-details", "-json", "link", "show", channel],
                             capture_output=True, text=True, timeout=2.0)
        return int(json.loads(out.stdout)[0]["linkinfo"]["info_data"]["bittiming"]["bitrate"])
    except (OSError, subprocess.TimeoutExpired, ValueError, KeyError, IndexError, TypeError):
        return None


def check_can_interface(channel: str, bitrate: int = PIPER_BITRATE, sysfs_net: str = "/sys/class/net") -> None:
    """Raise PiperConnectionError, with the command that fixes it, unless `channel` is a CAN
    interface that is up at `bitrate` (the SDK's JudgeCanInfo checks the same three things)."""
    path = os.path.join(sysfs_net, channel)
    up_cmd = f"sudo ip link set {channel} up type can bitrate {bitrate}"
    if not os.path.isdir(path):
        raise PiperConnectionError(
            f"no network interface {channel!r}: plug in the USB-CAN adapter and check that `ip link show` "
            f"lists it (AgileX's can_activate.sh names it can0), then `{up_cmd}`")
    with open(os.path.join(path, "type")) as f:
        if int(f.read().strip()) != ARPHRD_CAN:
            raise PiperConnectionError(f"{channel!r} is not a CAN interface (see `ip link show {channel}`)")
    with open(os.path.join(path, "flags")) as f:
        if not int(f.read().strip(), 16) & 0x1:  # IFF_UP
            raise PiperConnectionError(f"CAN interface {channel!r} is down: `{up_cmd}`")
    actual = _read_can_bitrate(channel)
    if actual is not None and actual != bitrate:
        raise PiperConnectionError(
            f"{channel} runs at {actual} bit/s but the PIPER needs {bitrate}: `sudo ip link set {channel} down && "
            f"{up_cmd}`")


class SocketCANBus:
    """SocketCAN through the standard library (socket.AF_CAN, CAN_RAW). Linux only."""

    def __init__(self, channel: str = "can0", bitrate: int = PIPER_BITRATE, check: bool = True):
        self.name = f"SocketCAN {channel}"
        if check:
            check_can_interface(channel, bitrate)
        try:
            self._sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except (AttributeError, OSError) as e:
            raise PiperConnectionError(
                f"this system has no SocketCAN ({e}); on Linux load it with `sudo modprobe can_raw`, "
                "elsewhere use --slcan PORT or --python-can INTERFACE:CHANNEL") from e
        try:
            self._sock.bind((channel,))
        except OSError as e:
            self._sock.close()
            raise PiperConnectionError(
                f"cannot open CAN interface {channel!r} ({e}); check `ip link show {channel}`") from e

    def send(self, frame: Frame) -> None:
        try:
            self._sock.send(pack_socketcan(frame))
        except OSError as e:
            if e.errno == errno.ENOBUFS:  # the TX queue fills when no node acknowledges our frames
                raise PiperConnectionError(
                    f"{self.name}: transmit queue full, nobody acknowledges the frames. Check that the arm is "
                    f"powered, the CAN-H/CAN-L wiring, and the bitrate ({PIPER_BITRATE}); "
                    "`ip -details -statistics link show` shows BUS-OFF if so") from e
            raise

    def recv(self, timeout_s: float) -> Frame | None:
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        return unpack_socketcan(self._sock.recv(_CAN_FRAME.size)) if ready else None

    def close(self) -> None:
        self._sock.close()


# --- slcan (a USB serial CAN adapter speaking the Lawicel ASCII protocol, e.g. CANable)

SLCAN_BITRATE_CODES = {10_000: b"S0", 20_000: b"S1", 50_000: b"S2", 100_000: b"S3", 125_000: b"S4",
                       250_000: b"S5", 500_000: b"S6", 800_000: b"S7", 1_000_000: b"S8"}


def format_slcan(frame: Frame) -> bytes:
    """Frame -> one slcan line: 't' + 3 hex ID + DLC + hex data + CR.

    >>> format_slcan(encode_enable(True))
    b't47180702000000000000\\r'
    """
    _check_frame(frame)
    data = bytes(frame.data)
    return f"t{frame.can_id:03X}{len(data)}{data.hex().upper()}\r".encode("ascii")


def parse_slcan(line: bytes) -> Frame | None:
    """One slcan line (without CR) -> Frame. None for lines that are not data frames (acks 'z'/'Z',
    remote frames 'r'/'R', version replies, empty acks); DecodeError for a garbled data frame.
    Extra characters after the data (the optional 4-digit timestamp) are ignored."""
    line = line.strip(b"\x07\n ")
    if line[:1] not in (b"t", b"T"):
        return None
    id_len = 3 if line[:1] == b"t" else 8
    try:
        can_id = int(line[1:1 + id_len], 16)
        dlc = int(line[1 + id_len:2 + id_len], 16)
        hexdata = line[2 + id_len:2 + id_len + 2 * dlc].decode("ascii")
        if dlc > 8 or len(hexdata) != 2 * dlc:
            raise ValueError("length")
        return Frame(can_id, bytes.fromhex(hexdata))
    except (ValueError, UnicodeDecodeError) as e:
        raise DecodeError(f"malformed slcan line {line!r}") from e


def _busy_message(port: str) -> str:
    return (f"serial port {port} is busy: another program holds it (the piper_sdk, slcand, a serial monitor, "
            f"ModemManager). Find it with `fuser -v {port}`; if slcand owns it, use --can slcan0 instead")


class SlcanBus:
    """An slcan serial adapter: pyserial if installed, else the tty directly; one handle for both
    directions (the SDK opens the port twice on Linux, once for RX and once for TX; we do not)."""

    def __init__(self, port: str = "/dev/ttyACM0", bitrate: int = PIPER_BITRATE, open_delay_s: float = 2.0,
                 baudrate: int = 115200):
        self.name = f"slcan {port}"
        self.bad_lines = 0  # garbled lines skipped so far
        if bitrate not in SLCAN_BITRATE_CODES:
            raise PiperConnectionError(f"slcan has no code for {bitrate} bit/s; the PIPER needs {PIPER_BITRATE}")
        if "://" not in port and not os.path.exists(port):
            raise PiperConnectionError(
                f"no serial port {port}: plug in the adapter and check `ls /dev/ttyACM* /dev/ttyUSB*` "
                "(on Linux your user may need the dialout group)")
        self._buf = b""
        self._ser = None
        self._fd = -1
        try:
            import serial  # pyserial, optional
        except ImportError:
            serial = None
        if serial is not None:
            try:  # exclusive=True takes an flock, so a second program cannot share the port by accident
                self._ser = serial.Serial(port, baudrate, timeout=READ_POLL_S, exclusive=True)
            except serial.SerialException as e:
                busy = "lock" in str(e).lower() or "busy" in str(e).lower()
                raise PiperConnectionError(_busy_message(port) if busy else f"cannot open {port}: {e}") from e
        else:
            self._fd = self._open_tty(port, baudrate)
        time.sleep(open_delay_s)  # python-can waits 2 s here: some adapters reset when the port opens
        # Flush any half-typed command, close the channel, set the bitrate, open the channel.
        self._write(b"\r\r\r" + b"C\r" + SLCAN_BITRATE_CODES[bitrate] + b"\r" + b"O\r")

    @staticmethod
    def _open_tty(port: str, baudrate: int) -> int:
        import fcntl
        import termios
        import tty
        try:  # O_NONBLOCK so open() cannot hang on modem lines; writes are made blocking again below
            fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as e:
            if e.errno == errno.EBUSY:
                raise PiperConnectionError(_busy_message(port)) from e
            raise PiperConnectionError(f"cannot open {port}: {e}") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the same lock pyserial's exclusive=True takes
        except OSError as e:
            os.close(fd)
            raise PiperConnectionError(_busy_message(port)) from e
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{baudrate}", termios.B115200)  # USB CDC adapters ignore it
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as e:
            os.close(fd)
            raise PiperConnectionError(f"{port} is not a serial port ({e})") from e
        os.set_blocking(fd, True)
        return fd

    def _write(self, data: bytes) -> None:
        if self._ser is not None:
            self._ser.write(data)
            return
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def _read(self, timeout_s: float) -> bytes:
        if self._ser is not None:  # returns what is waiting, or blocks up to READ_POLL_S for one byte
            return self._ser.read(max(1, self._ser.in_waiting))
        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        return os.read(self._fd, 4096) if ready else b""

    def send(self, frame: Frame) -> None:
        self._write(format_slcan(frame))

    def recv(self, timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\r" in self._buf or b"\x07" in self._buf:  # BEL (0x07) is the adapter's "error" reply
                cut = min(i for i in (self._buf.find(b"\r"), self._buf.find(b"\x07")) if i >= 0)
                line, self._buf = self._buf[:cut], self._buf[cut + 1:]
                try:
                    frame = parse_slcan(line)
                except DecodeError:
                    self.bad_lines += 1
                    continue
                if frame is not None:
                    return frame
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._buf += self._read(remaining)
            if len(self._buf) > 4096:  # a line never ends: garbage, not slcan
                self._buf, self.bad_lines = b"", self.bad_lines + 1

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._write(b"C\r")
        if self._ser is not None:
            self._ser.close()
        elif self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


# --- python-can (optional: only if you already have it, e.g. for a PEAK or Kvaser adapter)


class PythonCanBus:
    """Any python-can interface, e.g. PythonCanBus("pcan", "PCAN_USBBUS1")."""

    def __init__(self, interface: str, channel: str, bitrate: int = PIPER_BITRATE):
        self.name = f"python-can {interface}:{channel}"
        try:
            import can
        except ImportError as e:
            raise PiperConnectionError("python-can is not installed (`pip install python-can`); --can and --slcan "
                                       "need nothing extra") from e
        self._can = can
        try:
            self._bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate)
        except Exception as e:  # python-can raises many types here (CanError, OSError, ImportError...)
            raise PiperConnectionError(f"python-can could not open {interface}:{channel}: {e}") from e

    def send(self, frame: Frame) -> None:
        _check_frame(frame)
        self._bus.send(self._can.Message(arbitration_id=frame.can_id, data=bytes(frame.data), is_extended_id=False))

    def recv(self, timeout_s: float) -> Frame | None:
        msg = self._bus.recv(timeout_s)
        if msg is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        return Frame(msg.arbitration_id, bytes(msg.data))

    def close(self) -> None:
        self._bus.shutdown()


# --- In memory (tests, the simulated arm)


class MemoryBus:
    """An in-memory CAN bus. A frame one port sends reaches every other port; like on a real bus,
    a sender does not hear itself. `log` keeps the last frames as (monotonic time, sender, frame)."""

    def __init__(self, log_size: int = 20_000):
        self._ports: list[MemoryPort] = []
        self._lock = threading.Lock()
        self.log: deque[tuple[float, str, Frame]] = deque(maxlen=log_size)

    def open(self, name: str = "port", queue_size: int = 10_000) -> MemoryPort:
        port = MemoryPort(self, name, queue_size)
        with self._lock:
            self._ports.append(port)
        return port

    def _deliver(self, sender: MemoryPort, frame: Frame) -> None:
        with self._lock:
            self.log.append((time.monotonic(), sender.name, frame))
            for port in self._ports:
                if port is not sender:
                    try:
                        port._queue.put_nowait(frame)
                    except queue.Full:  # a port nobody reads drops frames, like a full socket buffer
                        port.dropped += 1

    def _remove(self, port: MemoryPort) -> None:
        with self._lock:
            if port in self._ports:
                self._ports.remove(port)


class MemoryPort:
    """One node's connection to a MemoryBus (a Transport)."""

    def __init__(self, bus: MemoryBus, name: str, queue_size: int):
        self.name, self._bus = f"memory:{name}", bus
        self._queue: queue.Queue[Frame] = queue.Queue(maxsize=queue_size)
        self.dropped = 0

    def send(self, frame: Frame) -> None:
        _check_frame(frame)
        self._bus._deliver(self, Frame(frame.can_id, bytes(frame.data)))

    def recv(self, timeout_s: float) -> Frame | None:
        try:
            return self._queue.get(timeout=timeout_s) if timeout_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self._bus._remove(self)


# =================================================================================================
# 4. Kinematics and a simulated PIPER
# =================================================================================================
# Forward kinematics from the SDK's modified (Craig) DH table (kinematics/piper_fk.py), for
# firmware >= S-V1.6-3 (older firmware offsets J2/J3 by 2 degrees more: -174.22 / -100.78).
# Link i: T = RotX(alpha) @ TransX(a) @ RotZ(theta + offset) @ TransZ(d).
DH_A_M = (0.0, 0.0, 0.28503, -0.02198, 0.0, 0.0)
DH_D_M = (0.123, 0.0, 0.0, 0.25075, 0.0, 0.091)
DH_ALPHA_RAD = (0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2)
DH_THETA_OFFSET_RAD = (0.0, math.radians(-172.22), math.radians(-102.78), 0.0, 0.0, 0.0)


def wrap_angle(a):
    """Angle(s) in rad -> [-pi, pi)."""
    return (np.asarray(a, dtype=float) + math.pi) % (2 * math.pi) - math.pi


def euler_to_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """(3, 3) rotation R = Rz(rz) @ Ry(ry) @ Rx(rx), the PIPER's pose convention ('sxyz')."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    return np.array([[cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
                     [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
                     [-sy, cy * sx, cy * cx]])


def matrix_to_euler(r: np.ndarray) -> tuple[float, float, float]:
    """(3, 3) rotation -> (rx, ry, rz) rad with R = Rz Ry Rx, ry in [-pi/2, pi/2]."""
    ry = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-9:  # gimbal lock: only rx - rz (or rx + rz) is defined; put it in rx
        return math.atan2(-r[1, 2], r[1, 1]), ry, 0.0
    return math.atan2(r[2, 1], r[2, 2]), ry, math.atan2(r[1, 0], r[0, 0])


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    """(6,) pose (m, rad) -> (4, 4) homogeneous transform."""
    t = np.eye(4)
    t[:3, :3] = euler_to_matrix(*pose[3:6])
    t[:3, 3] = pose[:3]
    return t


def fk_matrix(q: Sequence[float]) -> np.ndarray:
    """(6,) joint angles (rad) -> (4, 4) transform of the J6 flange in the base frame."""
    t = np.eye(4)
    for alpha, a, offset, d, qi in zip(DH_ALPHA_RAD, DH_A_M, DH_THETA_OFFSET_RAD, DH_D_M, q):
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(qi + offset), math.sin(qi + offset)
        t = t @ np.array([[ct, -st, 0.0, a],
                          [st * ca, ct * ca, -sa, -sa * d],
                          [st * sa, ct * sa, ca, ca * d],
                          [0.0, 0.0, 0.0, 1.0]])
    return t


def forward_kinematics(q: Sequence[float]) -> np.ndarray:
    """(6,) joint angles (rad) -> (6,) flange pose (x y z m, rx ry rz rad), as the arm reports on 0x2A2-0x2A4."""
    t = fk_matrix(q)
    return np.array([*t[:3, 3], *matrix_to_euler(t[:3, :3])])


def _rotation_vector(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) axis * angle (rad)."""
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-6:
        return w / 2.0
    if math.pi - angle < 1e-4:  # near 180 deg the skew part vanishes: take the axis from the symmetric part
        vals, vecs = np.linalg.eigh((r + r.T) / 2.0)
        return vecs[:, np.argmax(vals)] * angle
    return w * angle / (2.0 * math.sin(angle))


def _pose_error(t_goal: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(6,) error from t to t_goal: position (m) and rotation vector (rad), both in the base frame."""
    return np.concatenate([t_goal[:3, 3] - t[:3, 3], _rotation_vector(t_goal[:3, :3] @ t[:3, :3].T)])


def _ik_step(q: np.ndarray, t_goal: np.ndarray, max_dq: float, damping: float = 0.05) -> tuple[np.ndarray, float]:
    """One damped-least-squares step toward t_goal, at most max_dq rad per joint. Returns (q, |error|)."""
    t = fk_matrix(q)
    err = _pose_error(t_goal, t)
    jac = np.empty((6, 6))  # (6 error components, 6 joints), by finite differences
    for j in range(6):
        qj = q.copy()
        qj[j] += 1e-6
        jac[:, j] = _pose_error(fk_matrix(qj), t) / 1e-6
    dq = jac.T @ np.linalg.solve(jac @ jac.T + damping ** 2 * np.eye(6), err)
    dq *= min(1.0, max_dq / max(np.abs(dq).max(), 1e-12))  # scale, not clip, so the direction is kept
    return q + dq, float(np.linalg.norm(err))


SIM_READY_JOINTS = (0.0, 1.0, -0.6, 0.0, 0.5, 0.0)  # rad; flange at about (0.188, 0, 0.259) m, tool tilted down


class SimPiper:
    """A simulated PIPER on a MemoryBus port. It answers 0x471 (drivers enable after enable_delay_s),
    0x151, 0x150 and 0x159, moves toward 0x152-0x157 targets (joint targets directly, pose targets by
    damped-least-squares IK) at speed_pct of 3 rad/s per joint, and reports 0x2A1-0x2A8, 0x251-0x256
    every tick and 0x261-0x266 every 4th tick. Fault injection: set arm_status, teach_input or mute.
    MOVE P and MOVE L move the same way here (the real arm plans P in joint space, L in a line)."""

    def __init__(self, port: MemoryPort, rate_hz: float = 100.0, joints: Sequence[float] = SIM_READY_JOINTS,
                 enable_delay_s: float = 0.05):
        self.port, self.dt, self.enable_delay_s = port, 1.0 / rate_hz, enable_delay_s
        self.q = np.array(joints, dtype=float)  # (6,) joint angles, rad
        self.qdot = np.zeros(6)  # (6,) rad/s
        self.enabled = [False] * 6
        self.ctrl_mode, self.move_mode, self.speed_pct = CTRL_STANDBY, MOVE_P, 0
        self.arm_status = ARM_NORMAL  # set e.g. 0x07 to simulate a collision
        self.teach_input = False  # True: behave as a teach-input (master) arm: report ctrl_mode 6, obey nothing
        self.mute = False  # True: stop sending feedback (a cable pulled)
        self.gripper_m, self.gripper_target_m, self.gripper_enabled = 0.0, 0.0, False
        self.joint_target: np.ndarray | None = None
        self.pose_target: np.ndarray | None = None  # (4, 4)
        self.received: deque[Frame] = deque(maxlen=10_000)  # every command frame, for tests
        self._parts: dict[int, tuple[float, float]] = {}
        self._enable_at: float | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sim-piper", daemon=True)
        self._tick = 0
        self.moving = False  # feedback motion_status: 1 while not at target

    def start(self) -> SimPiper:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.port.close()

    def _loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            while (frame := self.port.recv(0)) is not None:
                self._handle(frame)
            self._step(self.dt)
            if not self.mute:
                for frame in self._feedback():
                    self.port.send(frame)
            self._tick += 1
            next_t += self.dt
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _handle(self, frame: Frame) -> None:
        self.received.append(frame)
        try:
            msg = decode(frame)
        except DecodeError:
            return
        if self.teach_input:  # a teach-input arm ignores every command
            return
        if isinstance(msg, EnableCommand):
            if msg.enable:
                if self._enable_at is None and not all(self.enabled):
                    self._enable_at = time.monotonic() + self.enable_delay_s
            else:
                self.enabled, self._enable_at = [False] * 6, None
                self.joint_target = self.pose_target = None
        elif isinstance(msg, ModeCommand) and msg.ctrl_mode == CTRL_CAN:
            if msg.move_mode != self.move_mode:
                self.joint_target = self.pose_target = None
            self.ctrl_mode, self.move_mode, self.speed_pct = CTRL_CAN, msg.move_mode, msg.speed_pct
        elif isinstance(msg, MotionCtrl1):
            if msg.emergency_stop == 0x01:
                self.arm_status, self.joint_target, self.pose_target = 0x01, None, None
            elif msg.emergency_stop == 0x02:  # reset: power off, errors cleared, back to standby
                self.enabled, self.arm_status, self.ctrl_mode = [False] * 6, ARM_NORMAL, CTRL_STANDBY
                self.joint_target = self.pose_target = None
        elif isinstance(msg, (EndPosePart, JointPart)) and not msg.feedback:
            # Apply a target only once all three frames of the group have arrived, the last one last.
            self._parts[frame.can_id] = msg.values
            ids = ID_END_POSE if isinstance(msg, EndPosePart) else ID_JOINTS
            if frame.can_id == ids[2]:
                if all(i in self._parts for i in ids):
                    values = np.array([v for i in ids for v in self._parts[i]])
                    if isinstance(msg, EndPosePart):
                        self.pose_target = pose_to_matrix(values)
                    else:
                        self.joint_target = values
                for i in ids:
                    self._parts.pop(i, None)
        elif isinstance(msg, GripperCommand):
            self.gripper_enabled = msg.enable
            if msg.enable:
                self.gripper_target_m = min(max(msg.width_m, 0.0), GRIPPER_OPEN_M)

    def _step(self, dt: float) -> None:
        if self._enable_at is not None and time.monotonic() >= self._enable_at:
            self.enabled, self._enable_at = [True] * 6, None
        can_move = (all(self.enabled) and self.ctrl_mode == CTRL_CAN and self.arm_status == ARM_NORMAL
                    and not self.teach_input)
        max_dq = MAX_JOINT_SPEED_RAD_S * max(self.speed_pct, 1) / 100.0 * dt  # rad per tick
        q_prev = self.q.copy()
        self.moving = False
        if can_move and self.move_mode == MOVE_J and self.joint_target is not None:
            self.q = self.q + np.clip(self.joint_target - self.q, -max_dq, max_dq)
            self.moving = bool(np.abs(self.joint_target - self.q).max() > 1e-5)
        elif can_move and self.move_mode in (MOVE_P, MOVE_L) and self.pose_target is not None:
            self.q, err = _ik_step(self.q, self.pose_target, max_dq)
            self.moving = err > 1e-5
        lows, highs = np.array(JOINT_LIMITS_RAD).T
        self.q = np.clip(self.q, lows, highs)
        self.qdot = (self.q - q_prev) / dt
        if self.gripper_enabled:
            step = 0.1 * dt  # the simulated gripper moves at 0.1 m/s
            self.gripper_m += float(np.clip(self.gripper_target_m - self.gripper_m, -step, step))

    def _feedback(self) -> list[Frame]:
        ctrl = CTRL_LINKAGE_TEACH_INPUT if self.teach_input else self.ctrl_mode
        status = ArmStatus(ctrl, self.arm_status, self.move_mode, 0, int(self.moving), 0, 0)
        frames = [encode_arm_status(status), *encode_end_pose_feedback(forward_kinematics(self.q)),
                  *encode_joint_feedback(self.q),
                  encode_gripper_feedback(self.gripper_m, 0.0, ENABLED_BIT if self.gripper_enabled else 0)]
        frames += [encode_motor_high_speed(m + 1, self.qdot[m], 0.0, round(self.q[m] * 1000)) for m in range(6)]
        if self._tick % 4 == 0:
            frames += [encode_motor_low_speed(m + 1, 24.0, 30.0, 28.0, ENABLED_BIT if self.enabled[m] else 0, 0.0)
                       for m in range(6)]
        return frames


# =================================================================================================
# 5. PiperArm and safety
# =================================================================================================


@dataclass
class SafetyLimits:
    """Limits every command passes through. On by default; the defaults are conservative, so measure
    your table and set the workspace box to it."""

    joint_limits_rad: tuple[tuple[float, float], ...] = JOINT_LIMITS_RAD
    """(low, high) per joint J1..J6, rad; default the SDK's table"""
    workspace_min_m: tuple[float, float, float] = (0.0, -0.40, 0.10)
    """lower corner (x, y, z) of the box the flange must stay in, base frame, m (the SDK documents none)"""
    workspace_max_m: tuple[float, float, float] = (0.55, 0.40, 0.60)
    """upper corner (x, y, z) of that box, m"""
    max_step_m: float = 0.02
    """largest distance (m) between a pose target's xyz and the measured xyz"""
    max_step_rad: float = 0.10
    """largest change (rad) from the measured value, per Euler angle of a pose target and per joint of a joint target"""
    max_rate_hz: float = 50.0
    """motion and gripper commands closer together than 1 / max_rate_hz wait"""
    gripper_max_m: float = GRIPPER_OPEN_M
    """widest gripper opening commanded, m"""
    gripper_effort_nm: float = 1.0
    """effort limit (N*m, 0..5) sent with each gripper command"""
    feedback_timeout_s: float = 0.25
    """status / pose / joint feedback older than this is stale (the SDK's own liveness check is ~0.25 s)"""
    policy_timeout_s: float = 1.0
    """once moving, no new command for this long trips the watchdog, which holds the arm"""
    on_violation: str = "clip"
    """'clip': bring a target inside the limits (and log it); 'raise': refuse it with SafetyError"""

    def __post_init__(self):
        self.joint_limits_rad = tuple((float(lo), float(hi)) for lo, hi in self.joint_limits_rad)
        if len(self.joint_limits_rad) != 6 or any(lo >= hi for lo, hi in self.joint_limits_rad):
            raise ValueError("joint_limits_rad needs six (low, high) pairs with low < high")
        if any(lo >= hi for lo, hi in zip(self.workspace_min_m, self.workspace_max_m)):
            raise ValueError(f"workspace box is empty: min {self.workspace_min_m} must be below "
                             f"max {self.workspace_max_m} on every axis")
        for name in ("max_step_m", "max_step_rad", "max_rate_hz", "feedback_timeout_s", "policy_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.gripper_max_m <= WIRE_MAX_GRIPPER / M_TO_WIRE:
            raise ValueError(f"gripper_max_m must be in (0, 0.15], got {self.gripper_max_m}")
        if not 0 <= self.gripper_effort_nm <= WIRE_MAX_EFFORT / NM_TO_WIRE:
            raise ValueError(f"gripper_effort_nm must be in [0, 5], got {self.gripper_effort_nm}")
        if self.on_violation not in ("clip", "raise"):
            raise ValueError(f"on_violation must be 'clip' or 'raise', got {self.on_violation!r}")


def _finite(values, n: int, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise SafetyError(f"{what} must be {n} finite numbers, got {values!r}")
    return v


def limit_pose_target(target, measured, limits: SafetyLimits) -> tuple[np.ndarray, list[str]]:
    """(6,) pose target (m, rad) -> (clipped target, notes on what was clipped). The xyz goes into the
    workspace box, then at most max_step_m (Euclidean) from the measured xyz; each Euler angle moves at
    most max_step_rad from the measured one (on the wrapped difference, so 179 -> -179 deg is 2 deg)."""
    t, m = _finite(target, 6, "pose target"), _finite(measured, 6, "measured pose")
    notes = []
    xyz = np.clip(t[:3], limits.workspace_min_m, limits.workspace_max_m)
    if not np.array_equal(xyz, t[:3]):
        notes.append(f"xyz {np.round(t[:3], 4).tolist()} m is outside the workspace box, clipped to "
                     f"{np.round(xyz, 4).tolist()}")
    step = xyz - m[:3]
    dist = float(np.linalg.norm(step))
    if dist > limits.max_step_m:
        xyz = m[:3] + step * (limits.max_step_m / dist)
        notes.append(f"position step {dist:.4f} m exceeds max_step_m {limits.max_step_m}, shortened")
    dang = wrap_angle(t[3:] - m[3:])
    if np.abs(dang).max() > limits.max_step_rad:
        notes.append(f"angle step {np.abs(dang).max():.3f} rad exceeds max_step_rad {limits.max_step_rad}, clipped")
        dang = np.clip(dang, -limits.max_step_rad, limits.max_step_rad)
    return np.concatenate([xyz, wrap_angle(m[3:] + dang)]), notes


def limit_joint_target(target, measured, limits: SafetyLimits) -> tuple[np.ndarray, list[str]]:
    """(6,) joint target (rad) -> (target inside the joint limits and within max_step_rad of measured, notes)."""
    t, m = _finite(target, 6, "joint target"), _finite(measured, 6, "measured joints")
    lows, highs = np.array(limits.joint_limits_rad).T
    notes = []
    q = np.clip(t, lows, highs)
    for j in np.flatnonzero(q != t):
        notes.append(f"J{j + 1} target {t[j]:.4f} rad is outside [{lows[j]}, {highs[j]}], clipped")
    step = q - m
    if np.abs(step).max() > limits.max_step_rad:
        notes.append(f"joint step {np.abs(step).max():.3f} rad exceeds max_step_rad {limits.max_step_rad}, clipped")
        q = m + np.clip(step, -limits.max_step_rad, limits.max_step_rad)
    return q, notes


def limit_gripper(width_m: float, limits: SafetyLimits) -> tuple[float, list[str]]:
    """Gripper width (m) -> (width in [0, gripper_max_m], notes)."""
    w = float(_finite([width_m], 1, "gripper width")[0])
    clipped = min(max(w, 0.0), limits.gripper_max_m)
    return clipped, ([f"gripper width {w:.4f} m outside [0, {limits.gripper_max_m}], clipped"] if clipped != w else [])


@dataclass
class PiperState:
    """The latest decoded feedback. Times are time.monotonic() seconds; -inf means never received."""

    status: ArmStatus | None = None
    """last 0x2A1"""
    status_t: float = -math.inf
    """when it arrived"""
    ee_pose: np.ndarray = field(default_factory=lambda: np.zeros(6))
    """(6,) flange pose x y z (m), rx ry rz (rad), from 0x2A2-0x2A4"""
    ee_pose_t: np.ndarray = field(default_factory=lambda: np.full(3, -math.inf))
    """(3,) arrival time of each of the three pose frames"""
    joints: np.ndarray = field(default_factory=lambda: np.zeros(6))
    """(6,) joint angles J1..J6 (rad), from 0x2A5-0x2A7"""
    joints_t: np.ndarray = field(default_factory=lambda: np.full(3, -math.inf))
    """(3,) arrival time of each of the three joint frames"""
    gripper: GripperFeedback | None = None
    """last 0x2A8"""
    gripper_t: float = -math.inf
    """when it arrived"""
    high_speed: list = field(default_factory=lambda: [None] * 6)
    """last MotorHighSpeed per motor 1..6"""
    low_speed: list = field(default_factory=lambda: [None] * 6)
    """last MotorLowSpeed per motor 1..6"""
    low_speed_t: np.ndarray = field(default_factory=lambda: np.full(6, -math.inf))
    """(6,) arrival time of each motor's 0x261-0x266"""
    counts: Counter = field(default_factory=Counter)
    """frames, decoded, malformed, unknown, foreign_commands, transport_errors"""
    unknown_ids: Counter = field(default_factory=Counter)
    """how often each unknown ID arrived"""
    last_error: str = ""
    """the last transport error the reader saw"""

    def ages(self, now: float) -> dict[str, float]:
        """Seconds since each kind of feedback arrived (inf if never); a pose counts from its oldest frame."""
        return {"status": now - self.status_t, "ee_pose": now - float(self.ee_pose_t.min()),
                "joints": now - float(self.joints_t.min()), "gripper": now - self.gripper_t,
                "drivers": now - float(self.low_speed_t.min())}

    @property
    def motors_enabled(self) -> list[bool]:
        """Driver-enabled bit of each motor 1..6 (False if not heard from)."""
        return [bool(m and m.enabled) for m in self.low_speed]


@contextlib.contextmanager
def _ctrl_c_deferred():
    """Hold back Ctrl-C (SIGINT) until the block is done, so a frame group goes out whole; the
    KeyboardInterrupt is raised right after. Only the main thread receives signals in Python."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
        if caught:
            if callable(previous):
                previous(signal.SIGINT, None)
            elif previous != signal.SIG_IGN:
                raise KeyboardInterrupt


class PiperArm:
    """A PIPER behind a Transport, with safety on by default.

        arm = PiperArm(SocketCANBus("can0"))
        arm.connect()                      # background reader; raises if no feedback
        arm.enable()                       # 0x471 until all six drivers report enabled
        arm.enter_can_control(MOVE_P, 30)  # 0x151
        arm.move_to_pose([0.2, 0, 0.25, math.pi, 0.8, math.pi], gripper_m=0.07)
        arm.stop(); arm.close()            # hold, then stop the threads (motors stay on)

    Every move checks, in order: watchdog hold, fresh feedback, not a teach-input arm, no other
    commander on the bus, arm_status normal, all drivers enabled (skipped in a dry run); then clips
    (or refuses) the target per SafetyLimits, waits for the rate limit, and sends one frame group
    that Ctrl-C cannot cut. The watchdog holds the measured pose when commands stop for
    policy_timeout_s, and stops sending when feedback goes stale.
    """

    def __init__(self, transport: Transport, limits: SafetyLimits | None = None, dry_run: bool = False, echo=print):
        self.transport = transport
        self.limits = limits or SafetyLimits()
        self.dry_run = dry_run  # print frames instead of sending them; feedback is still read
        self.dry_run_frames: list[Frame] = []
        self.clipped = 0  # commands a limit changed
        self._echo = echo
        self._state = PiperState()
        self._state_lock = threading.Lock()
        self._send_lock = threading.RLock()  # one frame group at a time (main thread vs watchdog)
        self._move_mode: int | None = None
        self._speed_pct = 0
        self._hold_reason: str | None = None
        self._armed = False  # a motion command was sent and the watchdog is watching
        self._last_command_t = -math.inf
        self._last_rate_t = -math.inf
        self._foreign_t = -math.inf
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # --- reading

    def state(self) -> PiperState:
        """A consistent copy of the latest feedback."""
        with self._state_lock:
            return copy.deepcopy(self._state)

    @property
    def hold_reason(self) -> str | None:
        """Why the arm is holding (watchdog, stop(), emergency stop), or None."""
        return self._hold_reason

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.transport.recv(READ_POLL_S)
            except Exception as e:  # a pulled adapter: count, keep trying; staleness trips the watchdog
                with self._state_lock:
                    self._state.counts["transport_errors"] += 1
                    self._state.last_error = f"{type(e).__name__}: {e}"
                self._stop.wait(READ_POLL_S)
                continue
            if frame is not None:
                self._ingest(frame, time.monotonic())

    def _ingest(self, frame: Frame, now: float) -> None:
        """Fold one received frame into the state. Never raises: bad frames are counted and skipped."""
        with self._state_lock:
            st = self._state
            st.counts["frames"] += 1
            if frame.can_id in COMMAND_IDS:
                st.counts["foreign_commands"] += 1
                self._foreign_t = now
                return
            try:
                msg = decode(frame)
            except Exception:  # DecodeError, and anything unforeseen: the reader must never die
                st.counts["malformed"] += 1
                return
            if msg is None:
                st.counts["unknown"] += 1
                st.unknown_ids[frame.can_id] += 1
                return
            st.counts["decoded"] += 1
            if isinstance(msg, ArmStatus):
                st.status, st.status_t = msg, now
            elif isinstance(msg, EndPosePart):
                st.ee_pose[msg.first_axis:msg.first_axis + 2] = msg.values
                st.ee_pose_t[msg.first_axis // 2] = now
            elif isinstance(msg, JointPart):
                st.joints[msg.first_joint:msg.first_joint + 2] = msg.values
                st.joints_t[msg.first_joint // 2] = now
            elif isinstance(msg, GripperFeedback):
                st.gripper, st.gripper_t = msg, now
            elif isinstance(msg, MotorHighSpeed):
                st.high_speed[msg.motor - 1] = msg
            elif isinstance(msg, MotorLowSpeed):
                st.low_speed[msg.motor - 1] = msg
                st.low_speed_t[msg.motor - 1] = now

    def connect(self, timeout_s: float = 2.0) -> PiperState:
        """Start the background reader and watchdog; wait for status, pose and joint feedback."""
        if not self._threads:
            for target, name in ((self._reader, "piper-reader"), (self._watchdog, "piper-watchdog")):
                thread = threading.Thread(target=target, name=name, daemon=True)
                thread.start()
                self._threads.append(thread)
        needed = ("status", "ee_pose", "joints")
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.state()
            ages = st.ages(time.monotonic())
            missing = [k for k in needed if ages[k] == math.inf]
            if not missing:
                return st
            if time.monotonic() > deadline:
                raise PiperTimeout(self._no_feedback_hint(st, missing, timeout_s))
            time.sleep(0.005)

    def _no_feedback_hint(self, st: PiperState, missing: list[str], waited: float) -> str:
        c = st.counts
        msg = (f"no {', '.join(missing)} feedback from the arm on {self.transport.name} within {waited:.1f} s "
               f"({c['frames']} frames, {c['malformed']} malformed, {c['unknown']} unknown). ")
        shifted = sorted(i for i in st.unknown_ids if i in SHIFTED_FEEDBACK_IDS)
        if c["frames"] == 0:
            msg += (f"Nothing arrived at all. Check that the arm is powered on, the CAN-H/CAN-L wiring, and "
                    f"the bitrate ({PIPER_BITRATE} bit/s: `ip -details link show can0`; a wrong bitrate shows "
                    "as no frames and ERROR-PASSIVE / BUS-OFF).")
        elif shifted:
            msg += (f"The arm reports on shifted IDs ({', '.join(f'0x{i:03X}' for i in shifted[:4])}): a 0x470 ID "
                    "offset is set. Send encode_master_slave() (0x470 FC 00 00 00) and power-cycle the arm.")
        elif c["foreign_commands"]:
            msg += ("Another node sends motion commands: a teach-input (master) arm is on this bus. Unplug it, or "
                    "make this arm a motion-output arm with encode_master_slave() (0x470 FC 00 00 00).")
        else:
            msg += ("Frames arrive but not the arm's feedback: a teach-input (master) arm reports no joints "
                    "(make it a motion-output arm: 0x470 FC 00 00 00), or another device shares the bus.")
        if st.last_error:
            msg += f" Last transport error: {st.last_error}."
        return msg

    # --- sending

    def _send_group(self, frames: list[Frame]) -> None:
        """Send frames back to back: no other group in between, no Ctrl-C in the middle."""
        with self._send_lock, _ctrl_c_deferred():
            for frame in frames:
                if self.dry_run:
                    self.dry_run_frames.append(frame)
                    self._echo(f"dry-run  {frame}")
                else:
                    self.transport.send(frame)

    def _wait_rate_slot(self) -> None:
        """Sleep until 1 / max_rate_hz has passed since the last command went out."""
        wait = self._last_rate_t + 1.0 / self.limits.max_rate_hz - time.monotonic()
        if wait > 0:
            time.sleep(wait)

    def _apply_limits(self, notes: list[str]) -> None:
        if not notes:
            return
        if self.limits.on_violation == "raise":
            raise SafetyError("; ".join(notes))
        self.clipped += 1
        log.debug("safety clip: %s", "; ".join(notes))

    def _check_ready(self, need: str | None) -> PiperState:
        """Raise SafetyError unless it is safe to command the arm; return the state checked."""
        if self._hold_reason:
            raise SafetyError(f"holding ({self._hold_reason}); call resume() once the cause is fixed")
        st, now = self.state(), time.monotonic()
        ages = st.ages(now)
        for key in ("status",) + ((need,) if need else ()):
            if ages[key] > self.limits.feedback_timeout_s:
                raise SafetyError(f"{key} feedback is stale ({ages[key]:.2f} s old, limit "
                                  f"{self.limits.feedback_timeout_s} s): check the cable and that the arm is on")
        s = st.status
        if s.ctrl_mode == CTRL_LINKAGE_TEACH_INPUT:
            raise SafetyError("this is a teach-input (master) arm and ignores commands: make it a motion-output "
                              "(normal, slave) arm with encode_master_slave() (0x470 FC 00 00 00), then reset it")
        if s.ctrl_mode not in (CTRL_STANDBY, CTRL_CAN):
            raise SafetyError(f"the arm is under {CTRL_MODE_NAMES.get(s.ctrl_mode, s.ctrl_mode)} control, not CAN; "
                              "end that mode on the arm first")
        if now - self._foreign_t < FOREIGN_COMMAND_WINDOW_S:
            raise SafetyError("another node is sending motion commands on this bus (a teach-input arm still cabled "
                              "in, or another program): unplug it or stop it")
        if s.arm_status != ARM_NORMAL:
            raise SafetyError(f"the arm reports '{ARM_STATUS_NAMES.get(s.arm_status, hex(s.arm_status))}' "
                              f"(arm_status 0x{s.arm_status:02X}): remove the cause; after a quick stop the SDK "
                              "needs a reset (0x150 02, motors lose power: support the arm) and enable() again")
        if s.comm_error_joints:
            raise SafetyError(f"joints {s.comm_error_joints} report a communication error (0x2A1 err_code)")
        if not self.dry_run:
            if ages["drivers"] > DRIVER_INFO_TIMEOUT_S or not all(st.motors_enabled):
                off = [j + 1 for j, on in enumerate(st.motors_enabled) if not on]
                raise SafetyError(f"drivers {off or 'all'} are not reported enabled: call enable() first")
        return st

    def enable(self, timeout_s: float = 5.0) -> None:
        """Send 0x471 07 02 every 10 ms until all six drivers report enabled in 0x261-0x266 frames that
        arrived after we started (the SDK's EnablePiper loop), then clear the gripper's errors."""
        st = self.state()
        if st.status and st.status.ctrl_mode == CTRL_LINKAGE_TEACH_INPUT:
            raise SafetyError("this is a teach-input (master) arm: make it a motion-output arm first "
                              "(encode_master_slave(), 0x470 FC 00 00 00)")
        t0 = time.monotonic()
        while True:
            self._send_group([encode_enable(True)])
            if self.dry_run:
                self._echo("dry-run  (not waiting for the drivers to report enabled)")
                break
            st = self.state()
            fresh = st.low_speed_t > t0
            if all(fresh) and all(st.motors_enabled):
                break
            if time.monotonic() - t0 > timeout_s:
                off = [j + 1 for j in range(6) if not (fresh[j] and st.motors_enabled[j])]
                raise PiperTimeout(
                    f"drivers {off} did not report enabled within {timeout_s} s. Check the arm's emergency-stop "
                    "button, its 24 V supply, and `python piper.py status` (an error state needs a reset first)")
            time.sleep(ENABLE_RETRY_S)
        self._send_group([encode_gripper(0.0, self.limits.gripper_effort_nm, enable=False, clear_error=True)])

    def disable(self, timeout_s: float = 5.0) -> None:
        """Send 0x471 07 01 until no driver reports enabled. THE MOTORS LOSE POWER: support the arm first."""
        with self._send_lock:
            self._armed = False
        t0 = time.monotonic()
        while True:
            self._send_group([encode_enable(False)])
            if self.dry_run:
                return
            st = self.state()
            if all(st.low_speed_t > t0) and not any(st.motors_enabled):
                return
            if time.monotonic() - t0 > timeout_s:
                raise PiperTimeout(f"drivers still report enabled after {timeout_s} s of disable commands")
            time.sleep(ENABLE_RETRY_S)

    def enter_can_control(self, move_mode: int = MOVE_P, speed_pct: float = 30.0) -> None:
        """0x151: CAN command control in MOVE_P / MOVE_L (for move_to_pose) or MOVE_J (move_to_joints).
        The frame is re-sent before every target, as the SDK demos do."""
        frame = encode_mode(move_mode, speed_pct)  # validates both
        self._check_ready(need=None)
        self._send_group([frame])
        self._move_mode, self._speed_pct = move_mode, frame.data[2]

    def _commanded(self) -> None:
        self._last_command_t = self._last_rate_t = time.monotonic()  # after the send: spacing is send to send
        self._armed = True

    def move_to_pose(self, pose: Sequence[float], gripper_m: float | None = None) -> np.ndarray:
        """Target the flange pose (x y z m, rx ry rz rad), optionally with a gripper width (m).
        Returns the pose actually sent, after the safety limits."""
        if self._move_mode not in (MOVE_P, MOVE_L):
            raise PiperError("move_to_pose needs MOVE P or MOVE L: call enter_can_control(MOVE_P) first")
        self._wait_rate_slot()
        with self._send_lock:
            st = self._check_ready(need="ee_pose")
            target, notes = limit_pose_target(pose, st.ee_pose, self.limits)
            frames = [encode_mode(self._move_mode, self._speed_pct), *encode_end_pose(*target)]
            if gripper_m is not None:
                width, more = limit_gripper(gripper_m, self.limits)
                notes += more
                frames.append(encode_gripper(width, self.limits.gripper_effort_nm))
            self._apply_limits(notes)
            try:
                self._send_group(frames)
            finally:  # even when Ctrl-C follows the (whole) group, the watchdog must know a target went out
                self._commanded()
        return target

    def move_to_joints(self, q: Sequence[float], gripper_m: float | None = None) -> np.ndarray:
        """Target joint angles J1..J6 (rad). The forward kinematics of the target must lie in the
        workspace box (a joint target cannot be clipped into a box, so this one always refuses)."""
        if self._move_mode != MOVE_J:
            raise PiperError("move_to_joints needs MOVE J: call enter_can_control(MOVE_J) first")
        self._wait_rate_slot()
        with self._send_lock:
            st = self._check_ready(need="joints")
            target, notes = limit_joint_target(q, st.joints, self.limits)
            xyz = forward_kinematics(target)[:3]
            if np.any(xyz < self.limits.workspace_min_m) or np.any(xyz > self.limits.workspace_max_m):
                raise SafetyError(f"joint target puts the flange at {np.round(xyz, 4).tolist()} m, outside the "
                                  f"workspace box {self.limits.workspace_min_m}..{self.limits.workspace_max_m}")
            frames = [encode_mode(MOVE_J, self._speed_pct), *encode_joints(target)]
            if gripper_m is not None:
                width, more = limit_gripper(gripper_m, self.limits)
                notes += more
                frames.append(encode_gripper(width, self.limits.gripper_effort_nm))
            self._apply_limits(notes)
            try:
                self._send_group(frames)
            finally:  # even when Ctrl-C follows the (whole) group, the watchdog must know a target went out
                self._commanded()
        return target

    def set_gripper(self, width_m: float, effort_nm: float | None = None) -> float:
        """Gripper opening (m, 0 closed .. gripper_max_m open), effort limit in N*m. Returns the width sent."""
        self._wait_rate_slot()
        with self._send_lock:
            self._check_ready(need=None)
            width, notes = limit_gripper(width_m, self.limits)
            effort = self.limits.gripper_effort_nm if effort_nm is None else effort_nm
            frame = encode_gripper(width, effort)
            self._apply_limits(notes)
            self._send_group([frame])
            self._last_command_t = self._last_rate_t = time.monotonic()  # a heartbeat; does not arm the watchdog
        return width

    # --- stopping

    def _hold(self, reason: str, send_target: bool = True) -> None:
        """Stop sending new targets; if feedback is fresh, target the measured pose so the arm stops there."""
        with self._send_lock:
            if self._hold_reason:
                return
            self._hold_reason, self._armed = reason, False
            log.warning("piper: holding: %s", reason)
            st = self.state()
            ages = st.ages(time.monotonic())
            need = "joints" if self._move_mode == MOVE_J else "ee_pose"
            fresh = max(ages["status"], ages[need]) <= self.limits.feedback_timeout_s
            if not (send_target and fresh and self._move_mode is not None and st.status.arm_status == ARM_NORMAL):
                return  # nothing trustworthy to send: the arm keeps its last target
            if self._move_mode == MOVE_J:
                frames = [encode_mode(MOVE_J, self._speed_pct), *encode_joints(st.joints)]
            else:
                frames = [encode_mode(self._move_mode, self._speed_pct), *encode_end_pose(*st.ee_pose)]
            try:
                self._send_group(frames)
            except Exception as e:
                log.error("piper: could not send the hold target: %s", e)

    def _watchdog(self) -> None:
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            if not self._armed or self._hold_reason:
                continue
            now = time.monotonic()
            ages = self.state().ages(now)
            need = "joints" if self._move_mode == MOVE_J else "ee_pose"
            stale = max(ages["status"], ages[need])
            if stale > self.limits.feedback_timeout_s:
                self._hold(f"watchdog: feedback stale for {stale:.2f} s", send_target=False)
            elif now - self._last_command_t > self.limits.policy_timeout_s:
                self._hold(f"watchdog: no command for {now - self._last_command_t:.2f} s (policy stalled?)")

    def stop(self) -> None:
        """Hold: target the measured pose (motors stay on) and refuse new moves until resume()."""
        self._hold("stop() called")

    def resume(self) -> None:
        """Clear a hold; the next move is checked as usual."""
        with self._send_lock:
            self._hold_reason = None
            self._last_command_t = time.monotonic()

    def emergency_stop(self) -> None:
        """0x150 01, sent at once whatever the state. The SDK then needs reset() and two enables to move again."""
        with self._send_lock:
            self._send_group([encode_estop()])
            self._hold_reason, self._armed = "emergency stop", False

    def reset(self) -> None:
        """0x150 02: clears errors, and THE MOTORS LOSE POWER, THE ARM FALLS. Support it first; enable() after."""
        with self._send_lock:
            self._send_group([encode_reset()])
            self._hold_reason, self._armed, self._move_mode = None, False, None

    def close(self) -> None:
        """Stop the reader and watchdog and close the transport. Does not disable: the motors stay on."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=1.0)
        self.transport.close()

    def __enter__(self) -> PiperArm:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self._armed:
                self.stop()
        finally:
            self.close()


def format_state(st: PiperState, now: float | None = None) -> str:
    """Human-readable feedback, as `python piper.py status` prints it."""
    now = time.monotonic() if now is None else now
    ages = st.ages(now)
    c = st.counts
    lines = [f"frames: {c['frames']} ({c['decoded']} decoded, {c['malformed']} malformed, {c['unknown']} unknown, "
             f"{c['foreign_commands']} from another commander)"]
    if st.status:
        s = st.status
        lines.append(f"arm:     {s.describe()}")
        if s.angle_limit_joints or s.comm_error_joints:
            lines.append(f"errors:  angle over limit on J{s.angle_limit_joints}, comm error on J{s.comm_error_joints}")
    if ages["joints"] < math.inf:
        lines.append("joints:  " + "  ".join(f"J{j + 1} {math.degrees(v):8.2f}" for j, v in enumerate(st.joints))
                     + "  deg")
    if ages["ee_pose"] < math.inf:
        p = st.ee_pose
        lines.append(f"pose:    x {p[0] * 1e3:8.2f}  y {p[1] * 1e3:8.2f}  z {p[2] * 1e3:8.2f} mm   rx "
                     f"{math.degrees(p[3]):8.2f}  ry {math.degrees(p[4]):8.2f}  rz {math.degrees(p[5]):8.2f} deg")
    if st.gripper:
        g = st.gripper
        faults = f", faults: {', '.join(g.faults)}" if g.faults else ""
        lines.append(f"gripper: {g.width_m * 1e3:.2f} mm, effort {g.effort_nm:.3f} N*m, "
                     f"{'enabled' if g.enabled else 'disabled'}{faults}")
    if any(st.low_speed):
        on_off = [f"J{j + 1} {'on ' if on else 'off'}" for j, on in enumerate(st.motors_enabled)]
        lines.append("drivers: " + "  ".join(on_off))
        lows = [m for m in st.low_speed if m]
        lines.append(f"         {min(m.bus_voltage_v for m in lows):.1f} V, driver up to "
                     f"{max(m.driver_temp_c for m in lows):.0f} C, "
                     f"motor up to {max(m.motor_temp_c for m in lows):.0f} C")
        faults = {f"J{m.motor}": m.faults for m in lows if m.faults}
        if faults:
            lines.append(f"faults:  {faults}")
    return "\n".join(lines)


# =================================================================================================
# 6. CLI: status, run (the policy loop), estop
# =================================================================================================

# --- Cameras: OpenCV if installed (imported lazily), or blank frames.


def _import_cv2():
    try:
        import cv2
    except ImportError as e:
        raise PiperError("OpenCV is not installed: `pip install opencv-python` (or pass --third-cam blank "
                         "--wrist-cam blank to try the loop without cameras)") from e
    return cv2


class BlankCamera:
    """Black 480x640 frames, for --sim and plumbing checks."""

    name = "blank"

    def read(self) -> np.ndarray:
        return np.zeros((480, 640, 3), np.uint8)  # (H, W, 3) uint8 RGB

    def close(self) -> None:
        pass


class OpenCVCamera:
    """An OpenCV capture: a device index ("0") or a path / URL. read() gives (H, W, 3) uint8 RGB."""

    def __init__(self, source: str):
        cv2 = _import_cv2()
        self.name = source
        self._cap = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self._cap.isOpened():
            raise PiperError(f"cannot open camera {source!r}: check `ls /dev/video*` and that no other program uses it")

    def read(self) -> np.ndarray:
        ok, bgr = self._cap.read()
        if not ok:
            raise PiperError(f"camera {self.name!r} stopped delivering frames")
        return np.ascontiguousarray(bgr[..., ::-1])  # OpenCV is BGR; the policy wants RGB

    def close(self) -> None:
        self._cap.release()


def open_camera(source: str):
    return BlankCamera() if source == "blank" else OpenCVCamera(source)


def square_resize(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) uint8: centre-crop to a square, then resize (OpenCV's INTER_AREA
    when OpenCV is installed, else nearest neighbour). Resize as your training data was resized."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise PiperError(f"camera frame must be (H, W, 3), got {img.shape}")
    h, w = img.shape[:2]
    s = min(h, w)
    img = img[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]  # (s, s, 3)
    try:
        import cv2
        return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA).astype(np.uint8)
    except ImportError:
        idx = ((np.arange(size) + 0.5) * s / size).astype(int)  # centre of each output pixel
        return np.ascontiguousarray(img[idx][:, idx]).astype(np.uint8)


# --- Policy glue: the only place that touches acvla.py (imported lazily: piper.py needs no torch).


def load_policy(ckpt: str, device: str = "cpu"):
    """acvla.load_policy(ckpt, device) -> object with .image_size (int S) and .act(obs, instruction) -> (7,)."""
    if ckpt == "demo":
        return DemoPolicy()
    try:
        import acvla
    except ImportError as e:
        raise PiperError(f"cannot import acvla.py ({e}): run from the repository root with its requirements "
                         "installed (`pip install -r requirements.txt`), or use --ckpt demo") from e
    if not hasattr(acvla, "load_policy"):
        raise PiperError("acvla.py has no load_policy(ckpt_path, device): update your checkout of the repository")
    return acvla.load_policy(ckpt, device=device)


class DemoPolicy:
    """A stand-in policy for plumbing checks (--ckpt demo): a 1 cm circle in the horizontal plane,
    40 steps per turn, gripper open for the first half turn and closed for the second."""

    image_size = 64

    def __init__(self):
        self.k = 0

    def act(self, obs: dict, instruction: str) -> np.ndarray:
        a0, a1 = 2 * math.pi * self.k / 40, 2 * math.pi * (self.k + 1) / 40
        self.k += 1
        d = 0.01 * np.array([math.cos(a1) - math.cos(a0), math.sin(a1) - math.sin(a0)])
        return np.array([d[0], d[1], 0.0, 0.0, 0.0, 0.0, -1.0 if (self.k - 1) % 40 < 20 else 1.0], np.float32)


def make_observation(third: np.ndarray, wrist: np.ndarray, st: PiperState, image_size: int) -> dict:
    """The policy's input: {"third", "wrist": uint8 (S, S, 3) RGB, "ee_pose": float32 (6,) m + rad,
    "gripper": float32 () opening in m}."""
    return {"third": square_resize(third, image_size), "wrist": square_resize(wrist, image_size),
            "ee_pose": st.ee_pose.astype(np.float32),
            "gripper": np.asarray(st.gripper.width_m if st.gripper else 0.0, dtype=np.float32)}


def action_to_targets(action, ee_pose) -> tuple[np.ndarray, float]:
    """(7,) action -> (pose target (6,), gripper width m). pose = ee_pose + [dx dy dz (m), drx dry drz (rad)]
    per step, angles wrapped; width = GRIPPER_OPEN_M * (1 - g) / 2 with g clipped to [-1 open, +1 closed]."""
    a = np.asarray(action, dtype=float).reshape(-1)
    if a.shape != (7,):
        raise PiperError(f"the policy returned an action of shape {np.asarray(action).shape}, expected (7,)")
    if not np.all(np.isfinite(a)):
        raise SafetyError(f"the policy returned a non-finite action {a.tolist()}")
    pose = np.asarray(ee_pose, dtype=float) + a[:6]
    pose[3:] = wrap_angle(pose[3:])
    g = float(np.clip(a[6], -1.0, 1.0))
    return pose, GRIPPER_OPEN_M * (1.0 - g) / 2.0


def run_policy(arm: PiperArm, policy, instruction: str, third_cam, wrist_cam, rate_hz: float = 10.0,
               max_steps: int | None = None, speed_pct: float = 30.0, echo=print) -> int:
    """Enable, enter MOVE P, then at rate_hz: read cameras + feedback, act, send the targets. Returns
    the number of steps done. Any exit (the end, an error, Ctrl-C) holds the arm; it stays enabled."""
    arm.enable()
    arm.enter_can_control(MOVE_P, speed_pct)
    period, step = 1.0 / rate_hz, 0
    next_t = time.monotonic()
    try:
        while max_steps is None or step < max_steps:
            st = arm.state()
            obs = make_observation(third_cam.read(), wrist_cam.read(), st, int(policy.image_size))
            action = policy.act(obs, instruction)
            pose, width = action_to_targets(action, st.ee_pose)
            sent = arm.move_to_pose(pose, gripper_m=width)
            step += 1
            if step == 1 or step % int(max(rate_hz, 1)) == 0:
                echo(f"step {step:5d}  xyz {np.round(sent[:3] * 1e3, 1).tolist()} mm  gripper {width * 1e3:.1f} mm"
                     f"  clipped {arm.clipped}")
            next_t += period
            late = time.monotonic() - next_t
            if late > period:  # the policy is slower than the control rate: do not try to catch up
                log.warning("piper: step %d is %.0f ms late; lower --rate", step, late * 1e3)
                next_t = time.monotonic()
            time.sleep(max(0.0, next_t - time.monotonic()))
    finally:
        arm.stop()
    return step


# --- Argument parsing and commands


def _add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--can", metavar="IFACE", help="SocketCAN interface, e.g. can0 (Linux)")
    g.add_argument("--slcan", metavar="PORT", help="slcan serial adapter, e.g. /dev/ttyACM0")
    g.add_argument("--python-can", metavar="INTERFACE:CHANNEL", help="any python-can bus, e.g. pcan:PCAN_USBBUS1")
    g.add_argument("--sim", action="store_true", help="a simulated PIPER on an in-memory bus (no hardware)")


def open_bus(args) -> tuple[Transport, SimPiper | None]:
    """The transport the flags name, and the simulated arm behind it for --sim."""
    if args.sim:
        bus = MemoryBus()
        return bus.open("host"), SimPiper(bus.open("sim")).start()
    if args.can:
        return SocketCANBus(args.can), None
    if args.slcan:
        return SlcanBus(args.slcan), None
    interface, sep, channel = args.python_can.partition(":")
    if not sep:
        raise PiperError("--python-can wants INTERFACE:CHANNEL, e.g. pcan:PCAN_USBBUS1")
    return PythonCanBus(interface, channel), None


def cmd_status(args) -> int:
    transport, sim = open_bus(args)
    arm = PiperArm(transport)
    try:
        arm.connect(timeout_s=args.timeout)
        deadline = time.monotonic() + DRIVER_INFO_TIMEOUT_S  # the slow driver frames may lag behind
        while arm.state().ages(time.monotonic())["drivers"] == math.inf and time.monotonic() < deadline:
            time.sleep(0.01)
        print(f"PIPER on {transport.name}")
        print(format_state(arm.state()))
    finally:
        arm.close()
        if sim:
            sim.close()
    return 0


def cmd_estop(args) -> int:
    transport, sim = open_bus(args)
    try:
        transport.send(encode_estop())
        print(f"sent quick stop {encode_estop()} on {transport.name}. To move again: support the arm, reset "
              "(0x150 02: the motors lose power), then enable twice.")
    finally:
        transport.close()
        if sim:
            sim.close()
    return 0


def cmd_run(args) -> int:
    lo, hi = (tuple(args.workspace[0::2]), tuple(args.workspace[1::2])) if args.workspace else (None, None)
    limits = SafetyLimits(max_step_m=args.max_step_m, max_step_rad=math.radians(args.max_step_deg),
                          policy_timeout_s=args.policy_timeout, gripper_effort_nm=args.gripper_effort,
                          **({"workspace_min_m": lo, "workspace_max_m": hi} if lo else {}))
    policy = load_policy(args.ckpt, args.device)  # before touching the arm: a bad checkpoint fails fast
    third = open_camera(args.third_cam or ("blank" if args.sim else "0"))
    wrist = open_camera(args.wrist_cam or ("blank" if args.sim else "1"))
    transport, sim = open_bus(args)
    arm = PiperArm(transport, limits, dry_run=args.dry_run)
    try:
        arm.connect(timeout_s=args.timeout)
        print(f"PIPER on {transport.name}{' (dry run: frames are printed, not sent)' if args.dry_run else ''}")
        print(f"workspace {limits.workspace_min_m}..{limits.workspace_max_m} m, step <= {limits.max_step_m} m / "
              f"{args.max_step_deg:.1f} deg, {args.rate} Hz, speed {args.speed} %. Ctrl-C stops (the arm holds).")
        steps = run_policy(arm, policy, args.instruction, third, wrist, rate_hz=args.rate,
                           max_steps=args.steps or None, speed_pct=args.speed)
        print(f"done after {steps} steps; the arm holds its pose, motors on.")
    except KeyboardInterrupt:
        print("Ctrl-C: stopped; the arm holds its pose, motors on.")
    finally:
        arm.close()
        third.close()
        wrist.close()
        if sim:
            sim.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piper.py", description=__doc__.split("\n")[0],
                                     epilog="Try --sim first; add --dry-run on the real arm before the first run.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("status", help="print the decoded feedback once")
    _add_bus_args(p)
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for feedback")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("run", help="run a trained AC-VLA policy on the arm")
    _add_bus_args(p)
    p.add_argument("--ckpt", required=True, help="checkpoint for acvla.load_policy, or 'demo' (a 1 cm circle)")
    p.add_argument("--instruction", default="", help="the language instruction given to the policy")
    p.add_argument("--device", default="cpu", help="torch device for the policy")
    p.add_argument("--rate", type=float, default=10.0, help="control rate, Hz (one action per step)")
    p.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: until Ctrl-C)")
    p.add_argument("--speed", type=float, default=30.0, help="PIPER speed percent, 0..100")
    p.add_argument("--third-cam", default=None,
                   help="third-person camera: index, path or 'blank' (default 0; blank with --sim)")
    p.add_argument("--wrist-cam", default=None,
                   help="wrist camera: index, path or 'blank' (default 1; blank with --sim)")
    p.add_argument("--dry-run", action="store_true", help="print the frames instead of sending them")
    p.add_argument("--workspace", type=float, nargs=6, metavar=("XMIN", "XMAX", "YMIN", "YMAX", "ZMIN", "ZMAX"),
                   help="flange workspace box in metres (default 0 0.55 -0.4 0.4 0.1 0.6)")
    p.add_argument("--max-step-m", type=float, default=0.02, help="largest position step per command, m")
    p.add_argument("--max-step-deg", type=float, default=math.degrees(0.10), help="largest angle step per command, deg")
    p.add_argument("--policy-timeout", type=float, default=1.0, help="watchdog: hold if no command for this long, s")
    p.add_argument("--gripper-effort", type=float, default=1.0, help="gripper effort limit, N*m (0..5)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for feedback")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("estop", help="send a quick stop (0x150 01)")
    _add_bus_args(p)
    p.set_defaults(func=cmd_estop)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        return args.func(args)
    except (PiperError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
