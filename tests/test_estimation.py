"""The state estimator: accuracy against the plant's truth, robustness to bad timing and data."""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from teleopd.config import EstimationConfig, PlantConfig, RobotConfig
from teleopd.control.allocation import PdController
from teleopd.estimation import Estimator, State, _KinematicFilter
from teleopd.geometry import IDENTITY_Q, euler_to_quat, quat_conj, quat_exp, quat_log, quat_mul
from teleopd.sim.plant import Plant

ROBOT = RobotConfig()
CONFIG = EstimationConfig()
MOCAP_HZ = 240.0


def test_quaternion_exp_and_log_are_inverse_and_match_axis_angle() -> None:
    rotation = np.array([0.3, -0.2, 0.9])
    angle = float(np.linalg.norm(rotation))
    q = quat_exp(rotation)
    np.testing.assert_allclose(q[0], math.cos(angle / 2))
    np.testing.assert_allclose(q[1:], math.sin(angle / 2) * rotation / angle)
    np.testing.assert_allclose(quat_log(q), rotation, atol=1e-12)
    np.testing.assert_allclose(quat_log(-q), rotation, atol=1e-12)
    np.testing.assert_allclose(quat_log(quat_exp(np.array([1e-14, 0.0, 0.0]))), [1e-14, 0, 0])


def _rms(errors: list[np.ndarray]) -> float:
    """Root mean square of the norms of error vectors."""
    return float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))


def _fly(with_imu: bool, seed: int = 11) -> tuple[dict[str, float], Estimator]:
    """PD flight along a moving target, estimator fed as the daemon would; RMSE vs truth.

    Mocap at 240 Hz with 0–1 ms sampling jitter (on the 1 ms physics grid), 2–8 ms delivery
    delay (so some samples arrive out of order), 5 % dropped and 3 % delivered twice; IMU rates
    at 200 Hz, 1–3 ms late; control ticks at 100 Hz fly the PD on the estimate. Errors are taken
    at every tick after 1 s.
    """
    options = PlantConfig(
        mocap_position_noise_m=0.0005, mocap_attitude_noise_rad=0.003, imu_rate_noise_rad_s=0.02
    )
    plant, pd, estimator = Plant(ROBOT, options, seed=seed), PdController(ROBOT), Estimator()
    rng = np.random.default_rng(seed)
    plant.reset(np.array([0.0, 0.0, 1.0]), IDENTITY_Q)
    seconds = 5.0
    events: list[tuple[float, str]] = [(k / 100.0 + 0.01, "tick") for k in range(500)]
    events += [(k / MOCAP_HZ + rng.uniform(0.0, 0.001), "mocap") for k in range(1200)]
    if with_imu:
        events += [(k / 200.0 + 0.0003, "imu") for k in range(1000)]
    events.sort()
    inbox: list[tuple[float, int, str, float, np.ndarray, np.ndarray]] = []
    errors: dict[str, list[np.ndarray]] = {"p": [], "v": [], "q": [], "omega": []}
    for n, (t, kind) in enumerate(events):
        while inbox and inbox[0][0] <= t:
            _, _, stream, t_sample, a, b = heapq.heappop(inbox)
            (estimator.on_mocap if stream == "mocap" else estimator.on_imu)(t_sample, a, b)
        plant.step_until(t)
        if kind == "mocap" and rng.uniform() > 0.05:
            p, q = plant.mocap_pose(t)
            for copy in range(2 if rng.uniform() < 0.03 else 1):
                delay = rng.uniform(0.002, 0.008) + copy * 0.001
                heapq.heappush(inbox, (plant.time + delay, n, "mocap", plant.time, p, q))
        elif kind == "imu":
            q, omega = plant.imu()
            heapq.heappush(
                inbox, (plant.time + rng.uniform(0.001, 0.003), n, "imu", plant.time, q, omega)
            )
        elif kind == "tick":
            now, truth = plant.time, plant.state()
            s = estimator.predict(now)
            target_p = np.array([0.5 * math.sin(1.5 * now), 0.5 * math.cos(1.5 * now), 1.0])
            target_q = euler_to_quat(0.3 * math.sin(2 * now), 0.3 * math.cos(1.7 * now), now / 5)
            out = pd.command(s.p, s.v, s.q, s.omega, target_p, target_q)
            plant.apply(out.thrust, out.servo, now)
            if now > 1.0 and now < seconds:
                assert s.valid
                errors["p"].append(s.p - truth.p)
                errors["v"].append(s.v - truth.v)
                errors["q"].append(quat_log(quat_mul(quat_conj(truth.q), s.q)))
                errors["omega"].append(s.omega - truth.omega)
    return {key: _rms(value) for key, value in errors.items()}, estimator


