"""End to end: the zenoh world flies a formation on the nodes' own relative estimates.

A router, a world with four virtual drones in formation mode (``[drones] then =
"formation"``) and four ``swarmd run`` nodes with estimation run as real
processes (:func:`swarmd.daemon_formation.formation_swarm`). After the Eq. (10)
initialization manoeuvre the leader flies a random flight and the three
followers fly seed 001 Eq. (13) towards set places in the leader's frame, on the
``relpose`` their own nodes publish. The test reads the public API only: the
world's truth scores each follower against its place; the world's ``stats``
says when the formation starts and how each follower does.
``swarmd experiment daemon-formation`` is the long version.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

import pytest

from swarmd.daemon_formation import INIT_S, LEADER, PLACES, formation_swarm

ROOT = Path(__file__).resolve().parents[1]
#: Each follower's median formation error over the window must be within this, m.
BOUND_M = 0.5
#: The window is the last WINDOW_S, starting at least SETTLE_S into the formation, s.
WINDOW_S = 8.0
SETTLE_S = 8.0


def test_followers_hold_their_places_in_the_leaders_frame_on_their_nodes_estimates(
    tmp_path: Path,
) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    with formation_swarm(tmp_path, swarm="e2e-formation") as sw:
        stats = sw.stats()
        assert stats is not None
        formation = stats["formation"]
        assert formation["leader"] == LEADER and formation["since_s"] == INIT_S
        assert {f["node"]: tuple(f["place"]) for f in formation["followers"]} == PLACES
        # Seed 001 holds its formation within 0.2 m of estimation error (Fig. 14); here 50 Hz
        # ranging, estimates converged from zero in INIT_S, on a loaded shared host.
        earliest = sw.started + SETTLE_S + WINDOW_S
        deadline = time.monotonic() + max(0.0, earliest - time.time()) + 20.0
        medians: dict[int, float] = {}
        excursion = 0.0
        while time.monotonic() < deadline:
            time.sleep(1.0)
            now = time.time()
            if now < earliest:
                continue
            dead = sw.procs.dead()
            assert not dead, {name: sw.procs.stderr_tail(name) for name in dead}
            errors = sw.recorder.formation_errors(now - WINDOW_S, now)
            medians = {f: statistics.median(e) for f, e in errors.items() if len(e) >= 20}
            # Open loop (followers hovering), the error would grow with the leader's excursion.
            excursion = sw.recorder.leader_excursion(sw.started, now)
            print({f: round(m, 2) for f, m in medians.items()}, round(excursion, 2))  # with -s
            if len(medians) == len(PLACES) and max(medians.values()) <= BOUND_M:
                break
        assert len(medians) == len(PLACES), f"truth for {sorted(medians)} only"
        assert max(medians.values()) <= BOUND_M, medians
        assert excursion > 2 * BOUND_M, f"the leader moved only {excursion:.2f} m"
        stats = sw.stats()
        assert stats is not None
        schema = json.loads((ROOT / "docs" / "schemas" / "world_stats.json").read_text())
        jsonschema.validate(stats, schema)
        states = {f["node"]: f["state"] for f in stats["formation"]["followers"]}
        assert states == dict.fromkeys(PLACES, "following")
        assert stats["formation"]["relpose"]["used"] > 0
