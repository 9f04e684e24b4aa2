"""Fuzzing at the session level: fuzzed inputs through whole decision chains, and at the daemon.

The decoders on their own are fuzzed in test_natnet_fuzz.py, test_handengine.py, test_mavlink.py
and test_telemetry.py; scripts/fuzz.py runs a million inputs per decoder behind the state each
has in the daemon (this file runs a bounded part of it). Here:
- hypothesis frames (and mutations of the real NatNet 3.0 frame) through MocapClient and the
  whole Pilot (core, estimator, MPC): every target finite and in the geofence, every setpoint
  finite and in the actuators' ranges, every status encodable;
- hypothesis attitude and rate values through MavlinkCodec, ImuDecoder and the Pilot;
- the daemon flying the simulated world while fuzzed datagrams are sprayed at its mocap, glove
  and MAVLink inputs: every SET_ACTUATOR_CONTROL_TARGET it sends is finite and in range, and
  every rejection shows in telemetry, counted by reason.
"""

from __future__ import annotations

import asyncio
import random
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import natnet as nn
from protocol.handengine import GloveDecoder
from protocol.mavlink import ImuDecoder, MavlinkCodec, actuator_controls
from protocol.telemetry import Status
from protocol.telemetry import encode as encode_status
from teleopd.config import Config
from teleopd.links.udp import UdpEndpoint, bound_socket, open_endpoint
from teleopd.mocap import MocapClient, MocapFrame
from teleopd.pilot import ActuatorSetpoint, Pilot
from teleopd.sim.faultproxy import proxied_session
from teleopd.sim.loopback import loopback_config, scenario
from tests.helpers import load_script, quiet
from tests.vectors import natnet_vector

pytestmark = pytest.mark.fuzz  # hypothesis campaigns: the fast loop leaves them to CI

CONFIG = loopback_config()


FUZZ = load_script("fuzz")


def test_fuzz_script_bounded_run() -> None:
    """The CI part of scripts/fuzz.py: no decoder crashes or lets an unsafe value through."""
    results = FUZZ.run(list(FUZZ.DECODERS), count=3000, seed=7, jobs=1)
    assert FUZZ.failures(results) == {}
    for decoder, accepted in [
        ("natnet", "frame"),
        ("osc", "flexion"),
        ("mavlink", "imu_sample"),
        ("telemetry", "status"),
    ]:
        outcomes = results[decoder]
        assert sum(outcomes.values()) == 3000
        assert outcomes[accepted] > 0, outcomes
        assert len(outcomes) >= 5, outcomes  # several rejection reasons reached


def _check_pilot(pilot: Pilot, config: Config, now: float) -> None:
    """One mode and control tick: the target, the setpoint and the status are all safe."""
    tick = pilot.mode_tick(now)
    if tick.target_p is not None:
        assert np.all(np.isfinite(tick.target_p)) and np.all(np.isfinite(tick.target_q))
        assert np.all(tick.target_p >= np.array(config.safety.geofence_min_m) - 1e-9)
        assert np.all(tick.target_p <= np.array(config.safety.geofence_max_m) + 1e-9)
    setpoint = pilot.control_tick(now)
    if isinstance(setpoint, ActuatorSetpoint):
        controls = actuator_controls(setpoint.thrust, setpoint.servo, config.robot)
        assert np.all(controls[:4] >= 0.0) and np.all(controls[:4] <= 1.0)
        assert np.all(np.abs(controls[4:]) <= 1.0)
    encode_status(pilot.status(now, {}))


def _serverinfo(version: nn.Version) -> bytes:
    """A SERVERINFO announcing version."""
    info = nn.ServerInfo("Motive", (3, 1, 0, 0), (*version, 0, 0), 10**7, 1511, False, "239.0.0.1")
    return nn.encode(info, version)