# Thresholds. Differencing 0.5 mm mocap noise at 240 Hz would give √2·0.0005·240 = 0.17 m/s of
# velocity noise per axis, and 0.003 rad of attitude noise 1.0 rad/s of rate noise: the filter
# must be an order of magnitude better (v < 0.025 m/s, ω < 0.1 rad/s from mocap alone; measured
# 0.013 and 0.058). With IMU rates (0.02 rad/s per axis, 0.035 rad/s as a 3-vector) the fused
# rate must beat the raw IMU: < 0.03 rad/s (measured 0.018). Position and attitude must beat the
# raw mocap noise as 3-vectors, √3·0.5 mm = 0.87 mm and √3·0.003 = 0.0052 rad: < 0.7 mm and
# < 0.004 rad (measured 0.46 mm and 0.0026 rad; 0.0011 rad with the IMU).


def test_mocap_only_tracks_velocity_and_rates() -> None:
    rmse, estimator = _fly(with_imu=False)
    assert rmse["p"] < 0.0007
    assert rmse["v"] < 0.025
    assert rmse["q"] < 0.004
    assert rmse["omega"] < 0.1
    assert estimator.stats.imu_used == 0
    assert estimator.stats.duplicates > 0 and estimator.stats.out_of_order > 0


def test_imu_rates_improve_the_rate_estimate() -> None:
    rmse, estimator = _fly(with_imu=True)
    assert rmse["p"] < 0.0007
    assert rmse["v"] < 0.025
    assert rmse["q"] < 0.002
    assert rmse["omega"] < 0.03
    assert estimator.stats.imu_used > 700


def test_constant_body_rate_is_recovered_from_mocap_attitudes() -> None:
    omega = np.array([0.4, -0.7, 1.1])
    estimator = Estimator()
    for k in range(480):
        t = k / MOCAP_HZ
        estimator.on_mocap(t, np.zeros(3), quat_exp(omega * t))
    s = estimator.predict(2.0)
    np.testing.assert_allclose(s.omega, omega, atol=1e-3)
    np.testing.assert_allclose(
        quat_log(quat_mul(quat_conj(quat_exp(2.0 * omega)), s.q)), 0, atol=1e-4
    )


def _hold_still(
    estimator: Estimator, seconds: float, offset: np.ndarray | None = None, start: float = 0.0
) -> list[State]:
    """Feed noisy mocap of a robot at rest at the origin; the estimates after every sample."""
    rng = np.random.default_rng(4)
    out = []
    for k in range(int(seconds * MOCAP_HZ)):
        t = start + k / MOCAP_HZ
        p = rng.normal(0.0, 0.0005, 3) + (0.0 if offset is None else offset)
        estimator.on_mocap(t, p, IDENTITY_Q)
        out.append(estimator.predict(t))
    return out


def test_a_single_outlier_is_ignored() -> None:
    # Ignoring it must leave exactly what a dropped sample leaves (kinematic propagation composes).
    clean, messy = Estimator(), Estimator()
    for estimator in (clean, messy):
        _hold_still(estimator, 1.0)
    assert not messy.on_mocap(1.0, np.array([1.0, 0.0, 0.0]), IDENTITY_Q)
    assert messy.stats.outliers == 1
    later = 1.0 + 1 / MOCAP_HZ
    expected, got = _hold_still(clean, 0.5, start=later), _hold_still(messy, 0.5, start=later)
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_allclose(
            np.concatenate((b.p, b.v)), np.concatenate((a.p, a.v)), atol=1e-9
        )
    assert max(float(np.linalg.norm(s.p)) for s in got) < 0.001


