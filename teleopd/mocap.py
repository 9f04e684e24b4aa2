"""Sans-I/O NatNet client: CONNECT, SERVERINFO, MODELDEF, KEEPALIVE, and frames to world poses.

Like aioquic's connection: datagrams and ``now`` (seconds, any monotonic clock) go in, datagrams
to send to Motive's command port and typed events come out; nothing here reads a clock or
touches a socket (``teleopd.links.natnet`` is the asyncio adapter).

Session rules (the NatNet SDK's NatNetClient.py, plus what a daemon near a flying robot needs):

- ``start`` sends CONNECT (app "Ping", asking for NatNet 4.1.0.0, laid out as NatNetClient.py
  sends it) and REQUEST_MODELDEF. CONNECT is re-sent every ``CONNECT_RETRY_S`` until a
  SERVERINFO arrives, and again whenever no frame has been accepted for ``STREAM_TIMEOUT_S``
  (Motive restarted and forgot this unicast client, or was reconfigured to a bitstream whose
  frames no longer decode): its SERVERINFO says which NatNet version frames are in now.
- Frames and model definitions carry no version: before the first SERVERINFO they are not
  decoded (counted as ``no_serverinfo``; ``MocapStatus.connected`` is False). A SERVERINFO with
  another version switches decoding at once (``VersionChanged``).
- Unicast only: KEEPALIVE every ``keepalive_interval_s`` (Motive drops silent unicast clients).
- Bodies given by name are resolved through MODELDEF (re-requested every ``MODELDEF_RETRY_S``
  while any is unresolved); samples of an unresolved body are not produced. Every SERVERINFO
  after the first drops the name resolutions and asks again, because a restarted Motive may have
  renumbered its assets: a stale id could hand the hand's pose to the robot.
- Frame numbers only go up within a sequence: a frame whose number is not above the newest
  accepted one is dropped (``stale_frame`` / ``duplicate``), so an older frame is never used. A
  sequence ends (Motive restarted and counts from 0 again) when a SERVERINFO arrives (the next
  frame starts a new one, whatever its number) or when no frame was accepted for
  ``STREAM_TIMEOUT_S``; a frame accepted with a lower number says so with ``SequenceReset``.
- A sample's time is the time the frame was transmitted minus the frame's latency from its
  stamps (transmit - camera mid-exposure, in ticks of SERVERINFO's high-resolution clock) when
  they give one in [0, MAX_LATENCY_S]; else ``now``. The transmit stamp is mapped to ``now``'s
  clock through the smallest delay seen since the last SERVERINFO (``protocol.mavlink.ClockMap``,
  as the flight controller's stream is), so the frame received soonest after its transmission
  gets ``now`` minus its latency, and frames that waited in the socket buffer (the daemon was
  not scheduled for a while, then read them all at once) keep their own times, 1/rate apart,
  instead of all getting about the same ``now``: samples a few microseconds apart carrying
  real motion would make the estimator see large speeds. Network transit is not included (not
  measurable). Sample times keep the frames' order (``FrameClock``): when that smallest delay
  falls by more than a frame interval (frames waited in the buffer while the daemon started,
  then one comes through at once), a newer frame whose latency is longer would otherwise be
  placed before the older one and dropped as out of order; it is placed at least half its
  exposure interval after it instead, but never after ``now`` (frames read in one burst stay
  close together), so the offset converges over a few frames.

Every rejected datagram is counted by reason in ``rejections`` (REASONS); the links add
``disallowed_source`` to the same dict before anything is decoded.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from protocol.mavlink import ClockMap
from protocol.natnet import (
    Connect,
    DecodeError,
    EchoResponse,
    FrameOfData,
    KeepAlive,
    MessageId,
    ModelDef,
    RequestModelDef,
    ServerInfo,
    Version,
    VersionBytes,
    decode,
    encode,
)
from protocol.telemetry import (
    MOCAP_NO_FRAMES,
    MOCAP_NO_SERVERINFO,
    MOCAP_UNRESOLVED_HAND,
    MOCAP_UNRESOLVED_ROBOT,
    MOCAP_UNRESOLVED_SHOULDER,
)
from teleopd.config import MocapConfig
from teleopd.geometry import motive_to_world_f
from teleopd.safety import PoseSample

Body = Literal["robot", "hand", "shoulder"]
_UNRESOLVED_FAULT: Final[dict[Body, str]] = {
    "robot": MOCAP_UNRESOLVED_ROBOT,
    "hand": MOCAP_UNRESOLVED_HAND,
    "shoulder": MOCAP_UNRESOLVED_SHOULDER,
}
"""The fault of each body given by name whose name Motive has not resolved."""
BODIES: Final[tuple[Body, ...]] = ("robot", "hand", "shoulder")

CLIENT_NATNET_VERSION: Final[VersionBytes] = (4, 1, 0, 0)
"""The bitstream version our CONNECT asks for, as NatNetClient.py (SDK 4.1) sends it."""
CONNECT_RETRY_S: Final = 1.0
"""CONNECT is re-sent this often while no SERVERINFO answers it."""
MODELDEF_RETRY_S: Final = 1.0
"""REQUEST_MODELDEF is re-sent this often while a body given by name is unresolved."""
STREAM_TIMEOUT_S: Final = 1.0
"""No frame accepted for this long: reconnect, and the next frame starts a new sequence."""
MAX_LATENCY_S: Final = 1.0
"""Stamps giving a latency above this (or below 0) are not believed: the sample time is now."""

DECODE_ERROR: Final = "decode_error"
NO_SERVERINFO: Final = "no_serverinfo"
STALE_FRAME: Final = "stale_frame"
DUPLICATE: Final = "duplicate"
UNEXPECTED_MESSAGE: Final = "unexpected_message"
REASONS: Final = (
    DECODE_ERROR,
    "disallowed_source",
    NO_SERVERINFO,
    STALE_FRAME,
    DUPLICATE,
    UNEXPECTED_MESSAGE,
)

_ANY_VERSION: Final[Version] = (4, 1)  # for messages whose layout does not depend on it
_CONNECT: Final = encode(Connect("Ping", requested_version=CLIENT_NATNET_VERSION), _ANY_VERSION)
_REQUEST_MODELDEF: Final = encode(RequestModelDef(), _ANY_VERSION)
_KEEPALIVE: Final = encode(KeepAlive(), _ANY_VERSION)
_NEEDS_VERSION: Final = frozenset((MessageId.FRAMEOFDATA, MessageId.MODELDEF))
# What each socket may carry; KEEPALIVE and ECHO_RESPONSE replies are taken and ignored.
_COMMAND_MESSAGES: Final = (ServerInfo, ModelDef, FrameOfData, KeepAlive, EchoResponse)
_DATA_MESSAGES: Final = (FrameOfData,)


@dataclass(frozen=True, slots=True)
class ServerConnected:
    """The first SERVERINFO: who the server is and the NatNet version frames are decoded in."""

    server: ServerInfo


@dataclass(frozen=True, slots=True)
class VersionChanged:
    """A SERVERINFO with another NatNet version (Motive restarted or reconfigured): switched."""

    old: Version
    server: ServerInfo

    @property
    def new(self) -> Version:
        """The version frames are decoded in from now on."""
        return self.server.version


@dataclass(frozen=True, slots=True)
class BodiesResolved:
    """The body-to-id map changed (a MODELDEF, or a SERVERINFO that dropped the names)."""

    ids: Mapping[Body, int]
    unresolved: tuple[Body, ...]


@dataclass(frozen=True, slots=True)
class SequenceReset:
    """A frame numbered at or below the newest was accepted: a new sequence (Motive restarted)."""

    previous: int
    first: int
    reason: Literal["serverinfo", "gap"]


@dataclass(frozen=True, slots=True)
class MocapFrame:
    """One accepted frame: world-frame poses of the configured bodies found in it."""

    frame_number: int
    t: float  # sample time: receive time minus latency_s when the stamps give it
    latency_s: float | None
    bodies: Mapping[Body, PoseSample]  # each PoseSample's t is this frame's t
    stamp_s: float | None = None  # Motive's timestamp of the frame, s on its own clock


MocapEvent = ServerConnected | VersionChanged | BodiesResolved | SequenceReset | MocapFrame


@dataclass(frozen=True, slots=True)
class MocapStatus:
    """What telemetry shows of the mocap session."""

    connected: bool  # a SERVERINFO has arrived: frames can be decoded
    streaming: bool  # a frame was accepted within STREAM_TIMEOUT_S
    version: Version | None
    ids: Mapping[Body, int]
    unresolved: tuple[Body, ...]
    newest_frame: int | None
    rejections: Mapping[str, int]

    @property
    def faults(self) -> tuple[str, ...]:
        """Fault names for the telemetry datagram's ``faults`` list."""
        faults = [] if self.connected else [MOCAP_NO_SERVERINFO]
        if self.connected and not self.streaming:
            faults.append(MOCAP_NO_FRAMES)
        faults += [_UNRESOLVED_FAULT[body] for body in self.unresolved]
        return tuple(faults)


