"""teleopd.mocap: the sans-I/O NatNet client, against hand-built and real Motive datagrams."""

import math
import struct

import numpy as np
import pytest

from protocol import natnet as nn
from teleopd.config import MocapConfig
from teleopd.mocap import (
    CONNECT_RETRY_S,
    STREAM_TIMEOUT_S,
    BodiesResolved,
    MocapClient,
    MocapEvent,
    MocapFrame,
    SequenceReset,
    ServerConnected,
    VersionChanged,
)
from tests.vectors import natnet_vector as vector

V30, V41 = (3, 0), (4, 1)
KEEPALIVE = b"\x0a\x00\x00\x00"
REQUEST_MODELDEF = b"\x04\x00\x00\x00"


def connect_bytes() -> bytes:
    """CONNECT as NatNetClient.py sends it: 270 bytes ("Ping", version at 265..268), then NUL."""
    body = bytearray(270)
    body[0:4] = b"Ping"
    body[265:269] = bytes((4, 1, 0, 0))
    return struct.pack("<HH", 0, 271) + bytes(body) + b"\0"


CONNECT = connect_bytes()


def serverinfo(version: nn.Version, clock_hz: int = 1_000_000) -> bytes:
    """A Motive SERVERINFO announcing the version."""
    info = nn.ServerInfo(
        "Motive", (3, 1, 0, 0), (*version, 0, 0), clock_hz, 1511, False, "239.255.42.99"
    )
    return nn.encode(info, version)


def frame(
    number: int,
    version: nn.Version = V41,
    bodies: tuple[nn.RigidBody, ...] = (),
    mid_exposure: int = 0,
    transmit: int = 0,
) -> bytes:
    """A FRAMEOFDATA in the version's layout."""
    message = nn.FrameOfData(
        number,
        rigid_bodies=bodies,
        stamp_camera_mid_exposure=mid_exposure,
        stamp_transmit=transmit,
    )
    return nn.encode(message, version)


def body(rid: int, tracked: bool = True) -> nn.RigidBody:
    """A rigid body at Motive (1, 2, 3), identity attitude."""
    return nn.RigidBody(rid, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 0.0, 1 if tracked else 0)


def modeldef(bodies: dict[str, int], version: nn.Version = V41) -> bytes:
    """A MODELDEF naming rigid bodies."""
    descriptions = tuple(nn.RigidBodyDescription(name, i) for name, i in bodies.items())
    return nn.encode(nn.ModelDef(descriptions), version)


def client(version: nn.Version | None = V41, **config: object) -> MocapClient:
    """A started client (multicast unless told: no keepalives), given a SERVERINFO at 0."""
    settings: dict[str, object] = {"transport": "multicast", **config}
    c = MocapClient(MocapConfig.model_validate(settings))
    c.start(0.0)
    if version is not None:
        c.on_command_datagram(serverinfo(version), 0.0)
    return c


def frames_of(events: list[MocapEvent]) -> list[MocapFrame]:
    """The MocapFrame events."""
    return [e for e in events if isinstance(e, MocapFrame)]


def numbers(c: MocapClient, feed: list[tuple[int, float]], version: nn.Version = V41) -> list[int]:
    """Feed frames (number, receive time) and return the numbers accepted."""
    accepted = []
    for n, now in feed:
        events = c.on_command_datagram(frame(n, version), now)
        accepted += [f.frame_number for f in frames_of(events)]
    return accepted


def test_start_sends_connect_as_natnetclient_py_then_request_modeldef() -> None:
    c = MocapClient(MocapConfig())
    assert c.start(0.0) == [CONNECT, REQUEST_MODELDEF]
    assert len(CONNECT) == 275


def test_connect_is_resent_every_second_until_serverinfo_and_after_the_stream_stops() -> None:
    c = client(version=None)
    assert c.timer() == CONNECT_RETRY_S
    assert c.poll(0.99) == []
    assert c.poll(1.0) == [CONNECT]
    assert c.poll(1.5) == []
    assert c.poll(2.0) == [CONNECT]
    c.on_command_datagram(serverinfo(V41), 2.1)
    assert c.poll(3.05) == []  # a SERVERINFO without frames yet: give the stream its second
    c.on_command_datagram(frame(1), 3.25)
    assert c.timer() == 3.25 + STREAM_TIMEOUT_S
    assert c.poll(4.0) == []
    assert c.poll(4.25) == [CONNECT]  # no frame for STREAM_TIMEOUT_S: ask Motive again
    assert c.poll(4.75) == []
    assert c.poll(5.25) == [CONNECT]


