"""`teleopd bench mpc`: the OSQP MPC in closed loop on the MuJoCo plant, against references.

One fixed scenario, flown in simulated time (no UDP, no wall clock in the loop) by the estimator
and a controller driving the MuJoCo plant: mocap poses sampled at 120 Hz with noise and the
NatNet latency, the flight controller's IMU rates at 200 Hz, the controller at 100 Hz, its
commands reaching the actuators after a command latency. The scenario: hover, a 1 m step, a
90° pitch-up and back (the paper's vertically mounted valve), then Operation mode following a
hand-like trajectory (slow drifts of a few cm/s and a few °/s with a small tremor, sampled at
the mode rate as the core would). A second, brisk scenario (``BRISK``) flies Operation on a
hand that moves at up to 0.3 m/s and turns at up to 45°/s, pitches 60° and back, and pitches
90° and back like the paper's valve (``BriskHand``).

Three controllers fly it in the same process: our MPC, the CasADi/Ipopt reference NMPC and the
PD baseline; our MPC flies it twice more, on a plant with a 10 % mass error, a 2 cm CoG offset
and a 2 N wind, and with a slow (50 ms) command link. Figures: our whole MPC step
(``MpcResult.solve_ms``) percentiles, Operation-mode RMSE of the plant's true pose against the
target (position per world axis, attitude per axis of the error rotation vector in the
target's frame, and their norms), the reference's step time relative to ours, and the
steady-state error: the offset (norm of the mean position error) from 3 s into the position
hold after the step to its end; the same after the 90° turns (``turn_settle_error_m``, full
scenario only) measures how far the turn's slow tail has come instead. The brisk figures: the
largest per-axis Operation RMSE on the nominal and the disturbed plant; ``turn_settle_s``, the
longest time from the 90° pitch step (or its return) until the attitude error stays within
``SETTLE_DEG`` (capped at the hold's length when it never does; ``disturbed_turn_settle_s``
and ``late_turn_settle_s`` on the disturbed plant and the slow link), and
``brisk_turn_settle_s``, the same from the end of the brisk hand's 90° pitch (or its return).
"""

from __future__ import annotations

import bisect
import math
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from teleopd.config import EstimationConfig, MpcConfig, PlantConfig, RobotConfig
from teleopd.control.airframe import Array
from teleopd.control.allocation import PdController
from teleopd.control.model import RobotModel
from teleopd.control.mpc import Mpc, MpcResult
from teleopd.control.nmpc_reference import ReferenceNmpc
from teleopd.estimation import Estimator
from teleopd.geometry import (
    IDENTITY_Q,
    euler_to_quat,
    quat_conj,
    quat_from_axis_angle,
    quat_log,
    quat_mul,
)
from teleopd.pilot import ServoModel
from teleopd.sim.flight_controller import OwnLoop, settle_in_position_hold
from teleopd.sim.motive import DEFAULT_LATENCY_S
from teleopd.sim.plant import Plant

Controller = Callable[[Array, Array, Array, float], tuple[Array, Array, float]]
"""(state x (17), target p, target q, now) -> (thrust N, servo command rad, step ms)."""

CONTROL_HZ = 100.0
MOCAP_HZ = 120.0
IMU_HZ = 200.0
MODE_HZ = 50.0  # the core's target rate
COMMAND_LATENCY_S = 0.01  # companion computer to actuators (MAVLink, flight controller)
LATE_LATENCY_S = 0.05  # a slow link (a busy radio, USB): the margin the loop keeps
HOLD_SETTLE_S = 3.0  # steady-state error is measured from this far into a hold
BRISK_SPEED_M_S = 0.3  # the brisk hand's peak speed ...
BRISK_RATE_DEG_S = 45.0  # ... and peak rotation rate
SETTLE_DEG = 2.0  # a turn has settled once the attitude error stays within this
START_P = np.array([0.0, 0.0, 1.0])
STEP_P = START_P + np.array([1.0, 0.0, 0.0])
PITCH_90 = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)
NOMINAL = PlantConfig(
    mocap_position_noise_m=0.0005,
    mocap_attitude_noise_rad=0.003,
    imu_rate_noise_rad_s=0.02,
    command_latency_s=COMMAND_LATENCY_S,
)
DISTURBED = NOMINAL.model_copy(
    update={
        "mass_error_fraction": 0.1,
        "cog_offset_m": (0.02 / math.sqrt(2.0), 0.02 / math.sqrt(2.0), 0.0),
        "wind_force_n": (2.0, 0.0, 0.0),
    }
)
LATE = NOMINAL.model_copy(update={"command_latency_s": LATE_LATENCY_S})


