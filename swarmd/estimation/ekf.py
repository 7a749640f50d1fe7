"""The relative EKF of seed 001 §V-A: where one neighbour is, from distances and shared odometry.

State ``X_ij = [x_ij, y_ij, psi_ij]``: the neighbour's position and yaw in our
horizontal frame (z vertical). Inputs ``U_ij = [v_i, r_i, v_j, r_j]``: both
robots' horizontal velocities (each in its own horizontal frame) and yaw rates.
Measurements: the UWB distance and both heights.

* Prediction, Eq. (2)-(3): ``dX/dt = f(X, U)`` with
  ``f = [R(psi) v_j - v_i - S r_i p; r_j - r_i]`` and ``P = A P A^T + B Q B^T``,
  ``A`` and ``B = dt df/dU`` the Jacobians of the discrete model.
* Update, Eq. (4)-(6): ``z = sqrt(x^2 + y^2 + (h_j - h_i)^2)``,
  ``H = [x/z, y/z, 0]``, scalar Kalman gain.

Choices the paper leaves open, and why:

* **Process noise per unit time.** With ``B = dt df/dU`` the noise added per step
  grows as dt^2, so the same Q means less noise per second at a faster predict
  rate. The paper tuned Q at dt = 0.01 s (§VI-A); here the noise added over a
  prediction of length dt is ``dt * q_step_s * J Q J^T`` (``J = df/dU``), which is
  exactly the paper's ``B Q B^T`` at dt = ``q_step_s`` and the same noise per
  second at any other call rate (the daemon predicts whenever odometry or a
  message arrives, not on a fixed tick).
* **Exact discretisation.** The paper's ``X += f dt`` (explicit Euler) turns the
  rotation term ``-S r_i p`` into a stretch: |p| grows by sqrt(1 + (r_i dt)^2) a
  step while we yaw (2 m became 2.16 m after 3 s at 1 rad/s, predicting at 20 Hz).
  With the inputs held over a step the kinematics have a closed-form solution,
  a rotation by ``-r_i dt`` of the position plus both displacements, and that is
  what a step applies; ``A`` is its exact Jacobian. Long predictions are still
  split into steps of at most ``max_step_s`` so that the added noise follows the state.
* **Long gaps.** A prediction over more than ``max_gap_s`` re-initialises the
  filter (P0 around its last estimate) instead of integrating: held inputs say
  nothing about that long, and a gap of days would take millions of steps.
* **Covariance update** in Joseph form, ``(I - KH) P (I - KH)^T + K R K^T``,
  keeping only the six distinct entries: symmetric by construction, and positive
  semi-definite up to rounding for any gain.
* **No gradient.** While the predicted neighbour is almost straight above or
  below us (at the start, the paper's zero estimate), ``H`` is near zero and a
  linearised update overshoots; such distances are rejected (``min_gradient``,
  ``degenerate``). Nothing moves an estimate out of that cone while the pair
  hovers, so after ``max_rejections`` of them in a row, when the distance clearly
  says the neighbour is outside it, the estimate is re-seeded at the distance's
  horizontal radius along its bearing (+x from zero) with the horizontal
  covariance back at P0 (``reseeded``).
* **Outliers.** The paper median-filters raw UWB distances before the EKF
  (§VII-A). Here the filter gates on the normalised innovation instead:
  a distance whose innovation exceeds ``gate_sigma`` standard deviations of its
  predicted spread is rejected, but never more than ``max_rejections`` in a row,
  so a filter that has become over-confident and wrong re-converges instead of
  locking the truth out. Non-finite, negative or implausibly long distances are
  always rejected.

Plain floats, not numpy: one predict + update is a few microseconds in CPython
(``swarmd bench ekf``, docs/benchmarks.md); numpy's per-call overhead for 3×3
matrices is several times that.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Final

from swarmd.estimation.events import (
    Covariance3,
    DistanceRejected,
    PoseUpdated,
    RejectReason,
    RelativeInputs,
    RelativePose,
)

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """``a`` wrapped to (-pi, pi]."""
    if -_PI < a <= _PI:
        return a
    a = math.fmod(a + _PI, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - _PI


def _rotation_integral(w: float, dt: float) -> tuple[float, float]:
    """``(sin(w dt) / w, (1 - cos(w dt)) / w)``: ``integral_0^dt R(w s) ds = [[a, -b], [b, a]]``.

    Without cancellation (``1 - cos`` as ``2 sin^2``), and its limit (dt, w dt^2 / 2)
    at small angles.
    """
    phi = w * dt
    if -1e-6 < phi < 1e-6:
        return dt * (1.0 - phi * phi / 6.0), 0.5 * phi * dt
    half = math.sin(0.5 * phi)
    return math.sin(phi) / w, 2.0 * half * half / w


@dataclass(frozen=True, slots=True)
class EkfConfig:
    """Filter parameters; the defaults are seed 001 §VI-A's."""

    #: Velocity input noise, m/s (Q's q_v).
    q_velocity: float = 0.25
    #: Yaw-rate input noise, rad/s (Q's q_r).
    q_yaw_rate: float = 0.4
    #: Distance noise, m (R = r_d^2).
    r_distance: float = 0.1
    #: Initial variances of x (m^2), y (m^2) and yaw (rad^2): P0 = diag(10, 10, 0.1).
    p0: tuple[float, float, float] = (10.0, 10.0, 0.1)
    #: The prediction step Q is defined at (the paper's dt), s.
    q_step_s: float = 0.01
    #: Longer predictions are integrated in steps of at most this, s (the state is exact
    #: at any step; the steps let the added noise follow the state).
    max_step_s: float = 0.1
    #: A prediction over a longer gap than this re-initialises the filter (P0, same
    #: estimate) instead of integrating: held inputs are no model of that long, s.
    max_gap_s: float = 5.0
    #: Innovation gate in standard deviations; None disables gating.
    gate_sigma: float | None = 5.0
    #: After this many gated distances in a row, the next one is fused regardless.
    max_rejections: int = 5
    #: Distances beyond this are rejected as implausible, m.
    max_distance_m: float = 100.0
    #: A distance is skipped while the predicted neighbour is almost straight above or
    #: below (|H| = horizontal / full range below this): the gradient is near zero or
    #: undefined there (the paper's zero initial estimate) and its gain would overshoot.
    min_gradient: float = 0.1

    def __post_init__(self) -> None:
        positive = {
            "q_velocity": self.q_velocity,
            "q_yaw_rate": self.q_yaw_rate,
            "r_distance": self.r_distance,
            "q_step_s": self.q_step_s,
            "max_step_s": self.max_step_s,
            "max_gap_s": self.max_gap_s,
            "max_distance_m": self.max_distance_m,
        }
        for name, value in positive.items():
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if len(self.p0) != 3 or not all(v > 0.0 and math.isfinite(v) for v in self.p0):
            raise ValueError(f"p0 must be three positive variances, got {self.p0!r}")
        if self.gate_sigma is not None and not self.gate_sigma > 0.0:
            raise ValueError(f"gate_sigma must be positive or None, got {self.gate_sigma!r}")
        if not 0.0 < self.min_gradient < 1.0:
            raise ValueError(f"min_gradient must be in (0, 1), got {self.min_gradient!r}")
        if self.max_rejections < 0:
            raise ValueError(f"max_rejections must be >= 0, got {self.max_rejections!r}")


