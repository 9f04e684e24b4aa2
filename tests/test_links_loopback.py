"""The NatNet, glove and telemetry links over loopback UDP, against the fake Motive and Hand Engine.

Every wait is a future resolved by a callback and bounded by asyncio.wait_for; nothing sleeps.
"""

import asyncio
import contextlib
import functools
import math
import select
import socket
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Literal

import pytest

import teleopd.mocap
from protocol.handengine import Flexion, encode_flexion
from protocol.natnet import Version
from protocol.telemetry import Status, decode
from teleopd.config import GloveConfig, MocapConfig, TelemetryConfig
from teleopd.gestures import GestureClassifier, flexion_showing
from teleopd.links.glove import finger_map, open_glove
from teleopd.links.natnet import open_natnet
from teleopd.links.telemetry import open_telemetry
from teleopd.links.udp import (
    Address,
    UdpEndpoint,
    bound_socket,
    multicast_sender,
    multicast_socket,
    open_endpoint,
)
from teleopd.mocap import MocapEvent, MocapFrame, ServerConnected, VersionChanged
from teleopd.sim.hand_engine import FakeHandEngine
from teleopd.sim.motive import FakeMotive, FakeMotiveServer, Pose

TIMEOUT_S = 5.0
LOOPBACK = "127.0.0.1"
OTHER_LOOPBACK = "127.0.0.2"  # a second source address on this host (127.0.0.0/8 is loopback)
C45 = math.cos(math.pi / 4)
YAW_90 = (C45, 0.0, 0.0, C45)
IDENTITY = (1.0, 0.0, 0.0, 0.0)
Transport = Literal["unicast", "multicast"]


def free_port() -> int:
    """A UDP port nothing on loopback is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((LOOPBACK, 0))
        port: int = sock.getsockname()[1]
        return port


@functools.cache
def loopback_multicast_problem() -> str | None:
    """Why multicast cannot be sent and received on loopback here (None: it can)."""
    group = "239.255.42.98"
    try:
        with contextlib.ExitStack() as stack:
            rx = stack.enter_context(multicast_socket(group, free_port(), LOOPBACK))
            tx = stack.enter_context(multicast_sender(LOOPBACK, 0))
            tx.sendto(b"probe", (group, rx.getsockname()[1]))
            if not select.select([rx], [], [], 1.0)[0]:
                return "a datagram to a multicast group on loopback never arrived"
    except OSError as exc:
        return f"no multicast on loopback: {exc}"
    return None


@functools.cache
def other_loopback_problem() -> str | None:
    """Why this host cannot send from 127.0.0.2 (None: it can)."""
    try:
        bound_socket(OTHER_LOOPBACK, 0).close()
    except OSError as exc:
        return f"cannot bind {OTHER_LOOPBACK}: {exc}"
    return None


def needs(problem: Callable[[], str | None]) -> None:
    """Skip the test, with the reason, when the machine lacks what it needs."""
    reason = problem()
    if reason is not None:
        pytest.skip(reason)


@contextlib.contextmanager
def intruder() -> Iterator[socket.socket]:
    """A blocking UDP socket sending from the second loopback address."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((OTHER_LOOPBACK, 0))
        yield sock


class Events:
    """Collects a link's (event, receive time) pairs; `expect` waits for one that matches."""

    def __init__(self) -> None:
        self.seen: list[tuple[Any, float]] = []
        self._waiters: list[tuple[Callable[[Any], bool], int, asyncio.Future[int]]] = []

    def __call__(self, events: list[Any], now: float) -> None:
        """The link's callback: keep the events, resolve the waiters they match."""
        for event in events:
            self.seen.append((event, now))
            for match, since, future in self._waiters:
                if not future.done() and len(self.seen) > since and match(event):
                    future.set_result(len(self.seen) - 1)

    def add(self, item: Any, now: float) -> None:
        """A callback for links that hand over one item at a time."""
        self([item], now)

    async def expect(self, match: Callable[[Any], bool], since: int = 0) -> tuple[Any, float, int]:
        """The first event at index >= since that matches: event, receive time, index."""
        for i in range(since, len(self.seen)):
            if match(self.seen[i][0]):
                return (*self.seen[i], i)
        future: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._waiters.append((match, since, future))
        i = await asyncio.wait_for(future, TIMEOUT_S)
        return (*self.seen[i], i)


def world(t0: float) -> Callable[[float], Mapping[str, Pose]]:
    """Poses at time t: the robot's x is the time since t0, so a frame says when it was seen."""

    def poses(t: float) -> Mapping[str, Pose]:
        return {
            "robot": ((t - t0, 2.0, 3.0), YAW_90, True),
            "hand": ((0.5, 0.0, 1.2), IDENTITY, True),
            "shoulder": ((0.2, 0.0, 1.4), IDENTITY, False),
        }

    return poses