def test_a_five_centimetre_jump_is_followed_without_a_velocity_spike() -> None:
    estimator = Estimator()
    before = _hold_still(estimator, 1.0)
    jump = np.array([0.05, 0.0, 0.0])
    after = _hold_still(estimator, 1.0, offset=jump, start=1.0)
    states = before[-1:] + after
    dv = [float(np.linalg.norm(b.v - a.v)) for a, b in itertools.pairwise(states)]
    # The stated bound: per update, |Δv| <= 2 max_accel Δt = 0.25 m/s (propagation + correction).
    assert max(dv) <= 2 * CONFIG.max_accel_m_s2 / MOCAP_HZ
    # In practice the jump is slewed onto at reacquire_speed_m_s with the velocity left alone.
    assert max(float(np.linalg.norm(s.v)) for s in after) < 0.1
    assert max(float(s.p[0]) for s in after) < 0.052  # no overshoot
    np.testing.assert_allclose(after[-1].p, jump, atol=0.001)
    slew_s = 0.05 / CONFIG.reacquire_speed_m_s + CONFIG.outliers_before_reacquire / MOCAP_HZ
    settled = after[int(1.2 * slew_s * MOCAP_HZ) :]
    assert max(float(np.linalg.norm(s.p - jump)) for s in settled) < 0.002
    # Invalid from the outlier that makes it a run until n samples agreed with the believed jump.
    n = CONFIG.outliers_before_reacquire
    assert [k for k, s in enumerate(after) if not s.valid] == list(range(n - 1, 2 * n))
    assert (estimator.stats.reacquired, estimator.stats.restarts) == (1, 0)


def test_an_attitude_jump_moves_the_rates_by_no_more_than_physics_allows() -> None:
    estimator = Estimator()
    jumped = quat_exp(np.array([0.0, 0.0, math.radians(5.0)]))
    states = []
    for k in range(480):
        t = k / MOCAP_HZ
        estimator.on_mocap(t, np.zeros(3), IDENTITY_Q if t < 1.0 else jumped)
        states.append(estimator.predict(t))
    d_omega = [float(np.linalg.norm(b.omega - a.omega)) for a, b in itertools.pairwise(states)]
    assert max(d_omega[240:]) <= 2 * CONFIG.max_angular_accel_rad_s2 / MOCAP_HZ
    assert max(float(np.linalg.norm(s.omega)) for s in states[240:]) < 0.6
    np.testing.assert_allclose(quat_log(states[-1].q), [0, 0, math.radians(5.0)], atol=1e-3)


def _snapshot(estimator: Estimator, now: float) -> np.ndarray:
    """The estimate at now as one vector, for exact comparisons."""
    s = estimator.predict(now)
    return np.concatenate((s.p, s.v, s.q, s.omega))


def test_out_of_order_duplicate_and_invalid_samples_are_counted_and_ignored() -> None:
    clean, messy = Estimator(), Estimator()
    for estimator in (clean, messy):
        _hold_still(estimator, 0.5)
    t = 0.5
    p, q = np.array([0.001, 0.0, 0.0]), IDENTITY_Q
    for estimator in (clean, messy):
        assert estimator.on_mocap(t, p, q)
        assert estimator.on_imu(t + 0.001, q, np.zeros(3))
    assert not messy.on_mocap(t, p + 0.5, q)  # duplicate timestamp
    assert not messy.on_mocap(t - 0.1, p - 0.5, q)  # out of order
    assert not messy.on_imu(t + 0.001, q, np.ones(3))  # duplicate
    assert not messy.on_imu(t - 0.05, q, np.ones(3))  # out of order
    assert not messy.on_mocap(t + 0.002, np.array([math.nan, 0.0, 0.0]), q)
    assert not messy.on_mocap(t + 0.002, p, np.array([1.0, 0.1, 0.0, 0.0]))  # not unit
    assert not messy.on_imu(t + 0.002, q, np.array([0.0, math.inf, 0.0]))
    assert not messy.on_mocap(t + 0.002, p, np.array([math.nan, 0.0, 0.0, 0.0]))
    assert not messy.on_mocap(math.inf, p, q)
    assert not messy.on_imu(math.nan, q, np.zeros(3))
    np.testing.assert_array_equal(_snapshot(messy, t + 0.01), _snapshot(clean, t + 0.01))
    stats = messy.stats
    assert (stats.duplicates, stats.out_of_order, stats.invalid) == (2, 2, 6)


def test_predict_before_any_pose_is_invalid_and_finite() -> None:
    s = Estimator().predict(3.0)
    assert not s.valid
    assert all(np.all(np.isfinite(x)) for x in (s.p, s.v, s.q, s.omega))


def test_imu_alone_does_not_start_the_estimate() -> None:
    estimator = Estimator()
    assert not estimator.on_imu(0.0, IDENTITY_Q, np.zeros(3))
    assert not estimator.predict(0.0).valid


