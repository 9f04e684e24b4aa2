"""The whole decision chain without I/O: samples in, mode ticks, control ticks, setpoints out.

The daemon feeds it from sockets and the event loop's clock; ``teleopd replay`` feeds it from a
flight log. Both get the same setpoints for the same inputs and tick times, because nothing here
reads a clock or a socket. The MPC's time budget is the one wall-clock check: replay turns it
off and instead repeats the recorded verdicts (``control_tick(now, mpc_overrun=True)`` where the
daemon's solve overran). A :class:`Journal` given to the Pilot hears every input and decision
(the daemon's flight recorder).

Per control tick:
- a valid state estimate (mocap that agrees with it within ``estimation.max_extrapolation_s``,
  see ``teleopd.estimation``): the MPC tracks the core's target (profiles ``actuator`` and
  ``px4_dds``), or the target is sent as a pose (profile ``pose``);
- no valid estimate but a fresh flight-controller attitude (mocap lost): the fallback PD holds
  the attitude level from the IMU alone at hover thrust (fault ``blind_level_hover``; its total
  thrust kept within 0.5 to 1.5 times the weight whatever the rates), since without a position
  every position command would be a guess;
- neither: no setpoint (fault ``no_state``), which leaves the flight controller to its own
  failsafe rather than sending a command built on nothing.

Once the last resort has fired (``teleopd.last_resort``, advanced every mode tick) the MPC is not
used again: with a valid estimate the fallback flies a level hover at the hover point (fault
``last_resort_hover``; profile ``pose``: that point, level, as a pose), without one the IMU-only
hover above; the shutdown hold is that hover too. Its fault is handed to the core as a link
fault is, so the core stays in idle and refuses every gesture from then on.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from protocol.mavlink import ImuSample
from protocol.telemetry import (
    BLIND_LEVEL_HOVER,
    LAST_RESORT_HOVER,
    NO_ROBOT_POSE,
    NO_STATE,
    ROBOT_STALE,
    ModeName,
    Status,
)
from teleopd.config import Config
from teleopd.control.airframe import Array
from teleopd.control.allocation import PdController
from teleopd.control.latency import InFlight
from teleopd.control.mpc import Mpc
from teleopd.core import Body, Core, PoseSample, TickResult
from teleopd.estimation import Estimator, State
from teleopd.geometry import rotate_f
from teleopd.last_resort import ARMED, LastResort, LastResortStep
from teleopd.outputs import output_profile
from teleopd.safety import level_attitude

IMU_FRESH_S = 0.1
"""An IMU sample older than this cannot carry a blind level hover."""


@dataclass(frozen=True, slots=True)
class ActuatorSetpoint:
    """Four rotor thrusts (N) and four servo angles (rad), in [robot] rotor order."""

    t: float
    thrust: Array
    servo: Array
    fault: str | None
    mpc_ms: float | None
    mpc_status: str | None = None  # OSQP's status text (None: the MPC did not run)
    mpc_prepared: bool = False  # the MPC's problem was built before the tick (prepare_control)


@dataclass(frozen=True, slots=True)
class PoseSetpoint:
    """A world-frame pose for a flight controller that does its own allocation."""

    t: float
    p: Array
    q: Array


Setpoint = ActuatorSetpoint | PoseSetpoint


class Journal(Protocol):
    """Hears every input a Pilot is fed and every decision it makes, in call order."""

    def mocap(self, now: float, bodies: Mapping[Body, PoseSample]) -> None:
        """A mocap frame's poses, fed at now."""

    def glove(self, now: float, flexion: Sequence[float]) -> None:
        """A glove sample, fed at now."""

    def imu(self, sample: ImuSample) -> None:
        """A flight-controller attitude and rate sample."""

    def link_faults(self, now: float, faults: tuple[str, ...]) -> None:
        """The links' faults changed to these at now."""

    def tick(self, result: TickResult) -> None:
        """A mode tick's result."""

    def control(self, now: float, setpoint: Setpoint | None) -> None:
        """A control tick's setpoint."""

    def hold(self, now: float, setpoint: Setpoint | None) -> None:
        """The setpoint that holds the estimated pose on shutdown."""

    def prepare(self, now: float, at: float) -> None:
        """The next control tick, expected at at, was prepared at now."""


