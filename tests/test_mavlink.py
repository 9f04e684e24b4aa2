"""MAVLink codec, heartbeat monitor, IMU decoding and signing, against values worked out by hand."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from protocol.mavlink import (
    INPUT_REASONS,
    REASONS,
    SIGNING_EPOCH_UNIX_S,
    HeartbeatMonitor,
    ImuDecoder,
    MavlinkCodec,
)
from protocol.telemetry import FC_HEARTBEAT_LOST
from teleopd.config import MavlinkConfig, RobotConfig
from teleopd.links.mavlink import SigningKeyError, codec_from_config, load_signing_key

S = math.sqrt(0.5)
KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
LIMITS = RobotConfig()  # thrust_max_n 30, servo ±pi


def decode_all(data: bytes) -> list[Any]:
    """Decode bytes with a separate, plain pymavlink parser (no signing key)."""
    return mavlink2.MAVLink(None).parse_buffer(data) or []


def fc_codec(key: bytes | None = None) -> MavlinkCodec:
    """A flight controller's codec (system 1, component 1), signing clock at 2015 + 100 s."""
    return MavlinkCodec(
        1,
        1,
        key,
        mav_type=mavlink2.MAV_TYPE_QUADROTOR,
        autopilot=mavlink2.MAV_AUTOPILOT_PX4,
        unix_offset_s=SIGNING_EPOCH_UNIX_S + 100.0,
    )


def teleopd_codec(key: bytes | None = None, boot_time: float = 0.0) -> MavlinkCodec:
    """teleopd's codec (system 1, component 191), same signing clock as fc_codec."""
    return MavlinkCodec(
        1, 191, key, boot_time=boot_time, unix_offset_s=SIGNING_EPOCH_UNIX_S + 100.0
    )


