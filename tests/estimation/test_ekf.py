"""The relative EKF (seed 001 Eq. 2-6): model, Jacobians, update, robustness."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from swarmd.bench import NumpyRelativeEKF
from swarmd.estimation.ekf import EkfConfig, RelativeEKF, wrap_angle
from swarmd.estimation.events import (
    Covariance3,
    DistanceRejected,
    PoseUpdated,
    RejectReason,
    RelativeInputs,
)
from swarmd.sim.drones import DroneConfig, DroneSwarm, InitializationManoeuvre

U = RelativeInputs(0.4, -0.3, 0.2, -0.5, 0.7, -0.1)
NO_GATE = EkfConfig(gate_sigma=None)


def state_after(x: float, y: float, yaw: float, u: RelativeInputs, dt: float) -> np.ndarray:
    ekf = RelativeEKF(2, 0.0, x=x, y=y, yaw=yaw)
    ekf.predict(u, dt)
    return np.array([ekf.x, ekf.y, ekf.yaw])


def matrix(cov: Covariance3) -> np.ndarray:
    return np.array(cov.matrix())


def test_prediction_follows_true_relative_kinematics() -> None:
    """Eq. (2) against two rigid bodies in a world frame, by finite differences of the truth."""
    # World poses and velocities (m, rad, m/s, rad/s) of i and j.
    pi, yi, vi, ri = np.array([0.3, -0.2]), 0.4, np.array([0.5, 0.1]), 0.3
    pj, yj, vj, rj = np.array([2.0, 1.5]), -0.7, np.array([-0.2, 0.6]), -0.2

    def rot(a: float) -> np.ndarray:
        return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    def relative(t: float) -> np.ndarray:
        p = rot(-(yi + ri * t)) @ ((pj + vj * t) - (pi + vi * t))
        return np.array([p[0], p[1], (yj + rj * t) - (yi + ri * t)])

    h = 1e-6
    truth_rate = (relative(h) - relative(0.0)) / h
    own_i, own_j = rot(-yi) @ vi, rot(-yj) @ vj  # what each drone's odometry reports
    u = RelativeInputs(own_i[0], own_i[1], ri, own_j[0], own_j[1], rj)
    x0 = relative(0.0)
    model_rate = (state_after(*x0, u, h) - x0) / h
    assert model_rate == pytest.approx(truth_rate, abs=1e-5)


def test_covariance_prediction_uses_the_finite_difference_jacobians() -> None:
    """P' = A P A^T + (q_step / dt) B Q B^T, A and B from finite differences of the step."""
    cfg = EkfConfig()
    x0, dt, eps = np.array([1.3, -0.8, 0.6]), 0.01, 1e-6
    step0 = state_after(*x0, U, dt)
    a = np.empty((3, 3))
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = eps
        a[:, k] = (state_after(*(x0 + dx), U, dt) - step0) / eps
    b = np.empty((3, 6))
    for k in range(6):
        du = list(U)
        du[k] += eps
        b[:, k] = (state_after(*x0, RelativeInputs(*du), dt) - step0) / eps
    p = np.array([[2.0, 0.3, -0.1], [0.3, 1.5, 0.2], [-0.1, 0.2, 0.4]])
    qv2, qr2 = cfg.q_velocity**2, cfg.q_yaw_rate**2
    q = np.diag([qv2, qv2, qr2, qv2, qv2, qr2])
    expected = a @ p @ a.T + (cfg.q_step_s / dt) * (b @ q @ b.T)
    cov = Covariance3(p[0, 0], p[0, 1], p[0, 2], p[1, 1], p[1, 2], p[2, 2])
    ekf = RelativeEKF(2, 0.0, cfg, x=x0[0], y=x0[1], yaw=x0[2], cov=cov)
    ekf.predict(U, dt)
    assert matrix(ekf.covariance) == pytest.approx(expected, rel=1e-5, abs=1e-9)