def test_stale_estimate_is_invalid_and_extrapolation_is_capped() -> None:
    estimator = Estimator()
    for k in range(240):
        t = k / MOCAP_HZ
        estimator.on_mocap(t, np.array([0.5 * t, 0.0, 1.0]), IDENTITY_Q)  # 0.5 m/s along x
    last = 239 / MOCAP_HZ
    fresh = estimator.predict(last + 0.05)
    assert fresh.valid and fresh.age_s == pytest.approx(0.05)
    assert fresh.p[0] == pytest.approx(0.5 * (last + 0.05), abs=1e-4)
    stale = estimator.predict(last + 1.0)
    assert not stale.valid
    assert stale.p[0] == pytest.approx(0.5 * (last + CONFIG.max_extrapolation_s), abs=1e-4)


def _moving_at_0_1_m_s(stamp: Callable[[float], float], until: float = 4.0) -> Estimator:
    """Mocap at 120 Hz of a robot moving along x at 0.1 m/s, stamped stamp(t); the estimator.

    Errors are checked from 3.15 s on: back within 5 cm and 0.05 m/s of the truth.
    """
    estimator = Estimator()
    errors = []
    for k in range(1, round(until * 120)):
        t = k / 120.0
        estimator.on_mocap(stamp(t), np.array([0.1 * t, 0.0, 1.0]), IDENTITY_Q)
        state = estimator.predict(max(stamp(t), t))
        if t > 3.15:
            errors.append((abs(state.p[0] - 0.1 * t), abs(state.v[0] - 0.1)))
    worst = np.max(errors, axis=0)
    assert worst[0] < 0.05 and worst[1] < 0.05, worst
    return estimator


def test_samples_with_compressed_times_are_recovered_from() -> None:
    # Frames of 2.0-2.15 s read late, stamped on receipt 0.1 ms apart from 2.15 s: the first
    # says the robot stopped for 150 ms, the rest that it then moved at 10 m/s. The filter used
    # to slew onto the data with the wrong rates kept, and ran away (31 m after 9 s).
    estimator = _moving_at_0_1_m_s(lambda t: 2.15 + 0.01 * (t - 2.0) if 2.0 < t <= 2.15 else t)
    assert estimator.stats.outliers > 0 and estimator.stats.reacquired > 0


def test_a_single_frame_stamped_late_is_recovered_from() -> None:
    # The smallest trigger of the above: one frame stamped 150 ms late (the 17 after it then
    # look older, and are ignored), so again "stopped for 150 ms", then at 0.1 m/s again.
    stamp = {241: 2.15 + 0.01 / 120}
    estimator = _moving_at_0_1_m_s(lambda t: stamp.get(round(t * 120), t))
    assert (estimator.stats.out_of_order, estimator.stats.reacquired) == (17, 1)


def test_a_burst_of_late_frames_is_recovered_from_within_0_3_s() -> None:
    # The frames of 0.1 s at 1 m/s delivered together, stamped on receipt 0.1 ms apart.
    rng = np.random.default_rng(1)
    estimator, speed, worst = Estimator(), 1.0, 0.0
    for k in range(480):
        t = k / MOCAP_HZ
        if k == 240:
            for j in range(100):
                taken = t - 0.1 + 0.1 * j / 100
                p = np.array([speed * taken, 0.0, 1.0]) + rng.normal(0.0, 0.0005, 3)
                estimator.on_mocap(t + j * 1e-4, p, IDENTITY_Q)
        elif k < 240 or k > 243:
            p = np.array([speed * t, 0.0, 1.0]) + rng.normal(0.0, 0.0005, 3)
            estimator.on_mocap(t, p, IDENTITY_Q)
            s = estimator.predict(t)
            if t > 1.3:
                assert s.valid
                worst = max(worst, float(np.linalg.norm(s.v - [speed, 0.0, 0.0])))
    assert worst < 0.03


