"""The start-up check (teleopd.autopilot) on scripted flight-controller messages, the output
profiles' rules, the registry, and the simulated flight controller's answers.

Messages are real MAVLink 2 frames: encoded by a codec playing the flight controller (system 1,
component 1) and parsed by teleopd's, as the daemon receives them.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from protocol.mavlink import (
    AUTOPILOT_VERSION_ID,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_RESULT_ACCEPTED,
    MAV_TYPE_QUADROTOR,
    MavlinkCodec,
    MavMessage,
)
from protocol.telemetry import (
    AUTOPILOT_FAULT_PREFIX,
    AUTOPILOT_UNCHECKED,
    BRIDGE_MISMATCH,
    NO_BRIDGE,
    PX4_DROPPED,
)
from teleopd.autopilot import AutopilotCheck, FirmwareVersion, Rule
from teleopd.config import ConfigError, parse_config
from teleopd.display.look import FAULT_WORDS
from teleopd.outputs import OutputLinks, output_profile, profile_names
from teleopd.pilot import ActuatorSetpoint, PoseSetpoint
from teleopd.sim.flight_controller import (
    DEFAULT_SIM_AUTOPILOT,
    SIM_AUTOPILOTS,
    SimAutopilot,
    SimFlightController,
)

MAV_AUTOPILOT_GENERIC = 0
REQUEST_S = 1.0
BRIDGE_S = 3.0
ACTUATOR = output_profile("actuator").accepts
POSE = output_profile("pose").accepts


class Peer:
    """A flight controller's codec and teleopd's, joined: what one sends, the other parses."""

    def __init__(self, autopilot: int, system: int = 1, mav_type: int = MAV_TYPE_QUADROTOR):
        self.fc = MavlinkCodec(system, 1, mav_type=mav_type, autopilot=autopilot)
        self.teleopd = MavlinkCodec(1, 191)

    def parse(self, data: bytes) -> list[MavMessage]:
        """data as teleopd's codec receives it."""
        messages = self.teleopd.receive(data, 0.0)
        assert messages, self.teleopd.rejections
        return messages

    def heartbeat(self) -> list[MavMessage]:
        """The flight controller's HEARTBEAT."""
        return self.parse(self.fc.heartbeat(0.0))

    def version(self, major: int, minor: int, patch: int, kind: int = 255) -> list[MavMessage]:
        """Its AUTOPILOT_VERSION (flight_sw_version written out as the spec lays the bytes)."""
        return self.parse(
            self.fc.autopilot_version(major << 24 | minor << 16 | patch << 8 | kind, 0)
        )

    def bridge(self, value: int) -> list[MavMessage]:
        """The Lua bridge's announcement as NAMED_VALUE_INT."""
        return self.parse(self.fc.named_value_int("TELEOPD", value, 0.0))