def test_paper_noise_at_the_paper_step_and_the_same_noise_per_second_at_any_rate() -> None:
    """At dt = 0.01 s the added noise is the paper's B Q B^T; six 10 ms steps equal one 60 ms."""
    still = RelativeInputs(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    cfg = EkfConfig()
    fine = RelativeEKF(2, 0.0, cfg, x=1.0, y=2.0)
    for k in range(1, 7):
        fine.predict(still, 0.01 * k)
    coarse = RelativeEKF(2, 0.0, cfg, x=1.0, y=2.0)
    coarse.predict(still, 0.06)
    assert matrix(fine.covariance) == pytest.approx(matrix(coarse.covariance), rel=1e-12)
    one = RelativeEKF(2, 0.0, cfg, x=1.0, y=2.0)
    one.predict(still, 0.01)
    added = matrix(one.covariance) - np.diag(cfg.p0)
    dt, qv2, qr2 = 0.01, 0.25**2, 0.4**2
    # J Q J^T with J = df/dU at x = 1, y = 2, yaw = 0 (Eq. 3's B = dt J).
    paper = dt**2 * np.array(
        [[2 * qv2 + 4 * qr2, -2 * qr2, -2 * qr2], [-2 * qr2, 2 * qv2 + qr2, qr2],
         [-2 * qr2, qr2, 2 * qr2]]
    )  # fmt: skip
    assert added == pytest.approx(paper, rel=1e-9)


def test_update_matches_textbook_form_and_finite_difference_h() -> None:
    """One update equals Eq. (6) with H from finite differences of Eq. (4), Joseph form."""
    x, y, yaw, hi, hj = 1.7, -2.2, 0.3, 1.0, 1.4
    p = np.array([[0.9, 0.2, 0.05], [0.2, 1.1, -0.03], [0.05, -0.03, 0.08]])

    def dist(s: np.ndarray) -> float:
        return math.sqrt(s[0] ** 2 + s[1] ** 2 + (hj - hi) ** 2)

    s0 = np.array([x, y, yaw])
    h = np.array([[(dist(s0 + d) - dist(s0)) / 1e-7 for d in np.eye(3) * 1e-7]])
    r = 0.1**2
    k = p @ h.T / (h @ p @ h.T + r)
    measured = dist(s0) + 0.25
    want_state = s0 + k[:, 0] * (measured - dist(s0))
    g = np.eye(3) - k @ h
    want_p = g @ p @ g.T + r * (k @ k.T)
    cov = Covariance3(p[0, 0], p[0, 1], p[0, 2], p[1, 1], p[1, 2], p[2, 2])
    ekf = RelativeEKF(5, 0.0, NO_GATE, x=x, y=y, yaw=yaw, cov=cov)
    out = ekf.update(measured, hi, hj, 0.0)
    assert isinstance(out, PoseUpdated)
    assert out.innovation_m == pytest.approx(0.25)
    assert out.pose.peer == 5
    assert [out.pose.x, out.pose.y, out.pose.yaw] == pytest.approx(list(want_state), rel=1e-6)
    assert matrix(out.pose.cov) == pytest.approx(want_p, rel=1e-5, abs=1e-12)


def test_same_estimates_as_the_numpy_textbook_filter_over_a_long_run() -> None:
    rng = random.Random(4)
    fast = RelativeEKF(2, 0.0, NO_GATE, x=2.0, y=1.0)
    ref = NumpyRelativeEKF(NO_GATE, 0.0, x=2.0, y=1.0)
    t = 0.0
    for _ in range(500):
        t += rng.choice((0.01, 0.06, 0.13))  # 0.13 s is split in steps of max_step_s
        u = RelativeInputs(*(rng.uniform(-1, 1) for _ in range(6)))
        fast.predict(u, t)
        ref.predict(u, t)
        d = rng.uniform(1.5, 3.0)
        fast.update(d, 1.0, 1.2, t)
        ref.update(d, 1.0, 1.2)
    assert [fast.x, fast.y] == pytest.approx(list(ref.state[:2]), abs=1e-9)
    assert wrap_angle(fast.yaw - float(ref.state[2])) == pytest.approx(0.0, abs=1e-9)
    assert matrix(fast.covariance) == pytest.approx(ref.P, rel=1e-7, abs=1e-12)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_noise_free_filter_converges_to_truth_under_the_initialization_manoeuvre(
    seed: int,
) -> None:
    """Zero initial estimate, exact odometry and distances, both drones flying Eq. (10)."""
    rng = random.Random(seed)
    truth0 = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-1, 1))
    start = {1: (0.0, 0.0, 1.0, 0.0), 2: (truth0[0], truth0[1], 1.3, truth0[2])}
    exact = DroneConfig(velocity_noise_m_s=0.0, yaw_rate_noise_rad_s=0.0)
    pilots = {a: InitializationManoeuvre(random.Random(seed * 10 + a), phase_s=0.7 * a)
              for a in (1, 2)}  # fmt: skip
    swarm = DroneSwarm(start, random.Random(seed), exact, pilots)
    ekf = RelativeEKF(2, 0.0)
    for k in range(1, 6001):  # 60 s at 100 Hz
        t = 0.01 * k
        oi, oj = swarm.odometry(1, t - 0.01), swarm.odometry(2, t - 0.01)
        ekf.predict(RelativeInputs(oi.vx, oi.vy, oi.yaw_rate, oj.vx, oj.vy, oj.yaw_rate), t)
        d = math.dist(swarm.position(1, t), swarm.position(2, t))
        ekf.update(d, 1.0, 1.3, t)
    x, y, yaw = swarm.relative(1, 2, 60.0)
    assert math.hypot(ekf.x - x, ekf.y - y) < 0.05
    assert abs(wrap_angle(ekf.yaw - yaw)) < 0.05


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    r_distance=st.sampled_from([1e-4, 0.1, 3.0]),
    p0=st.sampled_from([(1e-6, 1e-6, 1e-6), (10.0, 10.0, 0.1), (1e4, 1e4, 10.0)]),
)
# Eigenvalues 1e16 apart: the Joseph form alone left P a rounding error indefinite.
@example(seed=2627918456, r_distance=1e-4, p0=(1e4, 1e4, 10.0))
def test_covariance_stays_symmetric_positive_definite(
    seed: int, r_distance: float, p0: tuple[float, float, float]
) -> None:
    """Long runs with wild inputs, gaps, outliers and near-zero ranges."""
    rng = random.Random(seed)
    ekf = RelativeEKF(2, 0.0, EkfConfig(r_distance=r_distance, p0=p0), x=1.0, y=-1.0)
    t = 0.0
    for i in range(2000):
        t += rng.choice((0.001, 0.01, 0.06, 0.5))
        u = RelativeInputs(*(rng.uniform(-3, 3) for _ in range(6)))
        ekf.predict(u, t)
        d = rng.choice((rng.uniform(0.0, 0.05), rng.uniform(0.5, 5.0), rng.uniform(10, 90)))
        ekf.update(d, 1.0, rng.choice((1.0, 1.5)), t)
        if i % 20:
            continue
        p = matrix(ekf.covariance)
        assert np.all(np.isfinite(p))
        assert p == pytest.approx(p.T, abs=0)
        assert np.linalg.eigvalsh(p).min() > 0.0
    assert math.isfinite(ekf.x) and math.isfinite(ekf.y) and -math.pi < ekf.yaw <= math.pi


