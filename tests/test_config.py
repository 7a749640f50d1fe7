"""Configuration: TOML, SWARMD_* environment overrides, flags; one-line errors naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmd.cli import main
from swarmd.config import (
    ConfigError,
    NodeConfig,
    WorldConfig,
    env_overrides,
    load,
    swarm_size_env,
)

ROOT = Path(__file__).resolve().parents[1]


def test_example_configs_load() -> None:
    node = load(NodeConfig, ROOT / "configs" / "node.example.toml", environ={})
    assert node.node.address == 1 and node.zenoh.mode == "client"
    world = load(WorldConfig, ROOT / "configs" / "world.example.toml", environ={})
    assert world.swarm == node.swarm


def test_env_overrides_file_and_flags_override_env(tmp_path: Path) -> None:
    path = tmp_path / "n.toml"
    path.write_text('swarm = "a"\n[node]\naddress = 1\n')
    env = {
        "SWARMD_NODE__ADDRESS": "7",
        "SWARMD_ZENOH__CONNECT": '["tcp/router:7447"]',
        "SWARMD_SWARM": "b",
        "OTHER": "x",
    }
    cfg = load(NodeConfig, path, environ=env)
    assert (cfg.node.address, cfg.swarm, cfg.zenoh.connect) == (7, "b", ["tcp/router:7447"])
    cfg = load(NodeConfig, path, environ=env, overrides={"node": {"address": 9}})
    assert cfg.node.address == 9 and cfg.swarm == "b"


def test_env_overrides_parse_json_or_keep_strings() -> None:
    assert env_overrides({"SWARMD_A__B": "3", "SWARMD_C": "hello"}) == {"a": {"b": 3}, "c": "hello"}


def test_one_shell_can_hold_the_variables_of_a_world_a_node_and_the_hardware_tests() -> None:
    env = {
        "SWARMD_NODES": "12",  # the world's
        "SWARMD_NODE__ADDRESS": "3",  # the node's
        "SWARMD_HW_SERIAL_PORT": "/dev/ttyACM0",  # hwtests/
    }
    assert load(NodeConfig, None, environ=env).node.address == 3
    assert load(WorldConfig, None, environ=env).nodes == 12


def test_a_text_field_from_the_environment_keeps_its_text() -> None:
    for text in ("NaN", "true", "null", "007"):
        cfg = load(NodeConfig, None, environ={"SWARMD_SWARM": text, "SWARMD_NODE__ADDRESS": "3"})
        assert cfg.swarm == text


def test_a_bad_value_from_the_environment_names_its_variable() -> None:
    with pytest.raises(ConfigError) as err:
        load(NodeConfig, None, environ={"SWARMD_NODE__ADDRESS": "300"})
    assert "SWARMD_NODE__ADDRESS" in str(err.value) and "node.address" in str(err.value)
    with pytest.raises(ConfigError) as err:
        load(
            NodeConfig, None, environ={"SWARMD_NODE__ADDRESS": "3", "SWARMD_NODE__BACKEND_": "x"}
        )  # a typo
    assert "SWARMD_NODE__BACKEND_" in str(err.value)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[node]\naddress = 300\n", "node.address"),
        ('[node]\naddress = 1\nbackend = "usb"\n', "node.backend"),
        ("[node]\naddress = 1\n[ranging]\nkk = 3\n", "ranging.kk"),
        ('swarm = "a/b"\n[node]\naddress = 1\n', "swarm"),
        ("[node]\n", "node.address"),
        # A misspelt required field: the typo is named, not the missing field.
        ("[node]\nadress = 1\n", "node.adress: Extra inputs are not permitted"),
        ('[node]\naddress = 1\n[zenoh]\nconnect = ["127.0.0.1:7447"]\n', "zenoh.connect.0: '127"),
        ('[node]\naddress = 1\n[zenoh]\nconnect = ["tcp/localhost"]\n', "needs host:port"),
        ('[node]\naddress = 1\n[zenoh]\nlisten = ["tcp/0.0.0.0:99999"]\n', "zenoh.listen.0"),
        ("[node]\naddress = 1\n[backends.serail]\n", "backends.serail: Input should be"),
        ("[node]\naddress = 1\n[auth]\nenabled = true\n", "auth: enabled needs key_file"),
        ('[node]\naddress = 1\n[auth]\nkey_file = "/nope/k"\n', "file: '/nope/k'"),
    ],
)
def test_bad_values_name_the_field_in_one_line(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load(NodeConfig, path, environ={})
    message = str(err.value)
    assert field in message and "\n" not in message


def test_cli_bad_config_exits_2_before_starting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[node]\naddress = 1\n[zenoh]\nmode = "carrier-pigeon"\n')
    assert main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "zenoh.mode" in err and err.count("\n") == 1


def test_an_unusable_counter_file_is_a_configuration_error(tmp_path: Path) -> None:
    from swarmd.keys import new_key_entry

    keys = tmp_path / "keys.toml"
    keys.write_text(new_key_entry(1))

    def auth(counter: Path) -> dict[str, object]:
        section = {"enabled": True, "key_file": str(keys), "counter_file": str(counter)}
        return {"node": {"address": 1}, "auth": section}

    load(NodeConfig, None, environ={}, overrides=auth(tmp_path / "counter"))  # created later
    with pytest.raises(ConfigError, match="counter_file: no directory"):
        load(NodeConfig, None, environ={}, overrides=auth(tmp_path / "none" / "counter"))
    with pytest.raises(ConfigError, match="counter_file: no directory"):
        load(NodeConfig, None, environ={}, overrides=auth(keys / "counter"))  # under a file


def test_a_world_refuses_the_receive_queue_it_does_not_model() -> None:
    with pytest.raises(ConfigError, match=r"medium\.rx is not used by the world"):
        load(WorldConfig, None, environ={}, overrides={"medium": {"rx": {}}})


def test_cli_invalid_toml_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[node\n")
    assert main(["world", "--config", str(path)]) == 2
    assert "invalid TOML" in capsys.readouterr().err
    path.write_bytes(b"\xff\xfe[node]\n")
    for command in ("run", "world", "sim"):
        out = str(tmp_path / "out.json")
        args = (
            [command, str(path), "--out", out]
            if command == "sim"
            else [command, "--config", str(path)]
        )
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "not UTF-8" in err and err.count("\n") == 1


def test_check_validates_without_starting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["run", "--config", str(ROOT / "configs" / "node.example.toml"), "--check"]) == 0
    assert main(["run", "--address", "1-3", "--check"]) == 0
    assert main(["world", "--config", str(ROOT / "configs" / "world.example.toml"), "--check"]) == 0
    assert main(["router", "--listen", "tcp/127.0.0.1:7447", "--check"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1] == "swarmd run: configuration ok (swarm demo, nodes 1, 2, 3)"
    assert all("configuration ok" in line for line in out) and len(out) == 4
    bad = tmp_path / "w.toml"
    bad.write_text('[mobility]\nmodel = "trajectory"\nfile = "gone.csv"\n')
    assert main(["world", "--config", str(bad), "--check"]) == 2
    err = capsys.readouterr().err
    assert (
        "world configuration: mobility.file" in err and "gone.csv" in err and err.count("\n") == 1
    )


@pytest.mark.parametrize(
    ("backend", "table"),
    [("zenoh", "[backends.zenoh]\ntx_led_s = 0.01\n"),
     ("crazyflie", '[backends.crazyflie]\nodometry_period_ms = 25\n'),
     ("zenoh", '[backends.crazyflie]\nurii = "radio://0/80/2M"\n')],  # a section not in use
)  # fmt: skip
def test_a_bad_backend_option_exits_2_before_waiting_for_a_router(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], backend: str, table: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(f'[node]\naddress = 2\nbackend = "{backend}"\n{table}')
    for check in ([], ["--check"]):
        assert main(["run", "--config", str(path), *check]) == 2
        err = capsys.readouterr().err
        section = table.split("]")[0].removeprefix("[")
        assert f"{path}: {section}" in err and err.count("\n") == 1


def test_security_settings_reach_zenoh_and_half_settings_are_refused(tmp_path: Path) -> None:
    from swarmd.config import RouterConfig, security_settings

    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    pem = tmp_path / "x.pem"
    pem.write_text("-----BEGIN CERTIFICATE-----\n")

    def node(**zenoh: object) -> NodeConfig:
        overrides = {"node": {"address": 3}, "zenoh": zenoh}
        return load(NodeConfig, None, environ={}, overrides=overrides)

    def router(**zenoh: object) -> RouterConfig:
        return load(RouterConfig, None, environ={}, overrides={"zenoh": zenoh})

    tls = {"root_ca_certificate": str(pem)}
    settings = security_settings(node(user="node-3", password_file=str(pw), tls=tls).zenoh)
    assert settings["transport/auth/usrpwd/password"] == "s3cret"
    assert settings["transport/link/tls/root_ca_certificate"] == str(pem)
    with pytest.raises(ConfigError, match="password_file go together"):
        node(user="node-3")
    with pytest.raises(ConfigError, match=r"zenoh\.password_file"):
        node(user="u", password_file=str(tmp_path / "none"))
    access = {"swarm": "alpha", "node_addresses": [1, 2]}
    acl = security_settings(router(users_file=str(pw), access=access).zenoh)["access_control"]
    assert acl["default_permission"] == "deny"
    own = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert own["node-2"] == ["swarmd/alpha/2/**", "swarmd/alpha/world/medium/tx/2"]
    assert {s["id"] for s in acl["subjects"]} == {"everyone", "world", "node-1", "node-2"}
    with pytest.raises(ConfigError, match="node_user"):
        router(access={"swarm": "a", "node_user": "robot"})


@pytest.mark.parametrize(
    ("nodes", "selection", "tables"),
    [(25, "address", 32), (26, "bus-boarding", 32), (33, "bus-boarding", 32),
     (34, "bus-boarding", 33), (254, "bus-boarding", 253)],
)  # fmt: skip
def test_a_swarm_beyond_the_firmwares_limits_gets_settings_that_let_every_pair_range(
    nodes: int, selection: str, tables: int
) -> None:
    """24 reports per message, 32 neighbour tables: beyond, some pairs would never range."""
    overrides = env_overrides(swarm_size_env(nodes))
    node = NodeConfig.model_validate({"node": {"address": nodes}, **overrides})
    assert node.ranging.selection == selection
    assert node.ranging.max_neighbors == tables


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--address", "1", "--connect", "bogus"],
        ["run", "--address", "1", "--connect", "tcp/localhost", "--check"],
        ["router", "--listen", "tcp/127.0.0.1:99999"],
        ["watch", "--connect", "127.0.0.1:7447", "--once", "1"],
    ],
)
def test_a_malformed_endpoint_is_a_configuration_error_not_a_zenoh_failure(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2 before any session opens (zenoh's own error is a multi-line Rust message)."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "is not a zenoh endpoint" in err or "needs host:port" in err
    assert err.count("\n") == 1
