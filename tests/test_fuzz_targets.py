"""Every receive-path decoder under arbitrary bytes (the long runs: ``make fuzz``)."""

from __future__ import annotations

import io
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd import fuzz
from swarmd.fuzz import TARGETS, Target, mutate, run_mutation
from swarmd.mac.ranging import SwarmRanging


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_seeds_are_accepted_inputs(name: str) -> None:
    target = TARGETS[name]
    for seed in target.seeds():
        target.check(seed)


@pytest.mark.parametrize("name", sorted(TARGETS))
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_nothing_escapes_on_arbitrary_and_mutated_bytes(name: str, data: st.DataObject) -> None:
    target = TARGETS[name]
    seeds = target.seeds()
    raw = data.draw(st.binary(max_size=300))
    target.check(raw)
    seed = data.draw(st.sampled_from(seeds))
    rng_seed = data.draw(st.integers(0, 2**32))
    target.check(mutate(seed, random.Random(rng_seed)))


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_mutation_driver_runs_clean(name: str) -> None:
    out = io.StringIO()
    assert run_mutation(name, 3000, seed=7, out=out) == 0, out.getvalue()
    assert "nothing escaped" in out.getvalue()


def test_the_driver_reports_an_escaping_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    def fragile(data: bytes) -> None:
        if len(data) > 3 and data[0] == 1:
            raise IndexError("boom")

    monkeypatch.setitem(fuzz.TARGETS, "fragile", Target(fragile, lambda: [b"\x01\x02\x03\x04"]))
    out = io.StringIO()
    assert run_mutation("fragile", 5000, seed=1, out=out) == 1
    assert "IndexError: boom" in out.getvalue()


def test_ranging_target_detects_an_unaccounted_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    fuzz._RX_NODE.clear()
    node = SwarmRanging(200)
    monkeypatch.setattr(node, "receive_frame", lambda data, rx_ts, now: None)  # silently loses it
    fuzz._RX_NODE.append(node)
    try:
        with pytest.raises(fuzz.PropertyViolation):
            fuzz.ranging_receive(b"\x00")
    finally:
        fuzz._RX_NODE.clear()


def test_tdma_target_follows_a_block_into_the_schedule_it_changes() -> None:
    """A root 255 hops away once made every later block of ours unencodable."""
    from swarmd.mac import tdma

    far = tdma.TdmaBlock(tdma.BlockKind.SYNC, 3, 0, 1, 255, 7)
    fuzz.tdma_block(tdma.encode_block(far))
    node = tdma.TdmaNode(5, tdma.TdmaConfig(n_slots=16, listen_frames=0), 0.0)
    near = tdma.TdmaBlock(tdma.BlockKind.SYNC, 3, 0, 1, 254, 7)
    node.receive(0.001, 3, near)
    node.handle_timer(node.get_timer())
    assert node.root == 1  # the seed's block is followed: the target reaches the sync path
