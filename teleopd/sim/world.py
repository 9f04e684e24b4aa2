"""The simulated world: a MuJoCo plant behind a fake flight controller, a fake Motive streaming
the robot and the operator, and a fake Hand Engine, all real UDP peers on loopback, playing a
scenario in real time.

World time is seconds on the daemon's clock (``time.monotonic()``, or in lockstep the virtual
clock both run on) since the session began: in
position hold the world waits, its clock at 0 and the robot at rest on its trim, until a
companion computer is heard (teleopd's first HEARTBEAT, setpoint or command; at the latest
WAIT_FOR_COMPANION_S after ``start``), as an operator starts once the system is up: a daemon's
start-up time never eats into the scenario. The plant is advanced lazily: every mocap frame
steps it to the frame's exposure time, and commands from the flight-controller link are applied
at their receive time. The world starts airborne at the scenario's start pose (take-off is the
flight controller's job): by default (``[plant] start = "position_hold"``) the flight
controller's own loop holds that pose until teleopd's first setpoint, as a real autopilot's
position hold on mocap does; ``"open_loop"`` keeps the four hover thrusts on until then instead
(a robot with a CoG offset tips over: a broken-start case), and the clock runs from ``start``.
Told to land (MAV_CMD_NAV_LAND) the flight controller flies its own loop down at LAND_SPEED_M_S
to the floor and stops the rotors; told to terminate (MAV_CMD_DO_FLIGHTTERMINATION) it stops
them at once. Either way it ignores setpoints from then on.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from protocol.mavlink import MAV_CMD_NAV_LAND
from teleopd.config import Config, PlantConfig
from teleopd.control.airframe import Array
from teleopd.control.allocation import PdController, yaw_only
from teleopd.geometry import IDENTITY_Q
from teleopd.gestures import flexion_showing
from teleopd.links.mavlink import parse_url
from teleopd.links.ticker import MONOTONIC, Timers
from teleopd.links.udp import SOCKETS, Network
from teleopd.scenario import Scenario, parse_attitude
from teleopd.sim.flight_controller import (
    DEFAULT_SIM_AUTOPILOT,
    SIM_AUTOPILOTS,
    FakeFlightController,
    OwnLoop,
    settle_in_position_hold,
)
from teleopd.sim.hand_engine import FakeHandEngine
from teleopd.sim.motive import FakeMotive, Pose
from teleopd.sim.plant import BODY_HALF_HEIGHT_M, Plant, PlantState

if TYPE_CHECKING:
    from teleopd.sim.px4_dds_controller import FakePx4DdsController

log = logging.getLogger("teleopd.sim")

MOCAP_RATE_HZ = 120.0
"""The fake Motive's frame rate (Motive's common 120 Hz; the daemon works at 120–360)."""
GLOVE_RATE_HZ = 90.0
"""The fake Hand Engine's send rate."""
WAIT_FOR_COMPANION_S = 60.0
"""The longest the world waits in position hold for a companion before its clock starts (a
daemon that never came up still gets a bounded session)."""
UNTIL_POLL_S = 0.05
"""How often World.until looks at a clock that has not started yet."""
LAND_SPEED_M_S = 0.5
"""How fast the flight controller's own landing descends (the world's choice)."""
TOUCHDOWN_M = 0.01
"""The landing stops the rotors once the body is this close to resting on the floor, ..."""
LANDED_SPEED_M_S = 0.05
"""... or once its target is down at the floor and the robot moves slower than this (it lies
on the floor tipped, its origin higher than an upright robot's)."""


@dataclass
class Trace:
    """The world's own record: plant truth sampled at each mocap frame, for the summary."""

    t: list[float] = field(default_factory=list)
    p: list[Array] = field(default_factory=list)
    q: list[Array] = field(default_factory=list)
    commands: int = 0
    command_times: list[float] = field(default_factory=list)
    last_pose_setpoint: tuple[Array, Array] | None = None
    heartbeats: list[tuple[int, int, float]] = field(default_factory=list)
    fc_commands: list[tuple[int, float]] = field(default_factory=list)  # (MAV_CMD, world time)
    rotors_off_t: float | None = None  # when the flight controller stopped the rotors

    def command(self, t: float) -> None:
        """Count one setpoint received at world time t."""
        self.commands += 1
        self.command_times.append(t)


