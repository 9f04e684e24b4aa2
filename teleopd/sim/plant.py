"""A MuJoCo model of the tiltable quadrotor, generated from RobotConfig, with sensor imperfections.

The model is a free body with four light rotor bodies, each on a hinge about its arm's radial
axis (the same axes as ``Airframe``). Both actuator lags are MuJoCo's own:

- servo: a position actuator with stiffness kp and damping kv on a nearly massless hinge obeys
  ``kv θ' = kp (θ_cmd - θ)``, a first-order lag with time constant ``kv / kp``; we set
  ``kp = kv / servo_time_constant_s``. The implicitfast integrator treats kv implicitly, so the
  stiff hinge stays stable at 1 kHz.
- rotor: a site actuator with ``filterexact`` dynamics (time constant rotor_time_constant_s) whose
  6-D gear is the thrust along the tilted rotor axis plus the drag torque ``spin κ T`` about it;
  its gain is the rotor's thrust scale (its activation is the lagged command, its force the truth).

Both lags and the thrust scales carry the configured model errors, unknown to the controller.

Injected faults act between a command and MuJoCo's controls (``servo_sign``,
``rotor_thrust_scale``; mid-flight :meth:`Plant.break_actuators`), or move the CoG mid-flight
(:meth:`Plant.shift_cog`). The body's box collides with a floor plane at ``floor_z_m`` (the only
contact pair), so a robot that lands or falls comes to rest there.

Disturbances (wind, gusts) act at the centre of gravity through ``xfrc_applied``. Commands reach
the actuators after ``command_latency_s``. Mocap poses and IMU rates get white noise from a
generator seeded per plant, so the same world built twice gives the same trajectories.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from teleopd.config import PlantConfig, RobotConfig
from teleopd.control.airframe import Airframe, Array
from teleopd.geometry import (
    IDENTITY_Q,
    all_finite,
    quat_exp,
    quat_mul,
    quat_normalize,
    quat_to_matrix,
)

_ROTOR_MASS_KG = 1e-3
_ROTOR_INERTIA_KG_M2 = 1e-6
BODY_HALF_HEIGHT_M = 0.03
"""Half the height of the body's collision box: the body origin rests this high over the floor."""
_SERVO_DAMPING_NMS_RAD = 0.01
"""Hinge damping kv; with the rotor's 1e-6 kg m² the second servo pole is at 1e4 rad/s."""


def _vec(values: Array | Sequence[float]) -> str:
    """MJCF attribute text of a vector."""
    return " ".join(f"{float(v):.12g}" for v in values)


def build_mjcf(robot: RobotConfig, options: PlantConfig) -> str:
    """MJCF XML of the robot: true mass, inertia, actuator lags and thrust scales (with the
    configured errors) and CoG offset."""
    af = Airframe.from_config(robot)
    cog = np.array(options.cog_offset_m)
    arms = af.positions - cog
    # The base carries what the rotors do not, so the whole robot has exactly the true mass and
    # (about the CoG, to first order in the rotors' tiny mass) the true inertia.
    rotors_inertia = _ROTOR_MASS_KG * ((arms**2).sum() - (arms**2).sum(axis=0))
    base_mass = af.mass * (1.0 + options.mass_error_fraction) - 4 * _ROTOR_MASS_KG
    base_inertia = af.inertia * (1.0 + np.array(options.inertia_error_fraction))
    base_inertia -= rotors_inertia
    base_inertia -= 4 * _ROTOR_INERTIA_KG_M2
    kv = _SERVO_DAMPING_NMS_RAD
    kp = kv / (af.servo_tau * (1.0 + options.servo_time_constant_error_fraction))
    rotor_tau = af.rotor_tau * (1.0 + options.rotor_time_constant_error_fraction)
    bodies, servos, rotors = [], [], []
    for i in range(4):
        bodies.append(
            f'<body name="rotor{i}" pos="{_vec(af.positions[i])}">'
            f'<joint name="tilt{i}" type="hinge" axis="{_vec(af.radial[i])}"/>'
            f'<inertial pos="0 0 0" mass="{_ROTOR_MASS_KG}" '
            f'diaginertia="{_vec([_ROTOR_INERTIA_KG_M2] * 3)}"/>'
            f'<geom type="cylinder" size="0.12 0.005" contype="0" conaffinity="0"/>'
            f'<site name="thrust{i}"/></body>'
        )
        servos.append(
            f'<general name="servo{i}" joint="tilt{i}" gainprm="{kp:.12g}" biastype="affine" '
            f'biasprm="0 {-kp:.12g} {-kv:.12g}" ctrllimited="true" '
            f'ctrlrange="{af.servo_min:.12g} {af.servo_max:.12g}"/>'
        )
        rotors.append(
            f'<general name="rotor{i}" site="thrust{i}" dyntype="filterexact" '
            f'dynprm="{rotor_tau:.12g}" gainprm="1" ctrllimited="true" '
            f'ctrlrange="0 {af.thrust_max:.12g}" gear="0 0 1 0 0 {af.spin[i] * af.kappa:.12g}"/>'
        )
    return f"""<mujoco model="tiltable_quadrotor">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{options.timestep_s:.12g}" integrator="implicitfast"
          gravity="0 0 {-af.gravity:.12g}"/>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" pos="0 0 {options.floor_z_m:.12g}"
          contype="0" conaffinity="1"/>
    <body name="base">
      <freejoint name="root"/>
      <inertial pos="{_vec(cog)}" mass="{base_mass:.12g}" diaginertia="{_vec(base_inertia)}"/>
      <geom type="box" size="0.1 0.1 {BODY_HALF_HEIGHT_M}" contype="1" conaffinity="0"/>
      {"".join(bodies)}
    </body>
  </worldbody>
  <actuator>
    {"".join(servos + rotors)}
  </actuator>
</mujoco>
"""


