"""The daemon's TDMA driver: the :class:`~swarmd.mac.tdma.TdmaNode` core on the radio's clock.

The core's ``now`` is the radio's own clock (its 40-bit timestamps, unwrapped, in
seconds), not the event loop's: the slots are then instants of the radio's clock,
met by the radio's delayed TX (``backend.transmit(frame, at_ts)``), and the RX
timestamps the core synchronises on are in the same clock. The loop only has to
hand each frame over a lead ahead of its slot, so slot accuracy does not depend
on the loop's jitter; a late loop costs a frame (refused "late", counted), never a
shifted slot (over the zenoh medium the frame after a refusal goes soft, so that
the backend's stamp-based clock estimate gets a fresh stamp: see ``Node``).

A frame start is run a lead early (the core is told it is the frame start), so
that the first slots of the frame can be prepared ahead like every other.
Pure: no I/O, the node runtime calls :meth:`NodeTdma.due` and
:meth:`NodeTdma.receive` with radio readings.
"""

from __future__ import annotations

from typing import Final

from swarmd.mac.dstwr import TS_MASK, TS_WRAP, signed_delta
from swarmd.mac.tdma import TdmaConfig, TdmaNode, Transmission
from swarmd.sim.clock import TICKS_PER_S

__all__ = ["NodeTdma", "RadioClock"]

_HALF_WRAP: Final = TS_WRAP >> 1
#: A handover this close ahead counts as due (timers fire a little early; float rounding), s.
_EARLY_S: Final = 1e-6


#: A reading this far behind the last one is the radio's clock jumping back (a reset, a
#: glitch), not the jitter of a clock estimate, s.
BACKWARD_JUMP_S: Final = 0.1


class RadioClock:
    """Unwraps a radio's 40-bit timestamps into seconds, from readings that move forward.

    A clock that jumps back (a counter reset) would leave the seconds behind the
    schedule built on them, and nothing would be sent until the clock caught up,
    seconds later. So a reading more than :data:`BACKWARD_JUMP_S` behind shifts the
    axis instead (``jumps`` counts them): the seconds go on from the last reading,
    and :meth:`ticks_of` takes the shift back out for the radio.
    """

    def __init__(self) -> None:
        self._base = 0
        self._last: int | None = None
        #: Ticks added to the radio's readings to keep the seconds continuous.
        self._shift = 0
        self.jumps = 0

    def read(self, ticks: int) -> float:
        """Seconds of a new clock reading (a reading half a wrap behind the last one wrapped)."""
        ticks = (ticks + self._shift) & TS_MASK
        last = self._last
        if last is not None:
            behind = -signed_delta(ticks, last)
            if behind > BACKWARD_JUMP_S * TICKS_PER_S:
                self._shift += behind
                self.jumps += 1
                ticks = last
        if last is not None and ticks < last - _HALF_WRAP:
            self._base += TS_WRAP
        if last is None or signed_delta(ticks, last) >= 0:
            self._last = ticks
        return self._seconds(ticks)

    def seconds_of(self, ticks: int) -> float:
        """Seconds of a radio timestamp near the last reading (an RX stamp), without moving it."""
        return self._seconds((ticks + self._shift) & TS_MASK)

    def _seconds(self, shifted: int) -> float:
        last = 0 if self._last is None else self._last
        delta = signed_delta(shifted, last)
        return (self._base + last + delta) / TICKS_PER_S

    def ticks_of(self, seconds: float) -> int:
        """The radio's 40-bit timestamp at ``seconds`` (for a delayed TX)."""
        return (round(seconds * TICKS_PER_S) - self._shift) & TS_MASK


class NodeTdma:
    """One node's TDMA core and its next planned transmission, driven by radio readings."""

    def __init__(self, address: int, config: TdmaConfig, lead_s: float) -> None:
        self.address = address
        self.config = config
        #: Frames are handed to the radio this long before their slot time, s.
        self.lead_s = lead_s
        self.clock = RadioClock()
        self.core: TdmaNode | None = None
        self._next: Transmission | None = None
        #: Planned transmissions whose slot had passed when the loop got to them (every one
        #: of them, after a stall: not one per late wake-up).
        self.late_tx = 0

    def due(self, radio_ticks: int) -> tuple[Transmission | None, float, bool]:
        """(the transmission to hand over now, radio seconds until the next handover, new frame).

        Starts the core on the first call (the radio's clock is known from then on).
        """
        now = self.clock.read(radio_ticks)
        core = self.core
        if core is None:
            core = self.core = TdmaNode(self.address, self.config, now)
        send = None
        planned = self._next
        #: Transmissions from here to ``now`` were not reached in time (counted in late_tx).
        missed_from = None
        if planned is not None and planned.start - self.lead_s <= now + _EARLY_S:
            self._next = None
            if planned.start < now - self.config.slot_s / 2:
                missed_from = planned.start  # its slot is over: sending it would hit another's
            else:
                send = planned
        after = now if send is None else send.start + 1e-9
        new_frame = False
        while True:
            if missed_from is not None:  # it, and every later one the loop slept through
                self.late_tx += len(core.transmissions(missed_from, min(now, core.get_timer())))
            ahead = core.transmissions(max(after, core.frame_start), core.get_timer())
            if ahead:
                self._next = ahead[0]
                break
            frame_at = core.get_timer()
            if frame_at - self.lead_s > now + _EARLY_S:
                self._next = None
                break
            core.handle_timer(frame_at)  # a lead early: its first slots are prepared ahead
            core.events()  # the runtime publishes the state itself, once per frame
            new_frame = True
            if send is None and frame_at < now:  # a frame begun while the loop slept
                missed_from = frame_at
        wake = (self._next.start if self._next is not None else core.get_timer()) - self.lead_s
        return send, max(wake - now, 0.0), new_frame

    def block(self, tx: Transmission) -> bytes:
        """The TDMA block of the message sent in ``tx``."""
        assert self.core is not None
        return self.core.block(tx.start, tx)

    def at_ts(self, tx: Transmission) -> int:
        """The radio time at which ``tx`` goes on air."""
        return self.clock.ticks_of(tx.start)

    def receive(self, rx_ts: int, src: int, block: bytes) -> None:
        """A neighbour's TDMA block, with the RX timestamp of its frame."""
        if self.core is not None:
            self.core.receive(self.clock.seconds_of(rx_ts), src, block)
            self.core.events()
