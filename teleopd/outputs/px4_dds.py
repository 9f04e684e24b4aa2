"""Profile ``px4_dds``: the MPC's thrusts and tilts as PX4 >= 1.15 direct actuators over uXRCE-DDS.

PX4 1.15 brought direct motor and servo control back for offboard control over its DDS bridge
(``OffboardControlMode.direct_actuator``, ``/fmu/in/actuator_motors``, ``/fmu/in/actuator_servos``);
teleopd talks DDS to the Micro XRCE-DDS Agent on the same machine (``teleopd.links.px4_dds``,
``protocol.px4_dds``, ``docs/px4.md``) and reads the robot's attitude and rates from
``/fmu/out/vehicle_odometry``. The bridge is its only link: no MAVLink link is opened, link
health is PX4 being heard on DDS (``fc_heartbeat_lost`` when not), and the start-up check
cannot ask the version (PX4's DDS topics carry none), so the rule only says what PX4 must be.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Final

from teleopd.autopilot import Autopilot, Verdict
from teleopd.outputs import OutputLinks, Profile
from teleopd.pilot import ActuatorSetpoint, Setpoint

if TYPE_CHECKING:
    from teleopd.links.px4_dds import Px4DdsLink

MISSING: Final = "mavlink.profile = 'px4_dds' needs Cyclone DDS's Python binding"


def accepts(autopilot: Autopilot) -> Verdict:
    """Not asked (no MAVLink link): PX4's bridge carries no version; docs/px4.md says >= 1.15."""
    return Verdict(None, "PX4's DDS bridge (needs PX4 >= 1.15: direct actuators in Offboard)")


class Px4DdsOutput:
    """The DDS link as an output: setpoints out, PX4's attitude in at each poll."""

    def __init__(self, link: Px4DdsLink, now: Callable[[], float]) -> None:
        self._link = link
        self._now = now

    def send(self, setpoint: Setpoint) -> bool:
        """One setpoint's motors and servos; TypeError for a pose (the Pilot never makes one)."""
        if not isinstance(setpoint, ActuatorSetpoint):
            raise TypeError(f"profile px4_dds sends actuator setpoints, got {setpoint!r}")
        return self._link.send(setpoint, self._now())  # stamped on PX4's clock from now

    def poll(self, now: float) -> None:
        """PX4's attitude and rates to the estimator."""
        self._link.poll(now)

    def faults(self, now: float) -> list[str]:
        """fc_heartbeat_lost while PX4 is not heard on DDS for [px4] input_timeout_s."""
        return self._link.faults(now)

    @property
    def rejections(self) -> Mapping[str, int]:
        """Samples from PX4 the codec rejected, by reason."""
        return self._link.codec.rejections

    def close(self) -> None:
        """Stop the offboard heartbeat and delete the DDS entities."""
        self._link.close()


async def open_output(links: OutputLinks) -> Px4DdsOutput:
    """The DDS participant on [px4] domain_id (ValueError naming the extra without cyclonedds)."""
    try:
        from teleopd.links.px4_dds import Px4DdsLink, px4_codec_from_config
    except ImportError as error:  # cyclonedds is the optional extra "px4"
        raise ValueError(f"{MISSING} (pip install 'teleopd[px4]'): {error}") from None
    config = links.config
    codec = px4_codec_from_config(config.px4, config.robot)
    return Px4DdsOutput(Px4DdsLink(config.px4, codec, links.on_imu, links.now()), links.now)


PROFILE: Final = Profile(
    name="px4_dds",
    summary="direct actuators over PX4's uXRCE-DDS bridge (PX4 >= 1.15)",
    setpoints="actuator",
    mavlink_state=False,
    accepts=accepts,
    mavlink_link=False,
    open=open_output,
)