def named_value_float(value: float) -> bytes:
    """NAMED_VALUE_FLOAT TELEOPD = value from the flight controller (pymavlink's own packing)."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return bytes(mav.named_value_float_encode(0, b"TELEOPD", value).pack(mav))


def check(rule: Rule = ACTUATOR) -> AutopilotCheck:
    """A check as the daemon makes it (FC at system 1, component 1)."""
    return AutopilotCheck(rule, REQUEST_S, BRIDGE_S, 1, 1)


def feed(target: AutopilotCheck, messages: list[MavMessage], now: float) -> None:
    """Every message to the check at now."""
    for message in messages:
        target.on_message(message, now)


def test_flight_sw_version_is_major_minor_patch_type_from_the_top_byte() -> None:
    """MAVLink: "(major) (minor) (patch) (FIRMWARE_VERSION_TYPE)", MSB to LSB."""
    version = FirmwareVersion.decode(0x010F02FF)
    assert version == FirmwareVersion(1, 15, 2, 255)
    assert str(version) == "1.15.2"
    assert str(FirmwareVersion.decode(0x011000C0)) == "1.16.0 rc"
    assert str(FirmwareVersion.decode(0x04050711)) == "4.5.7 (type 17)"
    assert version.encode() == 0x010F02FF
    assert version.at_least(1, 15) and version.at_least(1, 14) and not version.at_least(1, 16)


def test_nothing_heard_is_unchecked_and_nothing_is_requested() -> None:
    target = check()
    assert target.verdict(10.0).fault == AUTOPILOT_UNCHECKED
    assert "no HEARTBEAT" in target.verdict(10.0).reason
    assert not target.request_due(10.0)


def test_px4_is_asked_for_its_version_until_it_answers() -> None:
    """A PX4 heartbeat: AUTOPILOT_VERSION requested at once, again each request interval (not
    more often), and no more once it came; unchecked until then."""
    peer, target = Peer(MAV_AUTOPILOT_PX4), check()
    feed(target, peer.heartbeat(), 0.0)
    assert target.request_due(0.0)
    assert not target.request_due(0.5)
    assert target.verdict(0.5).fault == AUTOPILOT_UNCHECKED
    assert "AUTOPILOT_VERSION" in target.verdict(0.5).reason
    assert target.request_due(1.0)
    feed(target, peer.version(1, 13, 3), 1.1)
    assert not target.request_due(5.0)
    assert target.verdict(1.1).compatible


@pytest.mark.parametrize(
    ("version", "fault"),
    [
        ((1, 13, 3), None),
        ((1, 13, 0), None),
        ((1, 14, 0), PX4_DROPPED),
        ((1, 15, 4), PX4_DROPPED),
        ((2, 0, 0), PX4_DROPPED),
    ],
)
def test_actuator_profile_flies_px4_up_to_1_13(version: tuple[int, int, int], fault: str) -> None:
    peer, target = Peer(MAV_AUTOPILOT_PX4), check()
    feed(target, peer.heartbeat() + peer.version(*version), 0.0)
    verdict = target.verdict(0.0)
    assert verdict.fault == fault
    if fault is not None:
        assert "px4_dds" in verdict.reason and "1.14" in verdict.reason


def test_ardupilot_waits_for_the_bridge_then_refuses_without_it() -> None:
    """ArduPilot heard, no announcement: unchecked for the bridge timeout, then no_bridge."""
    peer, target = Peer(MAV_AUTOPILOT_ARDUPILOTMEGA), check()
    feed(target, peer.heartbeat() + peer.version(4, 5, 7), 0.0)
    assert target.verdict(BRIDGE_S).fault == AUTOPILOT_UNCHECKED
    late = target.verdict(BRIDGE_S + 0.01)
    assert late.fault == NO_BRIDGE
    assert "teleopd_actuators.lua" in late.reason


def test_ardupilot_with_the_bridge_is_flown_while_it_announces_itself() -> None:
    """NAMED_VALUE_INT TELEOPD = 1: compatible at once, even before the version; an
    announcement older than the timeout counts as a bridge that stopped."""
    peer, target = Peer(MAV_AUTOPILOT_ARDUPILOTMEGA), check()
    feed(target, peer.heartbeat() + peer.bridge(1), 0.0)
    assert target.verdict(0.0).compatible
    assert target.verdict(BRIDGE_S).compatible
    assert target.verdict(BRIDGE_S + 0.01).fault == NO_BRIDGE
    feed(target, peer.bridge(1), 4.0)
    assert target.verdict(4.0).compatible


def test_the_bridge_may_announce_itself_as_a_float() -> None:
    peer, target = Peer(MAV_AUTOPILOT_ARDUPILOTMEGA), check()
    feed(target, peer.heartbeat(), 0.0)
    feed(target, peer.parse(named_value_float(1.0)), 0.1)
    assert target.verdict(0.1).compatible


def test_another_bridge_protocol_is_refused_and_a_bad_value_counted() -> None:
    peer, target = Peer(MAV_AUTOPILOT_ARDUPILOTMEGA), check()
    feed(target, peer.heartbeat() + peer.bridge(2), 0.0)
    verdict = target.verdict(0.0)
    assert verdict.fault == BRIDGE_MISMATCH and "protocol 2" in verdict.reason
    feed(target, peer.parse(named_value_float(float("nan"))), 0.5)
    assert target.rejections["bad_bridge_announcement"] == 1
    assert target.verdict(0.5).fault == BRIDGE_MISMATCH  # the bad one changed nothing


def test_an_unknown_autopilot_type_is_an_own_board_for_actuator() -> None:
    peer, target = Peer(MAV_AUTOPILOT_GENERIC), check()
    feed(target, peer.heartbeat(), 0.0)
    assert target.verdict(0.0).compatible


def test_pose_takes_any_autopilot_that_answered() -> None:
    peer, target = Peer(MAV_AUTOPILOT_PX4), check(POSE)
    assert target.verdict(0.0).fault == AUTOPILOT_UNCHECKED
    feed(target, peer.heartbeat(), 0.0)
    assert target.verdict(0.0).compatible


def test_others_on_the_link_are_not_the_autopilot() -> None:
    """A companion's heartbeat (MAV_AUTOPILOT_INVALID), another system's, and a bridge
    announcement from another system change nothing."""
    target = check()
    feed(target, Peer(8, mav_type=18).heartbeat(), 0.0)  # MAV_AUTOPILOT_INVALID
    feed(target, Peer(MAV_AUTOPILOT_PX4, system=2).heartbeat(), 0.0)
    assert target.verdict(0.0).fault == AUTOPILOT_UNCHECKED
    ardupilot = Peer(MAV_AUTOPILOT_ARDUPILOTMEGA)
    feed(target, ardupilot.heartbeat() + Peer(MAV_AUTOPILOT_PX4, system=2).bridge(1), 0.0)
    assert target.verdict(0.0).fault == AUTOPILOT_UNCHECKED


def test_forget_and_another_autopilot_start_the_check_afresh() -> None:
    """After forget (the link was lost) the next heartbeat is judged anew and the version
    asked for again; a heartbeat with another autopilot type drops the version it had."""
    px4, target = Peer(MAV_AUTOPILOT_PX4), check()
    feed(target, px4.heartbeat() + px4.version(1, 13, 3), 0.0)
    assert target.verdict(0.0).compatible
    target.forget()
    assert target.verdict(5.0).fault == AUTOPILOT_UNCHECKED
    feed(target, Peer(MAV_AUTOPILOT_PX4).heartbeat(), 5.0)
    assert target.request_due(5.0)
    feed(target, px4.version(1, 15, 4), 5.1)
    assert target.verdict(5.1).fault == PX4_DROPPED
    feed(target, Peer(MAV_AUTOPILOT_ARDUPILOTMEGA).heartbeat(), 6.0)
    autopilot = target.autopilot(6.0)
    assert autopilot is not None and autopilot.is_ardupilot and autopilot.version is None


def test_profiles_are_the_modules_and_the_config_names_them() -> None:
    assert {"actuator", "pose"} <= set(profile_names())
    assert output_profile("actuator").setpoints == "actuator"
    assert output_profile("pose").setpoints == "pose"
    with pytest.raises(ConfigError, match="unknown output profile; known: actuator"):
        parse_config({"mavlink": {"profile": "px4_mavlink"}}, "<test>")


def _flight_controller(played: SimAutopilot, key: bytes | None = None) -> SimFlightController:
    """The simulated flight controller playing an autopilot (signed with key, if given), level
    and at rest, its setpoints going nowhere."""
    codec = MavlinkCodec(1, 1, key, mav_type=MAV_TYPE_QUADROTOR, autopilot=played.kind)
    return SimFlightController(
        codec,
        parse_config({}, "<test>").robot,
        lambda: ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        lambda *_: None,
        lambda *_: None,
        autopilot=played,
    )


@pytest.mark.parametrize("name", sorted(SIM_AUTOPILOTS))
def test_the_simulated_flight_controller_answers_as_each_autopilot(name: str) -> None:
    """HEARTBEAT with its autopilot type (and the bridge's announcement for ardupilot-bridge);
    AUTOPILOT_VERSION on MAV_CMD_REQUEST_MESSAGE param1 = 148; the check judges it as the real
    one would be judged."""
    played = SIM_AUTOPILOTS[name]
    sim = _flight_controller(played)
    teleopd = MavlinkCodec(1, 191)
    target = check()
    beat = teleopd.receive(sim.heartbeat(0.0), 0.0)
    assert [m.get_type() for m in beat] == ["HEARTBEAT"] + ["NAMED_VALUE_INT"] * played.bridge
    feed(target, beat, 0.0)
    assert target.request_due(0.0)
    request = MavlinkCodec(1, 191).request_message(148, 0.0)
    replies = sim.handle(MavlinkCodec(1, 1).receive(request, 0.0), 0.0)
    assert sim.version_requests == 1
    answer = [m for data in replies for m in teleopd.receive(data, 0.1)]
    assert [m.get_type() for m in answer] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert answer[0].command == MAV_CMD_REQUEST_MESSAGE
    assert answer[0].result == MAV_RESULT_ACCEPTED
    feed(target, answer, 0.1)
    expected = {
        "px4-1.13": None,
        "px4-1.15": PX4_DROPPED,
        "ardupilot": AUTOPILOT_UNCHECKED,
        "ardupilot-bridge": None,
    }
    assert target.verdict(0.1).fault == expected[name]
    later = BRIDGE_S + 1.0  # heartbeats went on (each with the announcement, if any)
    feed(target, teleopd.receive(sim.heartbeat(later), later), later)
    assert target.verdict(later).fault == {**expected, "ardupilot": NO_BRIDGE}[name]


def test_every_fault_the_rules_raise_has_words_on_the_display() -> None:
    for fault in (AUTOPILOT_UNCHECKED, PX4_DROPPED, NO_BRIDGE, BRIDGE_MISMATCH):
        assert fault.startswith(AUTOPILOT_FAULT_PREFIX)
        assert fault in FAULT_WORDS


def test_an_output_sends_its_own_setpoints_and_refuses_the_other_kind() -> None:
    """actuator: SET_ACTUATOR_CONTROL_TARGET with the scaled controls; pose: the two targets;
    each refuses the other's setpoint (the Pilot never makes one: a wiring error, not a send)."""
    config = parse_config({}, "<test>")
    sent: list[bytes] = []

    class Link:
        def send(self, data: bytes) -> bool:
            sent.append(data)
            return True

    codec = MavlinkCodec(1, 191)
    links = OutputLinks(config, Link(), codec, lambda sample: None, lambda: 0.0)  # type: ignore[arg-type]
    actuator = asyncio.run(output_profile("actuator").open(links))
    pose = asyncio.run(output_profile("pose").open(links))
    thrust = np.full(4, config.robot.thrust_max_n / 2)
    actuators = ActuatorSetpoint(1.0, thrust, np.zeros(4), None, None)
    target = PoseSetpoint(1.0, np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    assert actuator.send(actuators) and pose.send(target)
    fc = MavlinkCodec(1, 1)
    decoded = [m for data in sent for m in fc.receive(data, 1.0)]
    assert [m.get_type() for m in decoded] == [
        "SET_ACTUATOR_CONTROL_TARGET",
        "SET_POSITION_TARGET_LOCAL_NED",
        "SET_ATTITUDE_TARGET",
    ]
    assert list(decoded[0].controls[:4]) == [0.5] * 4
    assert (decoded[1].x, decoded[1].y, decoded[1].z) == (2.0, 1.0, -3.0)  # ENU -> NED
    with pytest.raises(TypeError):
        actuator.send(target)
    with pytest.raises(TypeError):
        pose.send(actuators)


@settings(max_examples=200, deadline=None)
@given(
    kind=st.integers(0, 255),
    flight_sw_version=st.integers(0, 2**32 - 1),
    name=st.binary(min_size=0, max_size=10),
    as_float=st.floats(width=32),
    as_int=st.integers(-(2**31), 2**31 - 1),
)
def test_any_field_values_give_a_verdict_never_an_exception(
    kind: int, flight_sw_version: int, name: bytes, as_float: float, as_int: int
) -> None:
    """Whatever an autopilot puts in the fields the check reads, it judges or counts them."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        mav.heartbeat_encode(MAV_TYPE_QUADROTOR, kind, 0, 0, 0),
        mav.autopilot_version_encode(
            0, flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0
        ),
        mav.named_value_float_encode(0, name, as_float),
        mav.named_value_int_encode(0, name, as_int),
        mav.named_value_float_encode(0, b"TELEOPD", as_float),
        mav.named_value_int_encode(0, b"TELEOPD", as_int),
    ]
    teleopd = MavlinkCodec(1, 191)
    target = check()
    for frame in frames:
        feed(target, teleopd.receive(bytes(frame.pack(mav)), 0.0), 0.0)
    verdict = target.verdict(BRIDGE_S + 1.0)
    assert verdict.fault is None or verdict.fault in FAULT_WORDS


def test_a_signed_request_is_answered_in_frames_a_signed_receiver_accepts() -> None:
    """The COMMAND_ACK and the AUTOPILOT_VERSION after it are signed in the order they are
    sent, so a receiver with the key takes both (a frame signed before another but sent after
    it carries the older timestamp, and MAVLink signing refuses it as a replay)."""
    key = bytes(range(32))
    sim = _flight_controller(SIM_AUTOPILOTS[DEFAULT_SIM_AUTOPILOT], key)
    codec = sim.codec
    teleopd = MavlinkCodec(1, 191, key)
    request = teleopd.request_message(AUTOPILOT_VERSION_ID, 5.0)
    replies = sim.handle(codec.receive(request, 5.0), 5.0)
    answer = [m for data in replies for m in teleopd.receive(data, 5.0)]
    assert [m.get_type() for m in answer] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert codec.rejections == {} and teleopd.rejections == {}
