"""The rig protocol's packet codec: bytes in, named tuples out, and back.

This module is pure: no sockets, no clock. The server's UDP plant and the rig emulator both use it,
and ``docs/rig-protocol.md`` describes the same layouts byte by byte for hardware authors.

Two packets, both in network byte order (big-endian, what LabVIEW's Flatten To String writes):

* **command** (server -> rig, every tick, 32 bytes): magic ``PAMC``, version, flags (``HOLD``),
  the command's sequence number, the two valve voltages u1, u2 (V, float64).
* **measurement** (rig -> server, every rig tick, 40 bytes): magic ``PAMM``, version, status flags,
  the rig's own sequence number, the sequence number of the command in force (echoed) and how long
  the rig has held it (us), the rig's timestamp (us), theta (deg, float64).

Decoding never raises anything but :class:`PacketError`, whatever the bytes: the server must be
able to drop a bad datagram and carry on. Sequence numbers are unsigned 32-bit and wrap; compare
them with :func:`seq_delta` (serial-number arithmetic), never with ``<``.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

__all__ = [
    "CMD_HOLD",
    "COMMAND_MAGIC",
    "COMMAND_SIZE",
    "ECHO_AGE_NONE",
    "MEASUREMENT_MAGIC",
    "MEASUREMENT_SIZE",
    "SEQ_MOD",
    "STATUS_CMD_TIMEOUT",
    "STATUS_EMULATED",
    "STATUS_FAULT_MASK",
    "STATUS_HOLDING",
    "STATUS_HW_ESTOP",
    "STATUS_OVERRUN",
    "STATUS_SENSOR_FAULT",
    "VERSION",
    "Command",
    "Measurement",
    "PacketError",
    "decode",
    "decode_command",
    "decode_measurement",
    "encode_command",
    "encode_measurement",
    "seq_delta",
    "seq_next",
    "status_names",
]

#: Protocol version carried in byte 4 of both packets.
VERSION = 1
COMMAND_MAGIC = b"PAMC"
MEASUREMENT_MAGIC = b"PAMM"
#: Sequence numbers are taken modulo 2**32.
SEQ_MOD = 1 << 32

# magic, version, flags, reserved u16, seq, reserved u32, u1, u2
_COMMAND = struct.Struct(">4sBBHIIdd")
# magic, version, status, reserved u16, seq, echo_seq, echo_age_us, reserved u32, t_us, theta
_MEASUREMENT = struct.Struct(">4sBBHIIIIQd")
COMMAND_SIZE = _COMMAND.size
MEASUREMENT_SIZE = _MEASUREMENT.size

#: Command flag: put the valves in the safe state (both at u0 = 2 V, P0) whatever u1, u2 say.
CMD_HOLD = 0x01

#: Status: the valves are in the safe state (asked for by HOLD or by the rig's own timeout).
STATUS_HOLDING = 0x01
#: Status: no valid command for longer than the rig's command timeout; it holds on its own.
STATUS_CMD_TIMEOUT = 0x02
#: Status: the angle sensor reading is invalid (open potentiometer, ADC out of range).
STATUS_SENSOR_FAULT = 0x04
#: Status: the hardware emergency stop is pressed.
STATUS_HW_ESTOP = 0x08
#: Status: the rig missed one of its own tick deadlines since the previous packet.
STATUS_OVERRUN = 0x10
#: Status: the rig is the software emulator, not hardware.
STATUS_EMULATED = 0x80
#: Status bits that mean the server's commands are not being applied: the server trips on them.
STATUS_FAULT_MASK = STATUS_CMD_TIMEOUT | STATUS_SENSOR_FAULT | STATUS_HW_ESTOP

#: ``echo_age_us`` when the rig has not received any command yet.
ECHO_AGE_NONE = 0xFFFFFFFF

_STATUS_NAMES = (
    (STATUS_HOLDING, "holding"),
    (STATUS_CMD_TIMEOUT, "cmd_timeout"),
    (STATUS_SENSOR_FAULT, "sensor_fault"),
    (STATUS_HW_ESTOP, "hw_estop"),
    (STATUS_OVERRUN, "overrun"),
    (STATUS_EMULATED, "emulated"),
)

# Valve command range (V) a rig accepts; ITV2030-212S input (pam_control.valves).
_VALVE_MIN_V = 0.0
_VALVE_MAX_V = 5.0


class PacketError(ValueError):
    """A datagram is not a valid packet (or a field cannot be encoded).

    Attributes
    ----------
    reason : str
        Short code: ``"type"``, ``"truncated"``, ``"magic"``, ``"version"``, ``"length"`` or
        ``"range"``.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