def test_outliers_are_gated_but_never_more_than_max_rejections_in_a_row() -> None:
    cfg = EkfConfig(gate_sigma=5.0, max_rejections=3)
    cov = Covariance3(0.01, 0.0, 0.0, 0.01, 0.0, 0.01)
    ekf = RelativeEKF(2, 0.0, cfg, x=3.0, y=0.0, cov=cov)
    assert isinstance(ekf.update(3.05, 1.0, 1.0, 0.0), PoseUpdated)
    outcomes = [ekf.update(6.0, 1.0, 1.0, 0.0) for _ in range(4)]
    for out in outcomes[:3]:
        assert isinstance(out, DistanceRejected)
        assert out.reason is RejectReason.GATED
        assert out.innovation_m == pytest.approx(6.0 - 3.05, abs=0.05)
    assert isinstance(outcomes[3], PoseUpdated)  # the truth may have moved: fused at last
    assert ekf.x > 3.5


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.1, 1e6])
def test_implausible_distances_are_rejected_without_changing_the_estimate(bad: float) -> None:
    ekf = RelativeEKF(2, 0.0, x=1.0, y=1.0)
    before = ekf.pose()
    out = ekf.update(bad, 1.0, 1.0, 0.0)
    assert isinstance(out, DistanceRejected) and out.reason is RejectReason.IMPLAUSIBLE
    assert ekf.pose() == before