def test_an_estimate_a_run_of_samples_disagrees_with_is_invalid_until_one_agrees() -> None:
    estimator = Estimator()
    _hold_still(estimator, 1.0)
    n, last = CONFIG.outliers_before_reacquire, 239 / MOCAP_HZ
    for k in range(1, n + 1):
        t = last + k / MOCAP_HZ
        assert not estimator.on_mocap(t, np.array([0.05, 0.0, 0.0]), IDENTITY_Q)
        s = estimator.predict(t)
        assert s.valid == (k < n)  # a shorter run may be spikes; this one is not
        assert s.age_s == pytest.approx(k / MOCAP_HZ)  # to the newest sample it agreed with
    t = last + (n + 1) / MOCAP_HZ
    assert estimator.on_mocap(t, np.zeros(3), IDENTITY_Q)
    assert estimator.predict(t).valid
    assert estimator.stats.outliers == n and estimator.stats.reacquired == 0


@pytest.mark.parametrize(("speed", "spin"), [(3.0, 0.0), (0.0, 5.0)], ids=["moving", "spinning"])
def test_data_the_rates_cannot_follow_restarts_the_filter(speed: float, spin: float) -> None:
    # At rest, then data moving at 3 m/s (or spinning at 5 rad/s) at once, e.g. a swapped rigid
    # body: more than the robot's acceleration allows. Believed as a jump after a run of
    # outliers, it does not explain the next sample either, which restarts the filter on it.
    # Invalid from the run's last outlier until the restarted filter has agreed as many times.
    estimator, n, last = Estimator(), CONFIG.outliers_before_reacquire, 239 / MOCAP_HZ
    _hold_still(estimator, 1.0)

    def truth(k: int) -> tuple[np.ndarray, np.ndarray]:
        """Position and attitude k samples after the robot was last at rest."""
        return np.array([speed * k / MOCAP_HZ, 0.0, 0.0]), quat_exp(
            np.array([0.0, 0.0, spin * k / MOCAP_HZ])
        )

    states, outliers, restarts = [], [], []
    for k in range(1, 120):
        estimator.on_mocap(last + k / MOCAP_HZ, *truth(k))
        states.append(estimator.predict(last + k / MOCAP_HZ))
        outliers.append(estimator.stats.outliers)
        restarts.append(estimator.stats.restarts)
    assert (outliers[-1], estimator.stats.reacquired, restarts[-1]) == (n, 1, 1)
    run, restart = outliers.index(n), restarts.index(1)
    assert [i for i, s in enumerate(states) if not s.valid] == list(range(run, restart + n))
    p, q = truth(restart + 1)  # states[i] follows sample k = i + 1
    restarted = np.concatenate((states[restart].p, states[restart].q))
    np.testing.assert_allclose(restarted, [*p, *q], atol=1e-4)  # on the sample (or kept at rest)
    for i, omega_tol in ((restart + n, 0.5), (len(states) - 1, 0.001)):  # valid again, and later
        p, q = truth(i + 1)
        s = states[i]
        np.testing.assert_allclose(s.p, p, atol=0.001)
        np.testing.assert_allclose(s.v, [speed, 0, 0], atol=0.05)
        np.testing.assert_allclose(quat_log(quat_mul(quat_conj(q), s.q)), 0, atol=0.002)
        np.testing.assert_allclose(s.omega, [0, 0, spin], atol=omega_tol)


def test_an_outlier_after_a_dropout_restarts_the_filter_at_once() -> None:
    # No sample for longer than max_extrapolation_s, then one beyond even the widened gate:
    # nothing to slew from, so no run of outliers is waited for.
    estimator, n = Estimator(), CONFIG.outliers_before_reacquire
    _hold_still(estimator, 1.0)
    t = 1.0 + CONFIG.max_extrapolation_s + 0.05
    assert not estimator.predict(t).valid  # stale
    p = np.array([2.0, 0.0, 1.0])
    assert estimator.on_mocap(t, p, IDENTITY_Q)
    s = estimator.predict(t)
    np.testing.assert_allclose(np.concatenate((s.p, s.v)), [*p, 0, 0, 0])
    assert (estimator.stats.outliers, estimator.stats.restarts) == (0, 1)
    valid = [s.valid]
    for k in range(1, n + 1):
        estimator.on_mocap(t + k / MOCAP_HZ, p, IDENTITY_Q)
        valid.append(estimator.predict(t + k / MOCAP_HZ).valid)
    assert valid == [False] * n + [True]  # restarting until n samples agreed


