"""Configuration of the daemon's processes: node, world and router.

Pydantic models, strict (``extra="forbid"``: a typo is an error naming the
field), loaded from TOML and overridable by ``SWARMD_*`` environment variables
and command-line flags, in that order of precedence (flags win). Loading never
opens a port; a bad file or value raises :class:`ConfigError` with one line
naming the field, which the CLI turns into exit code 2 before starting anything.

Environment overrides name a field by its path with ``__`` between sections:
``SWARMD_NODE__ADDRESS=3``, ``SWARMD_ZENOH__CONNECT='["tcp/router:7447"]'``
(values are parsed as JSON when they parse, else taken as strings; a field typed
``str`` keeps the text). A process reads only the variables whose first part is
one of its model's fields (:func:`env_variables`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Final, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    FilePath,
    ValidationError,
    model_validator,
)

from swarmd.access import access_control
from swarmd.estimation.ekf import EkfConfig
from swarmd.estimation.localizer import LocalizerConfig
from swarmd.mac.ranging import Selection
from swarmd.sim.scenario import (
    ClockSection,
    MediumSection,
    MobilitySection,
    RangingSection,
    ScheduleSection,
    TdmaSection,
    format_validation_error,
    primary_error,
    read_toml,
)

#: A swarm's name: one zenoh key chunk (``swarmd/<swarm>/...``).
SWARM_NAME: Final = "[A-Za-z0-9_-]+"


class _Strict(BaseModel):
    # Numbers coerce to strings: SWARMD_SWARM=123 (parsed as JSON 123) names swarm "123".
    model_config = ConfigDict(extra="forbid", frozen=True, coerce_numbers_to_str=True)


class TlsSection(_Strict):
    """TLS on ``tls/...`` endpoints (docs/security.md); paths to PEM files."""

    #: The CA that signed the router's certificate (clients verify the router with it).
    root_ca_certificate: FilePath | None = None
    #: The router's own certificate and key (what a ``tls/`` listener presents).
    certificate: FilePath | None = None
    private_key: FilePath | None = None

    @model_validator(mode="after")
    def _pair(self) -> TlsSection:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("certificate and private_key go together")
        return self


#: Zenoh's link protocols whose address is ``host:port``.
_HOST_PORT_PROTOCOLS: Final = frozenset({"tcp", "udp", "tls", "quic", "ws"})


def check_endpoint(text: str) -> str:
    """``text`` if it is a zenoh endpoint, ``<protocol>/<address>``; else ValueError.

    Zenoh itself refuses a malformed endpoint only when the session opens, with a
    multi-line error from its Rust core; checked here, a typo is a configuration
    error (exit 2: systemd does not restart the node forever) and ``--check`` sees it.
    """
    protocol, slash, rest = text.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    example = "e.g. tcp/192.168.1.10:7447"
    if not slash or not protocol.replace("-", "").isalnum() or not address:
        raise ValueError(f"{text!r} is not a zenoh endpoint: <protocol>/<address>, {example}")
    if protocol in _HOST_PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ValueError(
                f"{text!r}: a {protocol} endpoint needs host:port (1..65535), {example}"
            )
    return text


Endpoint = Annotated[str, AfterValidator(check_endpoint)]


class ZenohSection(_Strict):
    """How a process joins the zenoh network. Every endpoint is explicit."""

    #: "client" connects to routers; "peer" talks to peers directly; "router" (swarmd router).
    mode: Literal["client", "peer", "router"] = "client"
    connect: list[Endpoint] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[Endpoint] = Field(default_factory=list)
    #: Multicast scouting (off: endpoints are explicit).
    multicast_scouting: bool = False
    tls: TlsSection | None = None
    #: User name this process authenticates with (zenoh user/password authentication).
    user: str | None = None
    #: File holding the password (one line), so that no secret sits in the config.
    password_file: FilePath | None = None
    #: Extra zenoh configuration (JSON5 values by key path) for anything not covered here.
    extra: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _credentials(self) -> ZenohSection:
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user and password_file go together")
        return self


class NodeSection(_Strict):
    #: The node's address, 1..254 (its ``<node>`` in the key space).
    address: int = Field(ge=1, le=254)
    #: Radio backend: "zenoh" (virtual medium), "serial" (DW3000 module), "crazyflie".
    backend: Literal["zenoh", "serial", "crazyflie"] = "zenoh"


class PublishSection(_Strict):
    #: Publish ``neighbors`` and ``health`` this often, s.
    interval_s: float = Field(1.0, gt=0)


class AuthSection(_Strict):
    """Frame authentication (docs/security.md): off unless switched on."""

    enabled: bool = False
    #: The swarm's key file (TOML, ``swarmd keygen``); every node of the swarm has the same.
    key_file: FilePath | None = None
    #: Where the node keeps its frame counter across restarts (created if missing).
    counter_file: Path | None = None

    @model_validator(mode="after")
    def _complete(self) -> AuthSection:
        if self.enabled and (self.key_file is None or self.counter_file is None):
            raise ValueError("enabled needs key_file and counter_file")
        counter = self.counter_file
        if self.enabled and counter is not None:
            # Checked now: a start that fails on it later would be restarted forever.
            if not counter.exists() and not counter.parent.is_dir():
                raise ValueError(f"counter_file: no directory {str(counter.parent)!r}")
            where = counter if counter.exists() else counter.parent
            if not os.access(where, os.W_OK):
                raise ValueError(f"counter_file: {str(where)!r} is not writable")
        return self


class EstimationSection(_Strict):
    """Relative localization (seed 001): one EKF per neighbour, published as ``relpose``.

    Needs odometry from the backend (a world that flies drones, a Crazyflie); the
    filter defaults are seed 001 §VI-A's (:class:`~swarmd.estimation.ekf.EkfConfig`).
    """

    enabled: bool = False
    #: Publish ``relpose`` (every tracked neighbour in one sample) this often, Hz.
    publish_hz: float = Field(10.0, gt=0, le=100)
    #: Velocity input noise, m/s.
    q_velocity: float = Field(0.25, gt=0)
    #: Yaw-rate input noise, rad/s.
    q_yaw_rate: float = Field(0.4, gt=0)
    #: Distance noise, m.
    r_distance: float = Field(0.1, gt=0)
    #: Innovation gate, standard deviations (0: no gate).
    gate_sigma: float = Field(5.0, ge=0)
    #: A neighbour silent (no distance, no state) this long is forgotten, s.
    hold_time_s: float = Field(3.0, gt=0)
    #: Neighbours tracked at most.
    max_tracks: int = Field(32, ge=1, le=254)
    #: Own odometry older than this is not shared in the state block, and our own
    #: velocity is then zero in our filters, s.
    odometry_max_age_s: float = Field(0.5, gt=0)
    #: A neighbour's shared velocity is held this long at most, then taken as zero (a
    #: message of it without a state block does the same at once), s.
    peer_state_max_age_s: float = Field(1.0, gt=0)
    #: A filter not predicted for longer than this starts over at P0, s.
    max_gap_s: float = Field(5.0, gt=0)
    #: Odometry (own or shared) beyond these is refused: horizontal speed, m/s; yaw
    #: rate, rad/s; height magnitude, m.
    max_speed_m_s: float = Field(20.0, gt=0)
    max_yaw_rate_rad_s: float = Field(20.0, gt=0)
    max_height_m: float = Field(1000.0, gt=0)

    def to_config(self) -> LocalizerConfig:
        """The localizer's configuration."""
        ekf = EkfConfig(
            q_velocity=self.q_velocity, q_yaw_rate=self.q_yaw_rate, r_distance=self.r_distance,
            gate_sigma=self.gate_sigma or None, max_gap_s=self.max_gap_s,
        )  # fmt: skip
        return LocalizerConfig(
            ekf=ekf, hold_time_s=self.hold_time_s, max_tracks=self.max_tracks,
            peer_state_max_age_s=self.peer_state_max_age_s,
            own_odometry_max_age_s=self.odometry_max_age_s, max_speed_m_s=self.max_speed_m_s,
            max_yaw_rate_rad_s=self.max_yaw_rate_rad_s, max_height_m=self.max_height_m,
        )  # fmt: skip