def yaw_of(q: list[float]) -> float:
    """Yaw (Z-Y-X) of a (w, x, y, z) quaternion, radians."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# -- encoders ----------------------------------------------------------------------------------


def test_heartbeat_is_an_onboard_controller_from_component_191() -> None:
    (msg,) = decode_all(teleopd_codec().heartbeat(0.0))
    assert msg.get_type() == "HEARTBEAT"
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 191)
    assert msg.type == 18  # MAV_TYPE_ONBOARD_CONTROLLER
    assert msg.autopilot == 8  # MAV_AUTOPILOT_INVALID
    assert msg.system_status == 4  # MAV_STATE_ACTIVE
    assert msg.mavlink_version == 3
    assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2


def test_actuator_setpoint_scaling_round_trip() -> None:
    data = teleopd_codec(boot_time=100.0).actuator_setpoint(
        [0.0, 7.5, 15.0, 30.0], [-math.pi, -math.pi / 2, 0.0, math.pi / 4], LIMITS, 102.5
    )
    (msg,) = decode_all(data)
    assert msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET"
    assert (msg.target_system, msg.target_component, msg.group_mlx) == (1, 1, 0)
    assert msg.time_usec == 2_500_000
    assert msg.controls == pytest.approx([0.0, 0.25, 0.5, 1.0, -1.0, -0.5, 0.0, 0.25], abs=1e-7)


def test_actuator_servo_scale_is_the_larger_limit_and_out_of_range_is_clipped() -> None:
    limits = RobotConfig(servo_min_rad=-1.0, servo_max_rad=2.0)  # scale 2
    data = teleopd_codec().actuator_setpoint(
        [-5.0, 40.0, 3.0, 30.0], [1.5, -3.0, 9.0, -1.0], limits, 0.0
    )
    (msg,) = decode_all(data)
    # thrust -5 -> 0, 40 -> 30 -> 1, 3/30 = 0.1; servo 1.5/2, -3 -> -1 -> -0.5, 9 -> 2 -> 1, -0.5
    assert msg.controls == pytest.approx([0.0, 1.0, 0.1, 1.0, 0.75, -0.5, 1.0, -0.5], abs=1e-7)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_actuator_setpoint_refuses_non_finite(bad: float) -> None:
    codec = teleopd_codec()
    with pytest.raises(ValueError, match="finite"):
        codec.actuator_setpoint([1.0, bad, 1.0, 1.0], [0.0] * 4, LIMITS, 0.0)
    with pytest.raises(ValueError, match="finite"):
        codec.actuator_setpoint([1.0] * 4, [0.0, 0.0, 0.0, bad], LIMITS, 0.0)
    with pytest.raises(ValueError, match="finite"):
        codec.actuator_setpoint([1.0] * 3, [0.0] * 4, LIMITS, 0.0)


def test_pose_setpoint_is_ned_position_and_attitude() -> None:
    # ENU (1, 2, 3) is 2 m north, 1 m east, 3 m up: NED (2, 1, -3). A level body facing east is
    # the identity in ENU/FLU and yaw +90 degrees in NED/FRD.
    data = teleopd_codec(boot_time=10.0).pose_setpoint([1.0, 2.0, 3.0], [1.0, 0, 0, 0], 12.25)
    position, attitude = decode_all(data)
    assert position.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert position.coordinate_frame == 1  # MAV_FRAME_LOCAL_NED
    assert position.type_mask == 0b1101_1111_1000  # position only
    assert (position.x, position.y, position.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (position.target_system, position.target_component) == (1, 1)
    assert position.time_boot_ms == 2250
    assert attitude.get_type() == "SET_ATTITUDE_TARGET"
    assert attitude.type_mask == 1 | 2 | 4 | 64  # body rates and thrust ignored
    assert attitude.thrust == 0.0
    assert attitude.time_boot_ms == 2250
    q = list(attitude.q)
    assert math.degrees(yaw_of(q)) == pytest.approx(90.0, abs=1e-4)
    assert abs(q[0]) == pytest.approx(S, abs=1e-6) and abs(q[3]) == pytest.approx(S, abs=1e-6)


def test_pose_setpoint_facing_north_is_ned_yaw_zero_and_refuses_nan() -> None:
    codec = teleopd_codec()
    _, attitude = decode_all(codec.pose_setpoint([0.0, 0.0, 1.0], [S, 0.0, 0.0, S], 0.0))
    assert math.degrees(yaw_of(list(attitude.q))) == pytest.approx(0.0, abs=1e-4)
    with pytest.raises(ValueError, match="finite"):
        codec.pose_setpoint([0.0, math.nan, 1.0], [1.0, 0.0, 0.0, 0.0], 0.0)
    with pytest.raises(ValueError):
        codec.pose_setpoint([0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], 0.0)


# -- heartbeat monitor -------------------------------------------------------------------------


def test_heartbeat_monitor_faults_after_three_missed_and_recovers() -> None:
    monitor = HeartbeatMonitor(interval_s=1.0, missed_max=3, now=0.0)
    fc = fc_codec()
    companion = MavlinkCodec(1, 192)  # another onboard controller: MAV_AUTOPILOT_INVALID
    receiver = teleopd_codec()

    def feed(codec: MavlinkCodec, now: float) -> None:
        for msg in receiver.receive(codec.heartbeat(now), now):
            monitor.on_message(msg, now)

    assert monitor.check(2.9) == []  # grace from start
    assert monitor.check(3.1) == [FC_HEARTBEAT_LOST]
    feed(fc, 4.0)
    assert monitor.check(4.0) == []
    assert monitor.check(6.9) == []
    feed(companion, 6.95)  # not an autopilot: does not count
    assert monitor.check(7.05) == [FC_HEARTBEAT_LOST]
    feed(fc, 7.5)
    assert monitor.check(7.5) == []


def test_heartbeat_monitor_ignores_other_systems() -> None:
    monitor = HeartbeatMonitor(interval_s=1.0, missed_max=3, now=0.0)
    other = MavlinkCodec(2, 1, autopilot=mavlink2.MAV_AUTOPILOT_PX4)
    for msg in teleopd_codec().receive(other.heartbeat(3.0), 3.0):
        monitor.on_message(msg, 3.0)
    assert monitor.check(3.5) == [FC_HEARTBEAT_LOST]


# -- IMU input ---------------------------------------------------------------------------------


def receive_one(codec: MavlinkCodec, data: bytes, now: float) -> Any:
    """The single message a datagram carries."""
    (msg,) = codec.receive(data, now)
    return msg


def attitude_frame(q: list[float], rates: list[float], time_boot_ms: int) -> bytes:
    """ATTITUDE_QUATERNION packed by plain pymavlink as a PX4 autopilot (1, 1)."""
    mav = mavlink2.MAVLink(None, 1, 1)
    return bytes(mav.attitude_quaternion_encode(time_boot_ms, *q, *rates).pack(mav))


C15, S15 = math.cos(math.radians(15.0)), math.sin(math.radians(15.0))


@pytest.mark.parametrize(
    ("q_ned_frd", "q_enu_flu"),
    [
        ([S, 0.0, 0.0, S], [1.0, 0.0, 0.0, 0.0]),  # level, facing east
        ([1.0, 0.0, 0.0, 0.0], [S, 0.0, 0.0, S]),  # level, facing north
        # facing north, right wing 30° down: NED/FRD (cos 15°, sin 15°, 0, 0); in ENU/FLU a quarter
        # turn about up after the same roll, (S, 0, 0, S) ∘ (cos 15°, sin 15°, 0, 0)
        ([C15, S15, 0.0, 0.0], [S * C15, S * S15, S * S15, S * C15]),
    ],
)
def test_attitude_quaternion_becomes_enu_flu(
    q_ned_frd: list[float], q_enu_flu: list[float]
) -> None:
    msg = receive_one(teleopd_codec(), attitude_frame(q_ned_frd, [0.1, 0.2, 0.3], 5000), 20.0)
    sample = ImuDecoder().decode(msg, 20.0)
    assert sample is not None and sample.q is not None
    assert abs(float(np.dot(sample.q, q_enu_flu))) == pytest.approx(1.0, abs=1e-6)
    assert sample.omega == pytest.approx([0.1, -0.2, -0.3], abs=1e-7)  # FRD -> FLU
    assert sample.t == pytest.approx(20.0)


def test_attitude_quaternion_rejects_non_finite_and_non_unit() -> None:
    codec, decoder = teleopd_codec(), ImuDecoder()
    cases = [
        ([1.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0]),
        ([math.inf, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ]
    for q, rates in cases:
        assert decoder.decode(receive_one(codec, attitude_frame(q, rates, 0), 1.0), 1.0) is None
    assert decoder.rejections == {"non_finite": 2, "non_unit_quaternion": 2}


def test_imu_decoder_ignores_other_sources_and_messages() -> None:
    codec, decoder = teleopd_codec(), ImuDecoder(target_system=1, target_component=1)
    mav = mavlink2.MAVLink(None, 7, 1)  # another vehicle
    other = bytes(mav.attitude_quaternion_encode(0, 1.0, 0.0, 0.0, 0.0, 0, 0, 0).pack(mav))
    assert decoder.decode(receive_one(codec, other, 1.0), 1.0) is None
    assert decoder.decode(receive_one(codec, fc_codec().heartbeat(1.0), 1.0), 1.0) is None
    assert not decoder.rejections


def highres_imu_frame(gyro: list[float], fields_updated: int, time_usec: int) -> bytes:
    """HIGHRES_IMU packed by plain pymavlink as the autopilot (1, 1)."""
    mav = mavlink2.MAVLink(None, 1, 1)
    msg = mav.highres_imu_encode(time_usec, 0, 0, -9.8, *gyro, 0, 0, 0, 0, 0, 0, 0, fields_updated)
    return bytes(msg.pack(mav))


def test_highres_imu_gyro_where_present() -> None:
    codec, decoder = teleopd_codec(), ImuDecoder()
    gyro = highres_imu_frame([0.1, 0.2, 0.3], 0b11_1111, 2_000_000)  # accel + gyro updated
    sample = decoder.decode(receive_one(codec, gyro, 7.0), 7.0)
    assert sample is not None and sample.q is None
    assert sample.omega == pytest.approx([0.1, -0.2, -0.3], abs=1e-7)
    assert sample.t == pytest.approx(7.0)
    accel_only = highres_imu_frame([0.1, 0.2, 0.3], 0b111, 2_010_000)
    assert decoder.decode(receive_one(codec, accel_only, 7.02), 7.02) is None


def test_sample_time_follows_the_smallest_delay() -> None:
    # Remote 1.00 s arrives at 11.05 (offset 10.05), 1.01 s at 11.02 (offset 10.01: t 11.02),
    # 1.02 s at 11.08: the offset may grow by 1e-3 s/s, 10.01 + 1e-5, so t = 11.03001.
    codec, decoder = teleopd_codec(), ImuDecoder()
    times = []
    for remote_ms, now in [(1000, 11.05), (1010, 11.02), (1020, 11.08)]:
        frame = attitude_frame([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], remote_ms)
        sample = decoder.decode(receive_one(codec, frame, now), now)
        assert sample is not None
        times.append(sample.t)
    assert times == pytest.approx([11.05, 11.02, 11.03001], abs=1e-9)
    # the flight controller rebooted: its clock went back, the mapping starts over
    frame = attitude_frame([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 500)
    sample = decoder.decode(receive_one(codec, frame, 30.0), 30.0)
    assert sample is not None and sample.t == pytest.approx(30.0)


# -- framing and signing -----------------------------------------------------------------------


def signed_timestamp(frame: bytes) -> int:
    """The 48-bit timestamp of a signed frame's signature block."""
    return int.from_bytes(frame[-12:-6], "little")