def full_frame(event: MocapEvent) -> bool:
    """A frame carrying all three bodies."""
    return isinstance(event, MocapFrame) and len(event.bodies) == 3


async def start_motive(
    t0: float, transport: Transport, version: Version
) -> tuple[FakeMotive, MocapConfig]:
    """A fake Motive streaming world(t0) at 100 Hz, and the mocap config that finds it."""
    data_port = free_port()
    motive = await FakeMotive.start(
        world(t0),
        rate_hz=100.0,
        version=version,
        multicast=transport == "multicast",
        data_port=data_port,
    )
    host, port = motive.command_address
    config = MocapConfig(
        server=host,
        transport=transport,
        command_port=port,
        data_port=data_port,
        robot="robot",
        hand="hand",
        shoulder="shoulder",
    )
    return motive, config


async def natnet_session(transport: Transport, version: Version) -> None:
    """Connect to a fake Motive, resolve the names and check a frame's poses and times."""
    t0 = time.monotonic()
    motive, config = await start_motive(t0, transport, version)
    events = Events()
    link = await open_natnet(config, events)
    try:
        connected, _, _ = await events.expect(lambda e: isinstance(e, ServerConnected))
        assert connected.server.version == version
        assert connected.server.multicast == (transport == "multicast")
        frame, received, _ = await events.expect(full_frame)
        robot, hand, shoulder = (frame.bodies[b] for b in ("robot", "hand", "shoulder"))
        assert robot.p[1:] == pytest.approx([2.0, 3.0])
        assert robot.q == pytest.approx(YAW_90, abs=1e-6)
        assert hand.p == pytest.approx([0.5, 0.0, 1.2], abs=1e-6)
        assert (robot.valid, hand.valid, shoulder.valid) == (True, True, False)
        # The cameras expose on their grid and the fake sends when its loop gets there: the
        # stamps' latency is the 5.5 ms the fake's Motive reports plus that loop's lateness.
        assert frame.latency_s is not None
        assert 0.0055 - 1e-6 <= frame.latency_s < 0.0055 + 0.01
        assert frame.t == pytest.approx(received - frame.latency_s, abs=1e-6)
        # robot x is when the fake exposed the frame: our sample time lags it by the transit only
        assert -1e-4 < (frame.t - t0) - robot.p[0] < 0.05
        assert link.client.version == version
        if transport == "multicast":
            assert link.data is not None and link.data.received > 0
        else:
            assert link.data is None
    finally:
        link.close()
        await motive.close()


@pytest.mark.parametrize("version", [(3, 0), (4, 1)], ids=["natnet3.0", "natnet4.1"])
@pytest.mark.parametrize("transport", ["unicast", "multicast"])
def test_natnet_link_against_fake_motive(transport: Transport, version: Version) -> None:
    if transport == "multicast":
        needs(loopback_multicast_problem)
    asyncio.run(natnet_session(transport, version))


async def restart_session(transport: Transport) -> None:
    """Motive restarts streaming 4.1 instead of 3.0: the link reconnects and follows."""
    t0 = time.monotonic()
    motive, config = await start_motive(t0, transport, (3, 0))
    events = Events()
    link = await open_natnet(config, events)
    try:
        await events.expect(full_frame)
        since = len(events.seen)
        motive.restart((4, 1))
        changed, _, at = await events.expect(lambda e: isinstance(e, VersionChanged), since)
        assert (changed.old, changed.new) == ((3, 0), (4, 1))
        frame, _, _ = await events.expect(full_frame, at)
        assert frame.frame_number <= motive.server.frame_number  # numbered by the new run
        assert link.client.version == (4, 1)
    finally:
        link.close()
        await motive.close()


@pytest.mark.parametrize("transport", ["unicast", "multicast"])
def test_natnet_link_follows_a_motive_restart_to_another_version(transport: Transport) -> None:
    if transport == "multicast":
        needs(loopback_multicast_problem)
    asyncio.run(restart_session(transport))


async def natnet_allow_list_session(spied: list[bytes]) -> None:
    """Frames from 127.0.0.2 are dropped uncounted by the decoder; Motive's still flow."""
    t0 = time.monotonic()
    motive, config = await start_motive(t0, "unicast", (4, 1))
    config = config.model_copy(update={"allowed_sources": [LOOPBACK]})
    events = Events()
    link = await open_natnet(config, events)
    try:
        await events.expect(full_frame)
        forger = FakeMotiveServer()
        forger.frame_number = 10**9  # would make every real frame stale if it were taken
        forged = forger.frame(0.0, {"robot": ((9.0, 9.0, 9.0), IDENTITY, True)})
        with intruder() as sock:
            for _ in range(3):
                sock.sendto(forged, link.command.local_address)
        sent_before = motive.server.frame_number  # later frames queue behind the forged ones
        later, _, _ = await events.expect(lambda e: full_frame(e) and e.frame_number > sent_before)
        assert later.bodies["robot"].p[1:] == pytest.approx([2.0, 3.0])
        assert link.rejections["disallowed_source"] == 3
        assert forged not in spied
        assert len(spied) > 0  # the spy does see the real traffic
    finally:
        link.close()
        await motive.close()