class Command(NamedTuple):
    """A decoded command packet (server -> rig).

    Attributes
    ----------
    seq : int
        The server's sequence number, u32 (increments by one per tick, wraps).
    u1_v, u2_v : float
        Valve command voltages (V), in [0, 5].
    flags : int
        Bit field; :data:`CMD_HOLD` asks for the safe state.
    """

    seq: int
    u1_v: float
    u2_v: float
    flags: int = 0

    @property
    def hold(self) -> bool:
        """True when the command asks for the safe state."""
        return bool(self.flags & CMD_HOLD)


class Measurement(NamedTuple):
    """A decoded measurement packet (rig -> server).

    Attributes
    ----------
    seq : int
        The rig's sequence number, u32: its tick counter (wraps).
    echo_seq : int
        Sequence number of the command in force when theta was sampled (0: none yet).
    echo_age_us : int
        Time from the rig receiving that command to sending this packet (us);
        :data:`ECHO_AGE_NONE` if no command yet.
    t_us : int
        The rig's own monotonic timestamp of the sample (us), u64.
    theta_deg : float
        The measured angle (deg); may be non-finite if the rig says so -- the server trips.
    status : int
        Status bit field (``STATUS_*``).
    """

    seq: int
    echo_seq: int
    echo_age_us: int
    t_us: int
    theta_deg: float
    status: int = 0

    @property
    def fault(self) -> bool:
        """True when a status bit says the rig is not applying the server's commands."""
        return bool(self.status & STATUS_FAULT_MASK)


def status_names(status: int) -> list[str]:
    """Names of the set status bits, e.g. ``["holding", "cmd_timeout"]``."""
    return [name for bit, name in _STATUS_NAMES if status & bit]


def seq_delta(a: int, b: int) -> int:
    """Signed distance from ``b`` to ``a`` modulo 2**32, in [-2**31, 2**31).

    Positive when ``a`` is newer than ``b`` (RFC 1982 serial-number arithmetic).
    """
    return ((a - b + (1 << 31)) % SEQ_MOD) - (1 << 31)


def seq_next(seq: int) -> int:
    """The sequence number after ``seq``, wrapping at 2**32 and skipping 0 (0 means "none")."""
    n = (seq + 1) % SEQ_MOD
    return 1 if n == 0 else n


def encode_command(seq: int, u1_v: float, u2_v: float, flags: int = 0) -> bytes:
    """Encode a command packet.

    Parameters
    ----------
    seq : int
        Sequence number in [0, 2**32).
    u1_v, u2_v : float
        Valve voltages (V), finite and in [0, 5].
    flags : int
        Flag bits in [0, 255].

    Returns
    -------
    bytes
        :data:`COMMAND_SIZE` bytes.

    Raises
    ------
    PacketError
        With ``reason="range"`` if a field is out of range.
    """
    _check_volts("u1_v", u1_v)
    _check_volts("u2_v", u2_v)
    try:
        return _COMMAND.pack(COMMAND_MAGIC, VERSION, flags, 0, seq, 0, u1_v, u2_v)
    except struct.error as exc:
        raise PacketError("range", f"command field out of range: {exc}") from None


