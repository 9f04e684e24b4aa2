"""The fake Motive and fake Hand Engine, sans-I/O: what they answer and what they stream."""

import math

import numpy as np
import pytest

from protocol import natnet as nn
from protocol.handengine import DEFAULT_FINGER_MAP, Flexion, GloveDecoder, encode_flexion
from teleopd.config import GloveConfig, MocapConfig
from teleopd.geometry import world_to_motive
from teleopd.gestures import GestureClassifier, flexion_showing
from teleopd.mocap import MocapClient, MocapFrame
from teleopd.sim.motive import FakeMotive, FakeMotiveServer, Pose
from teleopd.sim.virtual import VirtualClock

CLIENT = ("127.0.0.1", 40000)
C45 = math.cos(math.pi / 4)
YAW_90 = (C45, 0.0, 0.0, C45)  # world: 90° about z (up)


def connect() -> bytes:
    """A NatNetClient.py CONNECT."""
    return nn.encode(nn.Connect("Ping", requested_version=(4, 1, 0, 0)), (4, 1))


def decoded(data: bytes, version: nn.Version) -> nn.Message:
    """Decode one datagram the fake sent."""
    return nn.decode(data, version)


@pytest.mark.parametrize("version", [(4, 1), (3, 0)])
def test_connect_is_answered_with_serverinfo(version: nn.Version) -> None:
    server = FakeMotiveServer(version=version, data_port=1600, clock_hz=3_312_787)
    (reply,) = server.handle(connect(), CLIENT, 1.0)
    assert decoded(reply, version) == nn.ServerInfo(
        "Motive",
        (3, 1, 0, 0) if version == (4, 1) else (2, 1, 0, 0),
        (*version, 0, 0),
        3_312_787,
        1600,
        False,
        "239.255.42.99",
    )
    assert server.clients(1.0) == [CLIENT]


def test_multicast_serverinfo_and_no_unicast_clients() -> None:
    server = FakeMotiveServer(multicast=True, multicast_group="239.1.2.3")
    (reply,) = server.handle(connect(), CLIENT, 0.0)
    info = decoded(reply, (4, 1))
    assert isinstance(info, nn.ServerInfo)
    assert (info.multicast, info.multicast_group) == (True, "239.1.2.3")
    assert server.clients(0.0) == []


@pytest.mark.parametrize("version", [(4, 1), (3, 0)])
def test_modeldef_names_the_bodies(version: nn.Version) -> None:
    server = FakeMotiveServer(version=version)
    (reply,) = server.handle(nn.encode(nn.RequestModelDef(), version), CLIENT, 0.0)
    model = decoded(reply, version)
    assert isinstance(model, nn.ModelDef)
    assert [(d.name, d.id) for d in model.rigid_bodies] == [
        ("robot", 1),
        ("hand", 2),
        ("shoulder", 3),
    ]


def test_echo_and_keepalive() -> None:
    server = FakeMotiveServer(clock_hz=1000, uptime_s=0.0, now=10.0)
    (echo,) = server.handle(nn.encode(nn.EchoRequest(77), (4, 1)), CLIENT, 12.5)
    assert decoded(echo, (4, 1)) == nn.EchoResponse(77, 2500)
    keepalive = nn.encode(nn.KeepAlive(), (4, 1))
    assert server.handle(keepalive, CLIENT, 12.6) == []
    assert server.clients(12.6) == []  # a keepalive does not register a client
    server.handle(connect(), CLIENT, 13.0)
    assert server.handle(keepalive, CLIENT, 17.0) == []
    assert server.clients(21.9) == [CLIENT]  # kept alive at 17.0, timeout 5 s
    assert server.clients(22.1) == []
    assert server.handle(b"\x00", CLIENT, 23.0) == []
    assert server.counts["malformed"] == 1


def test_frame_is_motive_y_up_with_stamps_on_its_clock() -> None:
    server = FakeMotiveServer(clock_hz=10_000_000, latency_s=0.0055, uptime_s=0.0, now=0.0)
    data = server.frame(
        2.0, {"robot": ((1.0, 2.0, 3.0), YAW_90, True), "hand": ((0, 0, 1), (1, 0, 0, 0), False)}
    )
    frame = decoded(data, (4, 1))
    assert isinstance(frame, nn.FrameOfData)
    assert frame.frame_number == 1
    robot, hand = frame.rigid_bodies
    # World Z-up (x, y, z) is Motive Y-up (x, z, -y); world up (z) is Motive's y axis.
    assert robot.id == 1
    assert robot.position == pytest.approx((1.0, 3.0, -2.0))
    assert robot.orientation == pytest.approx((C45, 0.0, C45, 0.0))
    assert robot.tracking_valid
    assert (hand.id, hand.tracking_valid) == (2, False)
    assert frame.stamp_transmit == 20_000_000
    assert frame.stamp_camera_mid_exposure == 19_945_000
    assert frame.timestamp == pytest.approx(1.9945)
    second = decoded(server.frame(2.01, {}), (4, 1))
    assert isinstance(second, nn.FrameOfData)
    assert second.frame_number == 2