@dataclass(frozen=True)
class PlantState:
    """The simulated robot's true state (positions of the body origin, which mocap tracks)."""

    t: float
    p: Array  # (3,) world
    v: Array  # (3,) world
    q: Array  # (4,) body -> world
    omega: Array  # (3,) body
    servo: Array  # (4,) rad
    thrust: Array  # (4,) N, true (the lagged command × the rotor's thrust scale)

    def vector(self) -> Array:
        """The MPC's state layout (17,): [p, v, q, omega, servo]."""
        return np.concatenate((self.p, self.v, self.q, self.omega, self.servo))


class Plant:
    """The MuJoCo robot behind a fake flight controller: commands in, truth and sensors out."""

    def __init__(self, robot: RobotConfig, options: PlantConfig | None = None, seed: int = 0):
        """Compile the model, draw the gust phases from seed, and reset to a hover at the origin."""
        self.options = options = options if options is not None else PlantConfig()
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(robot, options))
        self.data = mujoco.MjData(self.model)
        self._rng = np.random.default_rng(seed)
        self._gust_phase = self._rng.uniform(0.0, 2.0 * math.pi, 3)
        self._gust_omega = 2.0 * math.pi * options.gust_frequency_hz
        self._wind = np.array(options.wind_force_n, dtype=float)
        self._gusty = options.gust_amplitude_n > 0.0
        self._gust = np.empty(3)
        base = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "base")
        self._force = self.data.xfrc_applied[base, :3]  # a view: the wind, plus each step's gust
        tilts = [f"tilt{i}" for i in range(4)]
        ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in tilts]
        self._servo_qpos = self.model.jnt_qposadr[ids]
        self._servo_ctrl = slice(0, 4)
        self._rotor_ctrl = slice(4, 8)
        self._rotor_act = self.model.actuator_actadr[4:8]
        self._base = base
        self._cog = self.model.body_ipos[base]  # a view: shift_cog writes it
        self._hover_thrust = (
            self.true_mass * robot.gravity_m_s2 / 4.0 / np.array(options.rotor_thrust_scale)
        )
        pivot = np.array(options.mocap_pivot_m, dtype=float)
        self._pivot = pivot if pivot.any() else None  # None: the cameras track the body origin
        self._pending: deque[tuple[float, Array, Array]] = deque()
        self._servo_sign = np.ones(4)
        self._thrust_scale = np.ones(4)
        self._acting = (np.zeros(4), np.zeros(4))  # the command the actuators are acting on
        self.break_actuators(options.servo_sign, options.rotor_thrust_scale)
        self.reset(np.zeros(3), IDENTITY_Q)

    def break_actuators(self, servo_sign: Sequence[float], thrust_scale: Sequence[float]) -> None:
        """From now on servo i turns to servo_sign[i] times its command and rotor i gives
        thrust_scale[i] times its (injected faults; (1, 1, 1, 1) twice is the sound robot)."""
        self._servo_sign[:] = servo_sign
        self._thrust_scale[:] = thrust_scale
        self._actuate(*self._acting)

    def shift_cog(self, offset_m: Sequence[float]) -> None:
        """From now on the centre of gravity is at offset_m from the body origin, body frame (an
        injected fault, e.g. a payload that slid; cog_offset_m sets it from the start)."""
        self._cog[:] = offset_m
        self.model.body_sameframe[self._base] = 0  # MuJoCo's shortcut for ipos 0 would ignore it

    def _actuate(self, thrust: Array, servo: Array) -> None:
        """Commands into MuJoCo's controls, through the injected faults."""
        self._acting = (thrust, servo)
        self.data.ctrl[self._rotor_ctrl] = thrust * self._thrust_scale
        self.data.ctrl[self._servo_ctrl] = servo * self._servo_sign

    @property
    def true_mass(self) -> float:
        """The simulated robot's mass (robot.mass_kg with the configured error)."""
        return float(self.model.body_subtreemass[1])

    @property
    def time(self) -> float:
        """Simulation time, s."""
        return float(self.data.time)

    def reset(
        self, p: Array, q: Array, thrust: Array | None = None, servo: Array | None = None
    ) -> None:
        """Start at rest at pose (p, q), at time 0, with these commanded thrusts (by default
        hovering: servos 0, each rotor commanded so that its true thrust is a quarter weight)."""
        mujoco.mj_resetData(self.model, self.data)
        thrust = self._hover_thrust.copy() if thrust is None else np.asarray(thrust, float)
        servo = np.zeros(4) if servo is None else np.asarray(servo, dtype=float)
        self.data.qpos[:3] = p
        self.data.qpos[3:7] = quat_normalize(q)
        self._actuate(thrust, servo)
        self.data.qpos[self._servo_qpos] = self.data.ctrl[self._servo_ctrl]
        self.data.act[self._rotor_act] = self.data.ctrl[self._rotor_ctrl]
        self._pending.clear()
        self._force[:] = self._wind  # mj_resetData zeroed it; steps add the gust, if any
        mujoco.mj_forward(self.model, self.data)

    def apply(self, thrust: Array, servo_cmd: Array, now: float) -> None:
        """Command rotor thrusts (4,) N and servo angles (4,) rad at now; they act after latency."""
        thrust, servo_cmd = np.asarray(thrust, dtype=float), np.asarray(servo_cmd, dtype=float)
        if thrust.shape != (4,) or servo_cmd.shape != (4,):
            raise ValueError("thrust and servo_cmd must have 4 values each")
        if not (all_finite(thrust) and all_finite(servo_cmd)):
            raise ValueError(f"non-finite command: thrust {thrust}, servo {servo_cmd}")
        self._pending.append((now + self.options.command_latency_s, thrust, servo_cmd))

    def step_until(self, t: float) -> None:
        """Integrate until simulation time t (to the nearest step): each command from the step
        nearest its due time on, the gust (if any) set at every step's start.

        Between two commands without gusts the steps go to MuJoCo as one call (``nstep``),
        which halves a step's cost (docs/performance.md#plant).
        """
        model, data, pending = self.model, self.data, self._pending
        half = 0.5 * model.opt.timestep
        while data.time < t - half:
            while pending and pending[0][0] <= data.time + half:
                _, thrust, servo = pending.popleft()
                self._actuate(thrust, servo)
            steps = _steps_before(t, data.time, half)
            if pending:
                steps = max(1, min(steps, _steps_before(pending[0][0], data.time, half)))
            if self._gusty:
                for _ in range(steps):
                    self._set_gust(data.time)
                    mujoco.mj_step(model, data)
            else:
                mujoco.mj_step(model, data, steps)

    def _set_gust(self, t: float) -> None:
        """The disturbance force at time t: the wind plus each axis's sinusoidal gust."""
        np.sin(self._gust_omega * t + self._gust_phase, out=self._gust)
        self._gust *= self.options.gust_amplitude_n
        np.add(self._wind, self._gust, out=self._force)

    def advance(self, dt: float) -> None:
        """Integrate dt seconds."""
        self.step_until(self.data.time + dt)

    def state(self) -> PlantState:
        """The true state now."""
        d = self.data
        return PlantState(
            t=float(d.time),
            p=d.qpos[:3].copy(),
            v=d.qvel[:3].copy(),
            q=quat_normalize(d.qpos[3:7]),
            omega=d.qvel[3:6].copy(),
            servo=d.qpos[self._servo_qpos].copy(),
            thrust=d.act[self._rotor_act].copy(),
        )

    def mocap_pose(self, now: float) -> tuple[Array, Array]:
        """The pose the cameras see at now (the plant is advanced to it): the rigid body's pivot
        (mocap_pivot_m from the body origin) and the body's attitude, with configured noise."""
        self.step_until(now)
        o = self.options
        p = self.data.qpos[:3] + self._rng.normal(0.0, o.mocap_position_noise_m, 3)
        if self._pivot is not None:
            p += quat_to_matrix(quat_normalize(self.data.qpos[3:7])) @ self._pivot
        noise = quat_exp(self._rng.normal(0.0, o.mocap_attitude_noise_rad, 3))
        return p, quat_normalize(quat_mul(self.data.qpos[3:7], noise))

    def imu(self) -> tuple[Array, Array]:
        """What the flight controller streams now: attitude (body->world) and body rates, noisy."""
        omega = self.data.qvel[3:6] + self._rng.normal(0.0, self.options.imu_rate_noise_rad_s, 3)
        return quat_normalize(self.data.qpos[3:7]), omega


def _steps_before(t: float, now: float, half_step: float) -> int:
    """How many steps from now end before the step nearest time t begins (at least 0)."""
    return max(0, math.ceil((t - half_step - now) / (2.0 * half_step)))
