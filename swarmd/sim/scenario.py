"""Scenario files: TOML validated by pydantic, strict (a typo is an error naming the field).

A scenario says who is in the swarm, how they move, how they schedule their
transmissions, which protocol they run and what the radio medium is like. The
models here are pure data; :mod:`swarmd.sim.engine` turns them into cores.
"""

from __future__ import annotations

import random
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import ErrorDetails

from swarmd.mac.dstwr import Fidelity
from swarmd.mac.ranging import (
    AdaptivePeriod,
    ProtocolName,
    RangingConfig,
    Selection,
)
from swarmd.mac.schedule import PeriodKind, PeriodModel
from swarmd.mac.tdma import Contention, TdmaConfig
from swarmd.sim import mobility as mob
from swarmd.sim.medium import ChannelConfig, PhyConfig, RangingErrorConfig, RxProcessingConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RangingSection(_Strict):
    """The ranging protocol every node runs (see :class:`swarmd.mac.ranging.RangingConfig`)."""

    protocol: ProtocolName = ProtocolName.SRV2
    k: int | None = Field(None, ge=1, le=15, description="carried TX stamps")
    fidelity: Fidelity = Fidelity.FIXED
    max_units: int = Field(24, ge=0, le=255, description="body units per message at most")
    max_neighbors: int = Field(32, ge=1, le=254)
    hold_time_s: float = Field(3.0, gt=0)
    selection: Selection = Selection.ADDRESS
    tx_event_all_tables: bool = False
    compensatory_order_check: bool = False
    antenna_delay_correction_ticks: int = 0
    max_clock_ppm: float | None = Field(
        0.05, gt=0, description="clock check: rate-ratio change allowed between exchanges"
    )
    adaptive_e0: float | None = Field(
        None, gt=0, lt=1, description="enable seed 002's adaptive period with this e0"
    )

    def to_config(self, protocol: ProtocolName | None = None) -> RangingConfig:
        return RangingConfig(
            protocol=protocol or self.protocol,
            k=self.k,
            fidelity=self.fidelity,
            max_units=self.max_units,
            max_neighbors=self.max_neighbors,
            hold_time_s=self.hold_time_s,
            selection=self.selection,
            tx_event_all_tables=self.tx_event_all_tables,
            compensatory_order_check=self.compensatory_order_check,
            antenna_delay_correction_ticks=self.antenna_delay_correction_ticks,
            max_clock_ppm=self.max_clock_ppm,
            adaptive=AdaptivePeriod(e0=self.adaptive_e0) if self.adaptive_e0 else None,
        )