@pytest.mark.parametrize("peer_height", [1.0, 3.0])
def test_no_update_while_the_neighbour_is_predicted_and_measured_straight_above(
    peer_height: float,
) -> None:
    """The paper's zero initial estimate: H is zero or undefined, the distance is skipped.

    The distance (2.05 m, 0 or 2 m of height difference) does not clearly put the
    neighbour elsewhere at 2 m above, so nothing moves; level, after max_rejections (5)
    in a row, the sixth re-seeds the estimate.
    """
    ekf = RelativeEKF(2, 0.0)
    out = ekf.update(2.05, 1.0, peer_height, 0.0)
    assert isinstance(out, DistanceRejected) and out.reason is RejectReason.DEGENERATE
    if peer_height == 1.0:
        outs = [ekf.update(2.05, 1.0, peer_height, 0.0) for _ in range(5)]
        assert all(isinstance(o, DistanceRejected) for o in outs)
        assert [o.reseeded for o in (out, *outs)] == [False] * 5 + [True]  # type: ignore[union-attr]
        assert (ekf.x, ekf.y) == (2.05, 0.0)
        return
    assert not out.reseeded and (ekf.x, ekf.y) == (0.0, 0.0)
    ekf.predict(U, 0.01)  # 1 cm of relative motion: still almost straight above
    out = ekf.update(2.05, 1.0, peer_height, 0.01)
    assert isinstance(out, DistanceRejected) and out.reason is RejectReason.DEGENERATE
    assert not out.reseeded
    ekf.predict(U, 0.5)  # half a metre away: a usable direction
    assert isinstance(ekf.update(2.05, 1.0, peer_height, 0.5), PoseUpdated)


