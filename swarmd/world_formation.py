"""Formation flight in the zenoh world, on the estimates the followers' own nodes publish.

With ``[drones] then = "formation"`` the leader (``formation_leader``) flies the
random flight after the initialization manoeuvre, and every other drone holds a
place in the leader's frame with :class:`~swarmd.sim.drones.FormationKeeping`
(seed 001 Eq. 12-13, the simulator's pilot). What a follower flies on is what
its own ``swarmd run`` node publishes on ``swarmd/<swarm>/<follower>/relpose``:
that node's EKF estimate of the leader. The loop closes through the real
daemon: estimates → commands → drone motion → distances and odometry →
estimates; nothing of the world's truth reaches a pilot.

:class:`FormationLink` is the pure part: it takes the relpose payloads (bytes,
validated with :class:`~swarmd.api.RelposePayload`; a bad one is counted by
reason and dropped) and the odometry records the world publishes, and gives
each follower's pilot a :class:`~swarmd.sim.drones.RelativeSource`:

* ``pose(leader, now)``: the latest estimate of the leader, extrapolated from
  its time to ``now`` with seed 001 Eq. (2) (:meth:`RelativeEKF.extrapolate`),
  both drones' velocities and yaw rates held at their latest odometry records,
  which is what the follower's node itself integrates between distances. None
  (so the pilot hovers) before the node has fused a distance with the leader
  (``updated`` null: the estimate is still the filter's zero start) and when the
  estimate is older than ``formation_max_age_s``.
* ``peer_state(leader)``: the leader's latest odometry record as the world
  published it. That is what the leader's node shares in its state block (its
  odometry averaged since its previous message, and the world sends one record
  per 50 ms while a node sends a message every few tens of ms), so it is what
  the follower's node holds as the leader's state; a relpose payload does not
  carry the leader's velocity.

Time. The drones fly on the world's clock (:meth:`World.now`, seconds since
the world started); a relpose ``t`` is the publisher's Unix time. A sample is
placed on the world's axis by its age at arrival, ``t_world = now - (wall -
t)``, with ``now`` and ``wall`` read together when it arrives; a sample that
claims to be from the future (another host's clock ahead) counts as new on
arrival. Nodes on other hosts need clocks synchronised well within
``formation_max_age_s``, or their followers hover.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Iterable, Mapping
from typing import Any, Final

from pydantic import ValidationError

from swarmd.api import PREFIX, FormationFollower, FormationStats, RelposePayload, key
from swarmd.backends.medium_wire import OdometryRecord
from swarmd.config import DronesSection
from swarmd.estimation.ekf import RelativeEKF
from swarmd.estimation.events import Covariance3, RelativeInputs, RelativePose
from swarmd.mac.message import SenderState
from swarmd.sim.drones import DroneSwarm, FormationKeeping

__all__ = ["FormationLink", "LeaderEstimate", "subscribe_relpose", "take_off_places"]

#: What became of the followers' relpose samples (``FormationStats.relpose``).
_COUNTERS: Final = (
    "received",  # samples on a follower's relpose key
    "used",  # an estimate of the leader kept
    "unfused",  # the leader tracked, but no distance fused into its estimate yet
    "no-leader",  # the follower's node does not track the leader (yet)
    "out-of-order",  # older than the estimate already kept
    "bad-json",
    "invalid",  # JSON that is not a relpose payload
    "node-mismatch",  # its node field is not the address in its key
    "non-finite",
)


def take_off_places(
    start: Mapping[int, tuple[float, float, float, float]], leader: int
) -> dict[int, tuple[float, float]]:
    """Each follower's take-off place in the leader's horizontal frame: hold the initial formation.

    ``start[addr] = (x, y, z, yaw)`` in the world frame.
    """
    lx, ly, _, lyaw = start[leader]
    c, s = math.cos(lyaw), math.sin(lyaw)
    places = {}
    for addr, (x, y, _, _) in start.items():
        if addr != leader:
            dx, dy = x - lx, y - ly
            places[addr] = (c * dx + s * dy, -s * dx + c * dy)
    return places


class LeaderEstimate:
    """One follower's view of the leader: a :class:`~swarmd.sim.drones.RelativeSource`."""

    __slots__ = ("_link", "follower")

    def __init__(self, link: FormationLink, follower: int) -> None:
        self._link = link
        self.follower = follower

    def pose(self, peer: int, now: float | None = None) -> RelativePose | None:
        """The leader's estimate extrapolated to ``now``; None if missing or stale."""
        link = self._link
        return link.estimate(self.follower, now) if peer == link.leader else None

    def peer_state(self, peer: int) -> SenderState | None:
        """The leader's latest odometry, as its node shares it (the module doc)."""
        link = self._link
        return link.odometry_of(peer) if peer == link.leader else None