def test_unicast_sends_keepalive_every_interval_multicast_never() -> None:
    uni = client(transport="unicast", keepalive_interval_s=0.5)
    uni.on_command_datagram(frame(1), 0.1)
    assert uni.poll(0.49) == []
    assert uni.poll(0.5) == [KEEPALIVE]
    assert uni.poll(0.9) == []
    assert uni.poll(1.0) == [KEEPALIVE]
    multi = client(keepalive_interval_s=0.5)
    multi.on_command_datagram(frame(1), 0.1)
    assert multi.poll(1.0) == []
    assert KEEPALIVE not in multi.poll(10.0)


def test_frames_before_serverinfo_are_not_decoded_and_counted() -> None:
    c = client(version=None)
    assert c.on_command_datagram(frame(1), 0.1) == []
    # Not decoded at all: these bytes would be a decode error if they were.
    assert c.on_data_datagram(b"\x07\x00\xff\xff", 0.2) == []
    assert c.on_command_datagram(modeldef({"robot": 1}), 0.3) == []
    assert c.rejections["no_serverinfo"] == 3
    assert c.rejections["decode_error"] == 0
    status = c.status(0.3)
    assert not status.connected
    assert status.version is None
    assert "mocap_no_serverinfo" in status.faults


def test_real_serverinfo_30_then_real_frame_decodes_as_30_in_the_world_frame() -> None:
    c = client(version=None, robot=2, hand=5, shoulder=6)
    (connected,) = c.on_command_datagram(vector("serverinfo.bin"), 0.0)
    assert isinstance(connected, ServerConnected)
    assert connected.server.version == V30
    assert c.version == V30
    (got,) = frames_of(c.on_data_datagram(vector("mocapframe.bin"), 100.0))
    assert got.frame_number == 162734
    assert got.stamp_s == pytest.approx(1356.1167)  # README: Motive's timestamp, s
    robot = got.bodies["robot"]
    # README: Motive Y-up (0.1744466, 1.4471314, -0.7343040) -> world Z-up (x, -z, y);
    # (qx, qy, qz, qw) = (-0.05459423, 0.5099482, 0.04370357, -0.8573577) -> (w, x, -z, y).
    assert robot.p == pytest.approx([0.1744466, 0.7343040, 1.4471314], rel=1e-6)
    assert robot.q == pytest.approx([-0.8573577, -0.05459423, -0.04370357, 0.5099482], rel=1e-6)
    assert robot.valid
    assert set(got.bodies) == {"robot"}
    assert c.on_data_datagram(frame(162735, V41, (body(2),)), 100.1) == []
    assert c.rejections["decode_error"] == 1  # a 4.1 frame does not read as 3.0


def test_a_new_serverinfo_switches_decoding_to_41() -> None:
    c = client(version=None, robot=2, hand=5, shoulder=6)
    c.on_command_datagram(vector("serverinfo.bin"), 0.0)
    (changed,) = c.on_command_datagram(serverinfo(V41), 1.0)
    assert isinstance(changed, VersionChanged)
    assert (changed.old, changed.new) == (V30, V41)
    assert c.version == V41
    assert c.on_data_datagram(vector("mocapframe.bin"), 1.1) == []
    assert c.rejections["decode_error"] == 1  # the 3.0 layout no longer reads
    (got,) = frames_of(c.on_data_datagram(frame(7, V41, (body(2),)), 1.2))
    assert got.bodies["robot"].p == pytest.approx([1.0, -3.0, 2.0])


def test_names_resolve_through_the_real_modeldef() -> None:
    c = client(version=None, robot="RaceQuad", hand=5, shoulder=6)
    c.on_command_datagram(vector("serverinfo.bin"), 0.0)
    (unresolved,) = frames_of(c.on_command_datagram(vector("mocapframe.bin"), 0.1))
    assert unresolved.bodies == {}  # body 2 is RaceQuad, but nobody said so yet
    assert c.status(0.1).unresolved == ("robot",)
    assert "mocap_unresolved_robot" in c.status(0.1).faults
    assert c.poll(1.0) == [REQUEST_MODELDEF]  # asked again while a name is unresolved
    (resolved,) = c.on_command_datagram(vector("modeldef.bin"), 1.1)
    assert resolved == BodiesResolved({"hand": 5, "shoulder": 6, "robot": 2}, ())
    assert c.poll(5.0) == [CONNECT]  # the stream stopped at 0.1; MODELDEF is no longer asked
    (got,) = frames_of(c.on_command_datagram(frame(162735, V30, (body(2),)), 5.1))
    assert set(got.bodies) == {"robot"}