def test_natnet_allowed_sources_drop_others_before_decoding(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    needs(other_loopback_problem)
    spied: list[bytes] = []
    decode = teleopd.mocap.decode

    def spy(data: bytes, version: Version) -> Any:
        spied.append(bytes(data))
        return decode(data, version)

    monkeypatch.setattr(teleopd.mocap, "decode", spy)
    asyncio.run(natnet_allow_list_session(spied))


async def glove_session() -> None:
    """The fake Hand Engine's spherical gesture arrives as its five flexion values."""
    port = free_port()
    flexions = Events()
    link = await open_glove(GloveConfig(port=port), flexions.add)
    hand_engine = await FakeHandEngine.start(
        (LOOPBACK, port), lambda now: flexion_showing("spherical", GloveConfig()), rate_hz=90.0
    )
    try:
        flexion, received, _ = await flexions.expect(lambda f: isinstance(f, Flexion))
        assert flexion.values == pytest.approx((1.8, 0.1, 0.1, 0.1, 1.5), abs=1e-6)
        assert GestureClassifier(GloveConfig()).classify(flexion.values) == "spherical"
        assert received <= time.monotonic()
        assert link.flexions >= 1
        assert link.rejections["malformed"] == 0
    finally:
        await hand_engine.close()
        link.close()


def test_glove_link_against_fake_hand_engine() -> None:
    asyncio.run(glove_session())


async def glove_allow_list_session() -> None:
    """A fist from 127.0.0.2 never reaches the decoder; the allowed sender's gesture does."""
    config = GloveConfig(port=free_port(), allowed_sources=[LOOPBACK])
    flexions = Events()
    link = await open_glove(config, flexions.add)
    spied: list[bytes] = []
    decode = link.decoder.decode

    def spy(data: bytes) -> Any:
        spied.append(data)
        return decode(data)

    link.decoder.decode = spy  # type: ignore[method-assign]
    fist = encode_flexion(flexion_showing("exit", GloveConfig()), finger_map(config))
    locking = encode_flexion(flexion_showing("locking", GloveConfig()), finger_map(config))
    target = link.endpoint.local_address
    try:
        with intruder() as sock, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as friend:
            for _ in range(3):
                sock.sendto(fist, target)
            friend.sendto(locking, target)  # queued behind the intruder's datagrams
        flexion, _, _ = await flexions.expect(lambda f: True)
        assert flexion.values == pytest.approx(flexion_showing("locking", GloveConfig()), abs=1e-6)
        assert spied == [locking]
        assert link.rejections["disallowed_source"] == 3
        assert len(flexions.seen) == 1
    finally:
        link.close()


def test_glove_allowed_sources_drop_others_before_decoding() -> None:
    needs(other_loopback_problem)
    asyncio.run(glove_allow_list_session())


STATUS = Status(
    t=3.5,
    mode="locking",
    target_p=(1.0, 2.0, 3.0),
    target_q=IDENTITY,
    robot_p=(1.0, 2.0, 2.9),
    robot_q=IDENTITY,
    gesture="locking",
    faults=("mocap_no_frames",),
    rejections={"stale_frame": 2},
)


async def telemetry_session() -> None:
    """Each target gets the status; one that cannot be encoded is counted, not raised."""
    loop = asyncio.get_running_loop()
    received: list[asyncio.Future[bytes]] = [loop.create_future() for _ in range(2)]

    def receiver(future: asyncio.Future[bytes]) -> UdpEndpoint:
        def got(data: bytes, source: Address, now: float) -> None:
            if not future.done():
                future.set_result(data)

        return UdpEndpoint(got)

    displays = [await open_endpoint(bound_socket(LOOPBACK, 0), receiver(f)) for f in received]
    targets = [f"{host}:{port}" for host, port in (d.local_address for d in displays)]
    sender = await open_telemetry(TelemetryConfig(targets=targets))
    try:
        assert sender.send(STATUS) == 2
        for future in received:
            assert decode(await asyncio.wait_for(future, TIMEOUT_S)) == STATUS
        oversized = Status(
            0.0, "idle", (0, 0, 0), IDENTITY, (0, 0, 0), IDENTITY, faults=("x" * 9000,)
        )
        assert sender.send(oversized) == 0
        assert sender.errors["encode"] == 1
        assert sender.sent == 2
    finally:
        sender.close()
        for display in displays:
            display.close()


def test_telemetry_sender_reaches_every_target() -> None:
    asyncio.run(telemetry_session())