class NodeConfig(_Strict):
    """One ``swarmd run`` process: a robot's radio, ranging and state publishing."""

    swarm: str = Field("demo", pattern=f"^{SWARM_NAME}$")
    node: NodeSection
    zenoh: ZenohSection = ZenohSection()
    ranging: RangingSection = RangingSection()
    schedule: ScheduleSection = ScheduleSection()
    #: "aloha": transmit at the schedule section's intervals; "tdma": in the slots of the
    #: distributed TDMA (seed 003) of the tdma section, by delayed TX at a radio time.
    mac: Literal["aloha", "tdma"] = "aloha"
    #: TDMA settings; ``n_slots`` (the swarm's largest address) is required with mac = "tdma".
    tdma: TdmaSection = TdmaSection()
    publish: PublishSection = PublishSection()
    auth: AuthSection = AuthSection()
    estimation: EstimationSection = EstimationSection()
    #: Backend-specific settings, by backend name (each validated by its backend, the
    #: unused ones too: a typo in a section for later is found now).
    backends: dict[Literal["zenoh", "serial", "crazyflie"], dict[str, Any]] = Field(
        default_factory=dict
    )

    @model_validator(mode="after")
    def _tdma_slots(self) -> NodeConfig:
        if self.mac == "tdma":
            if self.tdma.n_slots is None:
                raise ValueError("tdma.n_slots (the swarm's largest address) is required")
            if self.node.address > self.tdma.n_slots:
                raise ValueError("tdma.n_slots must be at least the node's address")
        return self

    @model_validator(mode="after")
    def _keys_load(self) -> NodeConfig:
        if self.auth.enabled and self.auth.key_file is not None:
            from swarmd.keys import KeyFileError, load_keyring

            try:
                load_keyring(self.auth.key_file, self.swarm)
            except KeyFileError as exc:
                raise ValueError(f"auth.key_file: {exc}") from None
        return self


