"""`teleopd run`: the links, the pilot and the ticks on one uvloop event loop.

Inputs take latest-value semantics: each datagram updates the pilot at once and nothing queues.
When each control tick runs is ``teleopd.schedule``'s to say: on every k-th robot frame as it is
read (phase-locked, at least ``mpc.min_rate_hz``), or on its own deadlines; the daemon only feeds
it frame arrivals and one timer (``links.ticker.Alarm``). Each control tick sends its setpoint
first, then runs the mode tick when the schedule says it is due (``modes.rate_hz``), then builds
the next control tick's MPC problem from the state predicted for then (``Pilot.prepare_control``): a
frame's path to its setpoint is the estimator, one solve and the send, and the build runs in
the same wake-up, on warm caches, with the target the next tick will have. (As its own timer
ahead of the tick the build ran on cold caches, at over twice the cost:
docs/performance.md#daemon.)
Setpoints leave through the output profile ``mavlink.profile`` names (``teleopd.outputs``).
The flight controller is identified at start and after every heartbeat loss
(``teleopd.autopilot``: its HEARTBEAT, its AUTOPILOT_VERSION requested until it comes, the Lua
bridge's announcement); until the profile's rule accepts it, its fault keeps the core idle.
Every control tick that has a setpoint sends one MAVLink message set; telemetry goes out at
``telemetry.rate_hz``; HEARTBEAT at ``mavlink.heartbeat_interval_s``. A profile
without a MAVLink link (``px4_dds``: PX4's DDS bridge) has none opened; the control tick first
polls the output's own link (``teleopd.outputs``).
Under systemd (``NOTIFY_SOCKET``) it reports READY once the links are open, STATUS on mode
changes, and WATCHDOG from the control tick, so a stalled control loop gets the service
restarted. SIGTERM/SIGINT: one hold setpoint as the last output, links closed, exit 0.
Time is ``time.monotonic()`` throughout (the links' receive times use the same clock), or the
virtual clock of a lockstep world (``teleopd.sim.lockstep``), which gives the daemon its own
``Timers`` and ``Network``: the same links, pilot and ticks then run without sockets or sleeps.
With ``recording.enabled`` every Pilot input and decision, and the links' events, go to a
flight log (``teleopd.recording``); on the loop that costs one encode and a buffer append.
Each step of the last resort (``teleopd.last_resort``) is logged as a warning and written to the
flight log as an event; at its ``land`` and ``terminate`` rungs the daemon sends MAV_CMD_NAV_LAND
or MAV_CMD_DO_FLIGHTTERMINATION from the control tick until the flight controller accepts it.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import resource
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from protocol.handengine import Flexion
from protocol.mavlink import (
    AUTOPILOT_VERSION_ID,
    MAV_CMD_DO_FLIGHTTERMINATION,
    MAV_CMD_NAV_LAND,
    CommandSender,
    HeartbeatMonitor,
    ImuDecoder,
    MavMessage,
)
from protocol.telemetry import AUTOPILOT_UNCHECKED, FC_HEARTBEAT_LOST, ModeName
from teleopd.autopilot import AutopilotCheck, Verdict
from teleopd.config import Config
from teleopd.core import EngageRefused, FaultCleared, FaultRaised, ModeChanged
from teleopd.last_resort import LAND, TERMINATE
from teleopd.links.glove import GloveLink, open_glove
from teleopd.links.mavlink import MavlinkLink, codec_from_config, open_link
from teleopd.links.natnet import NatNetLink, open_natnet
from teleopd.links.systemd import SystemdNotifier, watchdog_interval_s
from teleopd.links.telemetry import TelemetrySender, open_telemetry
from teleopd.links.ticker import MONOTONIC, OneShotTimer, PeriodicTimer, Timers
from teleopd.links.udp import SOCKETS, Network
from teleopd.mocap import MocapEvent, MocapFrame
from teleopd.outputs import Output, OutputLinks, output_profile
from teleopd.pilot import ActuatorSetpoint, Pilot, Setpoint
from teleopd.recording import FlightRecorder, RecordJournal, event_record
from teleopd.schedule import ControlSchedule, ControlTick

log = logging.getLogger("teleopd")

STATS_CAPACITY = 200_000
"""Latency and jitter samples kept for the stats file (33 minutes at 100 Hz), allocated once."""


class _Samples:
    """A preallocated ring of float samples (no allocation per tick)."""

    def __init__(self, capacity: int = STATS_CAPACITY) -> None:
        self._values = np.empty(capacity)
        self._values.fill(0.0)  # touched now: in RSS from the start, not growing as it fills
        self._count = 0

    def add(self, value: float) -> None:
        """Store one sample, overwriting the oldest when full."""
        self._values[self._count % self._values.size] = value
        self._count += 1

    def kept(self) -> NDArray[np.float64]:
        """The samples kept, oldest first."""
        size = self._values.size
        if self._count <= size:
            return self._values[: self._count]
        return np.roll(self._values, -(self._count % size))

    def percentiles_ms(self, prefix: str) -> dict[str, float]:
        """p50, p99 and max in milliseconds (nan-free: empty gives zeros)."""
        values = self.kept()
        if values.size == 0:
            return {f"{prefix}_p50_ms": 0.0, f"{prefix}_p99_ms": 0.0, f"{prefix}_max_ms": 0.0}
        p50, p99 = np.percentile(values, [50, 99]) * 1e3
        return {
            f"{prefix}_p50_ms": float(p50),
            f"{prefix}_p99_ms": float(p99),
            f"{prefix}_max_ms": float(values.max() * 1e3),
        }


@dataclass
class DaemonStats:
    """What the loop measured, in seconds: tick jitter, load, and two latencies.

    latency: from the newest robot frame's arrival to the setpoint that used it leaving (it
    includes any wait for the control tick: none when phase-locked, up to one mocap period when
    not); compute: from the control tick's start to its setpoint leaving (estimator, MPC,
    encode, send); jitter: how far each control tick started from when it was scheduled (its
    deadline, or phase-locked its frame's expected arrival).
    """

    latency: _Samples = field(default_factory=_Samples)
    compute: _Samples = field(default_factory=_Samples)
    jitter: _Samples = field(default_factory=_Samples)
    setpoints: int = 0
    prepared: int = 0  # setpoints whose MPC problem was built before the tick
    control_ticks: int = 0
    missed_deadlines: _Samples = field(default_factory=_Samples)
    """When the newest missed control deadlines were (time.monotonic()): to tell the host's
    stalls from the loop's own (scripts/soak.py)."""
    started: float = field(default_factory=time.monotonic)
    cpu_started: float = field(default_factory=time.process_time)
    rss_start_mb: float = 0.0

    def summary(self, missed: int) -> dict[str, float]:
        """The figures `teleopd bench loop` reports."""
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return {
            **self.latency.percentiles_ms("latency"),
            **self.compute.percentiles_ms("compute"),
            **self.jitter.percentiles_ms("jitter"),
            "setpoints": float(self.setpoints),
            "prepared_setpoints": float(self.prepared),
            "setpoint_hz": self.setpoints / elapsed,
            "control_ticks": float(self.control_ticks),
            "missed_ticks": float(missed),
            "cpu_percent": 100.0 * (time.process_time() - self.cpu_started) / elapsed,
            "rss_mb": rss_mb(),
            "rss_start_mb": self.rss_start_mb,
            "seconds": elapsed,
        }


def rss_mb() -> float:
    """Resident memory of this process now, in MiB (from /proc; peak RSS where it is missing)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return pages * resource.getpagesize() / 2**20


class Daemon:
    """Owns the links and tickers around one Pilot."""

    def __init__(
        self,
        config: Config,
        timers: Timers = MONOTONIC,
        network: Network = SOCKETS,
        mpc_time_budget: bool = True,
    ) -> None:
        """Prepare the pilot; links open in start(), on network, with timers' clock and timers.
        mpc_time_budget: judge each solve against mpc.time_budget_ms (off on a virtual clock,
        where a solve takes no time)."""
        self.config = config
        self.stats = DaemonStats()
        self._timers = timers
        self._network = network
        self._now: Callable[[], float] = timers.now
        start = self._now()
        self.recorder = FlightRecorder(config, start) if config.recording.enabled else None
        journal = None if self.recorder is None else RecordJournal(self.recorder.add)
        self.pilot = Pilot(config, mpc_time_budget=mpc_time_budget, journal=journal)
        self.codec = codec_from_config(config.mavlink, start)
        self.monitor = HeartbeatMonitor(
            config.mavlink.heartbeat_interval_s,
            config.mavlink.heartbeat_missed_max,
            start,
            config.mavlink.target_system,
            config.mavlink.target_component,
        )
        self.imu = ImuDecoder(config.mavlink.target_system, config.mavlink.target_component)
        self.profile = output_profile(config.mavlink.profile)
        self.autopilot = AutopilotCheck(
            self.profile.accepts,
            config.mavlink.autopilot_request_interval_s,
            config.mavlink.bridge_timeout_s,
            config.mavlink.target_system,
            config.mavlink.target_component,
        )
        self._verdict: Verdict | None = None
        self._output: Output | None = None
        self.notifier = SystemdNotifier()
        self._mocap: NatNetLink | None = None
        self._glove: GloveLink | None = None
        self._mavlink: MavlinkLink | None = None
        self._telemetry: TelemetrySender | None = None
        self._tickers: list[PeriodicTimer] = []
        self._alarm: OneShotTimer | None = None
        self._mocap_arrival: float | None = None
        self.schedule: ControlSchedule | None = None  # from start()
        self._last_mode = ModeName.IDLE
        self._link_faults: frozenset[str] = frozenset()
        self._watchdog_s = watchdog_interval_s()
        self._watchdog_at = 0.0
        self._last_resort_command: CommandSender | None = None

    async def start(self) -> None:
        """Open every link, start the tickers and tell systemd we are ready."""
        config, network, timers = self.config, self._network, self._timers
        self._mavlink = (
            await open_link(config.mavlink.url, self.codec, self._on_mavlink, network)
            if self.profile.mavlink_link
            else None
        )
        links = OutputLinks(config, self._mavlink, self.codec, self.pilot.on_imu, self._now)
        self._output = await self.profile.open(links)
        self._mocap = await open_natnet(config.mocap, self._on_mocap, timers, network)
        self._glove = await open_glove(config.glove, self._on_glove, network)
        self._telemetry = await open_telemetry(config.telemetry, network)
        # Everything built so far (modules, the MPC, the links) lives as long as the daemon: a
        # full collection scanned them for almost two control ticks, each time the collector ran
        # it mid-flight (docs/performance.md#daemon). Frozen, they are never scanned again.
        gc.collect()
        gc.freeze()
        # The other ticks fall between control ticks, so none of them delays one.
        control_s = 1.0 / config.mpc.min_rate_hz
        now = self._now() + control_s
        self.schedule = ControlSchedule(config.mpc, config.modes.rate_hz, now)
        self._alarm = timers.alarm(self._on_alarm)
        self._alarm.set(self.schedule.get_timer())
        telemetry_s = 1.0 / config.telemetry.rate_hz
        self._tickers = [timers.ticker(telemetry_s, self._telemetry_tick, now + 0.5 * control_s)]
        if self._mavlink is not None:
            heartbeat_s = config.mavlink.heartbeat_interval_s
            heartbeat = timers.ticker(heartbeat_s, self._heartbeat_tick, now + 0.3 * control_s)
            self._tickers.append(heartbeat)
        self.stats.rss_start_mb = rss_mb()
        log.info(
            "running: mocap %s from %s, glove on :%d, %s (profile %s: %s), control >= %.0f Hz",
            config.mocap.transport,
            config.mocap.server,
            config.glove.port,
            f"mavlink {config.mavlink.url}" if self._mavlink else "no MAVLink link",
            self.profile.name,
            self.profile.summary,
            config.mpc.min_rate_hz,
        )
        if self.recorder is not None:
            log.info("recording to %s (session %s)", config.recording.folder, self.recorder.session)
        self.notifier.notify(READY=1, STATUS=ModeName.IDLE)

    def _on_mocap(self, events: list[MocapEvent], now: float) -> None:
        """Frames go to the pilot; session events are logged."""
        for event in events:
            if isinstance(event, MocapFrame):
                self.pilot.on_mocap(now, event.bodies)
                if "robot" in event.bodies:
                    self._on_robot_frame(now, event.frame_number, event.stamp_s)
            else:
                log.info("mocap: %s", event)
                self._record_event(now, "mocap", str(event))

    def _on_robot_frame(self, now: float, number: int, stamp_s: float | None) -> None:
        """A robot pose (Motive's frame number and timestamp) arrived at now: the schedule may
        run the tick that waits for it."""
        self._mocap_arrival = now
        schedule = self.schedule
        if schedule is None:
            return  # not started: no ticks yet
        tick = schedule.on_frame(now, number, stamp_s)
        if schedule.relocked:
            self._log_lock(schedule)
        if tick is not None:
            self._control_tick(self._now(), tick)

    def _on_alarm(self, now: float) -> None:
        """The control timer fired: the schedule says whether a tick is due."""
        schedule, alarm = self.schedule, self._alarm
        if schedule is None or alarm is None:
            return  # closed
        tick = schedule.handle_timer(now)
        if tick is not None:
            self._control_tick(now, tick)
        else:
            alarm.set(schedule.get_timer())  # woke before the deadline: wait on

    def _on_glove(self, flexion: Flexion, now: float) -> None:
        """Latest flexion to the pilot."""
        self.pilot.on_glove(now, flexion.values)

    def _on_mavlink(self, messages: list[MavMessage], now: float) -> None:
        """Flight-controller heartbeats to the monitor, what it is to the start-up check (asking
        for its AUTOPILOT_VERSION when due), attitude and rates to the estimator (unless the
        output profile reads them itself)."""
        mavlink_state = self.profile.mavlink_state
        for message in messages:
            self.monitor.on_message(message, now)
            self.autopilot.on_message(message, now)
            sample = self.imu.decode(message, now) if mavlink_state else None
            if sample is not None:
                self.pilot.on_imu(sample)
            if self._last_resort_command is not None:
                self._on_command_reply(self._last_resort_command, message, now)
        if self._mavlink is not None and self.autopilot.request_due(now):
            self._mavlink.send(self.codec.request_message(AUTOPILOT_VERSION_ID, now))

    def _mode_tick(self, now: float) -> None:
        """The mode machine, and a log line per event."""
        result = self.pilot.mode_tick(now)
        for event in result.events:
            if isinstance(event, ModeChanged | EngageRefused | FaultRaised | FaultCleared):
                log.info("%s", event)
        self._on_last_resort_step(now)
        if result.mode != self._last_mode:
            self._last_mode = result.mode
            self.notifier.notify(STATUS=result.mode)

    def _control_tick(self, now: float, tick: ControlTick) -> None:
        """One setpoint out; then, when due, the link faults and the mode tick that acts on them;
        the timer for the next tick and that tick's preparation; the systemd watchdog."""
        self.stats.control_ticks += 1
        self.stats.jitter.add(abs(now - tick.scheduled))
        if tick.missed and self.schedule is not None:
            period = self.schedule.period_s
            for k in range(tick.missed, 0, -1):
                self.stats.missed_deadlines.add(tick.scheduled - k * period)
        if self._output is not None:
            self._output.poll(now)  # its own link's input, taken before the setpoint uses it
        setpoint = self.pilot.control_tick(now)
        if setpoint is not None and self._send(setpoint):
            self._count_sent(setpoint, now)
        self._send_last_resort_command(now)
        if tick.mode_tick:
            self._update_link_faults(now)  # the setpoint does not read them; the mode tick does
            self._mode_tick(now)
        self._follow_mocap_phase(tick.shift_s)
        if self._alarm is not None and self.schedule is not None:
            self._alarm.set(self.schedule.get_timer())
        self.pilot.prepare_control(self._now(), tick.prepare_at)
        if self._watchdog_s is not None and now >= self._watchdog_at:
            self._watchdog_at = now + self._watchdog_s
            self.notifier.notify(WATCHDOG=1)

    def _on_last_resort_step(self, now: float) -> None:
        """Log and record the last resort's step of this mode tick; at its land and terminate
        rungs, start commanding the flight controller (termination replaces a landing)."""
        step = self.pilot.last_resort_step
        if step is None:
            return
        log.warning("last resort: %s (%s), fault %s", step.stage, step.why, step.fault)
        self._record_event(now, "last_resort", f"{step.stage}: {step.why} ({step.fault})")
        if step.stage in (LAND, TERMINATE):
            land = step.stage == LAND
            self._last_resort_command = CommandSender(
                self.codec,
                MAV_CMD_NAV_LAND if land else MAV_CMD_DO_FLIGHTTERMINATION,
                (0.0,) * 7 if land else (1.0,) + (0.0,) * 6,
                self.config.safety.last_resort_resend_s,
                self.config.mavlink.target_system,
                self.config.mavlink.target_component,
            )

    def _send_last_resort_command(self, now: float) -> None:
        """Send the last resort's command when its (re)send is due."""
        sender = self._last_resort_command
        if sender is None or self._mavlink is None:
            return
        data = sender.poll(now)
        if data is not None:
            self._mavlink.send(data)
            if sender.sends > 1:
                log.warning("last resort: command %d resent (%d)", sender.command, sender.sends)

    def _on_command_reply(self, sender: CommandSender, message: MavMessage, now: float) -> None:
        """Log and record the flight controller's answer to the last resort's command."""
        was_accepted = sender.accepted
        result = sender.on_message(message, now)
        if result is None or (was_accepted and sender.accepted):
            return
        text = f"command {sender.command} answered {result} after {sender.sends} send(s)"
        log.warning("last resort: %s", text)
        self._record_event(now, "last_resort", text)

    def _record_event(self, now: float, source: str, text: str) -> None:
        """An event to the flight log, if one is kept."""
        if self.recorder is not None:
            self.recorder.add(event_record(now, source, text))

    def _count_sent(self, setpoint: Setpoint, started: float) -> None:
        """A setpoint left: its compute time since the tick started, and its frame's latency."""
        sent = self._now()
        self.stats.setpoints += 1
        self.stats.prepared += isinstance(setpoint, ActuatorSetpoint) and setpoint.mpc_prepared
        self.stats.compute.add(sent - started)
        if self._mocap_arrival is not None:
            self.stats.latency.add(sent - self._mocap_arrival)
            self._mocap_arrival = None

    def _follow_mocap_phase(self, step_s: float) -> None:
        """Shift the other tickers by the phase lock's step, so they keep their place between
        control ticks."""
        for ticker in self._tickers:
            ticker.shift(step_s)

    def _log_lock(self, schedule: ControlSchedule) -> None:
        """Say whether the control tick follows the frames, and at what rate."""
        lock = schedule.lock
        if lock is None:
            return
        if lock.frame_period_s is None:
            log.info(
                "control tick free-running at %.0f Hz: mocap at %.1f Hz is below mpc.min_rate_hz",
                self.config.mpc.min_rate_hz,
                lock.mocap_rate_hz,
            )
        else:
            log.info(
                "control tick phase-locked to mocap frames at %.1f Hz: every %s, %.1f Hz",
                lock.mocap_rate_hz,
                _ordinal_frame(lock.frames_per_tick),
                1.0 / lock.control_period_s,
            )

    def _update_link_faults(self, now: float) -> None:
        """Link health for telemetry: the output's own link, the flight-controller heartbeat and
        the start-up check's verdict (profiles on MAVLink), and the mocap session."""
        faults = set(self._output.faults(now)) if self._output is not None else set()
        if self.profile.mavlink_link:
            faults.update(self.monitor.check(now))
            if FC_HEARTBEAT_LOST in faults:
                self.autopilot.forget()  # judged afresh when it is heard again
            verdict = self.autopilot.verdict(now)
            if verdict != self._verdict:
                self._log_verdict(verdict, now)
            if verdict.fault is not None:
                faults.add(verdict.fault)
        if self._mocap is not None:
            faults.update(self._mocap.client.status(now).faults)
        frozen = frozenset(faults)
        if frozen != self._link_faults:
            for name in sorted(frozen - self._link_faults):
                log.warning("fault raised: %s", name)
            for name in sorted(self._link_faults - frozen):
                log.info("fault cleared: %s", name)
            self._link_faults = frozen
            self.pilot.set_link_faults(now, frozen)

    def _log_verdict(self, verdict: Verdict, now: float) -> None:
        """Say loudly when the flight controller cannot be flown with this profile, and why."""
        self._verdict = verdict
        profile = self.profile.name
        answered = self.autopilot.autopilot(now)
        who = "nothing" if answered is None else answered.described()
        if verdict.compatible:
            log.info("autopilot check: %s; profile %s can fly it: %s", who, profile, verdict.reason)
        elif verdict.fault == AUTOPILOT_UNCHECKED:
            log.warning("autopilot check: not known yet, engaging refused: %s", verdict.reason)
        else:
            log.error(
                "autopilot check: %s; profile %s CANNOT fly it, staying idle (%s): %s",
                who,
                profile,
                verdict.fault,
                verdict.reason,
            )

    def _send(self, setpoint: Setpoint) -> bool:
        """Send a setpoint through the configured output profile."""
        return self._output is not None and self._output.send(setpoint)

    def _telemetry_tick(self, now: float, deadline: float, missed: int) -> None:
        """One status datagram to each telemetry target."""
        if self._telemetry is not None:
            self._telemetry.send(self.pilot.status(now, self.rejections()))

    def _heartbeat_tick(self, now: float, deadline: float, missed: int) -> None:
        """HEARTBEAT as an onboard controller."""
        if self._mavlink is not None:
            self._mavlink.send(self.codec.heartbeat(now))

    def rejections(self) -> dict[str, int]:
        """Every input rejected so far, by link and reason (only non-zero counts)."""
        counts: dict[str, int] = {}
        sources = {
            "mocap": self._mocap.client.rejections if self._mocap else {},
            "glove": self._glove.rejections if self._glove else {},
            "mavlink": {
                **self.codec.rejections,
                **self.imu.rejections,
                **self.autopilot.rejections,
            },
            self.profile.name: self._output.rejections if self._output else {},
            "core": self.pilot.core.rejected,
        }
        for link, reasons in sources.items():
            for reason, count in reasons.items():
                if count:
                    counts[f"{link}.{reason}"] = count
        return counts

    def missed_ticks(self) -> int:
        """Control ticks the loop could not serve on time."""
        return 0 if self.schedule is None else self.schedule.missed

    def stop(self) -> None:
        """Send a hold setpoint as the last output, then close everything."""
        if self._alarm is not None:
            self._alarm.close()
            self._alarm = None
        for ticker in self._tickers:
            ticker.close()
        now = self._now()
        hold = self.pilot.hold_setpoint(now)
        if hold is not None and self._send(hold):
            log.info("sent hold setpoint")
        for link in (self._output, self._mocap, self._glove, self._mavlink, self._telemetry):
            if link is not None:
                link.close()
        if self.recorder is not None:
            self.recorder.close(self._now())
            log.info("flight log: %s", self.recorder.stats)
        self.notifier.notify(STOPPING=1)
        self.notifier.close()


def _ordinal_frame(frames: int) -> str:
    """'frame', 'second frame', 'third frame', ... for a log line."""
    names = {1: "frame", 2: "second frame", 3: "third frame"}
    return names.get(frames, f"{frames}th frame")


async def run_daemon(config: Config, stats_file: Path | None = None) -> int:
    """Run until SIGTERM or SIGINT; write the stats to stats_file on the way out."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    daemon = Daemon(config)
    await daemon.start()
    try:
        await stop.wait()
    finally:
        missed = daemon.missed_ticks()
        daemon.stop()
        summary = daemon.stats.summary(missed)
        if daemon.recorder is not None:
            summary.update(daemon.recorder.stats.summary())
        log.info("stopped: %s", json.dumps(summary, sort_keys=True))
        if stats_file is not None:
            stats = {**summary, "missed_deadlines_s": daemon.stats.missed_deadlines.kept().tolist()}
            stats_file.write_text(json.dumps(stats, sort_keys=True) + "\n")
    return 0