class World:
    """Plant, fake flight controller, fake Motive and fake Hand Engine playing one scenario."""

    def __init__(
        self,
        config: Config,
        scenario: Scenario,
        plant_options: PlantConfig | None = None,
        natnet_version: tuple[int, int] = (4, 1),
        seed: int = 0,
        mocap_rate_hz: float = MOCAP_RATE_HZ,
        signing_key: bytes | None = None,
        autopilot: str = DEFAULT_SIM_AUTOPILOT,
        timers: Timers = MONOTONIC,
        network: Network = SOCKETS,
    ) -> None:
        """Build the plant (plant_options: the world file's [plant], default the nominal robot)
        at the scenario's start pose; peers open in start(), on network, with timers' clock and
        timers. autopilot: which of SIM_AUTOPILOTS the flight controller answers as (KeyError
        if none)."""
        self.config = config
        self.timers = timers
        self.network = network
        self.scenario = scenario
        self.natnet_version = natnet_version
        self.mocap_rate_hz = mocap_rate_hz
        self.signing_key = signing_key  # the flight controller's MAVLink 2 key (None: unsigned)
        self.autopilot = autopilot
        self._autopilot = SIM_AUTOPILOTS[autopilot]
        self._occluded: dict[str, float] = {}
        self.seed = seed
        self.plant = Plant(config.robot, plant_options or PlantConfig(), seed=seed)
        world = scenario.spec.world
        start = (
            np.array(world.robot_start_m, dtype=float),
            parse_attitude(world.robot_start_attitude),
        )
        self.plant.reset(*start)
        self._hold = start if self.plant.options.start == "position_hold" else None
        self.trace = Trace()
        self.t0 = timers.now()
        self.begun = self._hold is None  # open loop: no hold to wait in, the clock runs at start
        self.motive: FakeMotive | None = None
        self.flight_controller: FakeFlightController | None = None
        self.px4_dds: FakePx4DdsController | None = None  # profile px4_dds: PX4 over DDS
        if config.mavlink.profile == "px4_dds":  # cyclonedds (an extra) imported before t0
            from teleopd.sim import px4_dds_controller  # noqa: F401
        self.hand_engine: FakeHandEngine | None = None
        self._own_loop = OwnLoop(PdController(config.robot, config.fallback))
        if self._hold is not None:
            settle_in_position_hold(self.plant, self._own_loop, *self._hold, mocap_rate_hz)
        self._landing: tuple[float, Array, Array] | None = None  # since, from, level attitude

    def clock(self, now: float) -> float:
        """World time of a monotonic time (0 until the session began)."""
        return now - self.t0 if self.begun else 0.0

    def begin(self, now: float, why: str) -> None:
        """Start the world's clock at now, once (the scenario plays from here)."""
        if self.begun:
            return
        waited = now - self.t0
        self.t0, self.begun = now, True
        log.info("world clock starts after %.1f s in position hold: %s", waited, why)

    async def until(self, t: float) -> None:
        """Sleep until the world clock reads t (bounded: it starts by WAIT_FOR_COMPANION_S)."""
        while (left := t - self.clock(self.timers.now())) > 0.0 or not self.begun:
            await asyncio.sleep(min(max(left, 0.0), UNTIL_POLL_S) or UNTIL_POLL_S)

    async def start(self) -> None:
        """Open the three peers on the addresses the daemon's config points at."""
        config, timers, network = self.config, self.timers, self.network
        self.t0 = timers.now()
        self.begun = self._hold is None  # open loop: no hold to wait in, the clock runs now
        fc = parse_url(config.mavlink.url)
        if config.mavlink.profile == "px4_dds":
            from teleopd.sim.px4_dds_controller import FakePx4DdsController  # cyclonedds: extra

            px4 = config.px4
            self.px4_dds = FakePx4DdsController(
                px4.domain_id,
                px4.namespace,
                px4.servos_layout,
                config.robot,
                self.plant.imu,
                self._on_actuators,
            )
        else:
            self.flight_controller = await FakeFlightController.start(
                f"udpin:{fc.host}:{fc.port}",
                config.robot,
                self.plant.imu,
                self._on_actuators,
                self._on_pose,
                on_heartbeat=self._on_heartbeat,
                on_command=self._on_command,
                signing_key=self.signing_key,
                autopilot=self._autopilot,
                hold=self._hold,
                timers=timers,
                network=network,
            )
        mocap = config.mocap
        self.motive = await FakeMotive.start(
            self._poses,
            rate_hz=self.mocap_rate_hz,
            host=mocap.server,
            command_port=mocap.command_port,
            version=self.natnet_version,
            multicast=mocap.transport == "multicast",
            multicast_group=mocap.multicast_group,
            data_port=mocap.data_port,
            bodies=self._body_ids(),
            up_axis=mocap.up_axis,
            timers=timers,
            network=network,
        )
        await self.start_glove()
        log.info(
            "world up: Motive on %s:%d (NatNet %d.%d), flight controller on %s:%d (as %s), "
            "glove to :%d, scenario %s (%.0f s)",
            mocap.server,
            mocap.command_port,
            *self.natnet_version,
            fc.host,
            fc.port,
            self.autopilot,
            config.glove.port,
            self.scenario.spec.name,
            self.scenario.duration_s,
        )

    async def start_glove(self) -> None:
        """Start the fake Hand Engine streaming to the daemon's glove port."""
        self.hand_engine = await FakeHandEngine.start(
            ("127.0.0.1", self.config.glove.port),
            self._flexion,
            rate_hz=GLOVE_RATE_HZ,
            glove=self.config.glove,
            timers=self.timers,
            network=self.network,
        )

    async def stop_glove(self) -> None:
        """Stop the fake Hand Engine (the glove stream ends; start_glove resumes it)."""
        if self.hand_engine is not None:
            await self.hand_engine.close()
            self.hand_engine = None

    def occlude(self, body: str, until_t: float) -> None:
        """Stream body ("robot", "hand" or "shoulder") as untracked until world time until_t."""
        self._occluded[body] = until_t

    def _body_ids(self) -> dict[str, int]:
        """Streaming ids for the three bodies: the configured ids, or 1, 2, 3 for names."""
        mocap = self.config.mocap
        picks = {"robot": mocap.robot, "hand": mocap.hand, "shoulder": mocap.shoulder}
        return {
            name: pick if isinstance(pick, int) else index
            for index, (name, pick) in enumerate(picks.items(), start=1)
        }

    def _poses(self, now: float) -> Mapping[str, Pose]:
        """What the cameras see at now: the plant (stepped to now) and the operator."""
        if not self.begun and now - self.t0 >= WAIT_FOR_COMPANION_S:
            self.begin(now, f"no companion heard in {WAIT_FOR_COMPANION_S:.0f} s")
        t = self.clock(now)
        p, q = self.plant.mocap_pose(t)
        self._fly_own_target(t)
        self._fly_landing(t)
        truth = self.plant.state()
        self.trace.t.append(t)
        self.trace.p.append(truth.p)
        self.trace.q.append(truth.q)
        operator = self.scenario.at(t)
        return {
            "robot": (p, q, self._tracked("robot", t)),
            "hand": (operator.hand_p, operator.hand_q, self._tracked("hand", t)),
            "shoulder": (operator.shoulder_p, IDENTITY_Q, self._tracked("shoulder", t)),
        }

    def _tracked(self, body: str, t: float) -> bool:
        """Whether the cameras see body at world time t (see occlude)."""
        return t >= self._occluded.get(body, -math.inf)

    def _flexion(self, now: float) -> tuple[float, ...]:
        """The glove's flexion for the gesture the scenario shows at now."""
        return flexion_showing(self.scenario.gesture_at(self.clock(now)), self.config.glove)

    def _on_actuators(self, thrust: Array, servo: Array, now: float) -> None:
        """A setpoint from teleopd: the plant flies it from now."""
        self.begin(now, "first setpoint")
        self.trace.command(self.clock(now))
        if self._flying_itself():
            return
        self.plant.apply(thrust, servo, max(self.clock(now), self.plant.time))

    def _on_heartbeat(self, system: int, component: int, now: float) -> None:
        """A companion's HEARTBEAT (teleopd's is system 1, component 191 by default)."""
        self.begin(now, f"HEARTBEAT from {system}/{component}")
        self.trace.heartbeats.append((system, component, self.clock(now)))

    def _on_pose(self, p: Array, q: Array, now: float) -> None:
        """A pose setpoint (profile "pose"): the fake's own controller flies it from now on."""
        self.begin(now, "first pose setpoint")
        self.trace.last_pose_setpoint = (np.array(p, dtype=float), np.array(q, dtype=float))
        self.trace.command(self.clock(now))

    def _flying_itself(self) -> bool:
        """Whether the flight controller was told to land or terminate (setpoints ignored)."""
        return self._landing is not None or self.trace.rotors_off_t is not None

    def _on_command(self, command: int, now: float) -> None:
        """MAV_CMD_NAV_LAND: land from where the robot is; else (termination) rotors off now."""
        self.begin(now, f"command {command}")
        t = self.clock(now)
        self.trace.fc_commands.append((command, t))
        if self.trace.rotors_off_t is not None:
            return
        if command != MAV_CMD_NAV_LAND:
            log.info("flight controller: flight terminated at %.2f s", t)
            self._rotors_off(t)
        elif self._landing is None:
            s = self.plant.state()
            self._landing = (t, s.p.copy(), yaw_only(s.q))
            self._own_loop.restart_clock(s.t)  # its integrators did not run while teleopd flew
            log.info("flight controller: landing from %s at %.2f s", s.p.round(2), t)

    def _rotors_off(self, t: float) -> None:
        """Stop the rotors (servos to zero) for good."""
        self._landing = None
        self.trace.rotors_off_t = t
        self.plant.apply(np.zeros(4), np.zeros(4), max(t, self.plant.time))

    def _fly_landing(self, t: float) -> None:
        """The flight controller's own landing: down at LAND_SPEED_M_S, level, then rotors off."""
        if self._landing is None:
            return
        since, start, level = self._landing
        s = self.plant.state()
        rest_z = self.plant.options.floor_z_m + BODY_HALF_HEIGHT_M
        target = start.copy()
        target[2] = max(rest_z - 2 * TOUCHDOWN_M, start[2] - LAND_SPEED_M_S * (t - since))
        down = target[2] <= rest_z - 2 * TOUCHDOWN_M
        if s.p[2] <= rest_z + TOUCHDOWN_M or (down and np.linalg.norm(s.v) < LANDED_SPEED_M_S):
            log.info("flight controller: landed at %s at %.2f s", s.p.round(2), t)
            self._rotors_off(t)
            return
        command = self._own_loop.command(s.t, s.p, s.v, s.q, s.omega, target, level)
        self.plant.apply(command.thrust, command.servo, t)

    def _fly_own_target(self, t: float) -> None:
        """The flight controller's own position and attitude loop (the PD) on its own target:
        the start pose held until teleopd takes over, or profile pose's setpoints."""
        target = None if self.flight_controller is None else self.flight_controller.sim.own_target
        if target is None or self._flying_itself():
            return
        s = self.plant.state()
        command = self._own_loop.command(s.t, s.p, s.v, s.q, s.omega, *target)
        self.plant.apply(command.thrust, command.servo, t)

    def truth(self) -> PlantState:
        """The plant's true state now."""
        return self.plant.state()

    async def close(self) -> None:
        """Close every peer."""
        for peer in (self.hand_engine, self.motive, self.flight_controller, self.px4_dds):
            if peer is not None:
                await peer.close()
