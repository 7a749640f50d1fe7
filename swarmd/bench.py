"""Micro-benchmarks of the hot paths (``swarmd bench ranging``).

The ranging benchmark records what one node hears in a fully connected swarm
(every node hears every other, no loss) and replays it into a fresh node,
timing only the work the node would do on hardware:

* RX path: decode one frame + the state machine + draining the events;
* TX path: build the next message + encode it.

Each figure is the median over ``repeat`` rounds of the mean per operation.
"""

from __future__ import annotations

import gc
import random
import statistics
import time
from dataclasses import dataclass
from typing import TextIO

from swarmd.mac import wire
from swarmd.mac.dstwr import TS_MASK, metres_to_ticks, seconds_to_ticks
from swarmd.mac.ranging import RangingConfig, SwarmRanging


@dataclass(frozen=True, slots=True)
class _Rx:
    frame: bytes
    rx_ts: int
    now: float


@dataclass(frozen=True, slots=True)
class _Tx:
    now: float
    tx_ts: int


def record_inputs(
    neighbours: int, rounds: int, config: RangingConfig, seed: int = 1
) -> list[_Rx | _Tx]:
    """What node 1 hears and does in ``rounds`` rounds of a fully connected swarm."""
    rng = random.Random(seed)
    n = neighbours + 1
    nodes = [SwarmRanging(a, config) for a in range(1, n + 1)]
    offsets = [rng.randrange(1 << 40) for _ in range(n)]
    tof = round(metres_to_ticks(3.0))
    inputs: list[_Rx | _Tx] = []
    slot = 0.06 / n  # 60 ms period shared evenly
    t = 0.0
    for _ in range(rounds):
        for i, node in enumerate(nodes):
            t += slot
            true_ticks = round(seconds_to_ticks(t))
            msg = node.build_message(t)
            frame = wire.encode(msg)
            tx_ts = (true_ticks + offsets[i]) & TS_MASK
            node.tx_done(msg.seq, tx_ts, t)
            if i == 0:
                inputs.append(_Tx(t, tx_ts))
            decoded = wire.decode(frame)
            for j, other in enumerate(nodes):
                if j != i:
                    rx_ts = (true_ticks + tof + offsets[j]) & TS_MASK
                    other.receive(decoded, rx_ts, t)
                    other.events()
                    if j == 0:
                        inputs.append(_Rx(frame, rx_ts, t))
    return inputs


def time_inputs(inputs: list[_Rx | _Tx], config: RangingConfig) -> tuple[float, float, int]:
    """Mean seconds per received frame and per built message, and the distances computed."""
    node = SwarmRanging(1, config)
    decode, encode = wire.decode, wire.encode
    clock = time.perf_counter
    rx_time = tx_time = 0.0
    rx_count = tx_count = distances = 0
    for item in inputs:
        if isinstance(item, _Rx):
            start = clock()
            node.receive(decode(item.frame), item.rx_ts, item.now)
            events = node.events()
            rx_time += clock() - start
            rx_count += 1
            distances += len(events)
        else:
            start = clock()
            msg = node.build_message(item.now)
            encode(msg)
            tx_time += clock() - start
            node.tx_done(msg.seq, item.tx_ts, item.now)
            tx_count += 1
    return rx_time / rx_count, tx_time / tx_count, distances


def run_bench(target: str, *, neighbours: int, repeat: int, out: TextIO) -> int:
    """``swarmd bench ranging``: print the medians in microseconds."""
    assert target == "ranging"
    config = RangingConfig()
    inputs = record_inputs(neighbours, rounds=60, config=config)
    rx_samples, tx_samples = [], []
    gc.collect()
    gc.disable()
    try:
        distances = 0
        for _ in range(repeat):
            rx, tx, distances = time_inputs(inputs, config)
            rx_samples.append(rx)
            tx_samples.append(tx)
    finally:
        gc.enable()
    frames = sum(isinstance(i, _Rx) for i in inputs)
    out.write(
        f"ranging bench: srv2, k={config.carried_stamps}, {neighbours} neighbours, "
        f"{frames} frames and {len(inputs) - frames} messages per round, {repeat} rounds\n"
        f"  RX path (decode + state machine + events): "
        f"median {statistics.median(rx_samples) * 1e6:.2f} us per frame "
        f"({distances} distances per round)\n"
        f"  TX path (build message + encode):           "
        f"median {statistics.median(tx_samples) * 1e6:.2f} us per message\n"
    )
    return 0