def encode_measurement(
    seq: int,
    echo_seq: int,
    echo_age_us: int,
    t_us: int,
    theta_deg: float,
    status: int = 0,
) -> bytes:
    """Encode a measurement packet.

    Parameters
    ----------
    seq, echo_seq : int
        Sequence numbers in [0, 2**32).
    echo_age_us : int
        Microseconds in [0, 2**32); saturate at :data:`ECHO_AGE_NONE`.
    t_us : int
        Rig timestamp (us) in [0, 2**64).
    theta_deg : float
        Angle (deg).
    status : int
        Status bits in [0, 255].

    Returns
    -------
    bytes
        :data:`MEASUREMENT_SIZE` bytes.

    Raises
    ------
    PacketError
        With ``reason="range"`` if a field is out of range.
    """
    try:
        return _MEASUREMENT.pack(
            MEASUREMENT_MAGIC, VERSION, status, 0, seq, echo_seq, echo_age_us, 0, t_us, theta_deg
        )
    except struct.error as exc:
        raise PacketError("range", f"measurement field out of range: {exc}") from None


def decode_command(data: object) -> Command:
    """Decode a command packet.

    Parameters
    ----------
    data : bytes-like
        One datagram.

    Returns
    -------
    Command

    Raises
    ------
    PacketError
        For anything that is not a valid version-1 command: wrong type, short, wrong magic,
        unknown version, wrong length, or a voltage that is non-finite or outside [0, 5] V.
        Never any other exception.
    """
    raw = _as_bytes(data)
    _check_header(raw, COMMAND_MAGIC, COMMAND_SIZE, "command")
    _, _, flags, _, seq, _, u1, u2 = _COMMAND.unpack(raw)
    if not (_VALVE_MIN_V <= u1 <= _VALVE_MAX_V and _VALVE_MIN_V <= u2 <= _VALVE_MAX_V):
        # NaN fails both comparisons, so this also rejects non-finite values.
        raise PacketError("range", f"command u1_v, u2_v must be in [0, 5] V (got {u1!r}, {u2!r})")
    return Command(seq, u1, u2, flags)


def decode_measurement(data: object) -> Measurement:
    """Decode a measurement packet.

    Parameters
    ----------
    data : bytes-like
        One datagram.

    Returns
    -------
    Measurement
        theta may be non-finite (a rig reporting a broken sensor): the server, not the codec,
        decides what that means.

    Raises
    ------
    PacketError
        For anything that is not a valid version-1 measurement. Never any other exception.
    """
    raw = _as_bytes(data)
    _check_header(raw, MEASUREMENT_MAGIC, MEASUREMENT_SIZE, "measurement")
    _, _, status, _, seq, echo, age, _, t_us, theta = _MEASUREMENT.unpack(raw)
    return Measurement(seq, echo, age, t_us, theta, status)


def decode(data: object) -> Command | Measurement:
    """Decode either packet, chosen by its magic.

    Raises
    ------
    PacketError
        As :func:`decode_command` / :func:`decode_measurement`.
    """
    raw = _as_bytes(data)
    if raw[:4] == COMMAND_MAGIC:
        return decode_command(raw)
    return decode_measurement(raw)


def _as_bytes(data: object) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, bytearray | memoryview):
        try:
            return bytes(data)
        except (TypeError, ValueError, BufferError) as exc:  # exotic memoryviews
            raise PacketError("type", f"cannot read the datagram's bytes: {exc}") from None
    raise PacketError("type", f"a packet must be bytes (got {type(data).__name__})")


def _check_header(raw: bytes, magic: bytes, size: int, kind: str) -> None:
    n = len(raw)
    if n < 5:
        raise PacketError("truncated", f"{kind} packet truncated: {n} bytes, need {size}")
    if raw[:4] != magic:
        raise PacketError("magic", f"not a {kind} packet: magic {raw[:4]!r}, expected {magic!r}")
    if raw[4] != VERSION:
        raise PacketError("version", f"{kind} packet version {raw[4]} unsupported (know {VERSION})")
    if n < size:
        raise PacketError("truncated", f"{kind} packet truncated: {n} bytes, need {size}")
    if n > size:
        raise PacketError(
            "length", f"{kind} packet too long: {n} bytes, version {VERSION} has {size}"
        )


def _check_volts(name: str, v: float) -> None:
    if not (isinstance(v, int | float) and math.isfinite(v) and _VALVE_MIN_V <= v <= _VALVE_MAX_V):
        raise PacketError("range", f"{name} must be a finite voltage in [0, 5] V (got {v!r})")