class ScheduleSection(_Strict):
    """When nodes transmit (random access); per-node fixed periods override the model."""

    model: PeriodKind = PeriodKind.UNIFORM
    period_ms: float = Field(60.0, gt=0)
    min_ms: float = Field(40.0, gt=0)
    max_ms: float = Field(80.0, gt=0)
    base_ms: float = Field(30.0, gt=0)
    window_ms: float = Field(40.0, ge=0)
    #: Address -> fixed period, ms (e.g. the two-drone period-mismatch tests).
    fixed_ms: dict[int, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _bounds(self) -> ScheduleSection:
        if self.max_ms < self.min_ms:
            raise ValueError("max_ms must be >= min_ms")
        return self

    def model_for(self, addr: int) -> PeriodModel:
        if addr in self.fixed_ms:
            return PeriodModel(PeriodKind.FIXED, period_s=self.fixed_ms[addr] / 1000)
        return PeriodModel(
            self.model,
            period_s=self.period_ms / 1000,
            min_s=self.min_ms / 1000,
            max_s=self.max_ms / 1000,
            base_s=self.base_ms / 1000,
            window_s=self.window_ms / 1000,
        )


class PhySection(_Strict):
    data_rate_bps: float = 6.8e6
    prf_mhz: int = 64
    preamble_symbols: int = 128
    sfd_symbols: int = 8
    #: Bytes the frame adds around swarmd's message: 802.15.4 MAC header (9) and FCS (2).
    mac_overhead_bytes: int = Field(11, ge=0)


class ChannelSection(_Strict):
    range_m: float = Field(30.0, gt=0)
    per_model: Literal["none", "logistic"] = "none"
    per_d50_m: float = Field(25.0, gt=0)
    per_width_m: float = Field(2.0, gt=0)
    loss_prob: float = Field(0.0, ge=0, le=1)
    turnaround_s: float = Field(16.41e-6, ge=0)
    collision_model: Literal["overlap", "preamble"] = "preamble"
    capture_db: float | None = 3.0
    path_loss_exponent: float = 2.0


class ErrorSection(_Strict):
    sigma_m: float = Field(0.05, ge=0)
    nlos_prob: float = Field(0.0, ge=0, le=1)
    nlos_bias_m: float = 0.3
    nlos_spread_m: float = Field(0.2, ge=0)
    outlier_prob: float = Field(0.0, ge=0, le=1)
    outlier_sigma_m: float = Field(1.0, ge=0)
    antenna_delay_bias_m: float = 0.0


class RxSection(_Strict):
    queue_len: int = Field(10, ge=1)
    cpu_scale: float = Field(1.0, gt=0)
    task_sleep_s: float = Field(0.001, ge=0)


class MediumSection(_Strict):
    """The DW3000 medium; defaults are the calibrated model of docs/medium.md."""

    phy: PhySection = PhySection()
    channel: ChannelSection = ChannelSection()
    errors: ErrorSection = ErrorSection()
    rx: RxSection = RxSection()

    def phy_config(self) -> PhyConfig:
        p = self.phy
        return PhyConfig(
            data_rate_bps=p.data_rate_bps,
            prf_mhz=p.prf_mhz,
            preamble_symbols=p.preamble_symbols,
            sfd_symbols=p.sfd_symbols,
        )

    def channel_config(self) -> ChannelConfig:
        return ChannelConfig(**self.channel.model_dump())

    def error_config(self) -> RangingErrorConfig:
        return RangingErrorConfig(**self.errors.model_dump())

    def rx_config(self) -> RxProcessingConfig:
        return RxProcessingConfig(**self.rx.model_dump())


class ClockSection(_Strict):
    max_drift_ppm: float = Field(10.0, ge=0, le=1000)


class TdmaSection(_Strict):
    """The distributed TDMA of seed 003 (``mac = "tdma"``; see :class:`swarmd.mac.tdma.TdmaConfig`).

    The guard must cover the worst frame-start error between neighbours: each hop
    from the root adds about 2 * max_drift_ppm * frame_s between resyncs (12 µs for
    100 slots of 3 ms at 10 ppm), so the default 200 µs holds for 16 hops.
    """

    slot_ms: float = Field(3.0, gt=0, description="slot duration")
    guard_us: float = Field(200.0, ge=0, description="TX start after the slot start")
    n_slots: int | None = Field(
        None, ge=1, le=2040, description="slots per cycle (default: the largest address)"
    )
    silent_frames: int = Field(3, ge=1)
    deadlock_frames: int = Field(3, ge=1)
    contention: Contention = Contention.PRIORITY
    fairness: bool = True
    relay_slots: int = Field(8, ge=0)
    listen_frames: int = Field(1, ge=0)
    #: Stop the run once no send or candidate set changed for this many frames and no
    #: node has a candidate left (0: always run for duration_s).
    stop_after_stable_frames: int = Field(0, ge=0)

    def to_config(self, n_slots: int) -> TdmaConfig:
        return TdmaConfig(
            n_slots=self.n_slots or n_slots,
            slot_s=self.slot_ms / 1000,
            guard_s=self.guard_us * 1e-6,
            silent_frames=self.silent_frames,
            deadlock_frames=self.deadlock_frames,
            contention=self.contention,
            fairness=self.fairness,
            relay_slots=self.relay_slots,
            listen_frames=self.listen_frames,
        )


class MobilitySection(_Strict):
    """How nodes move; the fields used depend on ``model``."""

    model: Literal[
        "static-grid",
        "static-random",
        "random-waypoint",
        "approach-retreat",
        "rotating-formation",
        "trajectory",
    ] = "static-random"
    spacing_m: float = Field(1.0, gt=0)
    height_m: float = 1.0
    box_m: tuple[float, float, float] = (5.0, 5.0, 0.0)
    min_separation_m: float = Field(0.3, ge=0)
    speed_min_m_s: float = Field(0.5, ge=0)
    speed_max_m_s: float = Field(1.5, ge=0)
    pause_max_s: float = Field(2.0, ge=0)
    near_m: float = Field(1.0, gt=0)
    far_m: float = Field(3.0, gt=0)
    speed_m_s: float = Field(1.0, gt=0)
    side_m: float = Field(2.0, gt=0)
    angular_speed_rad_s: float = 0.3
    file: str | None = None

    def build(self, nodes: int, rng: random.Random, base_dir: Path | None = None) -> mob.Mobility:
        m = self.model
        if m == "static-grid":
            return mob.Static.grid(nodes, self.spacing_m, height_m=self.height_m)
        if m == "static-random":
            return mob.Static.random_box(
                nodes, self.box_m, rng, min_separation_m=self.min_separation_m
            )
        if m == "random-waypoint":
            return mob.RandomWaypoint(
                nodes,
                self.box_m,
                rng,
                speed_range_m_s=(self.speed_min_m_s, self.speed_max_m_s),
                pause_s=(0.0, self.pause_max_s),
            )
        if m == "approach-retreat":
            if nodes != 2:  # nodes 1 and 2, whatever the swarm's size says
                raise ValueError(
                    f"nodes: mobility model 'approach-retreat' moves exactly 2 nodes, got {nodes}"
                )
            return mob.ApproachRetreat(
                near_m=self.near_m, far_m=self.far_m, speed_m_s=self.speed_m_s,
                height_m=self.height_m,
            )  # fmt: skip
        if m == "rotating-formation":
            return mob.RotatingFormation(
                nodes, side_m=self.side_m, angular_speed_rad_s=self.angular_speed_rad_s,
                height_m=self.height_m,
            )  # fmt: skip
        if self.file is None:
            raise ValueError("mobility.file is required for model 'trajectory'")
        path = Path(self.file)
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        try:
            return mob.Trajectory.from_csv(path)
        except OSError as exc:
            raise ValueError(f"mobility.file: {path}: {exc.strerror or exc}") from None


class Scenario(_Strict):
    """One simulated experiment."""

    name: str = "scenario"
    description: str = ""
    nodes: int = Field(5, ge=1, le=254)
    duration_s: float = Field(20.0, gt=0)
    seed: int = 1
    #: "aloha": random access by the schedule section; "tdma": the slots of the tdma section.
    mac: Literal["aloha", "tdma"] = "aloha"
    ranging: RangingSection = RangingSection()
    schedule: ScheduleSection = ScheduleSection()
    medium: MediumSection = MediumSection()
    clocks: ClockSection = ClockSection()
    mobility: MobilitySection = MobilitySection()
    tdma: TdmaSection = TdmaSection()

    @model_validator(mode="after")
    def _check(self) -> Scenario:
        if self.mobility.model == "trajectory" and self.mobility.file is None:
            raise ValueError("mobility.file is required for model 'trajectory'")
        n_slots = self.tdma.n_slots
        if self.mac == "tdma" and n_slots is not None and n_slots < self.nodes:
            raise ValueError(f"tdma.n_slots ({n_slots}) must be at least nodes ({self.nodes})")
        return self


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line naming the field."""


def primary_error(exc: ValidationError) -> ErrorDetails:
    """The error to show first: a field that does not exist, before the others.

    A misspelt required field gives two errors, "adress: extra" and "address:
    missing"; the first names the typo, the second only its consequence.
    """
    errors = exc.errors()
    return next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])


def format_validation_error(source: str, exc: ValidationError) -> str:
    """One line: ``source: field.path: message`` (the primary error, with a count of the others)."""
    first = primary_error(exc)
    where = ".".join(str(p) for p in first["loc"] if p != "[key]") or "(top level)"
    message = first["msg"].removeprefix("Value error, ")
    if first["type"].startswith("path_"):  # "Path does not point to a file": which path
        message = f"{message}: {str(first['input'])!r}"
    count = len(exc.errors())
    more = f" (and {count - 1} more)" if count > 1 else ""
    return f"{source}: {where}: {message}{more}"


def parse_scenario(data: dict[str, Any], source: str = "scenario") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(format_validation_error(source, exc)) from None


def read_toml(path: Path, error: type[ValueError]) -> dict[str, Any]:
    """The table of a TOML file; an unreadable or invalid file raises ``error`` (one line)."""
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise error(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: invalid TOML: {exc}") from None


def load_scenario(path: Path) -> Scenario:
    """Read and validate a scenario TOML file; a relative ``mobility.file`` is relative to it."""
    scenario = parse_scenario(read_toml(path, ScenarioError), str(path))
    file = scenario.mobility.file
    if file is not None and not Path(file).is_absolute():
        mobility = scenario.mobility.model_copy(update={"file": str(path.parent / file)})
        scenario = scenario.model_copy(update={"mobility": mobility})
    return scenario