@dataclass(frozen=True)
class Scenario:
    """Segment lengths (s): hover, the 1 m step, the pitch-up and back, Operation mode."""

    hover_s: float
    step_s: float
    pitch_s: float
    operation_s: float
    seed: int = 7
    brisk: tuple[BriskMove, ...] = ()  # if any, Operation follows these instead of HandMotion

    @property
    def duration_s(self) -> float:
        """The whole scenario's length."""
        return self.hover_s + self.step_s + self.pitch_s + self.operation_s

    @property
    def operation(self) -> tuple[float, float]:
        """Start and end time of the Operation segment."""
        return self.duration_s - self.operation_s, self.duration_s

    def holds(self) -> list[tuple[float, float]]:
        """Start and end of each constant-target segment (the step, pitched, level again)."""
        step = self.hover_s
        pitch = step + self.step_s
        half = 0.5 * self.pitch_s
        return [(step, pitch), (pitch, pitch + half), (pitch + half, pitch + self.pitch_s)]

    def turns(self) -> list[tuple[float, float]]:
        """Each 90° turn's end and the end of the hold after it: the pitch step and its return,
        or the brisk hand's 90° pitch and its return."""
        if not self.brisk:
            return self.holds()[1:]
        hand = BriskHand(self.brisk)
        operation, _ = self.operation
        return [
            (operation + end, operation + end + move.hold_s)
            for move, end, a, b in zip(
                self.brisk, hand.ends, hand.poses[:-1], hand.poses[1:], strict=True
            )
            if math.isclose(math.degrees(np.abs(b[3:] - a[3:]).max()), 90.0)
        ]

    def turn_holds(self) -> list[tuple[float, float]]:
        """The holds after a 90° turn that leave time to measure after HOLD_SETTLE_S."""
        return [(start, end) for start, end in self.holds()[1:] if end - start > HOLD_SETTLE_S]

    def targets(self) -> Callable[[float], tuple[Array, Array]]:
        """Target pose at any time, the Operation part held between mode ticks."""
        hand = BriskHand(self.brisk) if self.brisk else HandMotion(self.seed)
        (step, _), (pitch, level), _ = self.holds()
        operation, _ = self.operation

        def target(t: float) -> tuple[Array, Array]:
            """Target position (3) and attitude (4) at t."""
            if t < step:
                return START_P, IDENTITY_Q
            if t < operation:
                return STEP_P, PITCH_90 if pitch <= t < level else IDENTITY_Q
            offset, q = hand.at(math.floor((t - operation) * MODE_HZ) / MODE_HZ)
            return STEP_P + offset, q

        return target


@dataclass(frozen=True)
class BriskMove:
    """One brisk motion of the hand to a pose relative to its pose at entry, then a hold.

    offset_m (3, world) and turn_deg (roll, pitch, yaw: ``euler_to_quat``) are reached on a
    raised-cosine speed profile whose peak is BRISK_SPEED_M_S or BRISK_RATE_DEG_S, whichever
    takes longer; each move turns about one axis, so its rotation rate is that angle's rate.
    """

    offset_m: tuple[float, float, float]
    turn_deg: tuple[float, float, float]
    hold_s: float


class BriskHand:
    """An operator's hand moving briskly through BriskMoves, with the same ``at`` as HandMotion."""

    def __init__(self, moves: tuple[BriskMove, ...]) -> None:
        """Lay the moves out in time: each starts where the last one's hold ends."""
        self.poses = [np.zeros(6)] + [np.r_[m.offset_m, np.radians(m.turn_deg)] for m in moves]
        self.starts: list[float] = []  # each move's start ...
        self.ends: list[float] = []  # ... and the end of its motion (its hold then begins)
        t = 0.0
        for move, a, b in zip(moves, self.poses[:-1], self.poses[1:], strict=True):
            span = max(
                2.0 * float(np.linalg.norm(b[:3] - a[:3])) / BRISK_SPEED_M_S,
                2.0 * float(np.abs(b[3:] - a[3:]).max()) / math.radians(BRISK_RATE_DEG_S),
            )
            self.starts.append(t)
            self.ends.append(t + span)
            t += span + move.hold_s
        self.duration_s = t

    def at(self, t: float) -> tuple[Array, Array]:
        """Offset since entry (3) and attitude (4) t seconds after entering Operation."""
        i = max(bisect.bisect_right(self.starts, t) - 1, 0)
        a, b = self.poses[i], self.poses[i + 1]
        tau = min(max((t - self.starts[i]) / (self.ends[i] - self.starts[i]), 0.0), 1.0)
        values = a + (b - a) * (tau - math.sin(2.0 * math.pi * tau) / (2.0 * math.pi))
        return values[:3], euler_to_quat(*values[3:])