def test_an_estimate_stuck_in_the_no_gradient_cone_is_reseeded_at_the_measured_range() -> None:
    """1 m height difference, estimate 5 cm off, truth 2 m ahead, nobody moves (20 Hz, 60 s).

    Without the re-seed, all 1200 distances were rejected and the estimate stayed put;
    now the sixth in a row (after max_rejections) re-seeds it.
    """
    cov = Covariance3(0.5, 0.1, 0.02, 0.4, 0.03, 0.05)
    ekf = RelativeEKF(2, 0.0, x=0.05, y=0.0, yaw=0.2, cov=cov)
    d = math.sqrt(5.0)
    outcomes = []
    for k in range(1, 1201):
        ekf.predict(RelativeInputs(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 0.05 * k)
        outcomes.append(ekf.update(d, 0.5, 1.5, 0.05 * k))
    stuck = outcomes[:6]
    assert all(isinstance(o, DistanceRejected) and o.reason is RejectReason.DEGENERATE
               for o in stuck)  # fmt: skip
    assert [o.reseeded for o in stuck] == [False] * 5 + [True]  # type: ignore[union-attr]
    assert stuck[5].innovation_m == pytest.approx(d - math.hypot(0.05, 1.0))
    assert all(isinstance(o, PoseUpdated) for o in outcomes[6:])
    assert (ekf.x, ekf.y) == pytest.approx((2.0, 0.0), abs=1e-9)
    # Right after the re-seed: the horizontal covariance is P0's, yaw's is kept.
    again = RelativeEKF(2, 0.0, EkfConfig(max_rejections=0), x=0.0, y=-0.03, yaw=0.2, cov=cov)
    out = again.update(d, 0.5, 1.5, 0.0)
    assert isinstance(out, DistanceRejected) and out.reseeded
    assert (again.x, again.y) == pytest.approx((0.0, -2.0))  # along the estimate's bearing
    p0 = EkfConfig().p0
    assert again.covariance == (p0[0], 0.0, 0.0, p0[1], 0.0, 0.05)
    assert again.yaw == 0.2


def test_predicted_range_is_kept_while_yawing_at_any_predict_rate() -> None:
    """Own yaw 1 or 2 rad/s for 3 s, a hovering neighbour 2 m away: |p| stays 2 m.

    Explicit Euler grew it to 2.156 m (1 rad/s, 20 Hz) and 3.602 m (2 rad/s, one 3 s call).
    """
    for r in (1.0, 2.0):
        u = RelativeInputs(0.0, 0.0, r, 0.0, 0.0, 0.0)
        for hz in (100, 20, 10, 1 / 3):
            ekf = RelativeEKF(2, 0.0, x=2.0, y=0.0)
            for k in range(1, int(3 * hz) + 1):
                ekf.predict(u, k / hz)
            assert ekf.t == pytest.approx(3.0)
            assert math.hypot(ekf.x, ekf.y) == pytest.approx(2.0, abs=1e-12)
            assert math.atan2(ekf.y, ekf.x) == pytest.approx(wrap_angle(-3.0 * r), abs=1e-9)


def test_prediction_is_the_exact_solution_of_the_kinematics_with_held_inputs() -> None:
    """Two rigid bodies with constant body-frame velocities and yaw rates, over 2 s."""
    yi, ri, bi = 0.4, 0.7, np.array([0.5, 0.1])
    yj, rj, bj = -0.7, -1.1, np.array([-0.2, 0.6])

    def rot(a: float) -> np.ndarray:
        return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    def world(p0: np.ndarray, yaw: float, r: float, b: np.ndarray, t: float) -> np.ndarray:
        # integral of R(yaw + r s) b ds
        m = np.array(
            [[math.sin(r * t), math.cos(r * t) - 1], [1 - math.cos(r * t), math.sin(r * t)]]
        )
        return p0 + rot(yaw) @ (m / r) @ b

    pi0, pj0, t = np.array([0.3, -0.2]), np.array([2.0, 1.5]), 2.0
    rel0 = rot(-yi) @ (pj0 - pi0)
    rel = rot(-(yi + ri * t)) @ (world(pj0, yj, rj, bj, t) - world(pi0, yi, ri, bi, t))
    u = RelativeInputs(bi[0], bi[1], ri, bj[0], bj[1], rj)
    got = state_after(rel0[0], rel0[1], yj - yi, u, t)
    assert got[:2] == pytest.approx(rel, abs=1e-12)
    assert got[2] == pytest.approx(wrap_angle(yj - yi + (rj - ri) * t), abs=1e-12)


@pytest.mark.parametrize("dt", [0.01, 0.1])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_transition_jacobian_is_the_finite_difference_of_the_step(dt: float, seed: int) -> None:
    """A of P' = A P A^T + dt q_step J Q J^T against central differences of the step.

    Large yaw rates (up to 3 rad/s) so that a first-order A would be visibly off.
    """
    rng = random.Random(seed)
    cfg = EkfConfig()
    u = RelativeInputs(*(rng.uniform(-3, 3) for _ in range(6)))
    x0 = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(-3, 3)])
    eps = 1e-6
    a = np.empty((3, 3))
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = eps
        a[:, k] = (state_after(*(x0 + dx), u, dt) - state_after(*(x0 - dx), u, dt)) / (2 * eps)
    x, y, yaw = x0
    c, s = math.cos(yaw), math.sin(yaw)
    j = np.array([[-1.0, 0.0, y, c, -s, 0.0], [0.0, -1.0, -x, s, c, 0.0],
                  [0.0, 0.0, -1.0, 0.0, 0.0, 1.0]])  # fmt: skip
    qv2, qr2 = cfg.q_velocity**2, cfg.q_yaw_rate**2
    q = np.diag([qv2, qv2, qr2, qv2, qv2, qr2])
    p = np.array([[2.0, 0.3, -0.1], [0.3, 1.5, 0.2], [-0.1, 0.2, 0.4]])
    expected = a @ p @ a.T + dt * cfg.q_step_s * (j @ q @ j.T)
    cov = Covariance3(p[0, 0], p[0, 1], p[0, 2], p[1, 1], p[1, 2], p[2, 2])
    ekf = RelativeEKF(2, 0.0, cfg, x=x, y=y, yaw=yaw, cov=cov)
    ekf.predict(u, dt)
    assert matrix(ekf.covariance) == pytest.approx(expected, rel=1e-7, abs=1e-9)


