"""Every setting of teleopd as pydantic models, loaded from TOML.

Units are in the key names (``_m``, ``_s``, ``_hz``, ``_deg``, ``_rad``, ``_n``, ``_kg``).
Unknown keys are errors, and every error names the file, the key path and the bad value, so a
typo in a config never silently falls back to a default near a flying robot.
"""

from __future__ import annotations

import ipaddress
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Final, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    field_validator,
    model_validator,
)

from teleopd.outputs import profile_names

Port = Annotated[StrictInt, Field(ge=1, le=65535)]
PositiveFloat = Annotated[StrictFloat, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[StrictFloat, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[StrictFloat, Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
ServoSign = Literal[-1, 1]
ThrustScale = Annotated[StrictFloat, Field(ge=0.0, le=2.0, allow_inf_nan=False)]
RigidBodySelector = StrictInt | StrictStr
"""A rigid body by its streaming id (int) or by its name in Motive (str, resolved via MODELDEF)."""

FINGERS = ("thumb", "index", "middle", "ring", "little")


class Section(BaseModel):
    """Base of every config section: immutable, and unknown keys are errors."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, use_attribute_docstrings=True
    )


def _check_addresses(values: list[str]) -> list[str]:
    """Reject anything in an allow-list that is not an IP address."""
    for value in values:
        ipaddress.ip_address(value)
    return values


class MocapConfig(Section):
    """OptiTrack Motive's NatNet stream: where it comes from and which rigid bodies matter."""

    server: str = "127.0.0.1"
    """Motive's address (commands are sent there)."""
    interface: str = "127.0.0.1"
    """Local address to bind to (unicast) or to join the multicast group on."""
    transport: Literal["multicast", "unicast"] = "unicast"
    """multicast: join multicast_group on interface; unicast: frames come back to our CONNECT."""
    multicast_group: str = "239.255.42.99"
    """Motive's multicast group (its default)."""
    command_port: Port = 1510
    """Motive's command port (CONNECT, MODELDEF; unicast frames arrive here)."""
    data_port: Port = 1511
    """Motive's data port (multicast frames)."""
    up_axis: Literal["y", "z"] = "y"
    """Motive streams Y-up by default; "z" if its streaming pane is set to Z-up."""
    robot: RigidBodySelector = 1
    """The robot's rigid body: streaming id (int) or Motive name (str)."""
    hand: RigidBodySelector = 2
    """The operator's hand marker set: id or name."""
    shoulder: RigidBodySelector = 3
    """The operator's shoulder marker set: id or name."""
    keepalive_interval_s: PositiveFloat = 1.0
    """Unicast only: how often KEEPALIVE is sent to Motive's command port."""
    allowed_sources: list[str] = Field(default_factory=list)
    """Source addresses allowed to send mocap datagrams; empty means any."""

    _sources = field_validator("allowed_sources")(_check_addresses)

    @field_validator("server", "interface", "multicast_group")
    @classmethod
    def _ip(cls, value: str) -> str:
        ipaddress.ip_address(value)
        return value

    @model_validator(mode="after")
    def _distinct_bodies(self) -> MocapConfig:
        picks = [self.robot, self.hand, self.shoulder]
        if len(set(picks)) != 3:
            raise ValueError(f"robot, hand and shoulder must be three different bodies: {picks}")
        return self


class FingerMapConfig(Section):
    """Which Hand Engine slider indices are summed into each finger's flexion (authors' map)."""

    thumb: list[Annotated[StrictInt, Field(ge=0)]] = [5, 6, 8]
    """Slider indices summed into the thumb's flexion."""
    index: list[Annotated[StrictInt, Field(ge=0)]] = [9, 10]
    """Slider indices summed into the index finger's flexion."""
    middle: list[Annotated[StrictInt, Field(ge=0)]] = [12, 13]
    """Slider indices summed into the middle finger's flexion."""
    ring: list[Annotated[StrictInt, Field(ge=0)]] = [15, 16]
    """Slider indices summed into the ring finger's flexion."""
    little: list[Annotated[StrictInt, Field(ge=0)]] = [18, 19]
    """Slider indices summed into the little finger's flexion."""

    @model_validator(mode="after")
    def _non_empty(self) -> FingerMapConfig:
        for finger in FINGERS:
            if not getattr(self, finger):
                raise ValueError(f"{finger}: needs at least one slider index")
        return self


GesturePattern = Annotated[str, Field(pattern=r"^[CE]{5}$")]
"""Five letters, thumb to little finger: C contracted, E extended."""


class GesturePatternsConfig(Section):
    """The finger pattern that selects each mode (thumb, index, middle, ring, little)."""

    operation: GesturePattern = "CECCC"
    """Operation: index finger out."""
    cartesian: GesturePattern = "CEECC"
    """Cartesian: index and middle out."""
    spherical: GesturePattern = "CEEEC"
    """Spherical: index, middle and ring out."""
    locking: GesturePattern = "CEEEE"
    """Locking: four fingers out, thumb in."""
    exit: GesturePattern = "CCCCC"
    """Exit to idle: a fist."""

    @model_validator(mode="after")
    def _unique(self) -> GesturePatternsConfig:
        seen: dict[str, str] = {}
        for name, pattern in self.model_dump().items():
            if pattern in seen:
                raise ValueError(f"{seen[pattern]} and {name} have the same pattern {pattern!r}")
            seen[pattern] = name
        return self


class GloveConfig(Section):
    """StretchSense glove through Hand Engine's Open SDK (OSC over UDP)."""

    interface: str = "127.0.0.1"
    """Local address to receive glove datagrams on."""
    port: Port = 9400
    """UDP port Hand Engine streams to (its default 9400)."""
    address: str = "/v1/animation/slider/all"
    """OSC address of Hand Engine's slider message."""
    fingers: FingerMapConfig = FingerMapConfig()
    contract_threshold: FiniteFloat = 1.2
    """A finger whose flexion is above this is contracted."""
    thumb_contract_threshold: FiniteFloat = 1.5
    """The thumb's contraction threshold (it flexes further)."""
    extend_threshold: FiniteFloat = 0.4
    """A finger whose flexion is below this is extended; in between it is undetermined."""
    hold_s: PositiveFloat = 3.0
    """How long a gesture must be held before the mode switches."""
    timeout_s: PositiveFloat = 0.5
    """A gap in glove data longer than this restarts a hold and blocks switching."""
    patterns: GesturePatternsConfig = GesturePatternsConfig()
    allowed_sources: list[str] = Field(default_factory=list)
    """Source addresses allowed to send glove datagrams; empty means any."""

    _sources = field_validator("allowed_sources")(_check_addresses)

    @field_validator("address")
    @classmethod
    def _osc_address(cls, value: str) -> str:
        if not value.startswith("/"):
            raise ValueError("an OSC address starts with '/'")
        return value

    @model_validator(mode="after")
    def _thresholds(self) -> GloveConfig:
        if min(self.contract_threshold, self.thumb_contract_threshold) <= self.extend_threshold:
            raise ValueError("contract thresholds must be above extend_threshold")
        return self


class MavlinkConfig(Section):
    """The flight controller link (MAVLink 2 through pymavlink)."""

    url: str = "udpout:127.0.0.1:14550"
    """pymavlink connection string."""
    system_id: Annotated[StrictInt, Field(ge=1, le=255)] = 1
    """teleopd's own MAVLink system id (normally the vehicle's)."""
    component_id: Annotated[StrictInt, Field(ge=1, le=255)] = 191
    """teleopd's MAVLink component id (191: onboard controller)."""
    target_system: Annotated[StrictInt, Field(ge=1, le=255)] = 1
    """The flight controller's system id."""
    target_component: Annotated[StrictInt, Field(ge=0, le=255)] = 1
    """The flight controller's component id (1: autopilot)."""
    profile: StrictStr = "actuator"
    """Output profile, a module in teleopd/outputs: "actuator" sends SET_ACTUATOR_CONTROL_TARGET
    from the MPC (PX4 <= 1.13 Offboard with a pass-through mixer, own boards, the ArduPilot Lua
    bridge); "pose" sends NED pose setpoints, MPC off (autopilots that allocate for tilting
    rotors themselves); "px4_dds" sends the MPC's thrusts and tilts as PX4 >= 1.15 direct
    actuators over its uXRCE-DDS bridge ([px4])."""
    signing_key_file: str = ""
    """Path to a 32-byte MAVLink 2 signing key; empty means unsigned."""
    heartbeat_interval_s: PositiveFloat = 1.0
    """HEARTBEAT period; also the expected flight-controller heartbeat period."""
    heartbeat_missed_max: Annotated[StrictInt, Field(ge=1)] = 3
    """Flight-controller heartbeats missed in a row before a link fault."""
    autopilot_request_interval_s: PositiveFloat = 1.0
    """How often AUTOPILOT_VERSION is asked for again until the flight controller answers."""
    bridge_timeout_s: PositiveFloat = 3.0
    """The ArduPilot Lua bridge counts as running while its announcement is this recent."""

    @field_validator("profile")
    @classmethod
    def _known_profile(cls, value: str) -> str:
        if value not in profile_names():
            raise ValueError(f"unknown output profile; known: {', '.join(profile_names())}")
        return value


class Px4Config(Section):
    """PX4 >= 1.15 over its uXRCE-DDS bridge (mavlink.profile = "px4_dds"; docs/px4.md)."""

    domain_id: Annotated[StrictInt, Field(ge=0, le=232)] = 0
    """DDS domain of the Micro XRCE-DDS Agent (PX4's UXRCE_DDS_DOM_ID; 0 is its default)."""
    namespace: Annotated[StrictStr, Field(pattern=r"^([A-Za-z][A-Za-z0-9_]*)?$")] = ""
    """PX4's UXRCE_DDS_NS topic namespace (rt/<namespace>/fmu/...); empty for none."""
    servos_layout: Literal["v0_8", "v1_15"] = "v0_8"
    """ActuatorServos as PX4 1.15-1.17 has it (v0_8: 8 controls on actuator_servos) or as 1.18
and main (v1_15: MESSAGE_VERSION 1, 15 controls on actuator_servos_v1)."""
    offboard_rate_hz: Annotated[StrictFloat, Field(gt=2.0, le=100.0, allow_inf_nan=False)] = 10.0
    """OffboardControlMode (direct_actuator) rate; PX4 needs more than 2 Hz to stay in Offboard."""
    setpoint_timeout_s: PositiveFloat = 0.1
    """OffboardControlMode stops when no setpoint went out for this long (PX4 then leaves
Offboard after its COM_OF_LOSS_T)."""
    input_timeout_s: PositiveFloat = 0.5
    """No valid vehicle_odometry or vehicle_angular_velocity for this long raises
fc_heartbeat_lost."""


class TelemetryConfig(Section):
    """Status datagrams (msgpack) for the mode display."""

    targets: list[str] = ["127.0.0.1:9870"]
    """Where to send status, as host:port."""
    rate_hz: PositiveFloat = 50.0
    """Status datagrams per second."""
    robot_name: str = Field(default="", max_length=64)
    """The robot's name on the display (64 characters at most); empty: "robot <system_id>"."""

    @field_validator("targets")
    @classmethod
    def _host_ports(cls, values: list[str]) -> list[str]:
        for value in values:
            host, sep, port = value.rpartition(":")
            if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
                raise ValueError(f"{value!r} is not host:port with a port in 1..65535")
        return values


class EngageConfig(Section):
    """Hand-to-robot alignment needed before Operation is entered (authors' code)."""

    max_roll_deg: PositiveFloat = 10.0
    """Largest hand-to-robot roll difference that counts as aligned."""
    max_pitch_deg: PositiveFloat = 10.0
    """Largest hand-to-robot pitch difference that counts as aligned."""
    max_yaw_deg: PositiveFloat = 45.0
    """Largest hand-to-robot yaw difference that counts as aligned."""
    aligned_for_s: NonNegFloat = 2.0
    """How long the hand must stay aligned before Operation engages."""
    align_every_entry: bool = True
    """Also require the alignment when Operation is re-entered from another mode, not just idle."""


class OperationConfig(Section):
    """Operation mode: the hand's scaled displacement moves the robot, its attitude turns it."""

    scale: Vec3 = (1.0, 1.0, 1.0)
    """Per-axis scale k of the hand's displacement (the paper uses 1, 1, 1)."""
    map_to: Literal["cog", "end_effector"] = "cog"
    """cog: the hand drives the centre of gravity (the paper); end_effector: the tool point."""
    filter: Literal["one_euro", "none"] = "one_euro"
    """The hand's pose before it becomes the target: one_euro, the 1€ filter (teleopd/
    hand_filter.py: tremor and mocap jitter smoothed, a moving hand followed; the defaults'
    figures in docs/hand_filter.md); none, the raw pose (the paper). Operation only."""
    filter_min_cutoff_hz: PositiveFloat = 0.6
    """The 1€ filter's cutoff at rest: lower smooths more, lags a slow hand more."""
    filter_beta_1_m: NonNegFloat = 40.0
    """How fast the position cutoff rises with the hand's speed (Hz per m/s): less lag moving."""
    filter_attitude_beta_1_rad: NonNegFloat = 12.0
    """How fast the attitude cutoff rises with the hand's angular rate (Hz per rad/s)."""
    filter_d_cutoff_hz: PositiveFloat = 1.0
    """Cutoff of the low-pass on the speed that sets the cutoff (tremor's speed is kept out)."""


class SphericalConfig(Section):
    """Spherical mode (Algorithm 1): the robot rides the shoulder-to-hand ray at radius r."""

    r_min_m: PositiveFloat = 1.0
    """Smallest radius of the target from the origin."""
    r_max_m: PositiveFloat = 20.0
    """Largest radius of the target from the origin."""
    d_min_m: PositiveFloat = 0.2
    """Hand closer to the shoulder than this: r shrinks by delta_r_m each tick."""
    d_max_m: PositiveFloat = 0.4
    """Hand farther from the shoulder than this: r grows by delta_r_m each tick."""
    delta_r_m: PositiveFloat = 0.01
    """Radius change per tick while the hand is outside [d_min_m, d_max_m]."""
    origin: Literal["shoulder", "hand"] = "shoulder"
    """shoulder: the ray starts at the shoulder (the paper); hand: at the hand (authors' code)."""
    distance: Literal["3d", "horizontal"] = "3d"
    """3d: full distances (the paper); horizontal: distances in the x-y plane (authors' code)."""

    @model_validator(mode="after")
    def _ranges(self) -> SphericalConfig:
        if self.r_min_m >= self.r_max_m:
            raise ValueError("r_min_m must be below r_max_m")
        if self.d_min_m >= self.d_max_m:
            raise ValueError("d_min_m must be below d_max_m")
        return self


class CartesianConfig(Section):
    """Cartesian mode (Algorithm 2): a joystick around a point in front of the shoulder."""

    origin_offset_m: Vec3 = (0.3, 0.0, 0.0)
    """Joystick origin relative to the shoulder, world frame."""
    d_thresh_m: PositiveFloat = 0.15
    """Stop-zone radius: inside it the target is the robot's position."""
    delta_d_m: PositiveFloat = 0.01
    """Step ahead of the robot per tick outside the stop zone (paper 0.01; authors' code 0.2)."""
    distance: Literal["3d", "horizontal"] = "3d"
    """3d: full distances (the paper); horizontal: distances in the x-y plane (authors' code)."""


class ModesConfig(Section):
    """The interaction modes and the rate their targets are computed at."""

    rate_hz: PositiveFloat = 50.0
    """Mode/target tick (the paper: 50 Hz); the control tick runs it, so at most
    mpc.min_rate_hz."""
    height: Literal["direct", "relative"] = "direct"
    """direct: hand height sets robot altitude (the paper's experiment); relative: full 3-D."""
    engage: EngageConfig = EngageConfig()
    operation: OperationConfig = OperationConfig()
    spherical: SphericalConfig = SphericalConfig()
    cartesian: CartesianConfig = CartesianConfig()


class SafetyConfig(Section):
    """Limits applied to every target in every mode, and input staleness."""

    geofence_min_m: Vec3 = (-3.5, -3.0, 0.0)
    """Lower corner of the allowed box (the paper's field: 7 m x 6 m x 2 m)."""
    geofence_max_m: Vec3 = (3.5, 3.0, 2.0)
    """Upper corner of the allowed box."""
    keepout_radius_m: NonNegFloat = 1.5
    """Horizontal radius around the operator's hand that the target never enters."""
    max_speed_m_s: PositiveFloat = 1.0
    """Target speed limit; the per-tick step is this over modes.rate_hz."""
    max_angular_speed_rad_s: PositiveFloat = 1.5
    """Target angular speed limit; the per-tick step is this over modes.rate_hz."""
    hand_timeout_s: PositiveFloat = 0.2
    """Hand pose older than this is stale: the target freezes."""
    shoulder_timeout_s: PositiveFloat = 0.2
    """Shoulder pose older than this is stale: the target freezes."""
    robot_timeout_s: PositiveFloat = 0.1
    """Robot pose older than this: failsafe, holding the last target."""
    level_hover_after_s: PositiveFloat = 0.5
    """Robot pose older than this: failsafe drops to a level hover at the last position."""
    resume_within_s: NonNegFloat = 0.3
    """A failsafe that lasted at most this, never reaching the level hover, returns to the mode
    it left when the robot pose is fresh again (0: never; it always goes to idle)."""
    resume_max_drift_m: PositiveFloat = 0.15
    """Robot found farther than this from the failsafe's held target: idle, not the mode left."""
    geofence_margin_m: NonNegFloat = 0.3
    """Robot measured farther than this outside the geofence: robot_outside_geofence, idle."""
    tracking_error_max_m: PositiveFloat = 1.0
    """Robot farther than this from its target for tracking_error_for_s: tracking_diverged."""
    tracking_error_for_s: PositiveFloat = 1.0
    """How long the tracking error must last to raise tracking_diverged, and be gone to clear it."""
    last_resort_diverged_for_s: PositiveFloat = 0.5
    """tracking_diverged standing this long, with the robot still farther than
    tracking_error_max_m from its target, fires the last resort (robot_outside_geofence fires
    it at once): the MPC is no longer trusted and the fallback flies a level hover where the
    robot is measured, until the daemon restarts."""
    last_resort_grace_s: PositiveFloat = 1.0
    """How long each rung of the last resort (the level hover, the landing) has to stop the
    robot before it is judged still diverging."""
    last_resort_error_max_m: PositiveFloat = 0.5
    """Still diverging: from last_resort_grace_s after a rung began, the robot measured farther
    than this from where that rung holds it: the hover point, or for the landing the vertical
    line down from where it began (distance above that point counts, below does not)."""
    last_resort_escape_m: PositiveFloat = 1.0
    """Still diverging at once, grace or not: the robot measured farther than this from where
    the rung holds it (a robot this far off within the grace is not being stopped)."""
    last_resort_command: Literal["land", "terminate"] = "land"
    """What the flight controller is told when the hover fails: "land" (MAV_CMD_NAV_LAND: it
    descends under its own loop; still diverging after that, it is told to terminate) or
    "terminate" (MAV_CMD_DO_FLIGHTTERMINATION at once: rotors off, the robot falls)."""
    last_resort_resend_s: PositiveFloat = 0.5
    """The command is sent again, its confirmation counter raised, until the flight controller
    accepts it, this long after each send (MAVSDK's command timeout)."""

    @model_validator(mode="after")
    def _box(self) -> SafetyConfig:
        if any(lo >= hi for lo, hi in zip(self.geofence_min_m, self.geofence_max_m, strict=True)):
            raise ValueError("geofence_min_m must be below geofence_max_m on every axis")
        if self.level_hover_after_s <= self.robot_timeout_s:
            raise ValueError("level_hover_after_s must be longer than robot_timeout_s")
        if self.resume_within_s >= self.level_hover_after_s:
            raise ValueError("resume_within_s must be shorter than level_hover_after_s")
        if self.last_resort_escape_m < self.last_resort_error_max_m:
            raise ValueError("last_resort_escape_m must be at least last_resort_error_max_m")
        return self


class RobotConfig(Section):
    """Physical parameters of the tiltable quadrotor (beetle-omni defaults, authors' code)."""

    mass_kg: PositiveFloat = 3.04
    """Total mass."""
    gravity_m_s2: PositiveFloat = 9.798
    """Local gravity (the authors' value)."""
    inertia_kg_m2: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (0.0628, 0.0621, 0.0949)
    """Diagonal of the inertia tensor about the centre of gravity, body frame."""
    rotor_positions_m: tuple[Vec3, Vec3, Vec3, Vec3] = (
        (0.1948, 0.1950, -0.0037),
        (-0.1948, 0.1950, -0.0037),
        (-0.1948, -0.1950, -0.0037),
        (0.1948, -0.1950, -0.0037),
    )
    """Rotor hubs in the body frame: rotor 1 at +x+y, then counter-clockwise."""
    rotor_spin: tuple[StrictInt, StrictInt, StrictInt, StrictInt] = (1, -1, 1, -1)
    """Spin direction of each rotor (+1 or -1), sign of its drag torque about its axis."""
    drag_thrust_ratio_m: PositiveFloat = 0.0165
    """Rotor drag torque per newton of thrust."""
    rotor_time_constant_s: PositiveFloat = 0.0942
    """First-order lag of rotor thrust."""
    servo_time_constant_s: PositiveFloat = 0.0859
    """First-order lag of the tilt servos (0.048 for the Dynamixel XC330)."""
    thrust_min_n: NonNegFloat = 0.5
    """Smallest thrust a spinning rotor gives."""
    thrust_max_n: PositiveFloat = 30.0
    """Largest thrust of one rotor."""
    servo_min_rad: FiniteFloat = -math.pi
    """Lower tilt-servo limit."""
    servo_max_rad: FiniteFloat = math.pi
    """Upper tilt-servo limit."""
    end_effector_offset_m: Vec3 = (0.0, 0.0, 0.2)
    """The fork's tool point in the body frame (mounted on top of the robot)."""
    mocap_pivot_m: Vec3 = (0.0, 0.0, 0.0)
    """Where the robot's rigid body pivot (the point Motive streams; by default its markers'
    centroid) sits relative to the body origin (the centre of gravity the model assumes), body
    frame. teleopd moves each streamed robot pose back to the body origin; zero, the paper's
    assumption, flies the pivot as the centre of gravity. Measure it, or move the pivot onto the
    centre of gravity in Motive."""

    @field_validator("rotor_spin")
    @classmethod
    def _spins(cls, value: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        if any(s not in (-1, 1) for s in value):
            raise ValueError("each spin is +1 or -1")
        return value

    @model_validator(mode="after")
    def _limits(self) -> RobotConfig:
        if self.thrust_min_n >= self.thrust_max_n:
            raise ValueError("thrust_min_n must be below thrust_max_n")
        if self.servo_min_rad >= self.servo_max_rad:
            raise ValueError("servo_min_rad must be below servo_max_rad")
        if 4 * self.thrust_max_n <= self.mass_kg * self.gravity_m_s2:
            raise ValueError("four rotors at thrust_max_n cannot lift mass_kg")
        return self


AUTHORS_MPC: Final[dict[str, float]] = {
    "w_p_xy": 300.0,
    "w_p_z": 400.0,
    "w_q_xy": 300.0,
    "w_q_z": 600.0,
    "w_servo_cmd_minus_angle": 250.0,
    "max_attitude_error_rad": math.pi,
    "hold_thrust_floor_n": 0.0,
    "low_thrust_servo_pull": 1.0,
    "command_latency_s": 0.0,
}
"""The [mpc] keys whose defaults differ from the authors' NMPC, at the authors' values: the
paper's controller is this one setting away (MpcConfig(**AUTHORS_MPC))."""


class MpcConfig(Section):
    """The linearized actuator-level MPC: the authors' NMPC horizon and limits; its weights
    stiffer than theirs, the valve twist's lift on, and a 15 ms command latency predicted
    (docs/brisk.md: the authors' weights lag a brisk hand by 5-7°)."""

    min_rate_hz: PositiveFloat = 100.0
    """Lowest control rate (one MPC solve and one setpoint per tick). Phase-locked, the tick
    runs on every k-th robot frame, k the largest that keeps it at or above this: at 100,
    every frame at 100-180 Hz mocap, every second at 200-240 Hz, every third at 300-360 Hz.
    Without the lock, or with mocap slower than this, the tick runs at this rate."""
    phase_lock: bool = True
    """Run each control tick on a robot frame's arrival (teleopd.phase_lock); off: the tick
    runs on its own deadlines at min_rate_hz and a frame waits for it."""
    phase_lock_timeout_s: PositiveFloat = 0.001
    """Locked, how long a tick waits past its frame's expected arrival before it runs with
    the newest frame it has (a frame later than this, or lost)."""
    phase_lock_max_step_s: PositiveFloat = 0.0001
    """Largest change of the control tick's phase per tick (so of its interval) while locking."""
    horizon_s: PositiveFloat = 2.0
    """Prediction horizon."""
    steps: Annotated[StrictInt, Field(ge=2, le=200)] = 20
    """Shooting steps over the horizon."""
    w_p_xy: NonNegFloat = 1200.0
    """Weight on horizontal position error (4x the authors' 300)."""
    w_p_z: NonNegFloat = 1600.0
    """Weight on vertical position error (4x the authors' 400)."""
    w_v: NonNegFloat = 10.0
    """Weight on velocity."""
    w_q_xy: NonNegFloat = 2400.0
    """Weight on roll and pitch error (8x the authors' 300)."""
    w_q_z: NonNegFloat = 4800.0
    """Weight on yaw error (8x the authors' 600)."""
    w_omega: NonNegFloat = 5.0
    """Weight on body rates."""
    w_servo_angle: NonNegFloat = 2.0
    """Weight on servo angles."""
    w_thrust: NonNegFloat = 2.0
    """Weight on thrust deviation from hover."""
    w_servo_cmd_minus_angle: NonNegFloat = 100.0
    """Weight on servo command minus servo angle (the authors': 250, which keeps the servos
    from leading a turn)."""
    max_speed_m_s: PositiveFloat = 1.0
    """Soft limit on |v| (slack-penalised so the QP stays feasible)."""
    max_body_rate_rad_s: PositiveFloat = 6.0
    """Soft limit on |omega|."""
    time_budget_ms: PositiveFloat = 5.0
    """A solve slower than this is not used: the fallback allocation flies that tick."""
    w_slack_linear: NonNegFloat = 1000.0
    """Linear (exact-penalty) weight per step on the speed and body-rate slacks (per m/s, rad/s)."""
    w_slack_quadratic: NonNegFloat = 1000.0
    """Quadratic weight on the same slacks, keeping the QP strictly convex in them."""
    osqp_eps_abs: PositiveFloat = 1e-3
    """OSQP absolute tolerance."""
    osqp_eps_rel: PositiveFloat = 1e-3
    """OSQP relative tolerance."""
    osqp_max_iter: Annotated[int, Field(ge=1)] = 200
    """OSQP iteration cap; a QP not solved within it is not used (fallback, mpc_failed)."""
    disturbance_time_constant_s: PositiveFloat = 0.1
    """Low-pass time constant of the disturbance observer (offset-free tracking)."""
    disturbance_torque: Literal["off_centre", "body"] = "off_centre"
    """What the observer takes its torque residual for: "off_centre", the rotors' force acting
    at an unknown offset from the body origin (a centre of gravity off centre: the torque turns
    with the force as the robot turns; teleopd.control.off_centre), or "body", one constant
    body-frame torque, which a 90 degree turn makes wrong until the observer has relearnt it."""
    max_disturbance_accel_m_s2: PositiveFloat = 5.0
    """Clamp on each component of the estimated world linear acceleration disturbance."""
    max_disturbance_angular_accel_rad_s2: PositiveFloat = 20.0
    """Clamp on each component of the estimated body angular acceleration disturbance."""
    relinearize_tolerance: PositiveFloat = 0.02
    """Refresh the QP's dynamics once the linearization point moved this much (rad, or relative);
    a tick measured this far from the state its preparation started from builds its own QP."""
    max_position_error_m: PositiveFloat = 0.5
    """The QP sees the target at most this far away (a carrot): short solves after a target jump."""
    max_attitude_error_rad: Annotated[float, Field(gt=0.0, le=math.pi)] = 0.5
    """The QP sees the target attitude at most this far turned away (an attitude carrot), where
    the model linearized at the measured attitude still predicts the thrust's direction; pi:
    no cap."""
    hold_thrust_floor_n: NonNegFloat = 3.0
    """A rotor whose share of the hold allocation (the thrust and servo angle the QP weighs
    against) falls below this gets the shortfall as upright force from the allocation's null
    space, the rotors pushing against each other: at attitudes like the paper's twisted valve
    its reference then turns through upright instead of through zero thrust (docs/brisk.md).
    0: the least-squares allocation (the authors')."""
    low_thrust_servo_pull: Annotated[float, Field(ge=1.0)] = 40.0
    """For a rotor so lifted, the QP sees its reference servo angle this many times as far from
    the measured angle, so that it turns the servo the way the reference goes rather than the
    way its linearized attitude error points (which runs into the servo range's end). 1: as
    far as it is."""
    command_latency_s: NonNegFloat = 0.015
    """Time from a control tick to its command acting on the actuators (link, flight
    controller, ESCs and servo electronics). The MPC carries its state over it under the
    commands already sent, and plans from there (teleopd.control.latency); the servo model and
    the disturbance observer delay the commands by it too. Set it to your link's: the default
    is the middle of the 0-30 ms the simulated world's seeds draw, not a measurement. 0: no
    such prediction (the authors')."""
    feedforward: bool = True
    """Track the target's own velocity and body rate (filtered differences), not rest."""
    feedforward_time_constant_s: PositiveFloat = 0.1
    """Low-pass time constant of the target velocity and body rate the feedforward uses."""

    @model_validator(mode="before")
    @classmethod
    def _renamed_rate(cls, data: Any) -> Any:
        # rate_hz, the fixed control rate before the tick ran on the mocap frames, is read as
        # the minimum it now is, so older configs and flight logs still load.
        if isinstance(data, dict) and "rate_hz" in data:
            if "min_rate_hz" in data:
                raise ValueError("rate_hz is the old name of min_rate_hz: set only min_rate_hz")
            data = {**data, "min_rate_hz": data["rate_hz"]}
            del data["rate_hz"]
        return data


class FallbackConfig(Section):
    """Gains of the cascaded PD controller that flies when the MPC cannot (and is its baseline)."""

    kp_position_1_s2: PositiveFloat = 4.0
    """Position error (m) to commanded acceleration (m/s²)."""
    kd_position_1_s: PositiveFloat = 3.5
    """Velocity (m/s) to commanded acceleration (m/s²)."""
    kp_attitude_1_s2: PositiveFloat = 9.0
    """Attitude error (rad) to commanded angular acceleration (rad/s²), scaled by the inertia."""
    kd_attitude_1_s: PositiveFloat = 5.0
    """Body rate (rad/s) to commanded angular acceleration (rad/s²), scaled by the inertia."""
    max_accel_m_s2: PositiveFloat = 4.0
    """Commanded acceleration is clipped to this norm, so a large position error stays gentle."""
    max_angular_accel_rad_s2: PositiveFloat = 20.0
    """Commanded angular acceleration is clipped to this norm: a large attitude error is gentle."""


FractionError = Annotated[float, Field(gt=-0.5, lt=0.5, allow_inf_nan=False)]
RangeFraction = Annotated[StrictFloat, Field(ge=0.0, lt=0.5, allow_inf_nan=False)]


class PlantConfig(Section):
    """The simulated robot (MuJoCo): model errors, disturbances and sensor imperfections."""

    timestep_s: Annotated[float, Field(gt=0.0, le=0.001)] = 0.001
    """Physics step; 1 kHz or faster so the rotor and servo lags are resolved."""
    mass_error_fraction: FractionError = 0.0
    """Simulated mass is robot.mass_kg × (1 + this): a model error the controller does not know."""
    inertia_error_fraction: tuple[FractionError, FractionError, FractionError] = (0.0, 0.0, 0.0)
    """Simulated inertia is robot.inertia_kg_m2 × (1 + this), per body axis."""
    rotor_time_constant_error_fraction: FractionError = 0.0
    """Simulated rotor lag is robot.rotor_time_constant_s × (1 + this)."""
    servo_time_constant_error_fraction: FractionError = 0.0
    """Simulated servo lag is robot.servo_time_constant_s × (1 + this)."""
    start: Literal["position_hold", "open_loop"] = "position_hold"
    """Until teleopd's first setpoint: position_hold, the flight controller holds the start pose
    with its own loop (the PD of profile pose, on mocap), as a real autopilot's position mode
    does; open_loop, the four hover thrusts stay on (a robot with a CoG offset tips over)."""
    cog_offset_m: Vec3 = (0.0, 0.0, 0.0)
    """Centre of gravity relative to the body origin, body frame (the daemon assumes zero)."""
    mocap_pivot_m: Vec3 = (0.0, 0.0, 0.0)
    """The mocap rigid body's pivot (the point Motive streams; by default its markers' centroid)
    relative to the body origin, body frame (the daemon assumes zero)."""
    wind_force_n: Vec3 = (0.0, 0.0, 0.0)
    """Constant wind force on the robot, world frame."""
    gust_amplitude_n: NonNegFloat = 0.0
    """Amplitude of a sinusoidal gust force on each world axis (phases drawn from the seed)."""
    gust_frequency_hz: NonNegFloat = 0.5
    """Frequency of the gust force."""
    mocap_position_noise_m: NonNegFloat = 0.0
    """Standard deviation of white noise on each mocap position axis."""
    mocap_attitude_noise_rad: NonNegFloat = 0.0
    """Standard deviation of a white body-frame rotation noise on each mocap attitude axis."""
    imu_rate_noise_rad_s: NonNegFloat = 0.0
    """Standard deviation of white noise on each streamed body rate."""
    command_latency_s: NonNegFloat = 0.0
    """Delay between a command's time and the actuators receiving it."""
    servo_sign: tuple[ServoSign, ServoSign, ServoSign, ServoSign] = (1, 1, 1, 1)
    """Per tilt servo, +1 or -1: -1 turns the servo the wrong way (an injected wiring fault)."""
    rotor_thrust_scale: tuple[ThrustScale, ThrustScale, ThrustScale, ThrustScale] = (
        1.0,
        1.0,
        1.0,
        1.0,
    )
    """Per rotor, the thrust (and drag torque) it gives for each newton commanded: a weak rotor,
    injected, or a seed's thrust-scale error."""
    floor_z_m: FiniteFloat = 0.0
    """Height of the floor (world z) the robot's body box rests on once landed or fallen."""


class RandomizationConfig(Section):
    """The ranges `teleopd sim --seed N` and `teleopd campaign` draw a plant from; a draw
    replaces the [plant] keys named here (and Motive's frame rate), the others are kept."""

    mass_fraction: RangeFraction = 0.10
    """mass_error_fraction uniform in ±this."""
    inertia_fraction: RangeFraction = 0.15
    """Each axis of inertia_error_fraction uniform in ±this, independently."""
    cog_horizontal_m: NonNegFloat = 0.02
    """cog_offset_m's horizontal part: length uniform in [0, this], direction uniform."""
    cog_vertical_m: NonNegFloat = 0.01
    """cog_offset_m's vertical part uniform in ±this."""
    wind_horizontal_n: NonNegFloat = 2.0
    """wind_force_n: horizontal, magnitude uniform in [0, this], direction uniform."""
    gust_amplitude_n: NonNegFloat = 0.5
    """gust_amplitude_n uniform in [0, this]."""
    rotor_time_constant_fraction: RangeFraction = 0.20
    """rotor_time_constant_error_fraction uniform in ±this."""
    servo_time_constant_fraction: RangeFraction = 0.20
    """servo_time_constant_error_fraction uniform in ±this."""
    thrust_scale_fraction: RangeFraction = 0.05
    """Each rotor's rotor_thrust_scale uniform in 1 ± this, independently."""
    mocap_position_noise_m: NonNegFloat = 0.0005
    """mocap_position_noise_m uniform in [0, this]."""
    mocap_attitude_noise_rad: NonNegFloat = 0.003
    """mocap_attitude_noise_rad uniform in [0, this]."""
    imu_rate_noise_rad_s: NonNegFloat = 0.02
    """imu_rate_noise_rad_s uniform in [0, this]."""
    command_latency_s: NonNegFloat = 0.03
    """command_latency_s uniform in [0, this]."""
    mocap_rates_hz: list[PositiveFloat] = [120.0, 240.0, 360.0]
    """Motive's frame rate: one of these, each equally likely."""

    @field_validator("mocap_rates_hz")
    @classmethod
    def _rates(cls, value: list[float]) -> list[float]:
        if not value:
            raise ValueError("needs at least one frame rate")
        return value


class WorldConfig(Section):
    """The simulated world (`teleopd sim --world FILE`): the plant and what a seed may vary."""

    plant: PlantConfig = PlantConfig()
    randomization: RandomizationConfig = RandomizationConfig()


class EstimationConfig(Section):
    """The robot-state estimator: Kalman filters on mocap poses, plus IMU body rates if streamed."""

    mocap_position_std_m: PositiveFloat = 0.0005
    """Mocap position noise per axis (measurement model)."""
    mocap_attitude_std_rad: PositiveFloat = 0.003
    """Mocap attitude noise per body axis (measurement model)."""
    imu_rate_std_rad_s: PositiveFloat = 0.02
    """Noise of the flight controller's streamed body rates per axis (measurement model)."""
    jerk_psd_m2_s5: PositiveFloat = 1.0
    """Process noise: power spectral density of the white jerk driving the acceleration."""
    angular_jerk_psd_rad2_s5: PositiveFloat = 10.0
    """Process noise: power spectral density of the white angular jerk driving the rates."""
    max_accel_m_s2: PositiveFloat = 30.0
    """Largest acceleration the robot can reach: bounds how fast the velocity estimate moves."""
    max_angular_accel_rad_s2: PositiveFloat = 300.0
    """Largest angular acceleration the robot can reach: bounds how fast the rate estimate moves."""
    gate_sigma: PositiveFloat = 5.0
    """Outlier: innovation beyond this many standard deviations plus what max accel could add."""
    outliers_before_reacquire: Annotated[StrictInt, Field(ge=1)] = 5
    """After this many outliers in a row the data is believed again: the estimate slews onto it."""
    reacquire_speed_m_s: PositiveFloat = 0.25
    """How fast the position estimate slews onto data that jumped (velocity is left alone)."""
    reacquire_rate_rad_s: PositiveFloat = 0.5
    """How fast the attitude estimate slews onto data that jumped (body rates are left alone)."""
    initial_speed_std_m_s: PositiveFloat = 1.0
    """Uncertainty of the velocity at the first sample (the filter starts at rest)."""
    initial_rate_std_rad_s: PositiveFloat = 1.0
    """Uncertainty of the body rates at the first sample (the filter starts at rest)."""
    max_extrapolation_s: PositiveFloat = 0.1
    """predict() extrapolates at most this far; no agreeing sample for longer: invalid, restart."""


class RecordingConfig(Section):
    """Flight recording: every input, tick and setpoint to msgpack logs (teleopd replay, plot)."""

    enabled: bool = True
    """Record every flight of teleopd run (and so of teleopd sim)."""
    folder: str = "runs/flights"
    """Where flight logs go; a relative path is taken from the daemon's working directory."""
    max_file_mb: PositiveFloat = 64.0
    """A log file (MiB) this large is closed and the session goes on in a new part."""
    max_total_mb: PositiveFloat = 1024.0
    """The oldest logs in folder are deleted while all of them together exceed this (MiB)."""
    flush_interval_s: Annotated[StrictFloat, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 0.5
    """Records are written and fsynced this often (s): a crash or power cut loses at most this."""

    @model_validator(mode="after")
    def _sizes(self) -> RecordingConfig:
        if self.max_total_mb < self.max_file_mb:
            raise ValueError("max_total_mb must be at least max_file_mb")
        return self


class Config(Section):
    """The whole teleopd configuration."""

    mocap: MocapConfig = MocapConfig()
    glove: GloveConfig = GloveConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    px4: Px4Config = Px4Config()
    telemetry: TelemetryConfig = TelemetryConfig()
    modes: ModesConfig = ModesConfig()
    safety: SafetyConfig = SafetyConfig()
    robot: RobotConfig = RobotConfig()
    mpc: MpcConfig = MpcConfig()
    fallback: FallbackConfig = FallbackConfig()
    estimation: EstimationConfig = EstimationConfig()
    recording: RecordingConfig = RecordingConfig()

    @model_validator(mode="after")
    def _mode_rate(self) -> Config:
        # The daemon runs the mode tick in the first control tick at or after each of its
        # deadlines, so it can be no faster than the control tick.
        if self.modes.rate_hz > self.mpc.min_rate_hz:
            raise ValueError("modes.rate_hz must be at most mpc.min_rate_hz")
        return self

    def robot_name(self) -> str:
        """The robot's name in telemetry: telemetry.robot_name, or "robot <system_id>" if empty."""
        return self.telemetry.robot_name or f"robot {self.mavlink.system_id}"


class ConfigError(Exception):
    """A config file that cannot be used; the message names the file, key and value."""


def _format_location(loc: tuple[int | str, ...]) -> str:
    """Join a pydantic error location into a dotted key path (list items as [i])."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("int", "str") and out:  # union branch names are not keys
            continue
        else:
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def format_validation_error(source: str, error: ValidationError) -> str:
    """One line per problem: file: key.path: message (got value)."""
    lines = []
    for item in error.errors():
        value = item.get("input")
        shown = "" if item["type"] == "missing" else f" (got {value!r})"
        lines.append(f"{source}: {_format_location(item['loc'])}: {item['msg']}{shown}")
    return "\n".join(lines)


M = TypeVar("M", bound=BaseModel)

PLANT_MOVED = (
    "plant: the simulated plant is not the robot's: it moved to the world's file "
    "(configs/world.toml, read by `teleopd sim --world FILE`)"
)


def _validate(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate a mapping as model; raise ConfigError naming source, key path and value."""
    try:
        return model.model_validate(data)
    except ValidationError as error:
        raise ConfigError(format_validation_error(source, error)) from None


def _read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file's mapping; ConfigError naming the file when it cannot be read or parsed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"{path}: cannot read: {error.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: TOML syntax error: {error}") from None


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate a config mapping; raise ConfigError naming source, key path and value."""
    if "plant" in data:
        raise ConfigError(f"{source}: {PLANT_MOVED}")
    return _validate(Config, data, source)


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config file; raise ConfigError on any problem."""
    return parse_config(_read_toml(path), str(path))


def parse_world(data: dict[str, Any], source: str = "<world>") -> WorldConfig:
    """Validate a world mapping; raise ConfigError naming source, key path and value."""
    return _validate(WorldConfig, data, source)


def load_world(path: str | Path) -> WorldConfig:
    """Read and validate a TOML world file (configs/world.toml); ConfigError on any problem."""
    return parse_world(_read_toml(path), str(path))


def dump_toml(config: BaseModel, comments: bool = False) -> str:
    """Render a config (or world) as TOML; with comments, each key gets its doc line above it."""
    lines: list[str] = []
    _dump_model(config, [], lines, comments)
    return "\n".join(lines).strip() + "\n"


def _dump_model(model: BaseModel, path: list[str], lines: list[str], comments: bool) -> None:
    """Write one section's scalar keys under its [header], then recurse into sub-sections."""
    fields = type(model).model_fields
    values = {name: getattr(model, name) for name in fields}
    scalars = {k: v for k, v in values.items() if not isinstance(v, BaseModel)}
    if path and scalars:
        lines.append("")
        title = type(model).__doc__
        if comments and title:
            lines.append(f"# {title.strip().splitlines()[0]}")
        lines.append(f"[{'.'.join(path)}]")
    for key, value in scalars.items():
        doc = fields[key].description
        if comments and doc:
            lines.extend(f"# {line}" for line in doc.strip().splitlines())
        lines.append(f"{key} = {_toml_value(value)}")
    for key, value in values.items():
        if isinstance(value, BaseModel):
            _dump_model(value, [*path, key], lines, comments)


def _toml_value(value: Any) -> str:
    """A TOML literal for a config value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


GENERATED_FILE_NOTES = """\
# Units are in the key names: _m metres, _s seconds, _hz hertz, _deg degrees, _rad radians,
# _n newtons, _kg kilograms. World frame Z-up, x forward. Unknown keys are errors.
# Generated from teleopd/config.py by scripts/write_default_config.py (a test keeps them equal).
"""

DEFAULT_CONFIG_HEADER = (
    "# teleopd configuration: every key with its default and what it does.\n" + GENERATED_FILE_NOTES
)

DEFAULT_WORLD_HEADER = (
    "# The simulated world of `teleopd sim --world FILE` and `teleopd campaign`: the plant\n"
    "# (the robot's true physics and sensors) and the ranges a seed draws it from. Not a robot's\n"
    "# config: the daemon rejects [plant].\n" + GENERATED_FILE_NOTES
)


def default_config_text() -> str:
    """The documented default config file: the header, then every key with its comment."""
    return DEFAULT_CONFIG_HEADER + "\n" + dump_toml(Config(), comments=True)


def default_world_text() -> str:
    """The documented default world file: the header, then every key with its comment."""
    return DEFAULT_WORLD_HEADER + "\n" + dump_toml(WorldConfig(), comments=True)
