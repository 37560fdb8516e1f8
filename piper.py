"""piper.py: drive a real AgileX PIPER arm over CAN with a trained AC-VLA policy, safely.

The paper's real-world runs (Sec. 4.4) use a 6-DoF PIPER with a wrist and a third-person camera.
This drives your own PIPER with the standard library and numpy (no vendor SDK, no ROS); the wire
format follows AgileX's piper_sdk 0.6.2 (protocol "V2", firmware >= V1.5-2). Tests:
`python -m pytest -q test_acvla.py -k piper`.

    python piper.py status --sim                               # CPU only, the simulated arm
    python piper.py run --sim --ckpt demo --steps 40           # a built-in demo policy
    python piper.py run --sim --ckpt demo --steps 3 --dry-run  # print the frames, send nothing
    sudo ip link set can0 up type can bitrate 1000000          # the real arm, once per boot
    python piper.py ready --can can0 --workspace 0.15 0.55 -0.22 0.22 0.01 0.30
    python piper.py run --can can0 --workspace 0.15 0.55 -0.22 0.22 0.01 0.30 --ckpt CKPT \\
        --instruction "put the banana on the plate" --third-cam /dev/video0 --wrist-cam /dev/video2
    python piper.py estop --can can0       # from a second terminal: THE ARM SINKS, no hold

One control step, at the checkpoint's rate (20 Hz):

    cameras + feedback -> obs: images, fingertip pose, gripper opening (the sim's world frame)
      -> policy.act(obs, instruction) -> a (7,) = [dx dy dz m, drx dry drz rad, g (> 0 closed)]
      -> held target: tip_w += a[:3], |step| <= max_speed / rate; rpy kept unless --free-rotation
      -> world -> base: tip_b = Rz(yaw) tip_w + origin, R_flange = Rz(yaw) R(rpy_w) Rx(pi)
      -> limit_target: within max_lead of the measured tip, in the box, wrist out of the keep-out
      -> refused (the arm holds) on stale feedback, a joint beyond its limit or jumping, an error
         state, drivers off, another commander; the watchdog holds on the same and on a stall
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
import queue
import select
import signal
import socket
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
ID_ESTOP, ID_MODE, ID_GRIPPER, ID_ENABLE = 0x150, 0x151, 0x159, 0x471  # host -> arm
ID_END_POSE = (0x152, 0x153, 0x154)  # flange target X,Y / Z,RX / RY,RZ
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
MOVE_P = 0x00  # 0x151 B1 / 0x2A1 B2: point to point to an end pose, the only move mode used here
ARM_NORMAL, ARM_ESTOP = 0x00, 0x01  # 0x2A1 B1
CTRL_MODE_NAMES = ("standby", "CAN command control", "teach", "Ethernet", "Wi-Fi", "remote",
                   "linkage teach-input (master arm)", "offline trajectory")
ARM_STATUS_NAMES = ("normal", "emergency stop", "no IK solution", "singularity",
                    "target beyond limit", "joint communication error", "joint brake not released",
                    "collision", "drag-teach over-speed", "joint status error", "other error")
ENABLED_BIT = 1 << 6  # 0x261-0x266 B5: the driver is enabled

M_TO_WIRE, RAD_TO_WIRE, NM_TO_WIRE = 1e6, 180_000.0 / math.pi, 1000.0  # 0.001 mm, deg, N*m
POSE_SCALES = (M_TO_WIRE,) * 3 + (RAD_TO_WIRE,) * 3  # x y z rx ry rz
# Largest |wire value| accepted; the SDK drops feedback beyond these as "abnormal data".
POSE_LIMITS = (1_000_000,) * 3 + (361_000,) * 3  # 1 m, 361 deg
WIRE_MAX_JOINT, WIRE_MAX_GRIPPER, WIRE_MAX_EFFORT = 360_000, 150_000, 5_000  # 1 turn, 150 mm, 5 N*m
JOINT_LIMITS_RAD = ((-2.6179, 2.6179), (0.0, 3.14), (-2.967, 0.0),
                    (-1.745, 1.745), (-1.22, 1.22), (-2.09439, 2.09439))  # J1..J6, SDK table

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


class PiperError(Exception):
    """Anything piper.py refuses or cannot do; the one-line message says what to check."""


class SafetyError(PiperError):
    """A safety check refused a command; the run holds the arm."""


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


def encode_mode(speed_pct: float) -> Frame:
    """0x151: CAN control, MOVE P, speed_pct (0..100 %), position-velocity (not MIT), as the SDK.

    >>> str(encode_mode(50))
    '151#0100320000000000'
    """
    speed = to_wire(speed_pct, 1.0, 100, "speed_pct", low=0)
    return Frame(ID_MODE, bytes([CTRL_CAN, MOVE_P, speed, 0, 0, 0, 0, 0]))


def encode_end_pose(pose, ids=ID_END_POSE) -> list[Frame]:
    """0x152-0x154: flange target (x y z m, rx ry rz rad), all three, in order; the simulated arm
    answers with ids=ID_END_POSE_FB (0x2A2-0x2A4), which has the same layout."""
    return _pair_frames(ids, pose, POSE_SCALES, POSE_LIMITS, "x y z rx ry rz")


def encode_joints(q) -> list[Frame]:
    """0x2A5-0x2A7: joint feedback J1..J6 (rad), as the simulated arm reports it."""
    scales, limits = (RAD_TO_WIRE,) * 6, (WIRE_MAX_JOINT,) * 6
    return _pair_frames(ID_JOINTS_FB, q, scales, limits, "J1 J2 J3 J4 J5 J6")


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
        return (f"{mode}, {status}, move mode {self.mode_feed}, {moving}, "
                f"error bits 0x{self.err_code:04X}")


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
# 3. Transports: SocketCAN, slcan serial, python-can (optional), in-memory
# =================================================================================================
# A transport has .name, send(frame), close() and recv(timeout_s) -> (frame, arrival time in
# time.monotonic() s) or None. The arrival time comes from the kernel or the read, not from when
# the reader got round to it, so a backlog behind a busy policy never passes for fresh feedback.

def _wall_to_monotonic(t_wall: float) -> float:
    now_wall, now = time.time(), time.monotonic()
    return now - (now_wall - t_wall) if 0 <= now_wall - t_wall < 1.0 else now  # odd clock: "now"


# --- SocketCAN (Linux kernel CAN, standard library only)
_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: u32 can_id, u8 dlc, 3 pad, 8 data bytes
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
ARPHRD_CAN, SIOCGSTAMP = 280, 0x8906  # /sys/class/net/<if>/type of CAN; ioctl: kernel rx time


def pack_socketcan(frame: Frame) -> bytes:
    return _CAN_FRAME.pack(frame.can_id, len(frame.data), bytes(frame.data).ljust(8, b"\x00"))


def unpack_socketcan(raw: bytes) -> Frame | None:
    """16-byte struct can_frame -> Frame; None for error and remote frames."""
    can_id, dlc, data = _CAN_FRAME.unpack(raw[:_CAN_FRAME.size])
    if can_id & (CAN_ERR_FLAG | CAN_RTR_FLAG):
        return None
    return Frame(can_id & (0x1FFFFFFF if can_id & CAN_EFF_FLAG else 0x7FF), data[:dlc])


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


class SocketCANBus:
    """SocketCAN through socket.AF_CAN (Linux). Several programs may open one interface at once."""

    def __init__(self, channel: str = "can0"):
        self.name = f"SocketCAN {channel}"
        check_can_interface(channel)
        self._sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self._sock.bind((channel,))

    def send(self, frame: Frame) -> None:
        try:
            self._sock.send(pack_socketcan(frame))
        except OSError as e:
            if e.errno == errno.ENOBUFS:  # the TX queue fills when no node acknowledges our frames
                raise PiperError(f"{self.name}: transmit queue full, nobody acknowledges: check "
                                 "the arm's power, CAN-H/CAN-L wiring and bitrate") from e
            raise

    def recv(self, timeout_s: float) -> tuple[Frame, float] | None:
        import fcntl  # Unix only, like SocketCAN

        if not select.select([self._sock], [], [], max(0.0, timeout_s))[0]:
            return None
        frame = unpack_socketcan(self._sock.recv(_CAN_FRAME.size))
        timeval = fcntl.ioctl(self._sock, SIOCGSTAMP, bytes(struct.calcsize("@ll")))
        sec, usec = struct.unpack("@ll", timeval)  # struct timeval: two C longs
        return (frame, _wall_to_monotonic(sec + usec * 1e-6)) if frame else None

    def close(self) -> None:
        self._sock.close()


# --- slcan: a USB serial adapter speaking the Lawicel ASCII protocol (e.g. a CANable). A raw tty
# with termios, not pyserial: the standard library does it in a few lines and adds no dependency.
def format_slcan(frame: Frame) -> bytes:
    """Frame -> b't' + 3 hex ID + DLC + hex data + CR, e.g. b't47180702000000000000\\r'."""
    return f"t{frame.can_id:03X}{len(frame.data)}{bytes(frame.data).hex().upper()}\r".encode()


def parse_slcan(line: bytes) -> Frame | None:
    """One slcan line (no CR) -> Frame; None for acks, remote frames and replies; PiperError if
    garbled. Characters after the data (the optional timestamp) are ignored."""
    line = line.strip(b"\x07\n ")
    if line[:1] not in (b"t", b"T"):
        return None
    n = 3 if line[:1] == b"t" else 8  # T: a 29-bit ID
    try:
        can_id, dlc = int(line[1:1 + n], 16), int(line[1 + n:2 + n], 16)
        hexdata = line[2 + n:2 + n + 2 * dlc].decode("ascii")
        if dlc > 8 or len(hexdata) != 2 * dlc:
            raise ValueError("length")
        return Frame(can_id, bytes.fromhex(hexdata))
    except ValueError as e:
        raise PiperError(f"malformed slcan line {line!r}") from e


class SlcanBus:
    """An slcan adapter at 1 Mbit/s, locked (flock) so that no second program shares it: while
    `run` holds the port, stop the run itself (Ctrl-C, kill -INT)."""

    def __init__(self, port: str = "/dev/ttyACM0", open_delay_s: float = 2.0):
        import fcntl
        import termios
        import tty
        self.name, self.bad_lines, self._buf, self._buf_t = f"slcan {port}", 0, b"", 0.0
        busy = (f"serial port {port} is busy: another program holds it (a running `piper.py run`, "
                f"the piper_sdk, slcand, ModemManager); find it with `fuser -v {port}`")
        try:  # O_NONBLOCK so open() cannot hang on modem lines; blocking again below
            self._fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as e:
            raise PiperError(f"no serial port {port} ({e.strerror}): see `ls /dev/ttyACM*`") from e
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as pyserial's exclusive=True
            tty.setraw(self._fd)
        except (OSError, termios.error) as e:
            os.close(self._fd)
            raise PiperError(busy if isinstance(e, BlockingIOError) else
                             f"{port} is not a serial port ({e})") from e
        os.set_blocking(self._fd, True)
        time.sleep(open_delay_s)  # as python-can: some adapters reset when the port opens
        self._write(b"\r\r\rC\rS8\rO\r")  # flush, close, S8 = 1 Mbit/s, open

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def send(self, frame: Frame) -> None:
        self._write(format_slcan(frame))

    def recv(self, timeout_s: float) -> tuple[Frame, float] | None:
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\r" in self._buf:
                line, self._buf = self._buf.split(b"\r", 1)
                try:
                    frame = parse_slcan(line)
                except PiperError:
                    self.bad_lines += 1
                    continue
                if frame is not None:
                    return frame, self._buf_t  # when the read that completed this line returned
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([self._fd], [], [], remaining)[0]:
                return None
            data = os.read(self._fd, 4096).replace(b"\x07", b"\r")  # BEL: the adapter's "error"
            self._buf, self._buf_t = self._buf[-4096:] + data, time.monotonic()  # no endless line

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._write(b"C\r")
            os.close(self._fd)


# --- python-can (optional, e.g. for a PEAK or Kvaser adapter)
class PythonCanBus:
    """Any python-can interface, e.g. PythonCanBus("pcan", "PCAN_USBBUS1")."""

    def __init__(self, interface: str, channel: str):
        self.name = f"python-can {interface}:{channel}"
        try:
            import can
        except ImportError as e:
            raise PiperError("python-can is not installed (`pip install python-can`); --can and "
                             "--slcan need nothing extra") from e
        self._can = can
        try:
            self._bus = can.Bus(interface=interface, channel=channel, bitrate=PIPER_BITRATE)
        except Exception as e:  # python-can raises many types here (CanError, OSError, ...)
            raise PiperError(f"python-can could not open {interface}:{channel}: {e}") from e

    def send(self, frame: Frame) -> None:
        self._bus.send(self._can.Message(arbitration_id=frame.can_id, data=bytes(frame.data),
                                         is_extended_id=False))

    def recv(self, timeout_s: float) -> tuple[Frame, float] | None:
        msg = self._bus.recv(timeout_s)
        if msg is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        return Frame(msg.arbitration_id, bytes(msg.data)), _wall_to_monotonic(msg.timestamp)

    def close(self) -> None:
        self._bus.shutdown()


# --- In memory (tests, the simulated arm)
class MemoryBus:
    """In-memory CAN: a frame one port sends reaches every other port (not itself); `log` keeps
    the last frames as (monotonic time, sender name, frame)."""

    def __init__(self):
        self.ports, self.lock, self.log = [], threading.Lock(), deque(maxlen=20_000)

    def open(self, name: str = "port") -> MemoryPort:
        port = MemoryPort(self, name)
        with self.lock:
            self.ports.append(port)
        return port


class MemoryPort:
    """One node's connection to a MemoryBus; an unread port drops frames past 10,000."""

    def __init__(self, bus: MemoryBus, name: str):
        self.name, self.bus, self.queue = f"memory:{name}", bus, queue.Queue(maxsize=10_000)

    def send(self, frame: Frame) -> None:
        frame = Frame(frame.can_id, bytes(frame.data))
        with self.bus.lock:
            t = time.monotonic()
            self.bus.log.append((t, self.name, frame))
            for port in self.bus.ports:
                if port is not self and not port.queue.full():
                    port.queue.put_nowait((frame, t))

    def recv(self, timeout_s: float) -> tuple[Frame, float] | None:
        with contextlib.suppress(queue.Empty):
            return self.queue.get(timeout=timeout_s) if timeout_s > 0 else self.queue.get_nowait()
        return None

    def close(self) -> None:
        with self.bus.lock:
            if self in self.bus.ports:
                self.bus.ports.remove(self)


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