def test_signing_timestamp_comes_from_now() -> None:
    # unix_offset_s puts now = 0 at 2015-01-01 + 100 s: 100 s in 10 us units, then one per frame.
    codec = fc_codec(KEY)
    first, second = codec.heartbeat(0.0), codec.heartbeat(0.0)
    assert first[2] & 0x01  # incompat flag: signed
    assert signed_timestamp(first) == 10_000_000
    assert signed_timestamp(second) == 10_000_001
    assert signed_timestamp(codec.heartbeat(2.5)) == 10_250_000


def test_signed_with_the_right_key_is_accepted() -> None:
    receiver = teleopd_codec(KEY)
    (msg,) = receiver.receive(fc_codec(KEY).heartbeat(0.0), 0.0)
    assert msg.get_type() == "HEARTBEAT" and msg.get_signed()
    assert not receiver.rejections


def test_wrong_key_unsigned_and_replay_are_rejected_and_counted() -> None:
    receiver, sender = teleopd_codec(KEY), fc_codec(KEY)
    assert receiver.receive(fc_codec(OTHER_KEY).heartbeat(0.0), 0.0) == []
    assert receiver.receive(fc_codec().heartbeat(0.0), 0.0) == []
    frame = sender.heartbeat(0.1)
    assert len(receiver.receive(frame, 0.1)) == 1
    assert receiver.receive(frame, 0.2) == []  # the same frame again: a replay
    assert receiver.rejections == {"bad_signature": 2, "unsigned": 1}