class DronesSection(_Strict):
    """Virtual quadrotors (:class:`~swarmd.sim.drones.DroneSwarm`) for nodes 1..``nodes``.

    They take off where ``mobility`` places them, with random headings, fly the
    initialization manoeuvre of seed 001 Eq. (10) for ``init_s`` (relative poses
    become observable), then ``then``; each node's backend gets its drone's
    odometry (with the §VI-A noise) at ``odometry_hz``.
    """

    enabled: bool = False
    #: Length of the Eq. (10) manoeuvre, s.
    init_s: float = Field(30.0, ge=0)
    #: Its largest velocity component, m/s, and half period T, s.
    init_v_max_m_s: float = Field(1.0, gt=0)
    init_half_period_s: float = Field(1.0, gt=0)
    #: After it: "random" (waypoints around the start, on dead reckoning), "hover", or
    #: "formation" (the leader flies the random flight, every other drone holds a place
    #: in the leader's frame with seed 001 Eq. 13 on its own node's relpose estimate).
    then: Literal["random", "hover", "formation"] = "random"
    #: Random flight: half side of the square of waypoints, m, and speed, m/s.
    random_half_side_m: float = Field(1.5, gt=0)
    random_speed_m_s: float = Field(0.5, gt=0)
    #: Formation: the leader's address (one of the drones, 1..nodes).
    formation_leader: int = Field(1, ge=1, le=254)
    #: Formation: set places in the leader's frame (x ahead, y to its left), m, by follower
    #: address; a follower not listed holds its take-off place relative to the leader.
    formation_places: dict[int, tuple[float, float]] = Field(default_factory=dict)
    #: Formation: Eq. (13)'s gain k_c, 1/s, and the followers' speed limit, m/s.
    formation_gain: float = Field(1.0, gt=0)
    formation_max_speed_m_s: float = Field(1.0, gt=0)
    #: Formation: a follower whose latest estimate of the leader is older than this hovers, s.
    formation_max_age_s: float = Field(1.0, gt=0)
    #: Start headings are uniform in +-yaw_spread_rad.
    yaw_spread_rad: float = Field(0.5, ge=0, le=math.pi)
    #: Odometry published to the nodes this often, Hz (each sample the mean of the
    #: drone's 100 Hz measurements since the previous one).
    odometry_hz: float = Field(20.0, gt=0, le=100)
    #: Odometry noise (seed 001 §VI-A): velocity per axis, m/s; yaw rate, rad/s.
    velocity_noise_m_s: float = Field(0.25, ge=0)
    yaw_rate_noise_rad_s: float = Field(0.01, ge=0)

    @model_validator(mode="after")
    def _formation_places(self) -> DronesSection:
        for addr, place in self.formation_places.items():
            if not 1 <= addr <= 254 or addr == self.formation_leader:
                raise ValueError(
                    f"formation_places: {addr} is not a follower address "
                    f"(1..254, not formation_leader {self.formation_leader})"
                )
            if not all(math.isfinite(v) for v in place):
                raise ValueError(f"formation_places: the place of {addr} must be finite")
        return self


