"""A fake OptiTrack Motive: a NatNet server on loopback, built on protocol.natnet's codec.

FakeMotiveServer is the sans-I/O part (datagrams, their source and `now` in, replies out; frames
built on request); FakeMotive puts it on a UDP socket with a frame timer.

What it does, as a Motive would:
- CONNECT is answered with SERVERINFO (app "Motive", NatNet 4.1 or 3.0, the high-resolution clock
  rate, data port, multicast flag and group) and, in unicast, registers the sender as a client;
  REQUEST_MODELDEF with a MODELDEF of the rigid bodies (names and streaming ids); ECHO_REQUEST
  with ECHO_RESPONSE (its clock in ticks); KEEPALIVE refreshes a registered client. A unicast
  client heard from neither for `client_timeout_s` gets no more frames (the fake's choice of 5 s).
- Frames carry the bodies' poses, given in the world frame (Z-up) and streamed the way Motive's
  streaming pane would (Y-up by default: the inverse of geometry.motive_to_world), numbered from
  1, with stamps in ticks of the host's clock (QueryPerformanceCounter: it counts from the host's
  boot, so a restart does not reset it): camera mid-exposure on the cameras' frame grid, as
  their hardware sync makes it, and transmit `latency_s` after it, or later when the host (here
  the world's loop) is late.
- `restart(now, version)` is Motive being restarted (perhaps set to another bitstream): frame
  numbers and the frame timestamp start again and every unicast client is forgotten; no
  SERVERINFO is sent. Clients learn the new version on their reconnect: a unicast client's
  stream stops, and a multicast client's frames stop decoding (or go stale), so teleopd's client
  reconnects after STREAM_TIMEOUT_S, as it would with a real Motive.
"""

from collections import Counter
from collections.abc import Callable, Mapping
from typing import Final

from numpy.typing import ArrayLike

from protocol.natnet import (
    Connect,
    DecodeError,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    KeepAlive,
    ModelDef,
    RequestModelDef,
    RigidBody,
    RigidBodyDescription,
    ServerInfo,
    Version,
    decode,
    encode,
)
from teleopd.geometry import world_to_motive
from teleopd.links.ticker import MONOTONIC, Timers
from teleopd.links.udp import SOCKETS, Address, Network, UdpEndpoint

Pose = tuple[ArrayLike, ArrayLike, bool]
"""A body's world-frame position (m), quaternion (w, x, y, z) and whether it is tracked."""
PoseSource = Callable[[float], Mapping[str, Pose]]

DEFAULT_BODIES: Final[Mapping[str, int]] = {"robot": 1, "hand": 2, "shoulder": 3}
DEFAULT_CLOCK_HZ: Final = 10_000_000  # QueryPerformanceCounter's rate on current Windows
DEFAULT_LATENCY_S: Final = 0.0055  # the system latency the real NatNet 3.0 capture shows
DEFAULT_GROUP: Final = "239.255.42.99"
DEFAULT_UPTIME_S: Final = 3600.0  # how long the host's clock has run when the fake starts
CLIENT_TIMEOUT_S: Final = 5.0
_TRACKED: Final = 0x01


def _app_version(version: Version) -> tuple[int, int, int, int]:
    """A Motive release that streams this NatNet version (2.x speaks 3.x, 3.x speaks 4.x)."""
    return (2, 1, 0, 0) if version < (4, 0) else (3, 1, 0, 0)