def test_a_forged_frame_cannot_block_the_genuine_stream() -> None:
    # A wrong-key frame claiming a timestamp an hour ahead must not become the stream's newest.
    receiver, sender = teleopd_codec(KEY), fc_codec(KEY)
    forger = MavlinkCodec(1, 1, OTHER_KEY, unix_offset_s=SIGNING_EPOCH_UNIX_S + 3700.0)
    assert receiver.receive(forger.heartbeat(0.0), 0.0) == []
    assert len(receiver.receive(sender.heartbeat(1.0), 1.0)) == 1
    assert receiver.rejections == {"bad_signature": 1}


def test_signed_frames_pass_a_receiver_without_signing() -> None:
    assert len(teleopd_codec().receive(fc_codec(KEY).heartbeat(0.0), 0.0)) == 1


def test_bad_frames_are_counted_not_raised() -> None:
    codec = teleopd_codec()
    good = fc_codec().heartbeat(0.0)
    assert codec.receive(b"\x00\x01 not mavlink at all", 0.0) == []
    bad_crc = bytearray(good)
    bad_crc[12] ^= 0xFF
    assert codec.receive(bytes(bad_crc), 0.0) == []
    assert codec.receive(good[:-3], 0.0) == []
    v1 = mavlink2.MAVLink(None, 1, 1)
    assert codec.receive(bytes(v1.heartbeat_encode(2, 12, 0, 0, 4).pack(v1, True)), 0.0) == []
    unknown = bytearray(good)
    unknown[7:10] = (0xFF, 0xFF, 0xFF)  # message id 0xFFFFFF is in no dialect
    assert codec.receive(bytes(unknown), 0.0) == []
    assert codec.rejections == {
        "bad_prefix": 1,
        "bad_crc": 1,
        "truncated": 1,
        "mavlink1": 1,
        "unknown_message": 1,
    }
    # garbage, a good frame and a cut-off frame in one datagram: the good one gets through,
    # and the next datagram starts clean
    assert len(codec.receive(b"junk" + good + good[:5], 0.0)) == 1
    assert len(codec.receive(good, 0.0)) == 1
    assert set(codec.rejections) <= set(REASONS)