class FaultsSection(_Strict):
    """Fault injection in a running world, for tests and drills (docs/reliability.md).

    Off by default: a world without it declares nothing to inject faults with.
    """

    #: Answer ``swarmd/<swarm>/world/control/clock``: jump or set a node's radio clock.
    control: bool = False


class WorldConfig(_Strict):
    """The ``swarmd world`` process: the virtual radio channel and world of a swarm."""

    swarm: str = Field("demo", pattern=f"^{SWARM_NAME}$")
    zenoh: ZenohSection = ZenohSection()
    seed: int = 1
    #: Nodes the mobility model places (addresses 1..nodes); others get a random spot.
    nodes: int = Field(8, ge=1, le=254)
    medium: MediumSection = MediumSection()
    clocks: ClockSection = ClockSection()
    mobility: MobilitySection = MobilitySection()
    drones: DronesSection = DronesSection()
    #: Ground truth publishing rate, Hz.
    truth_hz: float = Field(10.0, gt=0)
    #: How far ahead of real time the world schedules an immediate transmission, s.
    tx_latency_s: float = Field(0.002, ge=0)
    faults: FaultsSection = FaultsSection()

    @model_validator(mode="after")
    def _check(self) -> WorldConfig:
        if "rx" in self.medium.model_fields_set:
            # The simulator's receive queue models a node's firmware; in the daemon each
            # node processes its own frames as they arrive.
            raise ValueError("medium.rx is not used by the world (a node's queue is its own)")
        return self


class AccessSection(_Strict):
    """Who may write where, enforced by the router (:mod:`swarmd.access`)."""

    #: The swarm the rules cover ("*" for every swarm).
    swarm: str = Field(pattern=r"^([A-Za-z0-9_-]+|\*)$")
    #: User name of node ``address``.
    node_user: str = "node-{address}"
    node_addresses: list[int] = Field(default_factory=lambda: list(range(1, 255)))
    world_users: list[str] = Field(default_factory=lambda: ["world"])
    #: Read-only users (dashboards, loggers).
    dashboard_users: list[str] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> AccessSection:
        if "{address}" not in self.node_user:
            raise ValueError("node_user must contain {address}")
        if any(not 1 <= a <= 254 for a in self.node_addresses):
            raise ValueError("node_addresses must be in 1..254")
        return self