class FakeMotiveServer:
    """Motive's NatNet side, sans-I/O: answers requests, builds frames, remembers clients."""

    def __init__(
        self,
        *,
        version: Version = (4, 1),
        bodies: Mapping[str, int] = DEFAULT_BODIES,
        multicast: bool = False,
        multicast_group: str = DEFAULT_GROUP,
        data_port: int = 1511,
        clock_hz: int = DEFAULT_CLOCK_HZ,
        latency_s: float = DEFAULT_LATENCY_S,
        up_axis: str = "y",
        client_timeout_s: float = CLIENT_TIMEOUT_S,
        uptime_s: float = DEFAULT_UPTIME_S,
        now: float = 0.0,
    ) -> None:
        self.bodies = dict(bodies)
        self.multicast = multicast
        self.multicast_group = multicast_group
        self.data_port = data_port
        self.clock_hz = clock_hz
        self.latency_s = latency_s
        self.up_axis = up_axis
        self.client_timeout_s = client_timeout_s
        self.version = version
        self.counts: Counter[str] = Counter()
        self._clients: dict[Address, float] = {}
        self._clock_origin = now - uptime_s
        self._boot = now
        self.frame_number = 0

    def restart(self, now: float, version: Version | None = None) -> None:
        """Start again (optionally streaming another version): frame 1, time 0, no clients."""
        if version is not None:
            self.version = version
        self._boot = now
        self.frame_number = 0
        self._clients.clear()

    def ticks(self, t: float) -> int:
        """The host's high-resolution clock at time t (it counts from the host's boot)."""
        return round((t - self._clock_origin) * self.clock_hz)

    def serverinfo(self) -> bytes:
        """The SERVERINFO this server answers CONNECT with."""
        info = ServerInfo(
            "Motive",
            _app_version(self.version),
            (*self.version, 0, 0),
            self.clock_hz,
            self.data_port,
            self.multicast,
            self.multicast_group,
        )
        return encode(info, self.version)

    def modeldef(self) -> bytes:
        """The MODELDEF of the rigid bodies (names and ids, no markers)."""
        descriptions = tuple(RigidBodyDescription(n, i) for n, i in self.bodies.items())
        return encode(ModelDef(descriptions), self.version)

    def handle(self, data: bytes, source: Address, now: float) -> list[bytes]:
        """Answer one datagram from source (replies go back to it)."""
        try:
            message = decode(data, self.version)
        except DecodeError:
            self.counts["malformed"] += 1
            return []
        self.counts[type(message).__name__] += 1
        if isinstance(message, Connect):
            if not self.multicast:
                self._clients[source] = now
            return [self.serverinfo()]
        if isinstance(message, RequestModelDef):
            return [self.modeldef()]
        if isinstance(message, KeepAlive):
            if source in self._clients:
                self._clients[source] = now
            return []
        if isinstance(message, EchoRequest):
            return [encode(EchoResponse(message.client_timestamp, self.ticks(now)), self.version)]
        return []

    def clients(self, now: float) -> list[Address]:
        """The unicast clients that frames go to (forgetting those silent for too long)."""
        expired = [a for a, seen in self._clients.items() if now - seen > self.client_timeout_s]
        for address in expired:
            del self._clients[address]
        return list(self._clients)

    def frame(self, now: float, poses: Mapping[str, Pose], exposure: float | None = None) -> bytes:
        """The next FRAMEOFDATA, transmitted at now, of poses seen at exposure (the cameras'
        mid-exposure; default latency_s before now)."""
        self.frame_number += 1
        if exposure is None:
            exposure = now - self.latency_s
        bodies = []
        for name, (position, quaternion, valid) in poses.items():
            p, q = world_to_motive(position, quaternion, self.up_axis)
            params = _TRACKED if valid else 0
            bodies.append(RigidBody(self.bodies[name], tuple(p), tuple(q), 0.0, params))
        frame = FrameOfData(
            self.frame_number,
            rigid_bodies=tuple(bodies),
            timestamp=exposure - self._boot,
            stamp_camera_mid_exposure=self.ticks(exposure),
            stamp_data_received=self.ticks(now - self.latency_s / 2),
            stamp_transmit=self.ticks(now),
        )
        return encode(frame, self.version)


class FakeMotive:
    """FakeMotiveServer on a UDP command socket, streaming frames at rate_hz."""

    def __init__(
        self,
        server: FakeMotiveServer,
        endpoint: UdpEndpoint,
        poses: PoseSource,
        rate_hz: float,
        timers: Timers = MONOTONIC,
    ) -> None:
        self.server = server
        self.endpoint = endpoint
        self._poses = poses
        self._timers = timers
        self._ticker = timers.ticker(1.0 / rate_hz, self._stream, timers.now())

    @classmethod
    async def start(
        cls,
        poses: PoseSource,
        *,
        rate_hz: float = 120.0,
        host: str = "127.0.0.1",
        command_port: int = 0,
        version: Version = (4, 1),
        multicast: bool = False,
        multicast_group: str = DEFAULT_GROUP,
        data_port: int = 1511,
        bodies: Mapping[str, int] = DEFAULT_BODIES,
        up_axis: str = "y",
        latency_s: float = DEFAULT_LATENCY_S,
        clock_hz: int = DEFAULT_CLOCK_HZ,
        timers: Timers = MONOTONIC,
        network: Network = SOCKETS,
    ) -> "FakeMotive":
        """Bind (host, command_port) (0: any free port) and start streaming poses(t) at rate_hz.

        poses(t) gives the world at t, the frame's mid-exposure time (latency_s before it is
        sent). Multicast frames go to multicast_group:data_port out of host's interface, looped.
        """
        server = FakeMotiveServer(
            version=version,
            bodies=bodies,
            multicast=multicast,
            multicast_group=multicast_group,
            data_port=data_port,
            clock_hz=clock_hz,
            latency_s=latency_s,
            up_axis=up_axis,
            now=timers.now(),
        )

        def on_datagram(data: bytes, source: Address, now: float) -> None:
            for reply in server.handle(data, source, now):
                endpoint.send(reply, source)

        endpoint = UdpEndpoint(on_datagram)
        opened = network.multicast_from if multicast else network.bind
        await opened(endpoint, host, command_port)
        return cls(server, endpoint, poses, rate_hz, timers)

    @property
    def command_address(self) -> Address:
        """Where clients send CONNECT (the fake's command socket)."""
        return self.endpoint.local_address

    def restart(self, version: Version | None = None) -> None:
        """Restart Motive now, optionally streaming another NatNet version (see the module doc)."""
        self.server.restart(self._timers.now(), version)

    def _stream(self, now: float, deadline: float, missed: int) -> None:
        """Send one frame, exposed latency_s before its deadline, to the group or to every live
        unicast client."""
        server = self.server
        server.frame_number += missed  # frames the loop was too late for: lost, numbers go on
        exposure = deadline - server.latency_s
        data = server.frame(now, self._poses(exposure), exposure)
        if server.multicast:
            targets = [(server.multicast_group, server.data_port)]
        else:
            targets = server.clients(now)
        for target in targets:
            self.endpoint.send(data, target)

    async def close(self) -> None:
        """Stop streaming and close the socket."""
        self._ticker.close()
        self.endpoint.close()