class ServoModel:
    """The servo angles the MPC needs as state: the commands, once their latency has passed,
    through the servos' first-order lag."""

    def __init__(self, time_constant_s: float, latency_s: float = 0.0) -> None:
        """Start at zero tilt, the hover the world starts in; a command acts latency_s after
        it is sent (the MPC's command_latency_s)."""
        self.angles = np.zeros(4)
        self._tau = time_constant_s
        self._flight = InFlight(latency_s, self.angles)
        self._t: float | None = None

    def advance(self, now: float) -> Array:
        """The angles at now, given the commands sent so far."""
        self.angles = self.angles_at(now)
        self._t = now
        self._flight.forget(now)
        return self.angles

    def angles_at(self, at: float) -> Array:
        """The angles at at (a new array) without advancing the model."""
        if self._t is None or at <= self._t:
            return self.angles.copy()
        return self._flight.lag(self.angles, self._t, at, self._tau)

    def command(self, servo: Array, now: float) -> None:
        """Remember the command sent at now."""
        self._flight.sent(now, servo)


class Pilot:
    """Core, estimator and controller wired together; every method takes the time it runs at."""

    def __init__(
        self, config: Config, mpc_time_budget: bool = True, journal: Journal | None = None
    ) -> None:
        """Build every stage from config; mpc_time_budget False makes runs repeatable (replay)."""
        self.config = config
        self.journal = journal
        self.core = Core(config)
        self.estimator = Estimator(config.estimation)
        mpc_config = config.mpc
        if not mpc_time_budget:
            mpc_config = mpc_config.model_copy(update={"time_budget_ms": 1e9})
        actuators = output_profile(config.mavlink.profile).setpoints == "actuator"
        self.mpc = Mpc(config.robot, mpc_config, 1.0 / config.modes.rate_hz) if actuators else None
        self.fallback = PdController(config.robot, config.fallback)
        self.servos = ServoModel(config.robot.servo_time_constant_s, config.mpc.command_latency_s)
        pivot = config.robot.mocap_pivot_m
        self._pivot = pivot if any(pivot) else None  # None: Motive streams the body origin
        self.last_tick: TickResult | None = None
        self.last_setpoint: Setpoint | None = None
        self.last_state: State | None = None
        self.last_resort = LastResort(config.safety)
        self.last_resort_step: LastResortStep | None = None  # the last mode tick's step, if any
        self._imu: ImuSample | None = None
        self._link_faults: tuple[str, ...] = ()
        self._control_faults: tuple[str, ...] = ()

    def on_mocap(self, now: float, bodies: Mapping[Body, PoseSample]) -> None:
        """One mocap frame's world poses: all go to the core, the robot's to the estimator, moved
        from its rigid body's pivot to the body origin ([robot] mocap_pivot_m); the journal keeps
        them as Motive streamed them."""
        if self.journal is not None:
            self.journal.mocap(now, bodies)
        robot = bodies.get("robot")
        if robot is not None and robot.valid and self._pivot is not None:
            robot = at_body_origin(robot, self._pivot)
            bodies = {**bodies, "robot": robot}
        self.core.on_mocap(now, bodies)
        if robot is not None and robot.valid:
            self.estimator.on_mocap(robot.t, robot.p, robot.q)

    def on_glove(self, now: float, flexion: Sequence[float]) -> None:
        """Five finger flexion values, thumb to little finger."""
        if self.journal is not None:
            self.journal.glove(now, flexion)
        self.core.on_glove(now, flexion)

    def on_imu(self, sample: ImuSample) -> None:
        """The flight controller's attitude and body rates (ENU/FLU, converted at the link)."""
        if self.journal is not None:
            self.journal.imu(sample)
        if sample.q is not None:
            self._imu = sample
        self.estimator.on_imu(sample.t, sample.q, sample.omega)

    def set_link_faults(self, now: float, faults: Iterable[str]) -> None:
        """Faults the links found at now (e.g. fc_heartbeat_lost): reported with the core's, and
        handed to every mode tick (the core leaves every mode while fc_heartbeat_lost stands)."""
        self._link_faults = tuple(sorted(faults))
        if self.journal is not None:
            self.journal.link_faults(now, self._link_faults)

    def mode_tick(self, now: float) -> TickResult:
        """Run the mode machine once (at modes.rate_hz); the last resort's fault, once it has
        fired, goes to the core with the links' (a disengaging fault: no mode flies again)."""
        rung = self.last_resort.fault
        link_faults = self._link_faults if rung is None else (*self._link_faults, rung)
        tick = self.last_tick = self.core.tick(now, link_faults)
        if self.journal is not None:
            self.journal.tick(tick)
        fresh = ROBOT_STALE not in tick.faults and NO_ROBOT_POSE not in tick.faults
        self.last_resort_step = self.last_resort.update(
            now, tick.faults, tick.robot_p, fresh, tick.target_p
        )
        return tick

    def control_tick(self, now: float, mpc_overrun: bool = False) -> Setpoint | None:
        """One setpoint for now (each control tick), or None when nothing safe can be said.

        mpc_overrun makes the MPC judge this tick over its time budget whatever the solve took,
        so a replay repeats the verdict the daemon's clock gave.
        """
        state = self.estimator.predict(now)
        self.last_state = state
        servo = self.servos.advance(now)
        tick = self.last_tick
        setpoint: Setpoint | None
        if self.last_resort.stage != ARMED:
            setpoint = self._last_resort_hover(now, state)
        elif state.valid and tick is not None and tick.target_p is not None:
            setpoint = self._track(
                now, state, servo, tick.target_p, tick.target_q, mpc_overrun, _feedforward(tick)
            )
        elif self._imu is not None and now - self._imu.t <= IMU_FRESH_S:
            setpoint = self._blind_level_hover(now)
        else:
            setpoint = None
        self._control_faults = _setpoint_faults(setpoint)
        if isinstance(setpoint, ActuatorSetpoint):
            self.servos.command(setpoint.servo, now)
        self.last_setpoint = setpoint
        if self.journal is not None:
            self.journal.control(now, setpoint)
        return setpoint

    def prepare_control(self, now: float, at: float) -> None:
        """Build the MPC's problem for the control tick expected at at, from the state the
        estimator predicts for then (between ticks, so the tick itself only adds the
        measurement and solves; see teleopd.control.mpc)."""
        if self.journal is not None:
            self.journal.prepare(now, at)
        tick = self.last_tick
        if self.mpc is None or tick is None or tick.target_p is None:
            return
        if self.last_resort.stage != ARMED:
            return
        state = self.estimator.predict(at)
        if state.valid:
            q = _target_attitude(state, tick.target_q)
            x = _mpc_state(state, self.servos.angles_at(at))
            self.mpc.prepare(x, tick.target_p, q, at, _feedforward(tick))

    def hold_setpoint(self, now: float, mpc_overrun: bool = False) -> Setpoint | None:
        """A setpoint that holds the estimated pose (sent last on shutdown)."""
        state = self.estimator.predict(now)
        setpoint: Setpoint | None
        if self.last_resort.stage != ARMED:
            setpoint = self._last_resort_hover(now, state)
        elif not state.valid:
            setpoint = self._blind_level_hover(now) if self._imu is not None else None
        else:
            servo = self.servos.advance(now)
            setpoint = self._track(now, state, servo, state.p, state.q, mpc_overrun, False)
        if self.journal is not None:
            self.journal.hold(now, setpoint)
        return setpoint

    def status(self, now: float, rejections: Mapping[str, int]) -> Status:
        """The telemetry status of the last ticks."""
        tick = self.last_tick
        setpoint = self.last_setpoint
        faults = (*(tick.faults if tick else ()), *self._control_faults, *self._link_faults)
        rung = self.last_resort.fault
        if rung is not None and rung not in faults:
            faults = (*faults, rung)
        holding = tick is not None and tick.gesture is not None
        hand = self.core.last_pose("hand")
        shoulder = self.core.last_pose("shoulder")
        actuators = setpoint if isinstance(setpoint, ActuatorSetpoint) else None
        return Status(
            t=now,
            mode=ModeName.IDLE if tick is None else tick.mode,
            target_p=_vec3(tick.target_p if tick else None),
            target_q=_vec4(tick.target_q if tick else None),
            robot_p=_vec3(tick.robot_p if tick else None),
            robot_q=_vec4(tick.robot_q if tick else None),
            gesture=tick.gesture if tick else None,
            hold_progress=tick.hold_progress if holding and tick else None,
            hold_remaining_s=tick.hold_remaining_s if holding and tick else None,
            faults=faults,
            mpc_ms=actuators.mpc_ms if actuators else None,
            rejections=dict(rejections),
            hand_p=_vec3(hand.p if hand else None),
            hand_q=_vec4(hand.q if hand else None),
            shoulder_p=_vec3(shoulder.p if shoulder else None),
            shoulder_q=_vec4(shoulder.q if shoulder else None),
            thrust_n=_vec4(actuators.thrust if actuators else None),
            servo_rad=_vec4(actuators.servo if actuators else None),
            system_id=self.config.mavlink.system_id,
            robot_name=self.config.robot_name(),
        )

    def _track(
        self,
        now: float,
        state: State,
        servo: Array,
        target_p: Array,
        target_q: Array | None,
        mpc_overrun: bool,
        feedforward: bool,
    ) -> Setpoint:
        """Drive the estimated state to the target: MPC (actuator profile) or a pose setpoint."""
        q = _target_attitude(state, target_q)
        if self.mpc is None:
            return PoseSetpoint(now, np.array(target_p, dtype=float), np.array(q, dtype=float))
        result = self.mpc.step(_mpc_state(state, servo), target_p, q, now, feedforward, mpc_overrun)
        return ActuatorSetpoint(
            now,
            result.thrust,
            result.servo_cmd,
            result.fault,
            result.solve_ms,
            result.status,
            result.prepared,
        )

    def _last_resort_hover(self, now: float, state: State) -> Setpoint | None:
        """The last resort's level hover at its hover point, from the estimate (without one,
        the IMU-only level hover)."""
        hover_p = self.last_resort.hover_p
        if not state.valid or hover_p is None:
            return self._blind_level_hover(now)
        if self.mpc is None:
            return PoseSetpoint(now, hover_p.copy(), level_attitude(state.q))
        command = self.fallback.level_hover(state.p, state.v, state.q, state.omega, hover_p)
        return ActuatorSetpoint(now, command.thrust, command.servo, LAST_RESORT_HOVER, None)

    def _blind_level_hover(self, now: float) -> Setpoint | None:
        """Level attitude at hover thrust from the IMU alone (no position known)."""
        imu = self._imu
        if imu is None or imu.q is None:
            return None
        if self.mpc is None:
            return None  # a pose flight controller runs its own failsafe without a position
        zero = np.zeros(3)
        command = self.fallback.level_hover(zero, zero, imu.q, imu.omega, zero)
        return ActuatorSetpoint(now, command.thrust, command.servo, BLIND_LEVEL_HOVER, None)