class RelativeEKF:
    """The relative EKF of one neighbour (seed 001 Eq. 2-6).

    Driven by :meth:`predict` (inputs held since the last call, up to ``now``) and
    :meth:`update` (a distance and both heights at ``now``); :meth:`pose` reads
    the estimate. Times are the caller's clock in seconds; a ``now`` earlier than
    the filter's time is taken as the filter's time (no retrodiction).
    """

    __slots__ = (
        "_gate2",
        "_max_gap",
        "_max_rejections",
        "_max_step",
        "_min_gradient2",
        "_noise_scale",
        "_qr2",
        "_qv2",
        "_r2",
        "_rejections",
        "_stuck",
        "config",
        "p00",
        "p01",
        "p02",
        "p11",
        "p12",
        "p22",
        "peer",
        "t",
        "x",
        "y",
        "yaw",
    )

    def __init__(
        self,
        peer: int,
        now: float,
        config: EkfConfig | None = None,
        *,
        x: float = 0.0,
        y: float = 0.0,
        yaw: float = 0.0,
        cov: Covariance3 | None = None,
    ) -> None:
        """A filter at ``(x, y, yaw)`` (the paper starts at zero), with P0 unless ``cov``."""
        self.config = cfg = config or EkfConfig()
        self.peer = peer
        self.t = now
        self.x = x
        self.y = y
        self.yaw = wrap_angle(yaw)
        if cov is None:
            cov = Covariance3(cfg.p0[0], 0.0, 0.0, cfg.p0[1], 0.0, cfg.p0[2])
        self.p00, self.p01, self.p02, self.p11, self.p12, self.p22 = cov
        self._qv2 = cfg.q_velocity**2
        self._qr2 = cfg.q_yaw_rate**2
        self._r2 = cfg.r_distance**2
        self._noise_scale = cfg.q_step_s
        self._max_step = cfg.max_step_s
        self._max_gap = cfg.max_gap_s
        self._gate2 = math.inf if cfg.gate_sigma is None else cfg.gate_sigma**2
        self._max_rejections = cfg.max_rejections
        self._min_gradient2 = cfg.min_gradient**2
        self._rejections = 0
        #: Degenerate distances in a row.
        self._stuck = 0

    # -- reading -----------------------------------------------------------------------------

    @property
    def covariance(self) -> Covariance3:
        return Covariance3(self.p00, self.p01, self.p02, self.p11, self.p12, self.p22)

    def pose(self) -> RelativePose:
        """The estimate at the filter's time."""
        return RelativePose(
            self.t,
            self.peer,
            self.x,
            self.y,
            self.yaw,
            Covariance3(self.p00, self.p01, self.p02, self.p11, self.p12, self.p22),
        )

    def extrapolate(self, inputs: RelativeInputs, now: float) -> RelativePose:
        """The estimate predicted to ``now`` with ``inputs``, leaving the filter unchanged.

        For a control loop that runs between the filter's updates.
        """
        ahead = copy.copy(self)
        ahead.predict(inputs, now)
        return ahead.pose()

    # -- prediction --------------------------------------------------------------------------

    def predict(self, inputs: RelativeInputs, now: float) -> bool:
        """Integrate Eq. (2)-(3) from the filter's time to ``now`` with ``inputs`` held.

        False, and the filter re-initialised at ``now`` with P0 around its last
        estimate (see :meth:`reinitialise`), when the gap is beyond ``max_gap_s``:
        integrating it would cost O(gap) steps and end far off, or overflow.
        """
        if not math.isfinite(now):
            raise ValueError(f"now must be finite, got {now!r}")
        remaining = now - self.t
        if not remaining > 0.0:
            return True
        if remaining > self._max_gap:
            self.reinitialise(now)
            return False
        self.t = now
        max_step = self._max_step
        while remaining > max_step:
            self._step(inputs, max_step)
            remaining -= max_step
        self._step(inputs, remaining)
        return True

    def reinitialise(
        self,
        now: float,
        *,
        x: float | None = None,
        y: float | None = None,
        yaw: float | None = None,
    ) -> None:
        """Start over at ``now`` with P0: at the given pose, or the current estimate's parts."""
        p0 = self.config.p0
        self.t = now
        self.x = self.x if x is None else x
        self.y = self.y if y is None else y
        self.yaw = self.yaw if yaw is None else wrap_angle(yaw)
        self.p00, self.p01, self.p02, self.p11, self.p12, self.p22 = (
            p0[0], 0.0, 0.0, p0[1], 0.0, p0[2])  # fmt: skip
        self._rejections = 0
        self._stuck = 0

    def is_finite(self) -> bool:
        """State and covariance are all finite (one sum: NaN and inf propagate through it).

        Also False when they are so large that the sum overflows: no less broken.
        """
        return math.isfinite(
            self.x + self.y + self.yaw + self.p00 + self.p01 + self.p02 + self.p11 + self.p12
            + self.p22
        )  # fmt: skip

    def _step(self, inputs: RelativeInputs, dt: float) -> None:
        """One step of the exact solution of Eq. (2) with the inputs held over ``dt``.

        With ``M(w) = integral_0^dt R(w s) ds`` (a scaled rotation):
        ``p' = R(-r_i dt) (p + R(psi) M(r_j) v_j - M(r_i) v_i)``, ``psi' = psi + (r_j - r_i) dt``.
        Explicit Euler would grow |p| by a factor sqrt(1 + (r_i dt)^2) per step while
        we yaw; this keeps it, at any step length. ``A`` is this map's Jacobian.
        """
        vix, viy, ri, vjx, vjy, rj = inputs
        x, y = self.x, self.y
        c = math.cos(self.yaw)
        s = math.sin(self.yaw)
        sj, kj = _rotation_integral(rj, dt)
        si, ki = _rotation_integral(ri, dt)
        # w = R(psi) M(r_j) v_j: the neighbour's displacement, in our frame at the step's start.
        mx = sj * vjx - kj * vjy
        my = kj * vjx + sj * vjy
        wx = c * mx - s * my
        wy = s * mx + c * my
        # R(-r_i dt) = [[ca, sa], [-sa, ca]].
        phi = ri * dt
        ca = math.cos(phi)
        sa = math.sin(phi)
        # A = [[ca, sa, b], [-sa, ca, d], [0, 0, 1]], [b, d] = R(-r_i dt) [-wy, wx].
        b = sa * wx - ca * wy
        d = ca * wx + sa * wy
        p00, p01, p02, p11, p12, p22 = self.p00, self.p01, self.p02, self.p11, self.p12, self.p22
        # A P, rows 0 and 1 (row 2 is P's row 2).
        r00 = ca * p00 + sa * p01 + b * p02
        r01 = ca * p01 + sa * p11 + b * p12
        r02 = ca * p02 + sa * p12 + b * p22
        r10 = -sa * p00 + ca * p01 + d * p02
        r11 = -sa * p01 + ca * p11 + d * p12
        r12 = -sa * p02 + ca * p12 + d * p22
        # + B Q B^T per unit time: dt * q_step * J Q J^T, J = df/dU.
        k = dt * self._noise_scale
        qv2 = self._qv2
        kqr = k * self._qr2
        self.p00 = ca * r00 + sa * r01 + b * r02 + k * 2.0 * qv2 + kqr * y * y
        self.p01 = -sa * r00 + ca * r01 + d * r02 - kqr * x * y
        self.p02 = r02 - kqr * y
        self.p11 = -sa * r10 + ca * r11 + d * r12 + k * 2.0 * qv2 + kqr * x * x
        self.p12 = r12 + kqr * x
        self.p22 = p22 + 2.0 * kqr
        # Our own displacement M(r_i) v_i, in our frame at the step's start.
        px = x + wx - (si * vix - ki * viy)
        py = y + wy - (ki * vix + si * viy)
        self.x = ca * px + sa * py
        self.y = ca * py - sa * px
        yaw = self.yaw + (rj - ri) * dt
        self.yaw = yaw if -_PI < yaw <= _PI else wrap_angle(yaw)

    # -- update ------------------------------------------------------------------------------

    def update(
        self, distance_m: float, own_height_m: float, peer_height_m: float, now: float
    ) -> PoseUpdated | DistanceRejected:
        """Fuse one distance (Eq. 4-6) measured at ``now``.

        Call :meth:`predict` up to ``now`` first; a ``now`` later than the filter's
        time only moves the time (as if nobody moved).
        """
        if now > self.t:
            self.t = now
        t = self.t
        if not (0.0 <= distance_m <= self.config.max_distance_m):  # also catches NaN
            return DistanceRejected(t, self.peer, RejectReason.IMPLAUSIBLE)
        x, y = self.x, self.y
        dh = peer_height_m - own_height_m
        z = math.sqrt(x * x + y * y + dh * dh)
        innovation = distance_m - z
        horizontal2 = x * x + y * y
        if (
            horizontal2 < self._min_gradient2 * z * z
            or horizontal2 == 0.0
            or not math.isfinite(innovation)
        ):
            if not math.isfinite(innovation):
                return DistanceRejected(t, self.peer, RejectReason.DEGENERATE)
            return self._degenerate(distance_m, dh, horizontal2, innovation)
        h0 = x / z
        h1 = y / z
        p00, p01, p02, p11, p12, p22 = self.p00, self.p01, self.p02, self.p11, self.p12, self.p22
        # u = P H^T, S = H P H^T + R.
        u0 = p00 * h0 + p01 * h1
        u1 = p01 * h0 + p11 * h1
        u2 = p02 * h0 + p12 * h1
        spread = h0 * u0 + h1 * u1 + self._r2
        if (
            innovation * innovation > self._gate2 * spread
            and self._rejections < self._max_rejections
        ):
            self._rejections += 1
            self._stuck = 0
            return DistanceRejected(t, self.peer, RejectReason.GATED, innovation)
        self._rejections = 0
        self._stuck = 0
        k0 = u0 / spread
        k1 = u1 / spread
        k2 = u2 / spread
        self.x = x + k0 * innovation
        self.y = y + k1 * innovation
        self.yaw = wrap_angle(self.yaw + k2 * innovation)
        # Joseph form with G = I - K H (H's third entry is zero): T = G P, P' = T G^T + R K K^T.
        g00 = 1.0 - k0 * h0
        g01 = -k0 * h1
        g10 = -k1 * h0
        g11 = 1.0 - k1 * h1
        g20 = -k2 * h0
        g21 = -k2 * h1
        t00 = g00 * p00 + g01 * p01
        t01 = g00 * p01 + g01 * p11
        t02 = g00 * p02 + g01 * p12
        t10 = g10 * p00 + g11 * p01
        t11 = g10 * p01 + g11 * p11
        t12 = g10 * p02 + g11 * p12
        t20 = g20 * p00 + g21 * p01 + p02
        t21 = g20 * p01 + g21 * p11 + p12
        t22 = g20 * p02 + g21 * p12 + p22
        r2 = self._r2
        c00 = t00 * g00 + t01 * g01 + r2 * k0 * k0
        c01 = t00 * g10 + t01 * g11 + r2 * k0 * k1
        c02 = t00 * g20 + t01 * g21 + t02 + r2 * k0 * k2
        c11 = t10 * g10 + t11 * g11 + r2 * k1 * k1
        c12 = t10 * g20 + t11 * g21 + t12 + r2 * k1 * k2
        c22 = t20 * g20 + t21 * g21 + t22 + r2 * k2 * k2
        c00, c11, c22 = _loaded_diagonal(c00, c01, c02, c11, c12, c22)
        self.p00, self.p01, self.p02, self.p11, self.p12, self.p22 = c00, c01, c02, c11, c12, c22
        cov = Covariance3(c00, c01, c02, c11, c12, c22)
        return PoseUpdated(RelativePose(t, self.peer, self.x, self.y, self.yaw, cov), innovation)

    def _degenerate(
        self, distance_m: float, dh: float, horizontal2: float, innovation: float
    ) -> DistanceRejected:
        """No gradient at the estimate; re-seed it if it is stuck and the distance says far off.

        Inside the cone nothing moves the estimate out while the pair hovers, so
        every distance would be rejected for good. After ``max_rejections`` of them
        in a row (a moving pair leaves the cone by itself within a few steps, with
        the information the filter has gathered), when the distance clearly puts
        the neighbour outside the cone (``rho = sqrt(d^2 - dh^2)`` at least twice the
        cone's radius, and ``d^2 - dh^2`` over three standard deviations of its noise,
        ``2 d r_distance``), the estimate is moved to radius ``rho`` along its bearing
        (+x if it has none) with the horizontal covariance back at P0.
        """
        rho2 = distance_m * distance_m - dh * dh
        self._stuck += 1
        reseed = (
            self._stuck > self._max_rejections
            and rho2 >= 4.0 * self._min_gradient2 * distance_m * distance_m
            and rho2 > 6.0 * distance_m * self.config.r_distance
        )
        if reseed:
            rho = math.sqrt(rho2)
            if horizontal2 > 0.0:
                h = math.sqrt(horizontal2)
                self.x, self.y = rho * self.x / h, rho * self.y / h
            else:
                self.x, self.y = rho, 0.0
            p0 = self.config.p0
            self.p00, self.p01, self.p02, self.p11, self.p12 = p0[0], 0.0, 0.0, p0[1], 0.0
            self._rejections = 0
            self._stuck = 0
        return DistanceRejected(
            self.t, self.peer, RejectReason.DEGENERATE, innovation, reseeded=reseed
        )


#: Smallest Cholesky pivot allowed, relative to the largest variance (see below).
_MIN_PIVOT: Final = 1e-12


def _loaded_diagonal(
    c00: float, c01: float, c02: float, c11: float, c12: float, c22: float
) -> tuple[float, float, float]:
    """P's diagonal, loaded just enough that P stays safely positive definite.

    The Joseph form keeps P symmetric and, in exact arithmetic, positive definite;
    in floating point a distance far more precise than the prior (P's eigenvalues
    1e16 apart) can leave it a rounding error indefinite. When a Cholesky pivot
    falls below ``_MIN_PIVOT`` of the largest variance, the diagonal is raised by
    that much (doubling until the pivots clear it): a shift of every eigenvalue by
    less than 1e-11 of the largest, nothing at ordinary conditioning.
    """
    floor = _MIN_PIVOT * max(c00, c11, c22)
    load = 0.0
    for _ in range(64):
        a, b, c = c00 + load, c11 + load, c22 + load
        if a > floor:
            s11 = b - c01 * c01 / a
            if s11 > floor:
                s12 = c12 - c01 * c02 / a
                if c - c02 * c02 / a - s12 * s12 / s11 > floor:
                    return a, b, c
        load = 2.0 * load if load else floor
    return a, b, c
