"""The torque disturbance kept as the rotors' force acting off the body origin."""

from __future__ import annotations

import numpy as np
import pytest

from teleopd.control.off_centre import CARRIED_FRACTION, OffCentreTorque

WEIGHT_N = 3.04 * 9.798
COG_M = np.array([0.02, -0.01, 0.03])
UP = np.array([0.0, 0.0, WEIGHT_N])  # the rotors' body force in a level hover
PITCHED = np.array([WEIGHT_N, 0.0, 0.0])  # pitched 90°: the force along body x
ROOMY_NM = (10.0, 10.0, 10.0)  # a clamp none of these torques reach


def learnt(model: OffCentreTorque, force: np.ndarray, cog_m: np.ndarray, ticks: int) -> None:
    """ticks updates at gain 0.1 with the torque of a centre of gravity at cog_m: F × c."""
    torque = np.cross(force, cog_m)
    for _ in range(ticks):
        model.update(torque.tolist(), force.tolist(), 0.1)


def test_the_torque_of_a_learnt_offset_turns_with_the_force() -> None:
    """Learnt in a level hover and pitched, the offset predicts the torque at a force between
    them at once, where one constant body torque would still hold the level hover's."""
    model = OffCentreTorque(WEIGHT_N, ROOMY_NM)
    learnt(model, UP, COG_M, 300)
    np.testing.assert_allclose(model.offset_m[:2], COG_M[:2], atol=1e-9)  # across F only
    assert model.offset_m[2] == 0.0
    learnt(model, PITCHED, COG_M, 300)
    np.testing.assert_allclose(model.offset_m, COG_M, atol=1e-9)
    between = np.array([0.6, 0.0, 0.8]) * WEIGHT_N
    np.testing.assert_allclose(model.torque(between.tolist()), np.cross(between, COG_M), atol=1e-9)
    np.testing.assert_allclose(model.body_nm, 0.0, atol=1e-12)


def test_a_torque_along_the_force_is_a_body_torque() -> None:
    """A yaw torque in a level hover (the rotors' drag) cannot come from an offset: it is the
    body torque, and the offset stays at zero."""
    model = OffCentreTorque(WEIGHT_N, ROOMY_NM)
    for _ in range(300):
        model.update([0.0, 0.0, 0.05], UP.tolist(), 0.1)
    assert model.offset_m == (0.0, 0.0, 0.0)
    assert model.body_nm == pytest.approx((0.0, 0.0, 0.05))
    assert model.torque(PITCHED.tolist()) == pytest.approx((0.0, 0.0, 0.05))


def test_a_robot_the_rotors_do_not_carry_learns_no_offset() -> None:
    """Below CARRIED_FRACTION of the weight (on the floor, falling) the whole torque goes to
    the body torque."""
    model = OffCentreTorque(WEIGHT_N, ROOMY_NM)
    light = UP * (0.9 * CARRIED_FRACTION)
    torque = np.cross(UP, COG_M)  # what the offset gave a moment ago
    for _ in range(300):
        model.update(torque.tolist(), light.tolist(), 0.1)
    assert model.offset_m == (0.0, 0.0, 0.0)
    assert model.body_nm == pytest.approx(tuple(torque))


def test_reset_forgets_the_estimate() -> None:
    model = OffCentreTorque(WEIGHT_N, ROOMY_NM)
    learnt(model, UP, COG_M, 10)
    model.update([0.0, 0.0, 0.05], UP.tolist(), 0.5)
    model.reset()
    assert model.offset_m == model.body_nm == (0.0, 0.0, 0.0)
    assert model.torque(UP.tolist()) == (0.0, 0.0, 0.0)


def test_the_estimate_is_held_to_the_clamp_at_the_force_seen() -> None:
    """A residual past most_nm (a broken actuator's): the offset stops where its torque at the
    force seen reaches the clamp on one axis, and the next force's torque is no larger, as a
    clamped body torque would be; below the clamp it is not touched."""
    most_nm = (0.2, 0.3, 0.4)
    model = OffCentreTorque(WEIGHT_N, most_nm)
    learnt(model, UP, np.array([0.05, 0.0, 0.0]), 300)  # 1.5 N m about y wanted
    torque = np.cross(UP, model.offset_m)
    assert abs(torque[1]) == pytest.approx(0.3)
    assert np.all(np.abs(torque) <= np.array(most_nm) + 1e-12)
    np.testing.assert_allclose(model.offset_m, [0.3 / WEIGHT_N, 0.0, 0.0], atol=1e-12)
    unclamped = OffCentreTorque(WEIGHT_N, most_nm)
    learnt(unclamped, UP, COG_M * 0.01, 300)
    np.testing.assert_allclose(unclamped.offset_m[:2], COG_M[:2] * 0.01, atol=1e-12)
