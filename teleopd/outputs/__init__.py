"""Output profiles: how setpoints leave teleopd, one module per profile (``mavlink.profile``).

Adding a profile is adding one module here, ``teleopd/outputs/NAME.py``, that defines
``PROFILE = Profile(name="NAME", ...)``; ``mavlink.profile = "NAME"`` then selects it (config
validation checks the name against the modules here, without importing them), and nothing
else in the daemon changes. A profile module must import without its optional
dependencies (import them in ``open``), so that a config can be checked anywhere.

A :class:`Profile` declares:

- ``name``: the module's name, the config value.
- ``setpoints``: what the Pilot makes for it: ``"actuator"`` (the MPC's four thrusts and four tilt
  angles, ``teleopd.pilot.ActuatorSetpoint``; the IMU-only level hover when mocap is lost) or
  ``"pose"`` (the target pose, ``PoseSetpoint``, MPC off).
- ``mavlink_state``: True if the robot's attitude and body rates for the estimator come from the
  MAVLink link (ATTITUDE_QUATERNION, HIGHRES_IMU); False if the profile feeds them itself through
  ``OutputLinks.on_imu`` (e.g. from DDS topics), and the MAVLink ones are then ignored.
- ``accepts``: its start-up compatibility rule (``teleopd.autopilot.Rule``): what it says of the
  flight controller that answered (HEARTBEAT autopilot type, AUTOPILOT_VERSION, the Lua bridge's
  announcement): compatible, ``unchecked`` (not known yet) or an ``autopilot_...`` fault whose
  name says why not (add its words to ``teleopd.display.look.FAULT_WORDS``).
- ``mavlink_link``: True if the profile flies over the MAVLink link (it is opened, and the flight
  controller's HEARTBEAT and the start-up check run over it); False if the profile's own link
  carries everything (``px4_dds``: PX4's DDS bridge), and the daemon opens no MAVLink link.
- ``open``: ``async open(links: OutputLinks) -> Output``, called once in ``Daemon.start`` after
  the MAVLink link (if any) is up. ``Output.send(setpoint)`` encodes and sends one setpoint without
  blocking and says whether it left (it runs in the control tick: keep it lean, no allocation
  beyond the encode); ``Output.poll(now)`` takes what its own link received (at the start
  of each control tick, so a sample reaches the estimator before the setpoint that can use it);
  ``Output.faults(now)`` names its own link's faults and ``Output.rejections`` counts what it
  rejected; ``Output.close()`` releases what ``open`` made (the daemon closes the MAVLink link
  itself). A setpoint that cannot be encoded raises ValueError (never a NaN out).

With ``mavlink_link`` the MAVLink link carries teleopd's HEARTBEAT, the flight controller's
HEARTBEAT (link health, ``fc_heartbeat_lost``), the start-up check and the last resort's
commands. :class:`MavlinkOutput` gives a MAVLink profile the calls it has nothing to do in.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable, Coroutine, Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any, Literal, Protocol

if TYPE_CHECKING:
    from protocol.mavlink import ImuSample, MavlinkCodec
    from teleopd.autopilot import Rule
    from teleopd.config import Config
    from teleopd.links.mavlink import MavlinkLink
    from teleopd.pilot import Setpoint


@dataclass(frozen=True, slots=True)
class OutputLinks:
    """What the daemon hands a profile's open: the config, the MAVLink link and its codec,
    where attitude samples go when the profile reads them itself, and the daemon's clock."""

    config: Config
    mavlink: MavlinkLink | None  # None when the profile has no mavlink_link
    codec: MavlinkCodec
    on_imu: Callable[[ImuSample], None]
    now: Callable[[], float]  # the daemon's clock (a virtual one in lockstep)


class Output(Protocol):
    """An open output: sends setpoints, and reports on its own link."""

    def send(self, setpoint: Setpoint) -> bool:
        """Encode and send one setpoint; False if it could not leave (link closed, no peer)."""

    def poll(self, now: float) -> None:
        """Take what the output's own link received (nothing for a MAVLink profile)."""

    def faults(self, now: float) -> Iterable[str]:
        """The output's own link faults (none for a MAVLink profile)."""

    @property
    def rejections(self) -> Mapping[str, int]:
        """What the output's own link rejected, by reason."""

    def close(self) -> None:
        """Release what open made."""


class MavlinkOutput:
    """What a profile on the MAVLink link inherits: its link is the daemon's (health, inputs and
    rejections counted there), so poll, faults and rejections have nothing of their own."""

    def poll(self, now: float) -> None:
        """The MAVLink link delivers by itself."""

    def faults(self, now: float) -> tuple[str, ...]:
        """The daemon's heartbeat monitor and start-up check judge the MAVLink link."""
        return ()

    @property
    def rejections(self) -> Mapping[str, int]:
        """The daemon counts the MAVLink link's rejections."""
        return {}

    def close(self) -> None:
        """Nothing of its own to release (the daemon closes the MAVLink link)."""


@dataclass(frozen=True, slots=True)
class Profile:
    """One output profile (see the module docstring)."""

    name: str
    summary: str  # one line for logs and `teleopd check-config`: what it sends, to what
    setpoints: Literal["actuator", "pose"]
    mavlink_state: bool
    accepts: Rule
    mavlink_link: bool
    open: Callable[[OutputLinks], Coroutine[Any, Any, Output]]  # an async def


@cache
def profile_names() -> tuple[str, ...]:
    """Every profile module in this package, sorted."""
    return tuple(sorted(module.name for module in pkgutil.iter_modules(__path__)))


def output_profile(name: str) -> Profile:
    """The profile of that name; ValueError naming the known ones if there is none."""
    if name not in profile_names():
        raise ValueError(f"unknown output profile {name!r}; known: {', '.join(profile_names())}")
    profile: Profile = importlib.import_module(f"{__name__}.{name}").PROFILE
    if profile.name != name:
        raise ValueError(f"{__name__}.{name} defines profile {profile.name!r}, not {name!r}")
    return profile
