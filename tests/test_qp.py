"""QpSolver against the osqp.OSQP wrapper it bypasses per tick: the same solves, bit for bit."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

import teleopd.control.mpc
from teleopd.config import MpcConfig, RobotConfig
from teleopd.control.airframe import Array
from teleopd.control.mpc import Mpc
from teleopd.control.qp import QpResult, QpSolver
from teleopd.geometry import quat_from_axis_angle

PITCH_90 = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)


class Twin(QpSolver):
    """A QpSolver that repeats every call on an osqp.OSQP set up alike and checks that each
    solve gives the same solution, status and iterations."""

    def __init__(self, *data: Any, **settings: float | int | bool) -> None:
        """Both solvers set up from the same data (P, q, A, l, u) and settings."""
        super().__init__(*data, **settings)
        self.wrapper = osqp.OSQP()
        self.wrapper.setup(*data, **settings)
        self.a_updates = 0
        self.statuses: list[str] = []

    def update(self, q: Array, lower: Array, upper: Array) -> None:
        """Update both."""
        super().update(q, lower, upper)
        self.wrapper.update(q=q, l=lower, u=upper)

    def update_a(self, ax: Array) -> None:
        """Update both, counting."""
        super().update_a(ax)
        self.wrapper.update(Ax=ax)
        self.a_updates += 1

    def solve(self) -> QpResult:
        """Solve both and compare."""
        ours = super().solve()
        theirs = self.wrapper.solve(raise_error=False)
        np.testing.assert_array_equal(ours.x, theirs.x)
        assert (ours.status, ours.status_val, ours.iterations) == (
            theirs.info.status,
            theirs.info.status_val,
            theirs.info.iter,
        )
        self.statuses.append(ours.status)
        return ours


def test_solves_the_mpc_qp_as_the_osqp_wrapper_does(monkeypatch: pytest.MonkeyPatch) -> None:
    # A 1 m step and a 90 degree pitch from hover, the second half of the ticks prepared ahead:
    # q, l and u change every tick, A's values at every relinearization (in step or prepare).
    monkeypatch.setattr(teleopd.control.mpc, "QpSolver", Twin)
    mpc = Mpc(RobotConfig(), MpcConfig(time_budget_ms=1000.0))
    twin = mpc._solver
    assert isinstance(twin, Twin)
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.0]))
    target_p = np.array([1.0, 0.0, 1.0])
    relinearized_in_step = 0
    for tick in range(60):
        now = tick * 0.01
        result = mpc.step(x, target_p, PITCH_90, now)
        relinearized_in_step += result.relinearized
        u = np.concatenate((result.thrust, result.servo_cmd))
        for _ in range(10):
            x = mpc.model.step(x, u, 1e-3)
        if tick >= 30:
            mpc.prepare(x, target_p, PITCH_90, now + 0.01)
    assert len(twin.statuses) == 60 and set(twin.statuses) == {"solved"}
    assert relinearized_in_step > 5 and twin.a_updates > relinearized_in_step + 5


def small_qp() -> tuple[sp.csc_matrix, Array, sp.csc_matrix, Array, Array]:
    """A two-variable QP with one equality, one box and one free row (infinite bounds)."""
    p = sp.csc_matrix(np.diag([4.0, 2.0]))
    a = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    return p, np.ones(2), a, np.array([1.0, 0.0, -np.inf]), np.array([1.0, 0.7, np.inf])


def test_a_solution_stays_as_it_was_after_the_next_solve() -> None:
    solver = QpSolver(*small_qp(), verbose=False)
    first = solver.solve()
    kept = first.x.copy()
    solver.update(np.array([3.0, -1.0]), np.array([-1.0, -1.0, -1.0]), np.ones(3))
    assert not np.array_equal(solver.solve().x, kept)
    np.testing.assert_array_equal(first.x, kept)


def test_infinite_bounds_are_clipped_as_the_wrapper_clips_them() -> None:
    # x0 + x1 = 1, x0 >= 2, x1 >= 0: given the infinite upper bounds unclipped, OSQP runs to
    # max_iter instead of finding the problem infeasible.
    p, q, a, lower, upper = small_qp()
    solver = QpSolver(p, q, a, lower, upper, verbose=False)
    solver.update(q, np.array([1.0, 2.0, 0.0]), np.array([1.0, np.inf, np.inf]))
    assert solver.solve().status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE


def test_strided_vectors_are_read_as_they_are() -> None:
    # The binding would read a strided view's memory as if contiguous.
    p, q, a, lower, upper = small_qp()
    strided, packed = QpSolver(p, q, a, lower, upper), QpSolver(p, q, a, lower, upper)
    store = np.array([[3.0, 9.0], [-1.0, 9.0]])
    strided.update(store[:, 0], lower, upper)
    packed.update(np.array([3.0, -1.0]), lower, upper)
    np.testing.assert_array_equal(strided.solve().x, packed.solve().x)


def test_refused_data_raises() -> None:
    p, q, a, lower, upper = small_qp()
    solver = QpSolver(p, q, a, lower, upper, verbose=False)
    with pytest.raises(osqp.OSQPException):
        solver.update(q, upper + 1.0, upper)  # lower above upper
    with pytest.raises(osqp.OSQPException):
        solver.update_a(a.data[:-1])  # one value short
    with pytest.raises(ValueError):
        solver.update(np.ones(3), lower, upper)


def test_a_solve_its_time_limit_stopped_is_reported_so_even_where_osqp_says_solved() -> None:
    # min x'x over the box [-1, 1]^2 from the solution itself: a limit no solve can keep stops
    # the first iteration, and OSQP, re-checking that iterate after its loop, says "solved".
    args = (sp.csc_matrix(np.eye(2)), np.zeros(2), sp.csc_matrix(np.eye(2)), -np.ones(2))
    settings: dict[str, Any] = {"verbose": False, "time_limit": 1e-9}
    wrapper = osqp.OSQP()
    wrapper.setup(*args, np.ones(2), **settings)
    cut = wrapper.solve(raise_error=False)
    assert cut.info.status == "solved"  # OSQP's own report of the cut solve
    result = QpSolver(*args, np.ones(2), **settings).solve()
    assert result.status == "run time limit reached"
    assert result.status_val == osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED
    relaxed = QpSolver(*args, np.ones(2), verbose=False).solve()  # no limit: OSQP's status
    assert relaxed.status == "solved"