def test_world_to_motive_inverts_motive_to_world_through_the_client() -> None:
    server = FakeMotiveServer(version=(3, 0), now=0.0)
    client = MocapClient(MocapConfig(transport="multicast"))
    client.start(0.0)
    (reply,) = server.handle(connect(), CLIENT, 0.0)
    client.on_command_datagram(reply, 0.0)
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    (got,) = client.on_data_datagram(
        server.frame(1.0, {"shoulder": ((-1, 0.5, 1.5), q, True)}), 1.0
    )
    assert isinstance(got, MocapFrame)
    assert got.bodies["shoulder"].p == pytest.approx([-1.0, 0.5, 1.5], abs=1e-6)
    assert got.bodies["shoulder"].q == pytest.approx(q, abs=1e-6)
    assert got.t == pytest.approx(1.0 - server.latency_s, abs=1e-9)
    p, q_m = world_to_motive((0, 0, 1), (1, 0, 0, 0), "z")
    assert list(p) == [0, 0, 1]
    assert list(q_m) == [1, 0, 0, 0]


def test_restart_resets_frames_and_clients_and_may_change_version() -> None:
    server = FakeMotiveServer(version=(4, 1), clock_hz=1000, latency_s=0.5, uptime_s=0.0)
    server.handle(connect(), CLIENT, 0.0)
    server.frame(1.0, {})
    server.frame(1.1, {})
    server.restart(5.0, (3, 0))
    assert server.clients(5.0) == []
    frame = decoded(server.frame(6.0, {}), (3, 0))
    assert isinstance(frame, nn.FrameOfData)
    assert frame.frame_number == 1
    assert frame.timestamp == pytest.approx(0.5)  # Motive's time restarts; exposed at 5.5
    assert frame.stamp_transmit == 6000  # the host's clock does not
    (reply,) = server.handle(connect(), CLIENT, 6.0)
    info = decoded(reply, (3, 0))
    assert isinstance(info, nn.ServerInfo)
    assert info.version == (3, 0)


@pytest.mark.parametrize(
    ("gesture", "values"),
    [
        # C: threshold + 0.3 (thumb 1.5 -> 1.8, others 1.2 -> 1.5); E: 0.4 - 0.3 = 0.1
        ("operation", (1.8, 0.1, 1.5, 1.5, 1.5)),
        ("cartesian", (1.8, 0.1, 0.1, 1.5, 1.5)),
        ("spherical", (1.8, 0.1, 0.1, 0.1, 1.5)),
        ("locking", (1.8, 0.1, 0.1, 0.1, 0.1)),
        ("exit", (1.8, 1.5, 1.5, 1.5, 1.5)),
    ],
)
def test_gesture_flexion_sums_back_to_the_gesture(gesture: str, values: tuple[float, ...]) -> None:
    assert flexion_showing(gesture, GloveConfig()) == pytest.approx(values)
    result = GloveDecoder().decode(encode_flexion(values, DEFAULT_FINGER_MAP))
    assert isinstance(result, Flexion)
    assert result.values == pytest.approx(values, abs=1e-6)  # thumb: 3 sliders of 0.6
    assert GestureClassifier(GloveConfig()).classify(result.values) == gesture


def test_gesture_flexion_refuses_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown gesture 'wave'"):
        flexion_showing("wave", GloveConfig())


class _Sent:
    """An endpoint stand-in keeping what was sent."""

    def __init__(self) -> None:
        self.datagrams: list[bytes] = []

    def send(self, data: bytes, address: object = None) -> None:
        self.datagrams.append(data)


def test_a_late_stream_keeps_exposures_on_the_camera_grid_and_numbers_the_lost_frames() -> None:
    """Cameras expose on their hardware sync whenever the host sends: a frame sent 3 ms late is
    still stamped on its deadline, and a frame the loop missed altogether is a number gone."""
    clock = VirtualClock()
    server = FakeMotiveServer(
        clock_hz=10_000_000, latency_s=0.0055, uptime_s=0.0, now=0.0, multicast=True
    )
    sent = _Sent()
    seen: list[float] = []

    def poses(t: float) -> dict[str, Pose]:
        seen.append(t)
        return {}

    motive = FakeMotive(server, sent, poses, 100.0, clock)  # type: ignore[arg-type]
    motive._stream(0.013, 0.01, 0)  # the 10 ms frame, sent 3 ms late
    motive._stream(0.0305, 0.03, 1)  # the 20 ms frame missed, the 30 ms one half a ms late
    first, second = (decoded(d, (4, 1)) for d in sent.datagrams)
    assert isinstance(first, nn.FrameOfData) and isinstance(second, nn.FrameOfData)
    assert (first.frame_number, second.frame_number) == (1, 3)
    assert first.stamp_camera_mid_exposure == 45_000  # 10 ms - 5.5 ms, in 10 MHz ticks
    assert first.stamp_transmit == 130_000
    assert second.stamp_camera_mid_exposure == 245_000
    assert second.timestamp - first.timestamp == pytest.approx(0.02)
    assert seen == pytest.approx([0.0045, 0.0245])
    motive._ticker.close()