def valid_frames() -> list[bytes]:
    """One of each frame teleopd and an autopilot exchange, unsigned and signed."""
    frames = []
    for key in (None, KEY):
        fc, ours = fc_codec(key), teleopd_codec(key)
        frames += [
            fc.heartbeat(0.0),
            fc.attitude_quaternion([1.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.3], 0.0),
            ours.heartbeat(0.0),
            ours.actuator_setpoint([1.0] * 4, [0.5] * 4, LIMITS, 0.0),
            ours.pose_setpoint([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0], 0.0),
        ]
    return frames


@st.composite
def mutated_frame(draw: st.DrawFn, frames: list[bytes]) -> bytes:
    """A valid frame with bytes flipped, inserted or cut off."""
    frame = bytearray(draw(st.sampled_from(frames)))
    for _ in range(draw(st.integers(0, 3))):
        i = draw(st.integers(0, len(frame) - 1))
        frame[i] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        frame.insert(draw(st.integers(0, len(frame))), draw(st.integers(0, 255)))
    return bytes(frame[: draw(st.integers(0, len(frame)))]) if draw(st.booleans()) else bytes(frame)


@pytest.mark.fuzz
def test_fuzz_never_raises() -> None:
    frames = valid_frames()
    datagram = st.one_of(st.binary(max_size=80), mutated_frame(frames), st.sampled_from(frames))
    codecs = [teleopd_codec(), teleopd_codec(KEY)]
    monitor, decoder = HeartbeatMonitor(1.0, 3, 0.0), ImuDecoder()
    fed = 0

    @settings(
        max_examples=600,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(st.lists(datagram, min_size=20, max_size=20))
    def feed(datagrams: list[bytes]) -> None:
        nonlocal fed
        for data in datagrams:
            for codec in codecs:
                for msg in codec.receive(data, 1.0):
                    monitor.on_message(msg, 1.0)
                    decoder.decode(msg, 1.0)
            fed += 1

    feed()
    assert fed >= 10_000
    assert set(decoder.rejections) <= set(INPUT_REASONS)
    for codec in codecs:
        assert set(codec.rejections) <= set(REASONS)
        assert codec.rejections["parser_error"] == 0
        assert len(codec.receive(fc_codec(KEY).heartbeat(2.0), 2.0)) == 1  # still parses


# -- signing key files ---------------------------------------------------------------------------


def write_key(path: Path, content: bytes, mode: int) -> Path:
    """Write a key file with the given permission bits."""
    path.write_bytes(content)
    os.chmod(path, mode)
    return path


def test_key_file_raw_and_hex(tmp_path: Path) -> None:
    assert load_signing_key(write_key(tmp_path / "raw", KEY, 0o600)) == KEY
    assert load_signing_key(write_key(tmp_path / "hex", KEY.hex().encode() + b"\n", 0o400)) == KEY


def test_key_file_readable_by_others_is_refused(tmp_path: Path) -> None:
    path = write_key(tmp_path / "key", KEY, 0o644)
    with pytest.raises(SigningKeyError, match=r"mode 644.*chmod 600") as err:
        load_signing_key(path)
    assert KEY.hex() not in str(err.value) and repr(KEY) not in str(err.value)


@pytest.mark.parametrize("content", [KEY[:31], KEY + b"!", b"zz" * 32, KEY.hex().encode()[:-2]])
def test_key_file_of_the_wrong_size_or_content_is_refused(tmp_path: Path, content: bytes) -> None:
    path = write_key(tmp_path / "key", content, 0o600)
    with pytest.raises(SigningKeyError, match=re.escape(str(path))) as err:
        load_signing_key(path)
    message = str(err.value) + repr(err.value)
    assert content.decode("latin-1") not in message and KEY.hex()[:16] not in message


def test_no_key_material_in_reprs(tmp_path: Path) -> None:
    path = write_key(tmp_path / "key", KEY.hex().encode(), 0o600)
    codec = codec_from_config(MavlinkConfig(signing_key_file=str(path)), now=0.0)
    assert codec.signing
    for text in (repr(codec), str(codec), repr(vars(codec).get("rejections"))):
        assert KEY.hex() not in text and repr(KEY) not in text
    with pytest.raises(ValueError) as err:
        MavlinkCodec(1, 191, KEY[:16])
    assert repr(KEY[:16]) not in str(err.value) and KEY[:16].hex() not in str(err.value)