# =================================================================================================
# 5. A simulated PIPER, no kinematics: the truths a real arm would tell where the guards need them
# =================================================================================================
SIM_JOINTS = (0.0, 1.2, -1.0, 0.0, 0.6, 0.0)  # rad, J2..J6 as reported (J1 follows the wrist)
SIM_MAX_STEP = np.array([1.0] * 3 + [4.0] * 3)  # m/s, rad/s: how fast the simulated flange moves


class SimPiper:
    """A simulated PIPER on a MemoryBus port, feedback at ~200 Hz. Its flange echoes the last
    complete 0x152-0x154 target, SIM_MAX_STEP at most, settling sag_m low (a steady tracking
    error); J1 reads the wrist's azimuth atan2(y, x), so it jumps when the wrist crosses the base
    axis, as the real IK's does; lowest_tip_z is the lowest the fingertip has been. Drivers report
    enabled enable_delay_s after 0x471; 0x151 is taken unless ignore_mode; 0x150 01 stops it.
    Faults to set: arm_status, teach_input (deaf to commands), mute (no feedback), q[1:]."""

    def __init__(self, port: MemoryPort, pose=None, enable_delay_s: float = 0.02,
                 sag_m: float = 0.0):
        self.port, self.enable_delay_s, self.sag_m = port, enable_delay_s, sag_m
        ready = world_to_base([*SIM_HOME_W, 0, 0, 0], math.pi / 2, np.array([0.35, 0.0, 0.0]))
        self.pose = tip_to_flange(ready, TOOL_M) if pose is None else np.array(pose, dtype=float)
        self.q = np.r_[self._j1(), SIM_JOINTS[1:]]  # (6,) rad
        self.target = self.enable_at = None  # (6,) commanded flange pose; when drivers enable
        self.enabled = self.teach_input = self.mute = self.ignore_mode = False
        self.ctrl_mode, self.move_mode, self.arm_status = CTRL_STANDBY, MOVE_P, ARM_NORMAL
        self.gripper_m, self.lowest_tip_z, self.max_j1_step = 0.0, math.inf, 0.0
        self._parts: dict[int, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sim-piper", daemon=True)

    def start(self) -> SimPiper:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.port.close()

    def _j1(self) -> float:  # the wrist's azimuth: flips by pi when it crosses the base axis
        wrist = tip_to_flange(self.pose, WRIST_TO_FLANGE_M)
        return math.atan2(wrist[1], wrist[0])

    def _loop(self) -> None:
        tick, last = 0, time.monotonic()
        while not self._stop.wait(0.005):
            while (got := self.port.recv(0)) is not None:
                self._handle(*got[0])
            now = time.monotonic()
            self._step(now - last)
            for frame in () if self.mute else self._feedback(drivers=tick % 5 == 0):
                self.port.send(frame)
            tick, last = tick + 1, now

    def _handle(self, cid: int, d: bytes) -> None:
        if self.teach_input:
            return
        if cid == ID_ENABLE and d[1] == 0x02 and not self.enabled and self.enable_at is None:
            self.enable_at = time.monotonic() + self.enable_delay_s
        elif cid == ID_MODE and d[0] == CTRL_CAN and self.enabled and not self.ignore_mode:
            self.ctrl_mode, self.move_mode = CTRL_CAN, d[1]
        elif cid == ID_ESTOP and d[0] == 0x01:
            self.arm_status, self.target = ARM_ESTOP, None
        elif cid in ID_END_POSE:  # a target counts once all three frames arrived, 0x154 last
            self._parts[cid] = struct.unpack(">ii", d)
            if cid == ID_END_POSE[2] and len(self._parts) == 3:
                self.target = np.array([self._parts[i] for i in ID_END_POSE]).ravel() / POSE_SCALES
            if cid == ID_END_POSE[2]:
                self._parts.clear()
        elif cid == ID_GRIPPER:
            width = struct.unpack(">i", d[:4])[0] / M_TO_WIRE
            self.gripper_m = min(max(width, 0.0), GRIPPER_OPEN_M)

    def _step(self, dt: float) -> None:
        if self.enable_at is not None and time.monotonic() >= self.enable_at:
            self.enabled, self.enable_at = True, None
        if (self.enabled and self.ctrl_mode == CTRL_CAN and self.arm_status == ARM_NORMAL
                and self.target is not None):
            goal = self.target - [0, 0, self.sag_m, 0, 0, 0]
            err = np.r_[goal[:3] - self.pose[:3], wrap_angle(goal[3:] - self.pose[3:])]
            self.pose = self.pose + np.clip(err, -SIM_MAX_STEP * dt, SIM_MAX_STEP * dt)
            self.pose[3:] = wrap_angle(self.pose[3:])
        self.lowest_tip_z = min(self.lowest_tip_z, float(tip_to_flange(self.pose, -TOOL_M)[2]))
        j1 = self._j1()
        self.max_j1_step = max(self.max_j1_step, abs(float(wrap_angle(j1 - self.q[0]))))
        self.q[0] = j1

    def _feedback(self, drivers: bool) -> list[Frame]:
        """0x2A1, 0x2A2-0x2A7, 0x2A8 and, if drivers, 0x261-0x266 (24.0 V, 30 C, 28 C, 0 A)."""
        ctrl = CTRL_LINKAGE_TEACH_INPUT if self.teach_input else self.ctrl_mode
        moving = (self.target is not None
                  and np.abs(self.target[:3] - self.pose[:3]).max() > self.sag_m + 1e-4)
        status = struct.pack(">6BH", ctrl, self.arm_status, self.move_mode, 0, int(moving), 0, 0)
        gripper = struct.pack(">ihBx", round(self.gripper_m * M_TO_WIRE), 0, 0)
        driver = struct.pack(">HhbBH", 240, 30, 28, ENABLED_BIT if self.enabled else 0, 0)
        return [Frame(ID_ARM_STATUS, status), *encode_end_pose(self.pose, ID_END_POSE_FB),
                *encode_joints(self.q), Frame(ID_GRIPPER_FB, gripper),
                *(Frame(i, driver) for i in (ID_DRIVERS if drivers else ()))]


# =================================================================================================
# 6. Safety limits and PiperArm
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
    joint_jump_rad: float = 0.3  # hold when a joint's feedback changes more than this at once
    gripper_effort_nm: float = 1.0  # effort limit (0..5 N*m) sent with each gripper command
    feedback_timeout_s: float = 0.25  # feedback older than this is stale (as the SDK's ~0.25 s)
    policy_timeout_s: float = 1.0  # once moving, no new command for this long: the watchdog holds

    def __post_init__(self):
        self.box_min_m, self.box_max_m = tuple(self.box_min_m), tuple(self.box_max_m)
        if len(self.box_min_m) != 3 or any(a >= b for a, b in zip(self.box_min_m, self.box_max_m)):
            raise PiperError(f"workspace box is empty: min {self.box_min_m} must be below max "
                             f"{self.box_max_m}")
        for name in ("max_lead_m", "max_lead_rad", "joint_jump_rad", "feedback_timeout_s",
                     "policy_timeout_s", "tool_m", "keepout_m"):
            if not getattr(self, name) >= (0 if name in ("tool_m", "keepout_m") else 1e-9):
                raise PiperError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.gripper_effort_nm <= 5:
            raise PiperError(f"gripper effort must be in [0, 5] N*m, got {self.gripper_effort_nm}")


def limit_target(target, measured, previous, limits: SafetyLimits) -> tuple[np.ndarray, list[str]]:
    """(6,) fingertip pose target (base frame) -> (target to send, notes on what changed). In order:
    at most max_lead from the measured fingertip pose, inside the box; a target whose wrist centre
    enters the keep-out is replaced by the previous target, if that is still within max_lead
    (else SafetyError: the arm holds rather than cross the base axis)."""
    t, m = np.array(target, dtype=float), np.asarray(measured, dtype=float)
    notes, step, dang = [], t[:3] - m[:3], wrap_angle(t[3:] - m[3:])
    if np.linalg.norm(step) > limits.max_lead_m:
        notes.append(f"lead {np.linalg.norm(step):.3f} m > max_lead {limits.max_lead_m}")
        t[:3] = m[:3] + step * (limits.max_lead_m / np.linalg.norm(step))
    if np.abs(dang).max() > limits.max_lead_rad:
        notes.append(f"angle lead {np.abs(dang).max():.2f} rad > max_lead {limits.max_lead_rad}")
        t[3:] = wrap_angle(m[3:] + np.clip(dang, -limits.max_lead_rad, limits.max_lead_rad))
    xyz = np.clip(t[:3], limits.box_min_m, limits.box_max_m)
    if not np.array_equal(xyz, t[:3]):
        notes.append(f"fingertip {np.round(t[:3], 3).tolist()} m outside the box")
        t[:3] = xyz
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
    joint_jump: str = ""  # set by the reader when a joint's feedback jumped; the arm then holds
    counts: Counter = field(default_factory=Counter)  # frames, decoded, malformed, unknown, foreign

    def ages(self, now: float) -> dict[str, float]:
        """Seconds since each kind of FEEDBACK_IDS arrived, from its oldest frame (inf: never)."""
        return {kind: now - min(self.arrived.get(i, -math.inf) for i in ids)
                for kind, ids in FEEDBACK_IDS.items()}

    def drivers_enabled(self) -> bool:
        return all(m is not None and m.status_bits & ENABLED_BIT for m in self.drivers)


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
    enable(); enter_can_control() (confirmed from 0x2A1); move_to_pose() each step; stop() holds."""

    def __init__(self, transport, limits: SafetyLimits | None = None, dry_run: bool = False,
                 echo=print):
        self.transport, self.dry_run, self._echo = transport, dry_run, echo
        self.limits = limits or SafetyLimits()
        self.clipped, self.last_clip = 0, ""  # how many commands a limit changed, and why the last
        self.hold_reason: str | None = None  # set once the arm holds; moves are refused from then
        self._state, self._state_lock = PiperState(), threading.Lock()
        self._send_lock = threading.RLock()  # one frame group at a time (main thread vs watchdog)
        self._speed_pct, self._target, self._last_command_t = 0, None, -math.inf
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
            except Exception as e:  # a pulled adapter: say so, keep trying; staleness trips
                log.warning("piper: %s: %s", self.transport.name, e)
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
            previous_t = st.arrived.get(frame.can_id, -math.inf)
            if msg is not None:
                st.arrived[frame.can_id] = t
            if isinstance(msg, ArmStatus):
                st.status = msg
            elif isinstance(msg, Part):
                values = st.ee_pose if msg.kind == "ee_pose" else st.joints
                jump = np.abs(wrap_angle(np.subtract(msg.values, values[msg.first:msg.first + 2])))
                # a jump across a gap shorter than the staleness limit still counts
                if (msg.kind == "joints" and t - previous_t <= self.limits.feedback_timeout_s
                        and jump.max() > self.limits.joint_jump_rad and not st.joint_jump):
                    st.joint_jump = (f"J{msg.first + 1}/J{msg.first + 2} feedback jumped "
                                     f"{jump.max():.2f} rad")
                values[msg.first:msg.first + 2] = msg.values
            elif isinstance(msg, GripperFeedback):
                st.gripper = msg
            elif msg is not None:
                st.drivers[msg.motor - 1] = msg

    def connect(self, timeout_s: float = 2.0) -> PiperState:
        """Start the reader and watchdog threads; wait for status, pose and joint feedback."""
        for target in (self._reader, self._watchdog) if not self._threads else ():
            self._threads.append(threading.Thread(target=target, daemon=True))
            self._threads[-1].start()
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

    def _send_group(self, frames: list[Frame]) -> None:
        """Send frames back to back: no other group in between, no Ctrl-C in the middle."""
        with self._send_lock, _ctrl_c_deferred():
            for frame in frames:
                if self.dry_run:
                    self._echo(f"dry-run  {frame}")
                else:
                    self.transport.send(frame)

    def _check_ready(self) -> PiperState:
        """SafetyError unless it is safe to command the arm now; returns the state checked."""
        if self.hold_reason:
            raise SafetyError(f"holding ({self.hold_reason})")
        st, now = self.state(), time.monotonic()
        ages, s = st.ages(now), st.status
        for key in ("status", "ee_pose", "joints"):
            if ages[key] > self.limits.feedback_timeout_s:
                raise SafetyError(f"{key} feedback is stale ({ages[key]:.2f} s): check the cable")
        if st.joint_jump:
            raise SafetyError(st.joint_jump + " (the IK flipped near the base axis?)")
        for j, ((lo, hi), q) in enumerate(zip(JOINT_LIMITS_RAD, st.joints)):
            if not lo - 0.02 <= q <= hi + 0.02:  # 0.02 rad of noise: J2 and J3 rest at their limit
                raise SafetyError(f"J{j + 1} reads {math.degrees(q):.1f} deg, beyond its limit "
                                  f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}] deg")
        if s.ctrl_mode not in (CTRL_STANDBY, CTRL_CAN):
            raise SafetyError(f"the arm is under {_name(CTRL_MODE_NAMES, s.ctrl_mode)} control, "
                              "deaf to CAN (teach-input: `cansend can0 470#FC00000000000000`)")
        if now - st.arrived.get("foreign", -math.inf) < FOREIGN_COMMAND_WINDOW_S:
            raise SafetyError("another node sends motion commands on this bus: stop it")
        if s.arm_status != ARM_NORMAL or s.err_code & 0x3F:
            raise SafetyError(f"the arm reports {s.describe()} (README: Stopping)")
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

    def enter_can_control(self, speed_pct: float = 30.0, timeout_s: float = 1.0) -> None:
        """0x151 CAN control in MOVE P, re-sent every 50 ms until 0x2A1 confirms both."""
        def done(st, t0):
            mode = (st.status.ctrl_mode, st.status.mode_feed)
            return st.ages(t0)["status"] < 0 and mode == (CTRL_CAN, MOVE_P)
        self._check_ready()
        frame = encode_mode(speed_pct)
        if not self._confirm(frame, 0.05, timeout_s, done):
            raise PiperError(f"the arm did not confirm CAN control in MOVE P within {timeout_s} s "
                             f"(it reports {self.state().status.describe()}): check the teach "
                             "pendant and `python piper.py status`")
        self._speed_pct = frame.data[2]

    def move_to_pose(self, pose, gripper_m: float | None = None,
                     period_s: float = MIN_COMMAND_PERIOD_S) -> np.ndarray:
        """Target the fingertip pose (base frame: xyz m, flange rx ry rz rad) and optionally a
        gripper opening (m), no sooner than period_s after the last target (so that a per-step
        cap is a speed cap). Returns the pose sent, after every check and limit_target."""
        period_s = max(period_s, MIN_COMMAND_PERIOD_S)
        time.sleep(max(0.0, self._last_command_t + period_s - time.monotonic()))
        with self._send_lock:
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
            try:
                self._send_group(frames)
            finally:  # even if Ctrl-C follows the (whole) group, the watchdog must know of it
                self._last_command_t, self._target = time.monotonic(), target
        return target

    def _hold(self, reason: str) -> None:
        """Take no more targets; with fresh feedback, target the measured pose so the arm stops
        there (the one target that skips limit_target: it is where the arm already is); with
        stale feedback send nothing, blind."""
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
                    self._send_group([encode_mode(self._speed_pct), *encode_end_pose(st.ee_pose)])
                except Exception as e:
                    log.error("piper: could not send the hold target: %s", e)

    def _watchdog(self) -> None:
        """Once moving, hold on whatever move_to_pose would refuse, and on a stalled policy."""
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            if self._target is None or self.hold_reason:  # not moving yet, or holding
                continue
            try:
                self._check_ready()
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
# 7. Cameras, policy glue, the control loop
# =================================================================================================
class Camera:
    """read() -> (H, W, 3) uint8 RGB from a V4L2 / OpenCV capture, its mode set and checked:
    width x height, FOURCC, a one-frame buffer (the default ~4 frames add ~100 ms of lag).
    Camera(None) gives black frames, for --sim and dry runs."""

    def __init__(self, source: str | None, width: int = 640, height: int = 480,
                 fourcc: str = "MJPG"):
        self.name, self.shape, self._cap = source, (height, width, 3), None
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
    image_size, control_hz = 64, 20

    def __init__(self):
        self.k = 0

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


def go_ready(arm: PiperArm, cfg: RunConfig, speed_m_s: float = 0.05, timeout_s: float = 30.0,
             echo=print) -> None:
    """Stream a straight line, every guard on, from the measured fingertip pose to the ready pose
    at speed_m_s (and speed_m_s / tool_m rad/s: the flange end of the tool no faster), then wait
    until the arm reports it there (5 mm, 3 deg) and at target. One far MOVE P target instead
    would leave the path to the arm's planner, unchecked against the box and the keep-out."""
    goal = ready_pose_b(cfg)
    if limit_target(goal, goal, None, arm.limits)[1]:  # (the keep-out raises)
        raise PiperError(f"the ready point {np.round(goal[:3], 3).tolist()} m is outside the box")
    arm.enable()
    arm.enter_can_control(cfg.speed_pct)
    target, deadline = arm.tip(), time.monotonic() + timeout_s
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
# 8. CLI: status, ready, run, estop
# =================================================================================================
def open_bus(args) -> tuple[object, SimPiper | None]:
    """The transport the flags name, and the simulated arm behind it for --sim."""
    if args.sim:
        bus = MemoryBus()
        return bus.open("host"), SimPiper(bus.open("sim")).start()
    if args.can:
        return SocketCANBus(args.can), None
    if args.slcan:
        return SlcanBus(args.slcan, open_delay_s=args.slcan_delay), None
    interface, sep, channel = args.python_can.partition(":")
    if not sep:
        raise PiperError("--python-can wants INTERFACE:CHANNEL, e.g. pcan:PCAN_USBBUS1")
    return PythonCanBus(interface, channel), None


def limits_and_config(args) -> tuple[SafetyLimits, RunConfig | None]:
    """Flags -> validated limits and run config; a real move needs a box above the table."""
    if args.command == "status":
        return SafetyLimits(tool_m=args.tool_m), None
    if not (args.sim or args.dry_run or args.workspace):
        raise PiperError("a real run needs --workspace XMIN XMAX YMIN YMAX ZMIN ZMAX (base, m)")
    box = args.workspace or SIM_BOX_B
    if box[4] < args.table_z:
        raise PiperError(f"--workspace ZMIN {box[4]} is below the table plane (--table-z)")
    limits = SafetyLimits(box[0::2], box[1::2], tool_m=args.tool_m, keepout_m=args.keepout_m,
                          joint_jump_rad=math.radians(args.joint_jump_deg),
                          policy_timeout_s=args.policy_timeout,
                          gripper_effort_nm=args.gripper_effort)
    cfg = RunConfig(math.radians(args.world_yaw_deg), (*args.world_xy, args.table_z),
                    tuple(args.ready), speed_pct=args.speed)
    return limits, cfg


def _with_arm(args, body) -> int:
    """Open the bus and a PiperArm, run body(arm, cfg), close everything; Ctrl-C or SIGTERM holds
    the arm and returns 130."""
    limits, cfg = limits_and_config(args)
    transport, sim = open_bus(args)
    arm = PiperArm(transport, limits, dry_run=args.dry_run)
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
        if sim:
            sim.close()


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
    cams = []
    for flag, src in (("--third-cam", args.third_cam), ("--wrist-cam", args.wrist_cam)):
        if src is None and not (args.sim or args.dry_run):
            raise PiperError(f"a real run needs {flag} (`v4l2-ctl --list-devices`)")
        cams.append(Camera(src, args.cam_width, args.cam_height, args.cam_format))

    def body(arm, cfg):
        cfg.rate_hz, cfg.max_speed_m_s, cfg.max_rot_speed = rate, args.max_speed, args.max_rot_speed
        cfg.free_rotation = args.free_rotation
        dry = " (dry run: frames are printed, not sent)" if args.dry_run else ""
        print(f"PIPER on {arm.transport.name}{dry}; {rate:g} Hz, tip <= {args.max_speed} m/s, "
              f"box {arm.limits.box_min_m}..{arm.limits.box_max_m} m.\nStop: Ctrl-C here or "
              f"`kill -INT {os.getpid()}` (holds); `piper.py estop` on SocketCAN (the arm sinks).")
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
    transport, sim = open_bus(args)
    try:
        transport.send(encode_estop())
        print(f"sent quick stop {encode_estop()} on {transport.name}: the arm SINKS slowly, "
              "support it (README: Stopping).")
    finally:
        transport.close()
        if sim:
            sim.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="piper.py", description=__doc__.split("\n")[0],
                                     epilog="Try --sim first; add --dry-run on the real arm first.")
    sub = parser.add_subparsers(dest="command", required=True)
    F = float
    common = [("--slcan-delay", F, 2.0, "s to wait after opening an slcan port (2: adapters that "
                                        "reset on open; a CANable: 0)"),
              ("--timeout", F, 2.0, "s to wait for feedback"),
              ("--tool-m", F, TOOL_M, "flange -> fingertip point along the flange z axis, m")]
    arm = [("--table-z", F, 0.0, "table top in the base frame, m (0: the arm stands on it); the "
                                 "box may not reach below it; the world frame's z = 0"),
           ("--world-yaw-deg", F, 90.0, "rotation about z from the world frame to the base, deg"),
           ("--keepout-m", F, 0.12, "keep the wrist centre this far from the base axis, m"),
           ("--joint-jump-deg", F, 17.0, "hold when a joint's feedback jumps more than this, deg"),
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
           ("--cam-format", str, "MJPG", "camera FOURCC, e.g. MJPG or YUYV")]
    for name, func, text, flags in (
            ("status", cmd_status, "print the decoded feedback once", common),
            ("ready", cmd_ready, "move slowly to the ready pose and confirm it", common + arm),
            ("run", cmd_run, "run a trained policy from the ready pose", common + arm + run),
            ("estop", cmd_estop, "quick stop (0x150 01): the arm sinks, it does not hold", common)):
        p = sub.add_parser(name, help=text, description=text)
        p.set_defaults(func=func)
        g = p.add_mutually_exclusive_group(required=True)
        g.add_argument("--can", metavar="IFACE", help="SocketCAN interface, e.g. can0 (Linux)")
        g.add_argument("--slcan", metavar="PORT", help="slcan serial adapter, e.g. /dev/ttyACM0")
        g.add_argument("--python-can", metavar="INTERFACE:CHANNEL",
                       help="any python-can bus, e.g. pcan:PCAN_USBBUS1")
        g.add_argument("--sim", action="store_true", help="a simulated PIPER at the ready pose")
        p.add_argument("--dry-run", action="store_true",
                       help="print the frames instead of sending them (status sends none)")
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
    except PiperError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
