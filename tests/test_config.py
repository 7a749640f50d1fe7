"""Configuration: TOML, SWARMD_* environment overrides, flags; one-line errors naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmd.cli import main
from swarmd.config import ConfigError, NodeConfig, WorldConfig, env_overrides, load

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


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[node]\naddress = 300\n", "node.address"),
        ('[node]\naddress = 1\nbackend = "usb"\n', "node.backend"),
        ("[node]\naddress = 1\n[ranging]\nkk = 3\n", "ranging.kk"),
        ('swarm = "a/b"\n[node]\naddress = 1\n', "swarm"),
        ("[node]\n", "node.address"),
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


def test_cli_invalid_toml_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[node\n")
    assert main(["world", "--config", str(path)]) == 2
    assert "invalid TOML" in capsys.readouterr().err
