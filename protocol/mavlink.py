"""MAVLink 2 with the flight controller, sans-I/O: bytes and `now` in, messages and bytes out."""

# Built on pymavlink's generated `common` dialect. Its MAVLink object writes frames into an
# in-memory outbox and parses bytes handed to it, so nothing here touches a socket; the only clock
# read is pymavlink's own `startup_time = time.time()` in its constructor, which no path used here
# reads back.
#
# `now` is the caller's clock in seconds (the daemon passes the event loop's monotonic clock).
# Message times (time_boot_ms, time_usec) count from `boot_time` on that clock. MAVLink 2 signing
# needs "10 us units since 2015-01-01 UTC"; pymavlink keeps it in `signing.timestamp`, sets it from
# time.time() only in mavutil.setup_signing (not used here), and otherwise just adds 1 per signed
# frame. Before every send and receive the codec raises it to (now + unix_offset_s) on that scale,
# so the timestamp comes from `now`, stays strictly increasing, and the adapter (which alone reads
# the wall clock, once) supplies unix_offset_s = unix time - now.
#
# pymavlink's check_signature records a stream's timestamp before it compares the signature, so a
# forged frame with a timestamp far ahead would make every later genuine frame of that stream look
# like a replay. The codec undoes the record for every frame it rejects.
#
# Rejections are counted by reason, never raised: bad_prefix (bytes before a frame marker),
# bad_crc, unsigned (signing on, frame unsigned), bad_signature (wrong key, or a replayed or
# stale timestamp), mavlink1 (a v1 frame: this link is MAVLink 2 only), unknown_message (an id
# not in the dialect), truncated (a frame cut off at the end of a datagram), malformed (anything
# else pymavlink refuses) and parser_error (pymavlink raised: a last-resort guard, never seen in
# fuzzing).

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import common as mavlink2

from protocol.telemetry import FC_HEARTBEAT_LOST
from teleopd.geometry import (
    Array,
    all_finite,
    enu_ned,
    is_unit_quat,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    rates_frd_flu,
)

MavMessage = Any  # pymavlink message objects (pymavlink ships no type information)

SIGNING_KEY_LEN: Final = 32
SIGNING_EPOCH_UNIX_S: Final = 1_420_070_400  # 2015-01-01T00:00:00Z, MAVLink 2 signing's epoch
SIGNING_TICKS_PER_S: Final = 100_000  # signing timestamps count 10 us units
REASONS: Final = (
    "bad_prefix",
    "bad_crc",
    "unsigned",
    "bad_signature",
    "mavlink1",
    "unknown_message",
    "truncated",
    "malformed",
    "parser_error",
)
INPUT_REASONS: Final = ("non_finite", "implausible_rate", "non_unit_quaternion")
MAX_BODY_RATE_RAD_S: Final = 70.0
"""A body rate above this on any axis is not a measurement: the largest MEMS gyro ranges
(±4000 °/s) saturate at 69.8 rad/s, and the robot's MPC keeps it below 6 rad/s."""

