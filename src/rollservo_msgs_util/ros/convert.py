"""Message <-> core conversions (stamps, named-value JointStates)."""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

from builtin_interfaces.msg import Time

NS_PER_S = 1_000_000_000


def stamp_from_ns(ns: int) -> Time:
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation: plain CDR, little endian
_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")


def _align(out: bytearray, n: int) -> None:
    out += bytes(-(len(out) - 4) % n)  # CDR aligns from the end of the encapsulation


def _put_string(out: bytearray, text: str) -> None:
    _align(out, 4)
    data = text.encode() + b"\0"
    out += _U32.pack(len(data)) + data


def joint_state_cdr(
    stamp_ns: int, frame_id: str, names: Sequence[str], position: Sequence[float]
) -> tuple[bytes, int]:
    """A sensor_msgs/JointState (empty velocity and effort) serialised as Fast DDS does
    (XCDR1, little endian; byte-equal on every message of a rig bag), and the offset of
    ``position[0]`` in it."""
    out = bytearray(_CDR_LE)
    out += _STAMP.pack(*divmod(int(stamp_ns), NS_PER_S))
    _put_string(out, frame_id)
    _align(out, 4)
    out += _U32.pack(len(names))
    for name in names:
        _put_string(out, name)
    _align(out, 4)
    out += _U32.pack(len(position))
    _align(out, 8)
    at = len(out)
    out += struct.pack(f"<{len(position)}d", *position)
    _align(out, 4)
    out += struct.pack("<II", 0, 0)
    return bytes(out), at


def joint_state_from_cdr(data: bytes) -> tuple[int, str, tuple[float, ...]]:
    """(stamp ns, frame_id, position) of a serialised little-endian sensor_msgs/JointState
    from any writer: every length is checked, anything else is a ValueError. (Bags are
    decoded in bulk by `rollservo_msgs_util.bag.series.decode_joint_states`.)"""
    if data[:2] != b"\x00\x01":
        raise ValueError("not a little-endian CDR message")

    def count(at: int) -> tuple[int, int]:
        at += -(at - 4) % 4
        (n,) = _U32.unpack_from(data, at)
        if n > len(data):
            raise ValueError("not a JointState: a length past the end of the message")
        return n, at + 4

    def doubles(at: int) -> tuple[tuple[float, ...], int]:
        n, at = count(at)
        at += -(at - 4) % 8 if n else 0
        return struct.unpack_from(f"<{n}d", data, at), at + 8 * n

    try:
        sec, nanosec = _STAMP.unpack_from(data, 4)
        n, at = count(12)
        if n < 1:
            raise ValueError("not a JointState: a string without its terminator")
        frame_id = data[at : at + n - 1].decode()
        at += n
        names, at = count(at)
        for _ in range(names):
            n, at = count(at)
            at += n
        position, at = doubles(at)
        _velocity, at = doubles(at)
        _effort, at = doubles(at)  # read, so a message cut short is refused
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"not a JointState: {exc}") from None
    return sec * NS_PER_S + nanosec, frame_id, position


class NamedValuesMessage:
    """One named-value JointState per topic, serialised once: names and ``frame_id`` are
    fixed, each `fill` writes only the stamp and the values into the CDR bytes, which
    ``Publisher.publish`` sends as they are (rclpy's conversion of a JointState to C and
    its serialisation cost ~7 us of each publish here)."""

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        self.data, self._values_at = joint_state_cdr(0, frame_id, names, [0.0] * len(names))
        self._buffer = bytearray(self.data)
        self._values = struct.Struct(f"<{len(names)}d")

    def fill(self, stamp_ns: int, values: Sequence[float]) -> bytes:
        """The message with this stamp and these values (one per name)."""
        _STAMP.pack_into(self._buffer, 4, *divmod(stamp_ns, NS_PER_S))
        self._values.pack_into(self._buffer, self._values_at, *values)
        self.data = bytes(self._buffer)
        return self.data


def float64_from_cdr(data: bytes) -> float:
    """``std_msgs/Float64.data`` of a serialised message (CDR, either byte order); inf (a
    rejected value, never the NaN "release") if the message is too short to hold one."""
    if len(data) < 12:
        return math.inf
    return struct.unpack_from("<d" if data[1] == 1 else ">d", data, 4)[0]