PITCH_90_MOVES = (  # the paper's valve: pitch 90° and back
    BriskMove((0.0, 0.0, 0.0), (0.0, 90.0, 0.0), 2.0),
    BriskMove((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2.0),
)
BRISK_MOVES = (
    BriskMove((0.3, 0.0, 0.0), (0.0, 0.0, 45.0), 1.0),  # forward while yawing: both peaks
    BriskMove((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),
    BriskMove((0.0, 0.25, 0.15), (30.0, 0.0, 0.0), 1.0),  # sideways and up while rolling
    BriskMove((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),
    BriskMove((0.0, 0.0, 0.0), (0.0, 60.0, 0.0), 0.5),  # a 60° pitch and a quick return
    BriskMove((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0),
    *PITCH_90_MOVES,
)


def brisk_scenario(moves: tuple[BriskMove, ...]) -> Scenario:
    """Hover, the 1 m step (the robot settles there), then Operation on the brisk hand."""
    return Scenario(0.5, 4.0, 0.0, BriskHand(moves).duration_s, brisk=moves)


FULL = Scenario(hover_s=3.0, step_s=5.0, pitch_s=8.0, operation_s=20.0)
QUICK = Scenario(hover_s=0.5, step_s=3.5, pitch_s=4.0, operation_s=2.0)
BRISK = brisk_scenario(BRISK_MOVES)
QUICK_BRISK = brisk_scenario(PITCH_90_MOVES[:1])


class HandMotion:
    """An operator's hand in Operation mode: band-limited drift plus physiological tremor.

    Each axis sums four sinusoids between 0.05 and 0.3 Hz with random phases (about 2 cm/s
    each horizontally, 1 cm/s vertically; 3°/s each in roll and pitch, 5°/s in yaw) and two
    between 8 and 12 Hz (0.3 mm, 0.1°). Offsets start at zero, as Operation mode maps the
    hand's displacement since entry onto the robot; the attitude is the hand's own.
    """

    def __init__(self, seed: int) -> None:
        """Draw frequencies and phases from seed."""
        rng = np.random.default_rng(seed)
        drift = rng.uniform(0.05, 0.3, (6, 4))
        tremor = rng.uniform(8.0, 12.0, (6, 2))
        speed = np.array([0.02, 0.02, 0.01] + [math.radians(r) for r in (3.0, 3.0, 5.0)])
        size = np.array([0.0003] * 3 + [math.radians(0.1)] * 3)
        self._freq = 2.0 * math.pi * np.concatenate((drift, tremor), axis=1)
        self._amp = np.concatenate((speed[:, None] / self._freq[:, :4], np.tile(size, (2, 1)).T), 1)
        self._phase = rng.uniform(0.0, 2.0 * math.pi, self._freq.shape)

    def _raw(self, t: float) -> Array:
        """Position (3) and roll, pitch, yaw (3) before removing the values at entry."""
        raw: Array = (self._amp * np.sin(self._freq * t + self._phase)).sum(axis=1)
        return raw

    def at(self, t: float) -> tuple[Array, Array]:
        """Offset since entry (3) and attitude (4) t seconds after entering Operation."""
        values = self._raw(t) - self._raw(0.0)
        return values[:3], euler_to_quat(*values[3:])


@dataclass(frozen=True)
class Flight:
    """One closed-loop run, logged at every control tick."""

    t: Array  # (ticks,)
    target_p: Array  # (ticks, 3)
    target_q: Array  # (ticks, 4)
    p: Array  # (ticks, 3) the plant's true position
    q: Array  # (ticks, 4) the plant's true attitude
    step_ms: Array  # (ticks,) the controller's step time

    def window(self, start: float, end: float) -> NDArray[np.bool_]:
        """Ticks with start <= t < end."""
        return (self.t >= start) & (self.t < end)

    def position_error(self) -> Array:
        """(ticks, 3) true position minus target, world frame."""
        return self.p - self.target_p

    def attitude_error_deg(self) -> Array:
        """(ticks, 3) rotation vector from the target to the true attitude, target frame, deg."""
        return np.degrees(
            [
                quat_log(quat_mul(quat_conj(t), q))
                for t, q in zip(self.target_q, self.q, strict=True)
            ]
        )


def fly(
    controller: Controller,
    scenario: Scenario,
    plant_options: PlantConfig,
    robot: RobotConfig,
    hold_start: bool = False,
    command_latency_s: float = 0.0,
) -> Flight:
    """Fly the scenario with controller from a level hover at the start point, at t = 0 (the
    benchmark's start; plant_options.start is teleopd sim's). hold_start: on the trim the flight
    controller's position hold found there (teleopd sim's position_hold start), not on four
    equal hover thrusts. command_latency_s: the latency the controller assumes, by which the
    servo model delays its commands (the plant's own is plant_options.command_latency_s)."""
    plant = Plant(robot, plant_options, seed=scenario.seed)
    plant.reset(START_P, IDENTITY_Q)
    if hold_start:
        loop = OwnLoop(PdController(robot))
        settle_in_position_hold(plant, loop, START_P, IDENTITY_Q, MOCAP_HZ)
    estimator = Estimator(EstimationConfig())
    servos = ServoModel(robot.servo_time_constant_s, command_latency_s)
    target = scenario.targets()
    mocap: deque[tuple[float, Array, Array]] = deque()  # sampled, not yet arrived
    n_mocap = n_imu = 0  # samples taken so far
    rows: list[tuple[float, Array, Array, Array, Array, float]] = []  # Flight's fields
    for tick in range(1, round(scenario.duration_s * CONTROL_HZ) + 1):
        now = tick / CONTROL_HZ
        while min(n_mocap / MOCAP_HZ, n_imu / IMU_HZ) <= now:  # the sensors, in time order
            t_mocap, t_imu = n_mocap / MOCAP_HZ, n_imu / IMU_HZ
            _deliver(estimator, mocap, min(t_mocap, t_imu))
            if t_mocap <= t_imu:
                mocap.append((t_mocap, *plant.mocap_pose(t_mocap)))
                n_mocap += 1
            else:
                plant.step_until(t_imu)
                estimator.on_imu(t_imu, *plant.imu())
                n_imu += 1
        plant.step_until(now)
        _deliver(estimator, mocap, now)
        state = estimator.predict(now)
        x = np.concatenate((state.p, state.v, state.q, state.omega, servos.advance(now)))
        target_p, target_q = target(now)
        thrust, servo, step_ms = controller(x, target_p, target_q, now)
        plant.apply(thrust, servo, now)
        servos.command(servo, now)
        truth = plant.state()
        rows.append((now, target_p, target_q, truth.p, truth.q, step_ms))
    return Flight(*(np.array(column) for column in zip(*rows, strict=True)))


def _deliver(estimator: Estimator, mocap: deque[tuple[float, Array, Array]], now: float) -> None:
    """Hand the estimator every mocap sample that has arrived by now (NatNet latency)."""
    while mocap and mocap[0][0] + DEFAULT_LATENCY_S <= now:
        estimator.on_mocap(*mocap.popleft())


def mpc_controller(mpc: Mpc) -> Controller:
    """Our MPC as a Controller; its step time is MpcResult.solve_ms."""

    def step(x: Array, target_p: Array, target_q: Array, now: float) -> tuple[Array, Array, float]:
        """One MPC tick."""
        result = mpc.step(x, target_p, target_q, now)
        return result.thrust, result.servo_cmd, result.solve_ms

    return step


def fly_mpc(mpc_config: MpcConfig, scenario: Scenario, plant: PlantConfig) -> Flight:
    """A fresh MPC of this setting flies the scenario on a plant with these options (the
    nominal robot), its servo model delayed by the latency the setting predicts."""
    robot = RobotConfig()
    controller = mpc_controller(Mpc(robot, mpc_config))
    return fly(controller, scenario, plant, robot, command_latency_s=mpc_config.command_latency_s)


def pd_controller(pd: PdController) -> Controller:
    """The cascaded PD with static allocation as a Controller (step time not measured)."""

    def step(x: Array, target_p: Array, target_q: Array, now: float) -> tuple[Array, Array, float]:
        """One PD tick."""
        cmd = pd.command(x[0:3], x[3:6], x[6:10], x[10:13], target_p, target_q)
        return cmd.thrust, cmd.servo, 0.0

    return step


def tracking(flight: Flight, scenario: Scenario, prefix: str = "") -> dict[str, float]:
    """Operation-mode RMSE: norms, per world axis (m) and per attitude-error axis (deg)."""
    inside = flight.window(*scenario.operation)
    e_p, e_q = flight.position_error()[inside], flight.attitude_error_deg()[inside]
    axes_p = np.sqrt(np.mean(e_p**2, axis=0))
    axes_q = np.sqrt(np.mean(e_q**2, axis=0))
    figures = {
        "rmse_p_m": float(np.sqrt(np.mean(np.sum(e_p**2, axis=1)))),
        "rmse_att_deg": float(np.sqrt(np.mean(np.sum(e_q**2, axis=1)))),
    }
    figures |= {f"rmse_p_{axis}_m": float(v) for axis, v in zip("xyz", axes_p, strict=True)}
    names = ("roll", "pitch", "yaw")
    figures |= {f"rmse_att_{axis}_deg": float(v) for axis, v in zip(names, axes_q, strict=True)}
    return {prefix + key: value for key, value in figures.items()}


def steady_error(flight: Flight, holds: list[tuple[float, float]]) -> float:
    """Worst offset over holds: |mean position error| from HOLD_SETTLE_S in to the end (m)."""
    errors = flight.position_error()
    return max(
        float(np.linalg.norm(errors[flight.window(start + HOLD_SETTLE_S, end)].mean(axis=0)))
        for start, end in holds
    )


def worst_axis(figures: dict[str, float], prefix: str = "") -> tuple[float, float]:
    """The largest per-axis position (m) and attitude (deg) RMSE among tracking's figures."""
    p = max(figures[f"{prefix}rmse_p_{axis}_m"] for axis in "xyz")
    q = max(figures[f"{prefix}rmse_att_{axis}_deg"] for axis in ("roll", "pitch", "yaw"))
    return p, q


def turn_settle(flight: Flight, turns: list[tuple[float, float]]) -> float:
    """Longest time from a turn's end until the attitude error stays within SETTLE_DEG to the
    end of the hold after it (s), over turns (end of the turn, end of its hold); the hold's
    length if it never does."""
    error = np.linalg.norm(flight.attitude_error_deg(), axis=1)
    worst = 0.0
    for start, stop in turns:
        inside = flight.window(start, stop)
        outside = np.nonzero(error[inside] > SETTLE_DEG)[0]
        settled = flight.t[inside][outside[-1]] + 1.0 / CONTROL_HZ if len(outside) else start
        worst = max(worst, min(float(settled), stop) - start)
    return worst


def brisk(flight: Flight, scenario: Scenario, prefix: str) -> dict[str, float]:
    """The brisk scenario's worst-axis Operation RMSE (prefix + brisk_rmse_p_m, _att_deg)."""
    p, q = worst_axis(tracking(flight, scenario))
    return {f"{prefix}brisk_rmse_p_m": p, f"{prefix}brisk_rmse_att_deg": q}


def our_mpc(mpc_config: MpcConfig, quick: bool = False) -> dict[str, float]:
    """Our MPC's figures for one [mpc] setting: its step times and tracking on the nominal,
    disturbed and slow-link plants, the brisk hand on the nominal and disturbed plants, and how
    long each 90° turn takes to settle (``scripts/brisk_means.py`` compares settings by them)."""
    scenario = QUICK if quick else FULL
    brisk_scenario = QUICK_BRISK if quick else BRISK

    def ours(plant: PlantConfig, flown: Scenario = scenario) -> Flight:
        """Our MPC, fresh, on a plant with these options."""
        return fly_mpc(mpc_config, flown, plant)

    nominal = ours(NOMINAL)
    load = os.getloadavg()[0]  # over the last minute: while our step times were taken
    disturbed, late = ours(DISTURBED), ours(LATE)
    times = nominal.step_ms
    late_figures = tracking(late, scenario)
    position_hold = scenario.holds()[:1]  # after the step
    turns = scenario.turns()
    figures = {
        "p50_ms": float(np.percentile(times, 50)),
        "p99_ms": float(np.percentile(times, 99)),
        "max_ms": float(times.max()),
        "steps": float(len(times)),
        "over_budget_steps": float(np.sum(times > MpcConfig().time_budget_ms)),
        "steady_error_m": steady_error(nominal, position_hold),
        "disturbed_steady_error_m": steady_error(disturbed, position_hold),
        "command_latency_ms": COMMAND_LATENCY_S * 1e3,
        "late_latency_ms": LATE_LATENCY_S * 1e3,
        "late_rmse_p_m": late_figures["rmse_p_m"],
        "late_rmse_att_deg": late_figures["rmse_att_deg"],
        "load_1min": load,
    }
    if scenario.turn_holds():
        figures["turn_settle_error_m"] = steady_error(nominal, scenario.turn_holds())
        figures["disturbed_turn_settle_error_m"] = steady_error(disturbed, scenario.turn_holds())
    figures |= tracking(nominal, scenario)
    figures |= tracking(disturbed, scenario, "disturbed_")
    brisk_nominal = ours(NOMINAL, brisk_scenario)
    figures |= brisk(brisk_nominal, brisk_scenario, "")
    figures |= brisk(ours(DISTURBED, brisk_scenario), brisk_scenario, "disturbed_")
    figures["turn_settle_s"] = turn_settle(nominal, turns)
    figures["disturbed_turn_settle_s"] = turn_settle(disturbed, turns)
    figures["late_turn_settle_s"] = turn_settle(late, turns)
    figures["brisk_turn_settle_s"] = turn_settle(brisk_nominal, brisk_scenario.turns())
    return figures


def run(quick: bool = False) -> dict[str, float]:
    """Fly the scenario with every controller; the benchmark's figures (one JSON object)."""
    scenario = QUICK if quick else FULL
    robot = RobotConfig()
    mpc_config = MpcConfig(time_budget_ms=1e9)  # a slow tick must not change the flight
    figures = our_mpc(mpc_config, quick)
    baseline = fly(pd_controller(PdController(robot)), scenario, NOMINAL, robot)
    nmpc = ReferenceNmpc(robot, mpc_config)
    reference = fly(nmpc.step, scenario, NOMINAL, robot)
    nmpc_p50_ms = float(np.percentile(reference.step_ms, 50))
    figures |= {
        "nmpc_p50_ms": nmpc_p50_ms,
        "nmpc_ratio": nmpc_p50_ms / figures["p50_ms"],
        "nmpc_failures": float(nmpc.failures),
    }
    figures |= tracking(reference, scenario, "nmpc_")
    figures |= tracking(baseline, scenario, "pd_")
    return figures


@dataclass(frozen=True)
class ModelFlight:
    """The MPC flown on its own model (RK4 at 1 kHz, exact state, ticks at 100 Hz): each tick's
    state after its 10 ms of flight, its command and its result."""

    states: Array  # (ticks, 17)
    commands: Array  # (ticks, 8)
    results: list[MpcResult]


def fly_model(
    robot: RobotConfig,
    cfg: MpcConfig,
    target_p: Array,
    target_q: Array | Callable[[float], Array],
    seconds: float,
    plant: RobotModel | None = None,
    disturbance: Array | None = None,
) -> ModelFlight:
    """Start level at rest at the origin and fly toward the target for some seconds, on the
    MPC's own model or on plant (another RobotModel), with a constant disturbance if given;
    target_q may be a function of time (s)."""
    mpc = Mpc(robot, cfg)
    plant = plant if plant is not None else mpc.model
    x = mpc.model.hover_state(np.zeros(3))
    attitude = target_q if callable(target_q) else lambda t: target_q
    states, commands, results = [], [], []
    for tick in range(round(seconds * 100)):
        result = mpc.step(x, target_p, attitude(tick * 0.01), tick * 0.01)
        u = np.concatenate((result.thrust, result.servo_cmd))
        for _ in range(10):
            x = plant.step(x, u, 1e-3, disturbance)
        states.append(x)
        commands.append(u)
        results.append(result)
    return ModelFlight(np.array(states), np.array(commands), results)