MAV_TYPE_ONBOARD_CONTROLLER: Final = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
MAV_TYPE_QUADROTOR: Final = mavlink2.MAV_TYPE_QUADROTOR
MAV_AUTOPILOT_INVALID: Final = mavlink2.MAV_AUTOPILOT_INVALID
MAV_AUTOPILOT_PX4: Final = mavlink2.MAV_AUTOPILOT_PX4
MAV_AUTOPILOT_ARDUPILOTMEGA: Final = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
AUTOPILOT_VERSION_ID: Final = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MAV_CMD_REQUEST_MESSAGE: Final = mavlink2.MAV_CMD_REQUEST_MESSAGE
MAV_FRAME_LOCAL_NED: Final = mavlink2.MAV_FRAME_LOCAL_NED
MAV_CMD_NAV_LAND: Final = mavlink2.MAV_CMD_NAV_LAND  # 21
MAV_CMD_DO_FLIGHTTERMINATION: Final = mavlink2.MAV_CMD_DO_FLIGHTTERMINATION  # 185
MAV_RESULT_ACCEPTED: Final = mavlink2.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS: Final = mavlink2.MAV_RESULT_IN_PROGRESS
MAV_RESULT_UNSUPPORTED: Final = mavlink2.MAV_RESULT_UNSUPPORTED
MAX_CONFIRMATION: Final = 255  # COMMAND_LONG.confirmation is a uint8
# Position only: velocity, acceleration, yaw and yaw rate ignored (0b1101_1111_1000 = 3576).
POSITION_ONLY_MASK: Final = (
    mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
# Attitude only: body rates ignored, and thrust too (the position setpoint sent with it sets the
# thrust, so the message's thrust field is sent as 0 and flagged ignored): 1 | 2 | 4 | 64 = 71.
ATTITUDE_ONLY_MASK: Final = (
    mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
)
GYRO_UPDATED: Final = (
    mavlink2.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO
)
_DRIFT_S_PER_S: Final = 1e-3  # how fast a remote-to-local clock offset may grow (crystals: ~1e-5)


class ActuatorLimits(Protocol):
    """The actuator ranges the setpoint scaling needs (RobotConfig has them)."""

    @property
    def thrust_max_n(self) -> float:
        """Largest thrust of one rotor; thrust control 1.0."""

    @property
    def servo_min_rad(self) -> float:
        """Lower tilt-servo limit."""

    @property
    def servo_max_rad(self) -> float:
        """Upper tilt-servo limit."""


@dataclass(frozen=True, slots=True, eq=False)
class ImuSample:
    """Attitude (ENU world / FLU body, or None for a gyro-only sample) and FLU body rates at t."""

    t: float
    q: Array | None
    omega: Array


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) of a Unix time."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def _servo_scale(limits: ActuatorLimits) -> float:
    """Servo angle that maps to control ±1: the larger limit magnitude."""
    return max(abs(limits.servo_min_rad), abs(limits.servo_max_rad))


def _finite(name: str, values: ArrayLike, n: int) -> Array:
    """values as a float array of length n; ValueError if it is another length or not finite."""
    out = np.asarray(values, dtype=float).reshape(-1)
    if out.shape != (n,) or not all_finite(out):
        raise ValueError(f"{name} must be {n} finite numbers, got {np.asarray(values).tolist()}")
    return out


def actuator_controls(thrust_n: ArrayLike, servo_rad: ArrayLike, limits: ActuatorLimits) -> Array:
    """SET_ACTUATOR_CONTROL_TARGET's 8 controls: thrusts (0..1), then servos (-1..1), clipped."""
    # Clipped and scaled on Python floats, as np.clip would, on every setpoint (performance.md).
    top, low, high = limits.thrust_max_n, limits.servo_min_rad, limits.servo_max_rad
    scale = _servo_scale(limits)
    thrust = [min(max(t, 0.0), top) / top for t in _finite("thrust_n", thrust_n, 4).tolist()]
    servo = [min(max(a, low), high) / scale for a in _finite("servo_rad", servo_rad, 4).tolist()]
    return np.array(thrust + servo)


def actuator_values(controls: ArrayLike, limits: ActuatorLimits) -> tuple[Array, Array]:
    """Thrusts (N) and servo angles (rad) of 8 controls: the inverse of actuator_controls."""
    c = _finite("controls", controls, 8)
    return c[:4] * limits.thrust_max_n, c[4:] * _servo_scale(limits)


def is_from(msg: MavMessage, system: int, component: int) -> bool:
    """True if msg comes from system and component (component 0 matches any)."""
    return bool(msg.get_srcSystem() == system and component in (0, msg.get_srcComponent()))