def test_a_gap_beyond_max_gap_reinitialises_instead_of_integrating() -> None:
    """A 1e6 s gap took 19 s of steps and ended in NaN; now it is a fresh P0 at once."""
    u = RelativeInputs(0.0, 0.0, 0.5, 0.3, 0.0, 0.0)
    cfg = EkfConfig(max_gap_s=5.0)
    cov = Covariance3(0.01, 0.0, 0.0, 0.01, 0.0, 0.01)
    ekf = RelativeEKF(2, 0.0, cfg, x=2.0, y=0.5, yaw=0.3, cov=cov)
    assert ekf.predict(u, 5.0) is True  # up to the limit: integrated
    moved = (ekf.x, ekf.y, ekf.yaw)
    assert moved != (2.0, 0.5, 0.3)
    for gap in (5.01, 1e6):
        assert ekf.predict(u, ekf.t + gap) is False
        assert (ekf.x, ekf.y, ekf.yaw) == moved  # not integrated
        assert ekf.covariance == (10.0, 0.0, 0.0, 10.0, 0.0, 0.1)
        assert ekf.is_finite()
    assert ekf.t == pytest.approx(5.0 + 5.01 + 1e6)


def test_time_never_goes_backwards_and_extrapolation_leaves_the_filter_alone() -> None:
    ekf = RelativeEKF(2, 10.0, x=1.0, y=0.0)
    ekf.predict(U, 9.0)  # earlier: nothing happens
    assert ekf.t == 10.0 and ekf.x == 1.0
    before = ekf.pose()
    ahead = ekf.extrapolate(U, 11.0)
    assert ekf.pose() == before
    ekf.predict(U, 11.0)
    assert ahead == ekf.pose()
    # A time that is not a number would integrate forever (inf) or poison the state (nan).
    for bad in (math.inf, math.nan):
        with pytest.raises(ValueError, match="finite"):
            ekf.predict(U, bad)
    assert ekf.pose() == ahead


def test_wrap_angle() -> None:
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-7.0) == pytest.approx(-7.0 + 2 * math.pi)
    assert wrap_angle(0.3) == 0.3


@pytest.mark.parametrize(
    "kwargs",
    [{"q_velocity": 0.0}, {"r_distance": -1.0}, {"p0": (1.0, 1.0)}, {"p0": (1.0, 0.0, 1.0)},
     {"gate_sigma": 0.0}, {"max_rejections": -1}, {"max_step_s": math.nan},
     {"min_gradient": 0.0}, {"min_gradient": 1.0}, {"max_gap_s": 0.0}, {"max_gap_s": math.inf}],
)  # fmt: skip
def test_bad_config_is_refused(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        EkfConfig(**kwargs)  # type: ignore[arg-type]