class FormationLink:
    """The followers' estimates of the leader, from their nodes' relpose (pure; no I/O)."""

    def __init__(
        self,
        leader: int,
        places: Mapping[int, tuple[float, float]],
        *,
        since_s: float = 0.0,
        gain: float = 1.0,
        max_speed_m_s: float = 1.0,
        max_age_s: float = 1.0,
    ) -> None:
        if leader in places:
            raise ValueError(f"the leader {leader} cannot have a place of its own")
        if not (max_age_s > 0.0 and gain > 0.0 and max_speed_m_s > 0.0):
            raise ValueError("gain, max_speed_m_s and max_age_s must be positive")
        self.leader = leader
        self.places = dict(sorted(places.items()))
        self.since_s = since_s
        self.gain = gain
        self.max_speed_m_s = max_speed_m_s
        self.max_age_s = max_age_s
        #: Latest estimate of the leader per follower, as a filter at its time (world axis).
        self._estimates: dict[int, RelativeEKF] = {}
        #: Latest odometry record per drone, as the world published it.
        self._states: dict[int, SenderState] = {}
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)

    @classmethod
    def from_config(
        cls, config: DronesSection, start: Mapping[int, tuple[float, float, float, float]]
    ) -> FormationLink:
        """The formation ``config`` asks for, over drones taking off at ``start``."""
        leader = config.formation_leader
        drones = f"{min(start)}..{max(start)}"
        if leader not in start:
            raise ValueError(f"drones.formation_leader: {leader} is not a drone ({drones})")
        for addr in config.formation_places:
            if addr not in start:
                raise ValueError(f"drones.formation_places: {addr} is not a drone ({drones})")
        places = take_off_places(start, leader) | dict(config.formation_places)
        return cls(
            leader, places, since_s=config.init_s, gain=config.formation_gain,
            max_speed_m_s=config.formation_max_speed_m_s, max_age_s=config.formation_max_age_s,
        )  # fmt: skip

    @property
    def followers(self) -> tuple[int, ...]:
        """Follower addresses, ascending."""
        return tuple(self.places)

    def source(self, follower: int) -> LeaderEstimate:
        """What ``follower``'s pilot reads."""
        if follower not in self.places:
            raise KeyError(f"{follower} is not a follower")
        return LeaderEstimate(self, follower)

    def pilot(self, follower: int) -> FormationKeeping:
        """Eq. (13) towards ``follower``'s place, on its node's estimate of the leader."""
        return FormationKeeping(
            self.source(follower), self.leader, [(0.0, self.places[follower])],
            gain=self.gain, max_speed_m_s=self.max_speed_m_s,
        )  # fmt: skip

    def estimate(self, follower: int, now: float | None = None) -> RelativePose | None:
        """``follower``'s latest estimate of the leader, extrapolated to ``now``.

        None without one, or when it is older than ``max_age_s`` at ``now``; held
        (not extrapolated) before both drones' odometry has been seen.
        """
        ekf = self._estimates.get(follower)
        if ekf is None:
            return None
        if now is None or now <= ekf.t:
            return ekf.pose()
        if now - ekf.t > self.max_age_s:
            return None
        own = self._states.get(follower)
        lead = self._states.get(self.leader)
        if own is None or lead is None:
            return ekf.pose()
        inputs = RelativeInputs(own.vx, own.vy, own.yaw_rate, lead.vx, lead.vy, lead.yaw_rate)
        return ekf.extrapolate(inputs, now)

    def odometry_of(self, addr: int) -> SenderState | None:
        """Drone ``addr``'s latest odometry record, as the world published it."""
        return self._states.get(addr)

    # -- inputs ------------------------------------------------------------------------------

    def odometry(self, records: Iterable[OdometryRecord]) -> None:
        """The odometry bundle the world just published (the drones' own measurements)."""
        for r in records:
            self._states[r.addr] = SenderState(r.vx, r.vy, r.yaw_rate, r.height)

    def relpose(self, follower: int, payload: bytes, now: float, wall: float) -> None:
        """A sample from ``follower``'s relpose key, arrived at world time ``now`` (Unix ``wall``).

        Never raises on bad input: it is counted by reason and dropped.
        """
        if follower not in self.places:
            return
        counters = self.counters
        counters["received"] += 1
        try:
            sample = RelposePayload.model_validate_json(payload)
        except ValidationError as exc:
            json_error = any(e["type"] == "json_invalid" for e in exc.errors())
            counters["bad-json" if json_error else "invalid"] += 1
            return
        if sample.node != follower:
            counters["node-mismatch"] += 1
            return
        entry = next((e for e in sample.peers if e.peer == self.leader), None)
        if entry is None:
            counters["no-leader"] += 1
            return
        if not all(map(math.isfinite, (sample.t, entry.x, entry.y, entry.yaw, *entry.cov))):
            counters["non-finite"] += 1
            return
        if entry.updated is None:
            counters["unfused"] += 1
            return
        t = now - max(0.0, wall - sample.t)
        kept = self._estimates.get(follower)
        if kept is not None and t < kept.t:
            counters["out-of-order"] += 1
            return
        self._estimates[follower] = RelativeEKF(
            self.leader, t, x=entry.x, y=entry.y, yaw=entry.yaw, cov=Covariance3(*entry.cov)
        )
        counters["used"] += 1

    # -- reading -----------------------------------------------------------------------------

    def stats(self, now: float, drones: DroneSwarm) -> FormationStats:
        """How each follower does at world time ``now``, its error from ``drones``' truth."""
        followers = []
        for f, place in self.places.items():
            ekf = self._estimates.get(f)
            age = None if ekf is None else max(0.0, now - ekf.t)
            if now < self.since_s:
                state = "initialization"
            elif age is not None and age <= self.max_age_s and self.leader in self._states:
                state = "following"
            else:
                state = "hovering"
            x, y, _ = drones.relative(self.leader, f, now)
            followers.append(FormationFollower(
                node=f, place=place, state=state, estimate_age_s=age,
                error_m=math.hypot(x - place[0], y - place[1]),
            ))  # fmt: skip
        return FormationStats(
            leader=self.leader, since_s=self.since_s, max_age_s=self.max_age_s,
            followers=followers, relpose=dict(self.counters),
        )  # fmt: skip


def subscribe_relpose(
    session: Any, swarm: str, link: FormationLink, loop: asyncio.AbstractEventLoop, t0: float
) -> Any:
    """Subscribe to the followers' relpose; each sample reaches ``link`` on the loop thread.

    ``t0`` is the world's start on the monotonic clock; arrival is stamped in the
    callback (world time and Unix time together), so a busy loop does not age samples.
    """
    call = loop.call_soon_threadsafe
    prefix = f"{PREFIX}/{swarm}/"
    monotonic = time.monotonic
    wall_clock = time.time
    followers = {str(f): f for f in link.followers}

    def on_sample(sample: Any) -> None:
        node = str(sample.key_expr)[len(prefix) :].split("/", 1)[0]
        follower = followers.get(node)
        if follower is None:  # the leader's own relpose, or not a follower
            return
        now = monotonic() - t0
        wall = wall_clock()
        with contextlib.suppress(RuntimeError):  # the loop is closed
            call(link.relpose, follower, sample.payload.to_bytes(), now, wall)

    return session.declare_subscriber(key(swarm, "*", "relpose"), on_sample)