class _Outbox:
    """The file pymavlink's send() writes frames into."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        """Keep one packed frame."""
        self.frames.append(bytes(data))

    def take(self) -> bytes:
        """The frames written since the last take, joined."""
        out = b"".join(self.frames)
        self.frames.clear()
        return out


class MavlinkCodec:
    """One MAVLink 2 endpoint: parses datagrams into messages and encodes setpoints into bytes."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        signing_key: bytes | None = None,
        *,
        mav_type: int = MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: int = MAV_AUTOPILOT_INVALID,
        target_system: int = 1,
        target_component: int = 1,
        boot_time: float = 0.0,
        unix_offset_s: float = 0.0,
        link_id: int = 0,
    ) -> None:
        self._out = _Outbox()
        self._mav = mavlink2.MAVLink(self._out, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True  # bad data comes back as MAVLink_bad_data, not raised
        self._mav_type = mav_type
        self._autopilot = autopilot
        self._target = (target_system, target_component)
        self._boot_time = boot_time
        self._unix_offset_s = unix_offset_s
        self.rejections: Counter[str] = Counter()
        if signing_key is not None:
            if len(signing_key) != SIGNING_KEY_LEN:
                raise ValueError(
                    f"signing key: {SIGNING_KEY_LEN} bytes needed, got {len(signing_key)}"
                )
            self._mav.signing.secret_key = bytes(signing_key)
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = link_id

    @property
    def system_id(self) -> int:
        """This endpoint's MAVLink system id."""
        return int(self._mav.srcSystem)

    @property
    def component_id(self) -> int:
        """This endpoint's MAVLink component id."""
        return int(self._mav.srcComponent)

    @property
    def signing(self) -> bool:
        """True if outgoing frames are signed and unsigned ones are refused."""
        return self._mav.signing.secret_key is not None

    def _sync_signing_clock(self, now: float) -> None:
        """Raise pymavlink's signing timestamp to now's (it then counts up by one per frame);
        unsigned, pymavlink reads no timestamp, so nothing is done."""
        signing = self._mav.signing
        if signing.secret_key is not None:
            signing.timestamp = max(signing.timestamp, signing_timestamp(now + self._unix_offset_s))

    def time_boot_ms(self, now: float) -> int:
        """Milliseconds since boot_time, as the uint32 the messages carry."""
        return int(max(0.0, now - self._boot_time) * 1000.0) & 0xFFFFFFFF

    def time_usec(self, now: float) -> int:
        """Microseconds since boot_time."""
        return int(max(0.0, now - self._boot_time) * 1e6)

    # -- receive -------------------------------------------------------------------------------

    def receive(self, data: bytes, now: float) -> list[MavMessage]:
        """Every valid message in one datagram; everything else counted in rejections."""
        self._sync_signing_clock(now)
        messages: list[MavMessage] = []
        chunk = bytes(data)
        signing = self._mav.signing
        while True:
            # A refused signed frame must not advance its stream (unsigned: none are kept).
            streams = None if signing.secret_key is None else dict(signing.stream_timestamps)
            try:
                msg = self._mav.parse_char(chunk)
            except Exception:
                self.rejections["parser_error"] += 1
                self._reset_parser()
                return messages
            chunk = b""
            if msg is None:
                break
            reason = self._reject_reason(msg)
            if reason is None:
                messages.append(msg)
            else:
                if streams is not None:
                    signing.stream_timestamps = streams
                self.rejections[reason] += 1
        if self._mav.buf_len() > 0:
            self.rejections["truncated"] += 1
            self._reset_parser()
        return messages

    def _reset_parser(self) -> None:
        """Drop a partial frame: a datagram never continues in the next one."""
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _reject_reason(self, msg: MavMessage) -> str | None:
        """Why a parsed frame is refused, or None if it is a valid MAVLink 2 message."""
        if isinstance(msg, mavlink2.MAVLink_bad_data):
            return self._bad_data_reason(bytes(msg.data), str(msg.reason))
        if isinstance(msg, mavlink2.MAVLink_unknown):
            return "unknown_message"
        if msg.get_msgbuf()[0] != mavlink2.PROTOCOL_MARKER_V2:
            return "mavlink1"
        return None

    @staticmethod
    def _bad_data_reason(data: bytes, reason: str) -> str:
        """Map pymavlink's bad-data text to a rejection reason."""
        if reason == "Bad prefix":
            return "bad_prefix"
        if data[0] == mavlink2.PROTOCOL_MARKER_V1:
            return "mavlink1"
        if reason.startswith("invalid MAVLink CRC"):
            return "bad_crc"
        if reason == "Invalid signature":
            signed = len(data) > 2 and data[2] & mavlink2.MAVLINK_IFLAG_SIGNED
            return "bad_signature" if signed else "unsigned"
        return "malformed"

    # -- encode --------------------------------------------------------------------------------

    def _emit(self, now: float, *messages: MavMessage) -> bytes:
        """Pack messages (signed if signing is on) into one datagram's bytes."""
        self._sync_signing_clock(now)
        for msg in messages:
            self._mav.send(msg)
        return self._out.take()

    def heartbeat(self, now: float) -> bytes:
        """HEARTBEAT as this endpoint's type and autopilot, state active."""
        msg = self._mav.heartbeat_encode(
            self._mav_type, self._autopilot, 0, 0, mavlink2.MAV_STATE_ACTIVE
        )
        return self._emit(now, msg)

    def request_message(self, message_id: int, now: float) -> bytes:
        """COMMAND_LONG MAV_CMD_REQUEST_MESSAGE (param1 = message_id) to the flight controller."""
        msg = self._mav.command_long_encode(
            *self._target, MAV_CMD_REQUEST_MESSAGE, 0, float(message_id), *[0.0] * 6
        )
        return self._emit(now, msg)

    def autopilot_version(self, flight_sw_version: int, now: float) -> bytes:
        """AUTOPILOT_VERSION with flight_sw_version (major, minor, patch, type bytes; the
        simulator's side), every other field zero."""
        blank = [0] * 8
        msg = self._mav.autopilot_version_encode(
            0, flight_sw_version, 0, 0, 0, blank, blank, blank, 0, 0, 0
        )
        return self._emit(now, msg)

    def named_value_int(self, name: str, value: int, now: float) -> bytes:
        """NAMED_VALUE_INT name (at most 10 ASCII characters) = value."""
        msg = self._mav.named_value_int_encode(self.time_boot_ms(now), name.encode("ascii"), value)
        return self._emit(now, msg)

    def actuator_setpoint(
        self, thrust_n: ArrayLike, servo_rad: ArrayLike, limits: ActuatorLimits, now: float
    ) -> bytes:
        """SET_ACTUATOR_CONTROL_TARGET, group 0, scaled and clipped; ValueError if not finite."""
        controls = actuator_controls(thrust_n, servo_rad, limits)
        msg = self._mav.set_actuator_control_target_encode(
            self.time_usec(now), 0, *self._target, controls.tolist()
        )
        return self._emit(now, msg)

    def pose_setpoint(self, p_world_enu: ArrayLike, q_world_flu: ArrayLike, now: float) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED (position only) + SET_ATTITUDE_TARGET, both NED/FRD."""
        p_ned = enu_ned(_finite("p_world_enu", p_world_enu, 3))
        q_ned = quat_enu_flu_to_ned_frd(_finite("q_world_flu", q_world_flu, 4))
        t_ms = self.time_boot_ms(now)
        ignored = [0.0] * 8  # velocity, acceleration, yaw, yaw rate
        position = self._mav.set_position_target_local_ned_encode(
            t_ms, *self._target, MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK, *p_ned, *ignored
        )
        attitude = self._mav.set_attitude_target_encode(
            t_ms, *self._target, ATTITUDE_ONLY_MASK, q_ned.tolist(), 0.0, 0.0, 0.0, 0.0
        )
        return self._emit(now, position, attitude)

    def command_long(
        self, command: int, params: Sequence[float], confirmation: int, now: float
    ) -> bytes:
        """COMMAND_LONG to the target with seven parameters (confirmation 0 on the first send)."""
        if len(params) != 7:
            raise ValueError(f"COMMAND_LONG has 7 parameters, got {len(params)}")
        msg = self._mav.command_long_encode(*self._target, command, confirmation, *params)
        return self._emit(now, msg)

    def command_ack(
        self, command: int, result: int, target_system: int, target_component: int, now: float
    ) -> bytes:
        """COMMAND_ACK of command to its sender (the flight controller's side)."""
        msg = self._mav.command_ack_encode(command, result, 0, 0, target_system, target_component)
        return self._emit(now, msg)

    def attitude_quaternion(self, q_enu_flu: ArrayLike, omega_flu: ArrayLike, now: float) -> bytes:
        """ATTITUDE_QUATERNION in NED/FRD, as an autopilot streams it (the simulator's side)."""
        q_ned = quat_enu_flu_to_ned_frd(_finite("q_enu_flu", q_enu_flu, 4))
        rates = rates_frd_flu(_finite("omega_flu", omega_flu, 3))
        msg = self._mav.attitude_quaternion_encode(
            self.time_boot_ms(now), *q_ned.tolist(), *rates.tolist()
        )
        return self._emit(now, msg)


class HeartbeatMonitor:
    """Link health from the flight controller's HEARTBEAT: a fault after missed_max periods."""

    def __init__(
        self,
        interval_s: float,
        missed_max: int,
        now: float,
        target_system: int = 1,
        target_component: int = 1,
    ) -> None:
        self._timeout_s = interval_s * missed_max
        self._last = now  # the link gets missed_max periods from start to come up
        self._source = (target_system, target_component)

    def on_message(self, msg: MavMessage, now: float) -> None:
        """Note a HEARTBEAT from the flight controller (an autopilot, not another companion)."""
        if (
            msg.get_type() == "HEARTBEAT"
            and msg.autopilot != MAV_AUTOPILOT_INVALID
            and is_from(msg, *self._source)
        ):
            self._last = max(self._last, now)

    def check(self, now: float) -> list[str]:
        """[FC_HEARTBEAT_LOST] while no heartbeat came for missed_max periods, else []."""
        return [FC_HEARTBEAT_LOST] if now - self._last > self._timeout_s else []


class CommandSender:
    """One command sent until the flight controller accepts it: MAVLink's command protocol.

    The first COMMAND_LONG goes out at once with confirmation 0; every resend_s without a
    COMMAND_ACK of MAV_RESULT_ACCEPTED (or IN_PROGRESS, accepted and running) for this command
    from the target, it is sent again with the confirmation counter raised by one (held at 255).
    Other results (denied, failed, ...) are counted in ``results`` and the resends go on: this
    is a last resort, so it never gives up.
    """

    def __init__(
        self,
        codec: MavlinkCodec,
        command: int,
        params: Sequence[float],
        resend_s: float,
        target_system: int = 1,
        target_component: int = 1,
    ) -> None:
        """Nothing sent yet; poll() sends."""
        self._codec = codec
        self.command = command
        self._params = tuple(float(p) for p in params)
        self._resend_s = resend_s
        self._source = (target_system, target_component)
        self._due = -math.inf
        self.confirmation = 0
        self.sends = 0
        self.accepted_at: float | None = None
        self.results: Counter[int] = Counter()

    @property
    def accepted(self) -> bool:
        """Whether the flight controller has accepted the command."""
        return self.accepted_at is not None

    def poll(self, now: float) -> bytes | None:
        """The COMMAND_LONG to send now (None: accepted, or the next resend is not due)."""
        if self.accepted or now < self._due:
            return None
        data = self._codec.command_long(self.command, self._params, self.confirmation, now)
        self.sends += 1
        self.confirmation = min(self.confirmation + 1, MAX_CONFIRMATION)
        self._due = now + self._resend_s
        return data

    def on_message(self, msg: MavMessage, now: float) -> int | None:
        """Take a COMMAND_ACK of this command from the target; its result (None: not one)."""
        if msg.get_type() != "COMMAND_ACK" or msg.command != self.command:
            return None
        if not is_from(msg, *self._source):
            return None
        ours = self._codec.system_id, self._codec.component_id
        if msg.target_system not in (0, ours[0]) or msg.target_component not in (0, ours[1]):
            return None
        result = int(msg.result)
        self.results[result] += 1
        if result in (MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS) and self.accepted_at is None:
            self.accepted_at = now
        return result


class ClockMap:
    """Maps a remote clock to local time by the smallest delay seen, following drift and reboots."""

    def __init__(self) -> None:
        self._offset: float | None = None
        self._last_remote = 0.0

    def local(self, remote_s: float, now: float) -> float:
        """Local time of a remote timestamp received at now (never later than now)."""
        candidate = now - remote_s
        if self._offset is None or remote_s < self._last_remote:  # first sample, or a reboot
            self._offset = candidate
        else:
            grown = self._offset + _DRIFT_S_PER_S * (remote_s - self._last_remote)
            self._offset = min(candidate, grown)
        self._last_remote = remote_s
        return remote_s + self._offset


class ImuDecoder:
    """The flight controller's ATTITUDE_QUATERNION and HIGHRES_IMU as ENU/FLU ImuSamples."""

    # A sample's t is the message's own timestamp (time_boot_ms, time_usec) mapped to local time
    # through the smallest transport delay seen so far (a per-message-type ClockMap), so jitter in
    # delivery does not become jitter in t; t is never later than the receive time. A sample with
    # a non-finite value, a body rate above MAX_BODY_RATE_RAD_S or a non-unit quaternion is
    # dropped and counted in rejections by reason (INPUT_REASONS).

    def __init__(self, target_system: int = 1, target_component: int = 1) -> None:
        self._source = (target_system, target_component)
        self._clocks = {"ATTITUDE_QUATERNION": ClockMap(), "HIGHRES_IMU": ClockMap()}
        self.rejections: Counter[str] = Counter()

    def decode(self, msg: MavMessage, now: float) -> ImuSample | None:
        """An ImuSample from a flight-controller message, or None (not one, or rejected)."""
        kind = msg.get_type()
        if kind not in self._clocks or not is_from(msg, *self._source):
            return None
        if kind == "ATTITUDE_QUATERNION":
            rates = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            q = (msg.q1, msg.q2, msg.q3, msg.q4)
            return self._sample(kind, msg.time_boot_ms * 1e-3, now, rates, q)
        if msg.fields_updated & GYRO_UPDATED == GYRO_UPDATED:
            rates = (msg.xgyro, msg.ygyro, msg.zgyro)
            return self._sample(kind, msg.time_usec * 1e-6, now, rates, None)
        return None

    def _sample(
        self,
        kind: str,
        remote_s: float,
        now: float,
        rates_frd: Sequence[float],
        q_ned_frd: Sequence[float] | None,
    ) -> ImuSample | None:
        """Check, convert to ENU/FLU and time-stamp one sample; None (counted) if rejected."""
        checked = checked_enu_flu(rates_frd, q_ned_frd, self.rejections)
        if checked is None:
            return None
        t = self._clocks[kind].local(remote_s, now)
        return ImuSample(t=t, q=checked[1], omega=checked[0])


def checked_enu_flu(
    rates_frd: Sequence[float], q_ned_frd: Sequence[float] | None, rejections: Counter[str]
) -> tuple[Array, Array | None] | None:
    """FLU body rates and ENU/FLU attitude (None if none given) of an autopilot's FRD rates and
    NED/FRD attitude; None, counted in rejections by reason (INPUT_REASONS), if implausible."""
    # Checked on Python floats rather than numpy's reductions on 7 values, as the quaternion
    # functions are: it runs at 100 Hz and more (docs/performance.md#mavlink).
    rates = [float(r) for r in rates_frd]
    attitude = [float(c) for c in q_ned_frd] if q_ned_frd is not None else []
    if not all(map(math.isfinite, rates + attitude)):
        rejections["non_finite"] += 1
        return None
    if max(map(abs, rates)) > MAX_BODY_RATE_RAD_S:
        rejections["implausible_rate"] += 1
        return None
    q = None
    if q_ned_frd is not None:
        if not is_unit_quat(attitude):
            rejections["non_unit_quaternion"] += 1
            return None
        q = quat_ned_frd_to_enu_flu(attitude)
    return rates_frd_flu(rates), q