class RouterZenohSection(ZenohSection):
    """A router listens, and connects only to the other routers it is told about."""

    mode: Literal["client", "peer", "router"] = "router"
    connect: list[Endpoint] = Field(default_factory=list)
    listen: list[Endpoint] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    #: ``user:password`` lines: the router refuses sessions that do not match one.
    users_file: FilePath | None = None
    access: AccessSection | None = None


class RouterConfig(_Strict):
    """The ``swarmd router`` process: zenoh's own router mode."""

    zenoh: RouterZenohSection = RouterZenohSection()


class ViewerConfig(BaseModel):
    """What ``watch``, ``record``, ``foxglove`` and ``dashboard`` take from ``--config``.

    The swarm and the ``[zenoh]`` section (endpoints, TLS, user and password) of any
    node's configuration file; its other sections are not theirs and are ignored. A
    viewer is always a client, whatever the file's mode.
    """

    model_config = ConfigDict(extra="ignore")

    swarm: str = Field("demo", pattern=f"^{SWARM_NAME}$")
    zenoh: ZenohSection = ZenohSection()

    def client_settings(self) -> dict[str, Any]:
        """The zenoh settings (key path -> value) beyond the endpoints: security, extra."""
        return {**security_settings(self.zenoh), **self.zenoh.extra}


def swarm_size_env(nodes: int) -> dict[str, str]:
    """The ``SWARMD_*`` settings every node of a swarm of ``nodes`` needs beyond the defaults.

    The ranging defaults are the firmware's, made for swarms within its limits. A
    message has reports for 24 peers: beyond, address order never reports the
    highest addresses, so bus boarding takes every peer in turn. A node keeps 32
    neighbour tables: beyond, the peers it heard last get none and never range
    with it, so it keeps one per peer. ``swarmd demo``, ``swarmd compose`` and
    ``swarmd bench daemon`` set these for the swarms they start.
    """
    default = RangingSection()
    env = {}
    selection = Selection.for_swarm(nodes, default.max_units)
    if selection is not Selection.ADDRESS:
        env["SWARMD_RANGING__SELECTION"] = selection.value
    if nodes - 1 > default.max_neighbors:
        env["SWARMD_RANGING__MAX_NEIGHBORS"] = str(nodes - 1)
    return env


class ConfigError(ValueError):
    """A configuration that cannot be used; the message is one line naming the field."""


_M = TypeVar("_M", bound=BaseModel)


def _set_path(data: dict[str, Any], path: list[str], value: Any) -> None:
    for part in path[:-1]:
        child = data.get(part)
        if not isinstance(child, dict):
            child = data[part] = {}
        data = child
    data[path[-1]] = value


def env_variables(
    environ: Mapping[str, str], model: type[BaseModel] | None = None, prefix: str = "SWARMD_"
) -> dict[tuple[str, ...], tuple[str, Any]]:
    """Field path -> (variable, value) of every ``SWARMD_A__B=v``; JSON values where they parse.

    With ``model``, only variables whose first part is one of its fields count: one
    shell may hold a world's ``SWARMD_NODES`` and a node's ``SWARMD_NODE__ADDRESS``,
    and neither is the other's mistake. A field typed ``str`` keeps the raw text
    (``SWARMD_SWARM=NaN`` is the swarm "NaN", not a float).
    """
    out: dict[tuple[str, ...], tuple[str, Any]] = {}
    for name, raw in environ.items():
        if not name.startswith(prefix) or name == prefix:
            continue
        path = tuple(name[len(prefix) :].lower().split("__"))
        if model is not None and path[0] not in model.model_fields:
            continue
        try:
            value: Any = json.loads(raw)
        except ValueError:
            value = raw
        if not isinstance(value, str) and model is not None and _is_str_field(model, path):
            value = raw
        out[path] = (name, value)
    return out


def _is_str_field(model: type[BaseModel], path: tuple[str, ...]) -> bool:
    """Whether ``path`` leads through nested models to a field annotated ``str``."""
    for i, part in enumerate(path):
        field = model.model_fields.get(part)
        if field is None:
            return False
        annotation = field.annotation
        if i == len(path) - 1:
            return annotation is str
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return False
        model = annotation
    return False