@st.composite
def _bunched_stamps(draw: st.DrawFn) -> list[float]:
    """Stamps of 3 s of samples at 240 Hz, with up to three runs of frames (in the first 2 s)
    read late together and stamped on receipt: increasing, bunched, never before taken."""
    stamps = [k / MOCAP_HZ for k in range(720)]
    for _ in range(draw(st.integers(0, 3))):
        length = draw(st.integers(2, 40))
        end = draw(st.integers(length, 480))
        spacing = draw(st.floats(1e-7, 1.0 / (MOCAP_HZ * length)))
        received = stamps[end]
        for j, k in enumerate(range(end - length + 1, end + 1)):
            stamps[k] = max(stamps[k], received + j * spacing)
    assume(all(b > a for a, b in itertools.pairwise(stamps)))
    return stamps


def _smooth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth flight (under 1 m/s², 0.5 rad/s): position, velocity and attitude at t."""
    p = np.array([0.3 * math.sin(1.5 * t), 0.2 * math.cos(t), 1.0 + 0.1 * math.sin(2 * t)])
    v = np.array([0.45 * math.cos(1.5 * t), -0.2 * math.sin(t), 0.2 * math.cos(2 * t)])
    return p, v, euler_to_quat(0.2 * math.sin(t), 0.1 * math.cos(2 * t), 0.5 * t)


@pytest.mark.fuzz
@settings(max_examples=40, deadline=None)
@given(_bunched_stamps(), st.integers(0, 2**32 - 1))
def test_bunched_stamps_of_a_smooth_flight_end_near_the_truth(
    stamps: list[float], seed: int
) -> None:
    # One second after the last run, whatever the runs did, the estimate tracks again.
    rng = np.random.default_rng(seed)
    estimator = Estimator()
    for k, stamp in enumerate(stamps):
        p, _, q = _smooth(k / MOCAP_HZ)
        estimator.on_mocap(stamp, p + rng.normal(0.0, 0.0005, 3), q)
    p, v, q = _smooth(stamps[-1])
    s = estimator.predict(stamps[-1])
    assert s.valid
    assert float(np.linalg.norm(s.p - p)) < 0.002
    assert float(np.linalg.norm(s.v - v)) < 0.04
    assert float(np.linalg.norm(quat_log(quat_mul(quat_conj(q), s.q)))) < 0.002


def _matrix(cov: tuple[float, ...]) -> np.ndarray:
    """The filter's six covariance floats as the symmetric 3x3 matrix."""
    a, b, c, e, f, i = cov
    return np.array([[a, b, c], [b, e, f], [c, f, i]])


@given(
    st.floats(1e-4, 0.05),
    st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9),
    st.lists(st.floats(-0.01, 0.01), min_size=3, max_size=3),
)
def test_the_filter_algebra_is_the_kalman_filters(
    dt: float, factor: list[float], innovation: list[float]
) -> None:
    """The propagation and update written out on floats equal the matrix forms: x <- F x,
    P <- F P F' + Q, then for a value measurement g = P[:, 0] / s, x <- x + g (innovation)',
    P <- P - g P[0, :] (no rate limit on probation)."""
    kf = _KinematicFilter(2.0, 1e9, 1.0, 1e9, 3, (0.01, 0.5), 0.5)
    m = np.array(factor).reshape(3, 3)
    p0 = m @ m.T + 1e-3 * np.eye(3)
    kf.cov = (p0[0, 0], p0[0, 1], p0[0, 2], p0[1, 1], p0[1, 2], p0[2, 2])
    x0 = np.array(factor).reshape(3, 3)
    kf.value, kf.rate, kf.rate2 = (list(row) for row in x0.tolist())
    transition = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    powers = np.array([[5, 4, 3], [4, 3, 2], [3, 2, 1]])
    noise = 2.0 * dt**powers / np.array([[20.0, 8.0, 6.0], [8.0, 3.0, 2.0], [6.0, 2.0, 1.0]])
    kf.propagate(dt)
    x1, p1 = transition @ x0, transition @ p0 @ transition.T + noise
    np.testing.assert_allclose([kf.value, kf.rate, kf.rate2], x1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(_matrix(kf.cov), p1, rtol=1e-12, atol=1e-15)
    assert kf.update_value(innovation, 0.3, dt) == "fused"
    s = p1[0, 0] + 0.3
    gain = p1[:, 0] / s
    x2 = x1 + np.outer(gain, innovation)
    np.testing.assert_allclose([kf.value, kf.rate, kf.rate2], x2, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(_matrix(kf.cov), p1 - np.outer(gain, p1[0]), rtol=1e-12, atol=1e-15)
