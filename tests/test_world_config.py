"""The simulated world's file: its defaults, the generated file, and errors naming file and key."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from teleopd.config import (
    ConfigError,
    WorldConfig,
    default_world_text,
    load_config,
    load_world,
    parse_config,
    parse_world,
)
from teleopd.sim.runner import DEFAULT_WORLD

ROOT = Path(__file__).resolve().parent.parent


def test_world_file_is_in_sync_with_the_models() -> None:
    assert DEFAULT_WORLD.read_text(encoding="utf-8") == default_world_text(), (
        "run: python scripts/write_default_config.py"
    )


def test_world_file_is_the_defaults() -> None:
    assert load_world(DEFAULT_WORLD) == WorldConfig()


def test_every_world_key_is_documented() -> None:
    text = DEFAULT_WORLD.read_text(encoding="utf-8")
    for section in (WorldConfig().plant, WorldConfig().randomization):
        for name, field in type(section).model_fields.items():
            assert field.description, f"{name} has no docstring"
            assert f"\n{name} = " in text


def test_daemon_config_rejects_plant_and_says_where_it_went(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text("[plant]\nmass_error_fraction = 0.1\n")
    with pytest.raises(ConfigError) as error:
        load_config(path)
    message = str(error.value)
    assert message.startswith(f"{path}: plant:")
    assert "configs/world.toml" in message and "--world" in message
    with pytest.raises(ConfigError, match=r"world\.toml"):
        parse_config({"plant": {}})


def test_world_errors_name_the_file_the_key_and_the_value(tmp_path: Path) -> None:
    path = tmp_path / "world.toml"
    path.write_text("[plant]\ncommand_latency_s = -0.01\n[randomization]\nmass_fraktion = 0.1\n")
    with pytest.raises(ConfigError) as error:
        load_world(path)
    lines = str(error.value).splitlines()
    assert any(
        line.startswith(f"{path}: plant.command_latency_s:") and "-0.01" in line for line in lines
    )
    assert any(line.startswith(f"{path}: randomization.mass_fraktion:") for line in lines)


def test_world_rejects_an_empty_rate_list_and_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"randomization\.mocap_rates_hz"):
        parse_world({"randomization": {"mocap_rates_hz": []}}, "w.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        load_world(tmp_path / "absent.toml")


@pytest.mark.flight  # `teleopd sim` as a process
def test_sim_names_the_world_file_in_its_error(tmp_path: Path) -> None:
    world = tmp_path / "bad.toml"
    world.write_text("[plant]\nmass_error_fraction = 0.7\n")
    done = subprocess.run(
        [sys.executable, "-m", "teleopd.cli", "sim", "--world", str(world), "--no-daemon"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert done.returncode == 2
    assert f"{world}: plant.mass_error_fraction:" in done.stderr