def env_overrides(environ: Mapping[str, str], prefix: str = "SWARMD_") -> dict[str, Any]:
    """``SWARMD_A__B=v`` -> ``{"a": {"b": v}}``, with JSON values where they parse."""
    out: dict[str, Any] = {}
    for path, (_, value) in env_variables(environ, prefix=prefix).items():
        _set_path(out, list(path), value)
    return out


def merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of nested dicts; ``override`` wins."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def load(
    model: type[_M],
    path: Path | None,
    *,
    environ: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> _M:
    """Load ``model`` from a TOML file (or defaults), then env, then explicit overrides."""
    data: dict[str, Any] = {}
    source = str(path) if path is not None else "configuration"
    if path is not None:
        data = read_toml(path, ConfigError)
    variables = env_variables(os.environ if environ is None else environ, model)
    for field_path, (_, value) in variables.items():
        _set_path(data, list(field_path), value)
    if overrides:
        data = merge(data, overrides)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        loc = tuple(str(p) for p in primary_error(exc)["loc"])
        # A bad value from the environment is named by its variable, not the file.
        culprit = next((v for p, (v, _) in variables.items() if loc[: len(p)] == p), None)
        if culprit is not None and not (overrides and _has_path(overrides, loc)):
            source = f"{source} ({culprit})"
        raise ConfigError(format_validation_error(source, exc)) from None


def _has_path(data: Mapping[str, Any], path: tuple[str, ...]) -> bool:
    for part in path:
        if not isinstance(data, Mapping) or part not in data:
            return False
        data = data[part]
    return True


def zenoh_config(section: ZenohSection) -> Any:
    """A ``zenoh.Config`` from a section (imports zenoh: only processes that use it call this)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(section.mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(section.multicast_scouting))
    cfg.insert_json5("connect/endpoints", json.dumps(section.connect))
    if section.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(section.listen))
    if section.mode == "client":
        # Wait for routers that are not up yet, and keep retrying after they go away:
        # every second at most (zenoh's default backs off to 4 s, so a router back after a
        # long outage took 4 s to be found again).
        cfg.insert_json5("connect/timeout_ms", "-1")
        cfg.insert_json5(
            "connect/retry", "{period_init_ms: 500, period_max_ms: 1000, period_increase_factor: 2}"
        )
    if section.mode == "router":
        # Do not wait half a second for peers at start-up: routers are found by endpoint.
        cfg.insert_json5("scouting/delay", "0")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    for key_path, value in security_settings(section).items():
        cfg.insert_json5(key_path, json.dumps(value))
    for key_path, value in section.extra.items():
        cfg.insert_json5(key_path, json.dumps(value))
    return cfg


def security_settings(section: ZenohSection) -> dict[str, Any]:
    """The zenoh configuration (key path -> value) of a section's TLS, credentials and ACL."""
    out: dict[str, Any] = {}
    tls = section.tls
    if tls is not None:
        if tls.root_ca_certificate is not None:
            out["transport/link/tls/root_ca_certificate"] = str(tls.root_ca_certificate)
        if tls.certificate is not None and tls.private_key is not None:
            out["transport/link/tls/listen_certificate"] = str(tls.certificate)
            out["transport/link/tls/listen_private_key"] = str(tls.private_key)
    if section.user is not None and section.password_file is not None:
        out["transport/auth/usrpwd/user"] = section.user
        out["transport/auth/usrpwd/password"] = section.password_file.read_text().strip()
    if isinstance(section, RouterZenohSection):
        if section.users_file is not None:
            out["transport/auth/usrpwd/dictionary_file"] = str(section.users_file)
        if section.access is not None:
            a = section.access
            out["access_control"] = access_control(
                a.swarm,
                node_addresses=a.node_addresses,
                node_user=a.node_user,
                world_users=a.world_users,
                dashboard_users=a.dashboard_users,
            )
    return out