_floats = st.floats(width=32, allow_nan=True, allow_infinity=True)
_body = st.tuples(
    st.sampled_from([1, 2, 3, 7]),
    st.tuples(_floats, _floats, _floats),
    st.tuples(_floats, _floats, _floats, _floats),
    st.sampled_from([0, 1]),
)
_frame = st.tuples(st.integers(-5, 2**31 - 1), st.lists(_body, max_size=4))


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(_frame, min_size=1, max_size=25), version=st.sampled_from([(3, 0), (4, 1)]))
def test_fuzzed_frames_through_the_whole_pilot_stay_safe(
    frames: list[tuple[int, list[tuple[int, tuple[float, ...], tuple[float, ...], int]]]],
    version: nn.Version,
) -> None:
    """A plausible hover, then hypothesis frames: targets, setpoints and statuses stay safe."""
    client = MocapClient(CONFIG.mocap)
    pilot = Pilot(CONFIG, mpc_time_budget=False)
    client.on_command_datagram(_serverinfo(version), 0.0)
    hover = nn.RigidBody(1, (0.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0, 1)
    numbered = [(n, [hover]) for n in range(1, 11)]
    fuzzed = [
        (number, [nn.RigidBody(i, p, (q[3], q[0], q[1], q[2]), 0.0, v) for i, p, q, v in bodies])
        for number, bodies in frames
    ]
    now = 0.0
    for number, bodies in numbered + fuzzed:
        now += 0.01
        try:
            data = nn.encode(nn.FrameOfData(number, rigid_bodies=tuple(bodies)), version)
        except nn.EncodeError:  # a NaN the encoder refuses: the decoder would refuse it too
            continue
        for event in client.on_command_datagram(data, now):
            if isinstance(event, MocapFrame):
                pilot.on_mocap(now, event.bodies)
        _check_pilot(pilot, CONFIG, now)


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_mutated_real_frames_through_the_whole_pilot_stay_safe(seed: int) -> None:
    """The real NatNet 3.0 frame (robot as id 2), mutated, after good copies of it."""
    config = loopback_config(mocap={"robot": 2, "hand": 5, "shoulder": 6})
    rng = random.Random(seed)
    client = MocapClient(config.mocap)
    pilot = Pilot(config, mpc_time_budget=False)
    client.on_command_datagram(natnet_vector("serverinfo.bin"), 0.0)
    real = natnet_vector("mocapframe.bin")
    seeds = [real, natnet_vector("mocapframe_occluded.bin")]
    good = [real] * 5
    mutated = [FUZZ.mutate(rng, real, seeds, False) for _ in range(10)]
    now = 0.0
    for data in good + mutated:
        now += 0.01
        for event in client.on_command_datagram(data, now):
            if isinstance(event, MocapFrame):
                pilot.on_mocap(now, event.bodies)
        _check_pilot(pilot, config, now)


_rate = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=100, deadline=None)
@given(
    values=st.lists(st.tuples(*[_rate] * 7), min_size=1, max_size=10),
    with_mocap=st.booleans(),
)
def test_fuzzed_attitude_messages_through_the_whole_pilot_stay_safe(
    values: list[tuple[float, ...]], with_mocap: bool
) -> None:
    """ATTITUDE_QUATERNION with any float values, with and without a robot pose (the blind
    level hover flies on the IMU alone): setpoints stay finite and in range."""
    fc = FUZZ.Sender(None)
    codec = MavlinkCodec(1, 191)
    imu = ImuDecoder()
    pilot = Pilot(CONFIG, mpc_time_budget=False)
    client = MocapClient(CONFIG.mocap)
    client.on_command_datagram(_serverinfo((4, 1)), 0.0)
    now = 0.0
    good = [(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)] * 3
    for number, (q1, q2, q3, q4, p, q, r) in enumerate(good + values, start=1):
        now += 0.01
        if with_mocap:
            hover = nn.RigidBody(1, (0.0, 1.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0, 1)
            frame = nn.encode(nn.FrameOfData(number, rigid_bodies=(hover,)), (4, 1))
            for event in client.on_command_datagram(frame, now):
                if isinstance(event, MocapFrame):
                    pilot.on_mocap(now, event.bodies)
        msg = fc.mav.attitude_quaternion_encode(int(now * 1000), q1, q2, q3, q4, p, q, r)
        for message in codec.receive(fc.pack(msg), now):
            sample = imu.decode(message, now)
            if sample is not None:
                pilot.on_imu(sample)
        _check_pilot(pilot, CONFIG, now)


SPRAY_PER_STREAM = 4000
SPRAY_BATCH = 20
COMMAND_MESSAGES = (nn.ServerInfo, nn.ModelDef, nn.FrameOfData, nn.KeepAlive, nn.EchoResponse)
"""What MocapClient takes on its command socket (anything else is an unexpected_message)."""


def _spray(decoder: str, seed: int, keep: Callable[[bytes], bool] = bool) -> list[bytes]:
    """SPRAY_PER_STREAM non-empty fuzzed datagrams for one input that keep() accepts."""
    datagrams = FUZZ.inputs(decoder, 3 * SPRAY_PER_STREAM, seed)
    return [d for d in datagrams if d and keep(d)][:SPRAY_PER_STREAM]


def _expected_glove(datagrams: list[bytes]) -> Counter[str]:
    """The rejection counts the daemon's glove decoder must report for these datagrams."""
    decoder = GloveDecoder(CONFIG.glove.address)
    for data in datagrams:
        decoder.decode(data)
    return Counter({f"glove.{r}": n for r, n in decoder.counts.items() if n})


def _expected_mavlink(datagrams: list[bytes]) -> Counter[str]:
    """The rejection counts the daemon's codec and IMU decoder must report for these."""
    codec, imu = MavlinkCodec(1, 191), ImuDecoder()
    for data in datagrams:
        for message in codec.receive(data, 1.0):
            imu.decode(message, 1.0)
    counts = {**codec.rejections, **imu.rejections}
    return Counter({f"mavlink.{r}": n for r, n in counts.items() if n})


def _expected_mocap(datagrams: list[bytes]) -> Counter[str]:
    """Decode errors and misplaced messages of these datagrams (NatNet 4.1 all along)."""
    counts: Counter[str] = Counter()
    for data in datagrams:
        try:
            message = nn.decode(data, (4, 1))
        except nn.DecodeError:
            counts["mocap.decode_error"] += 1
            continue
        if not isinstance(message, COMMAND_MESSAGES):
            counts["mocap.unexpected_message"] += 1
    return counts


@pytest.mark.flight
def test_fuzzed_datagrams_at_every_input_never_make_an_unsafe_command(tmp_path: Path) -> None:
    """Fuzzed NatNet (as if from Motive), OSC and MAVLink (as if from the flight controller)
    sprayed while the daemon flies: every actuator setpoint it sends is finite and within
    [0, 1] (thrust) and [-1, 1] (servo), it keeps running, and telemetry counts every
    rejection by reason, exactly as the decoders count them."""
    # asyncio does not send empty datagrams; no SERVERINFO keeps NatNet at 4.1, so the counts
    # are exact.
    natnet_spray = _spray("natnet", 3, lambda d: d[:2] != b"\x01\x00")
    glove_spray = _spray("osc", 4)
    mavlink_spray = _spray("mavlink", 5)
    expected = (
        _expected_mocap(natnet_spray)
        + _expected_glove(glove_spray)
        + _expected_mavlink(mavlink_spray)
    )
    sent: list[bytes] = []

    async def run() -> dict[str, int]:
        async with proxied_session(
            CONFIG,
            scenario("operation_follow"),
            tmp_path,
            ["mocap", "mavlink"],
            echo=quiet,
            world_telemetry=("127.0.0.1", 0),
        ) as (session, proxies):
            proxies["mavlink"].taps.append(
                lambda direction, data, now: (
                    sent.append(data) if direction == "to_upstream" else None
                )
            )
            await session.telemetry.wait_for(
                lambda s: s.robot_p is not None and "fc_heartbeat_lost" not in s.faults, 10.0
            )
            glove = await open_endpoint(bound_socket("127.0.0.1", 0), UdpEndpoint())
            try:
                for start in range(0, SPRAY_PER_STREAM, SPRAY_BATCH):
                    for i in range(start, start + SPRAY_BATCH):
                        assert proxies["mocap"].inject("to_client", natnet_spray[i])
                        glove.send(glove_spray[i], ("127.0.0.1", CONFIG.glove.port))
                        assert proxies["mavlink"].inject("to_client", mavlink_spray[i])
                    await asyncio.sleep(0.01)  # pacing: about 2000 datagrams/s per input
            finally:
                glove.close()

            def counted(status: Status) -> bool:
                return all(status.rejections.get(key, 0) >= n for key, n in expected.items())

            status = await session.telemetry.wait_for(counted, 5.0)
            assert session.process is not None and session.process.returncode is None
            return dict(status.rejections)

    rejections = asyncio.run(run())
    for key, n in expected.items():
        assert rejections[key] == n, key
    assert any(key.startswith("core.") for key in rejections)
    capture = MavlinkCodec(1, 1)
    actuators = 0
    for data in sent:
        for message in capture.receive(data, 1.0):
            if message.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                actuators += 1
                controls = np.array(message.controls)
                assert np.all(np.isfinite(controls)), controls
                assert np.all((controls[:4] >= 0.0) & (controls[:4] <= 1.0)), controls
                assert np.all(np.abs(controls[4:]) <= 1.0), controls
    assert not capture.rejections
    assert actuators > 150  # 100 Hz while the spray lasts (2 s), and more
    assert (tmp_path / "daemon-stats.json").exists()  # it exited cleanly on SIGTERM