def _target_attitude(state: State, target_q: Array | None) -> Array:
    """The attitude to fly: the target's, or the estimate's where the mode sets none."""
    return state.q if target_q is None else target_q


def _feedforward(tick: TickResult) -> bool:
    """Whether the MPC feeds the target's motion forward: Cartesian targets are the robot's own
    position plus a step, so never there."""
    return tick.mode != ModeName.CARTESIAN


def _mpc_state(state: State, servo: Array) -> Array:
    """The MPC's state (17): the estimate and the servo angles."""
    return np.concatenate((state.p, state.v, state.q, state.omega, servo))


def _setpoint_faults(setpoint: Setpoint | None) -> tuple[str, ...]:
    """The control stage's own faults for telemetry."""
    if setpoint is None:
        return (NO_STATE,)
    if isinstance(setpoint, ActuatorSetpoint) and setpoint.fault is not None:
        return (setpoint.fault,)
    return ()


def _vec3(v: Array | None) -> tuple[float, float, float] | None:
    """A position for telemetry (None stays None)."""
    return None if v is None else (float(v[0]), float(v[1]), float(v[2]))


def _vec4(v: Array | None) -> tuple[float, float, float, float] | None:
    """A quaternion for telemetry (None stays None)."""
    return None if v is None else (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def at_body_origin(sample: PoseSample, pivot_m: Sequence[float]) -> PoseSample:
    """The pose of the body origin from a tracked sample of the point pivot_m (body frame) on
    the same rigid body: p - R(q) pivot_m, the attitude unchanged."""
    px, py, pz = sample.p.tolist()
    ox, oy, oz = rotate_f(sample.q.tolist(), pivot_m)
    origin = np.array((px - ox, py - oy, pz - oz))
    return PoseSample(origin, sample.q, sample.valid, sample.t)