class FrameClock:
    """Local sample times of stamped frames, in frame order (the module doc's sample time)."""

    def __init__(self) -> None:
        """No frame seen yet."""
        self._transmit = ClockMap()
        self._last: tuple[float, float] | None = None  # the newest frame's exposure (s), t

    def sample_time(self, transmit_s: float, latency_s: float, now: float) -> float:
        """The local time of the exposure of a frame transmitted at transmit_s (remote s)
        latency_s after it, received now."""
        t = self._transmit.local(transmit_s, now) - latency_s
        exposure_s = transmit_s - latency_s
        if self._last is not None:
            last_exposure, last_t = self._last
            if exposure_s > last_exposure:  # the next frame of the sequence, by the cameras
                t = min(max(t, last_t + 0.5 * (exposure_s - last_exposure)), now)
        self._last = (exposure_s, t)
        return t


class MocapClient:
    """One NatNet client session, sans-I/O: bytes and ``now`` in, bytes and events out."""

    def __init__(self, config: MocapConfig) -> None:
        self._config = config
        self._unicast = config.transport == "unicast"
        selectors = {body: getattr(config, body) for body in BODIES}
        self._fixed: dict[Body, int] = {b: s for b, s in selectors.items() if isinstance(s, int)}
        self._names: dict[Body, str] = {b: s for b, s in selectors.items() if isinstance(s, str)}
        self._ids: dict[Body, int] = dict(self._fixed)
        self._by_id: dict[int, Body] = {i: b for b, i in self._ids.items()}
        self.server: ServerInfo | None = None
        self._version: Version | None = None
        self._newest: int | None = None
        self._newest_at = -math.inf
        self._new_sequence = False
        self._alive_at = -math.inf
        self._connect_due = math.inf
        self._modeldef_due = math.inf
        self._keepalive_due = math.inf
        self._frame_clock = FrameClock()
        self.rejections: dict[str, int] = dict.fromkeys(REASONS, 0)

    @property
    def version(self) -> Version | None:
        """The NatNet version frames are decoded in (None before any SERVERINFO)."""
        return self._version

    def start(self, now: float) -> list[bytes]:
        """Open the session: CONNECT and REQUEST_MODELDEF for Motive's command port."""
        self._connect_due = now + CONNECT_RETRY_S
        if self._names:
            self._modeldef_due = now + MODELDEF_RETRY_S
        if self._unicast:
            self._keepalive_due = now + self._config.keepalive_interval_s
        return [_CONNECT, _REQUEST_MODELDEF]

    def timer(self) -> float:
        """When poll next has something to send (inf: nothing until a datagram arrives)."""
        connect = self._connect_due
        if self.server is not None:
            connect = max(connect, self._alive_at + STREAM_TIMEOUT_S)
        return min(connect, self._modeldef_due, self._keepalive_due)

    def poll(self, now: float) -> list[bytes]:
        """The datagrams due by now: CONNECT retries, MODELDEF requests, unicast KEEPALIVE."""
        out = []
        if now >= self._connect_due and self._needs_connect(now):
            out.append(_CONNECT)
            self._connect_due = now + CONNECT_RETRY_S
        if now >= self._modeldef_due:
            out.append(_REQUEST_MODELDEF)
            self._modeldef_due = now + MODELDEF_RETRY_S
        if now >= self._keepalive_due:
            out.append(_KEEPALIVE)
            self._keepalive_due = now + self._config.keepalive_interval_s
        return out

    def on_command_datagram(self, data: bytes, now: float) -> list[MocapEvent]:
        """A datagram on the command socket: replies, and in unicast the frames too."""
        return self._receive(data, now, _COMMAND_MESSAGES)

    def on_data_datagram(self, data: bytes, now: float) -> list[MocapEvent]:
        """A datagram on the multicast data socket: frames only."""
        return self._receive(data, now, _DATA_MESSAGES)

    def status(self, now: float) -> MocapStatus:
        """The session's state for telemetry."""
        return MocapStatus(
            connected=self._version is not None,
            streaming=now - self._newest_at < STREAM_TIMEOUT_S,
            version=self._version,
            ids=dict(self._ids),
            unresolved=self._unresolved(),
            newest_frame=self._newest,
            rejections=dict(self.rejections),
        )

    def _needs_connect(self, now: float) -> bool:
        """No SERVERINFO yet, or nothing accepted from the server for STREAM_TIMEOUT_S."""
        return self.server is None or now >= self._alive_at + STREAM_TIMEOUT_S

    def _reject(self, reason: str) -> list[MocapEvent]:
        """Count a rejected datagram."""
        self.rejections[reason] += 1
        return []

    def _receive(self, data: bytes, now: float, expected: tuple[type, ...]) -> list[MocapEvent]:
        """Decode a datagram (frames only once a version is known) and act on it."""
        version = self._version
        if version is None:
            if len(data) >= 2 and int.from_bytes(data[:2], "little") in _NEEDS_VERSION:
                return self._reject(NO_SERVERINFO)
            version = _ANY_VERSION
        try:
            message = decode(data, version)
        except DecodeError:
            return self._reject(DECODE_ERROR)
        if not isinstance(message, expected):
            return self._reject(UNEXPECTED_MESSAGE)
        if isinstance(message, FrameOfData):
            return self._frame(message, now)
        if isinstance(message, ServerInfo):
            return self._serverinfo(message, now)
        if isinstance(message, ModelDef):
            return self._modeldef(message)
        return []

    def _serverinfo(self, info: ServerInfo, now: float) -> list[MocapEvent]:
        """Take the server's version; after the first, a new sequence and fresh name lookups."""
        old, first = self._version, self.server is None
        self.server, self._version = info, info.version
        self._alive_at = now
        self._new_sequence = True
        self._frame_clock = FrameClock()  # the clock (its rate, its host) may be another now
        if first:
            return [ServerConnected(info)]
        events: list[MocapEvent] = []
        if old is not None and old != info.version:
            events.append(VersionChanged(old, info))
        if self._names:
            self._modeldef_due = now
            if self._set_ids(dict(self._fixed)):
                events.append(BodiesResolved(dict(self._ids), self._unresolved()))
        return events

    def _modeldef(self, model: ModelDef) -> list[MocapEvent]:
        """Resolve the bodies given by name; stop asking once all are found."""
        ids = dict(self._fixed)
        taken = set(ids.values())
        for body, name in self._names.items():
            found = next((d.id for d in model.rigid_bodies if d.name == name), None)
            if found is not None and found not in taken:  # one id never feeds two bodies
                ids[body] = found
                taken.add(found)
        changed = self._set_ids(ids)
        if not self._unresolved():
            self._modeldef_due = math.inf
        return [BodiesResolved(dict(self._ids), self._unresolved())] if changed else []

    def _set_ids(self, ids: dict[Body, int]) -> bool:
        """Use a new body-to-id map; whether it differs from the old one."""
        if ids == self._ids:
            return False
        self._ids = ids
        self._by_id = {i: b for b, i in ids.items()}
        return True

    def _unresolved(self) -> tuple[Body, ...]:
        """Bodies given by name that have no id yet."""
        return tuple(b for b in self._names if b not in self._ids)

    def _frame(self, frame: FrameOfData, now: float) -> list[MocapEvent]:
        """Accept a frame newer than the newest (or starting a sequence) and make its samples."""
        number = frame.frame_number
        newest = self._newest
        events: list[MocapEvent] = []
        if newest is not None and number <= newest:
            gap = now - self._newest_at >= STREAM_TIMEOUT_S
            if not (self._new_sequence or gap):
                return self._reject(DUPLICATE if number == newest else STALE_FRAME)
            events.append(
                SequenceReset(newest, number, "serverinfo" if self._new_sequence else "gap")
            )
        self._newest, self._newest_at, self._alive_at = number, now, now
        self._new_sequence = False
        t, latency = self._sample_time(frame, now)
        up_axis, by_id = self._config.up_axis, self._by_id
        bodies: dict[Body, PoseSample] = {}
        for rb in frame.rigid_bodies:
            body = by_id.get(rb.id)
            if body is not None:
                p, q = motive_to_world_f(rb.position, rb.orientation, up_axis)
                position, attitude = np.array(p, dtype=float), np.array(q, dtype=float)
                bodies[body] = PoseSample(position, attitude, rb.tracking_valid, t)
        events.append(MocapFrame(number, t, latency, bodies, frame.timestamp))
        return events

    def _sample_time(self, frame: FrameOfData, now: float) -> tuple[float, float | None]:
        """The frame's sample time and latency from its stamps (module doc), else (now, None)."""
        clock_hz = self.server.high_res_clock_hz if self.server is not None else None
        exposure = frame.stamp_camera_mid_exposure
        if not clock_hz or not exposure:
            return now, None
        latency = (frame.stamp_transmit - exposure) / clock_hz
        if not 0.0 <= latency <= MAX_LATENCY_S:
            return now, None
        return self._frame_clock.sample_time(frame.stamp_transmit / clock_hz, latency, now), latency