def test_every_later_serverinfo_drops_names_and_asks_again() -> None:
    c = client(robot="robot", hand="hand", shoulder=3)
    (resolved,) = c.on_command_datagram(modeldef({"hand": 2, "robot": 1}), 0.1)
    assert resolved == BodiesResolved({"shoulder": 3, "hand": 2, "robot": 1}, ())
    events = c.on_command_datagram(serverinfo(V41), 0.2)  # same version: Motive restarted?
    assert events == [BodiesResolved({"shoulder": 3}, ("robot", "hand"))]
    assert c.poll(0.2) == [REQUEST_MODELDEF]
    (got,) = frames_of(c.on_command_datagram(frame(1, V41, (body(1), body(3))), 0.3))
    assert set(got.bodies) == {"shoulder"}


def test_a_name_whose_id_another_body_uses_stays_unresolved() -> None:
    c = client(robot="robot", hand=1, shoulder=3)
    assert c.on_command_datagram(modeldef({"robot": 1}), 0.1) == []
    assert c.status(0.1).unresolved == ("robot",)
    (got,) = frames_of(c.on_command_datagram(frame(1, V41, (body(1),)), 0.2))
    assert set(got.bodies) == {"hand"}


@pytest.mark.parametrize(
    ("up_axis", "position", "quaternion"),
    [("y", [1.0, -3.0, 2.0], [0.5, 0.5, -0.5, 0.5]), ("z", [1.0, 2.0, 3.0], [0.5, 0.5, 0.5, 0.5])],
)
def test_up_axis(up_axis: str, position: list[float], quaternion: list[float]) -> None:
    c = client(up_axis=up_axis)
    rb = nn.RigidBody(1, (1.0, 2.0, 3.0), (0.5, 0.5, 0.5, 0.5), 0.0, 1)
    (got,) = frames_of(c.on_command_datagram(frame(1, V41, (rb,)), 0.1))
    assert got.bodies["robot"].p == pytest.approx(position)
    assert got.bodies["robot"].q == pytest.approx(quaternion)


def test_untracked_bodies_are_flagged() -> None:
    c = client()
    (got,) = frames_of(c.on_command_datagram(frame(1, V41, (body(1), body(2, False))), 0.1))
    assert got.bodies["robot"].valid
    assert not got.bodies["hand"].valid


def test_stale_and_duplicate_frames_are_dropped_and_counted() -> None:
    c = client()
    assert numbers(c, [(10, 0.1), (12, 0.2), (11, 0.3), (12, 0.4), (13, 0.5)]) == [10, 12, 13]
    assert c.rejections["stale_frame"] == 1
    assert c.rejections["duplicate"] == 1
    assert c.status(0.5).newest_frame == 13


def test_a_serverinfo_starts_a_new_frame_sequence() -> None:
    c = client()
    assert numbers(c, [(1000, 0.1), (1001, 0.2)]) == [1000, 1001]
    (changed,) = c.on_command_datagram(serverinfo(V30), 0.3)  # Motive restarted at 3.0
    assert isinstance(changed, VersionChanged)
    reset, got = c.on_command_datagram(frame(1, V30), 0.4)
    assert reset == SequenceReset(1001, 1, "serverinfo")
    assert isinstance(got, MocapFrame)
    assert numbers(c, [(1, 0.5), (1001, 0.6), (2, 0.7)], V30) == [1001]  # strict again
    assert c.rejections["duplicate"] == 1
    assert c.rejections["stale_frame"] == 1


def test_a_gap_in_frames_starts_a_new_frame_sequence() -> None:
    c = client()
    assert numbers(c, [(500, 0.1), (3, 0.5), (4, 0.1 + STREAM_TIMEOUT_S - 0.01)]) == [500]
    reset, _ = c.on_command_datagram(frame(5), 0.1 + STREAM_TIMEOUT_S)
    assert reset == SequenceReset(500, 5, "gap")
    assert numbers(c, [(4, 1.2), (6, 1.3)]) == [6]


def test_sample_time_is_corrected_by_the_real_frame_latency() -> None:
    c = client(version=None, robot=2, hand=5, shoulder=6)
    c.on_command_datagram(vector("serverinfo.bin"), 0.0)
    (got,) = frames_of(c.on_data_datagram(vector("mocapframe.bin"), 50.0))
    # README: transmit 1416497748722 - mid-exposure 1416497730518 ticks of 3,312,787 Hz = 5.50 ms
    latency = (1416497748722 - 1416497730518) / 3_312_787
    assert latency == pytest.approx(0.00550, abs=5e-6)
    assert got.latency_s == pytest.approx(latency, abs=1e-12)
    assert got.t == pytest.approx(50.0 - latency, abs=1e-12)
    assert got.bodies["robot"].t == got.t


def test_frames_read_in_a_burst_keep_their_order_and_then_their_stamped_times() -> None:
    """Motive streams at 120 Hz with a latency that varies by 2 ms; the daemon, starting, reads
    the first 30 frames at once, then each as it comes. Every sample time is after the last one
    and never after its receive time; once the frames come at their interval they are at least
    half of it apart, and once they come promptly each is its exposure again (on this clock,
    which is the receiver's)."""
    c = client()  # clock 1 MHz
    interval_us = 8_333
    exposures = [1_000_000 + k * interval_us for k in range(1, 61)]
    transmits = [e + (5_500 if k % 2 else 7_500) for k, e in enumerate(exposures)]
    burst_at = (transmits[29] + 20) * 1e-6
    received = [burst_at + k * 1e-6 for k in range(30)] + [(x + 100) * 1e-6 for x in transmits[30:]]
    times = []
    for k, (mid, transmit, now) in enumerate(zip(exposures, transmits, received, strict=True)):
        (got,) = frames_of(c.on_command_datagram(frame(k + 1, V41, (), mid, transmit), now))
        assert got.t <= now
        times.append(got.t)
    assert min(np.diff(times)) > 0.0
    assert min(np.diff(times[29:])) >= 0.5 * interval_us * 1e-6 - 1e-9
    settled = np.array(times[40:]) - np.array(exposures[40:]) * 1e-6
    assert np.abs(settled).max() <= 100e-6 + 1e-9  # the transit the stamps cannot see


@pytest.mark.parametrize(
    ("mid", "transmit"), [(0, 0), (2_000, 1_000), (1, 2_000_000)], ids=["none", "negative", "2s"]
)
def test_unusable_stamps_give_the_receive_time(mid: int, transmit: int) -> None:
    c = client()
    (got,) = frames_of(c.on_command_datagram(frame(1, V41, (), mid, transmit), 7.0))
    assert got.latency_s is None
    assert got.t == 7.0


def test_41_latency_uses_the_serverinfo_clock() -> None:
    c = client()  # clock 1 MHz
    (got,) = frames_of(c.on_command_datagram(frame(1, V41, (), 10_000, 14_000), 3.0))
    assert got.t == pytest.approx(3.0 - 0.004)


def test_bad_and_misplaced_datagrams_are_counted() -> None:
    c = client()
    assert c.on_command_datagram(b"\x07\x00", 0.1) == []
    assert c.on_command_datagram(frame(1)[:-1], 0.1) == []
    assert c.on_data_datagram(serverinfo(V41), 0.2) == []
    connect = nn.encode(nn.Connect("Ping", requested_version=(4, 1, 0, 0)), V41)
    assert c.on_command_datagram(connect, 0.3) == []
    assert c.on_command_datagram(KEEPALIVE, 0.3) == []  # taken, not a rejection
    assert c.rejections == {
        "decode_error": 2,
        "disallowed_source": 0,
        "no_serverinfo": 0,
        "stale_frame": 0,
        "duplicate": 0,
        "unexpected_message": 2,
    }


def test_status_says_whether_frames_flow() -> None:
    c = client()
    assert c.status(0.0).faults == ("mocap_no_frames",)
    c.on_command_datagram(frame(1), 1.0)
    assert c.status(1.5).streaming
    assert c.status(1.5).faults == ()
    assert not c.status(1.0 + STREAM_TIMEOUT_S).streaming
    assert c.status(1.5).ids == {"robot": 1, "hand": 2, "shoulder": 3}
    assert math.isinf(MocapClient(MocapConfig()).timer())  # not started: nothing to send
