"""Config: defaults, the documented default file, and errors that name file, key and value."""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from pydantic import BaseModel

from teleopd.cli import main
from teleopd.config import Config, ConfigError, default_config_text, load_config, parse_config

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_FILE = ROOT / "configs" / "teleopd.toml"


def _leaf_fields(model: BaseModel, path: str = "") -> list[tuple[str, str | None]]:
    """Every leaf key of a config with its description."""
    out = []
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        key = f"{path}.{name}" if path else name
        if isinstance(value, BaseModel):
            out.extend(_leaf_fields(value, key))
        else:
            out.append((key, field.description))
    return out


def test_default_file_is_the_defaults() -> None:
    assert load_config(DEFAULT_FILE) == Config()


def test_default_file_is_in_sync_with_the_models() -> None:
    assert DEFAULT_FILE.read_text(encoding="utf-8") == default_config_text(), (
        "run: python scripts/write_default_config.py"
    )


def test_every_key_is_documented_and_listed() -> None:
    text = DEFAULT_FILE.read_text(encoding="utf-8")
    for key, doc in _leaf_fields(Config()):
        assert doc, f"{key} has no docstring"
        assert f"\n{key.rsplit('.', 1)[-1]} = " in text, f"{key} missing from {DEFAULT_FILE}"


def test_paper_defaults() -> None:
    config = Config()
    assert config.modes.rate_hz == 50.0
    assert (config.modes.spherical.r_min_m, config.modes.spherical.r_max_m) == (1.0, 20.0)
    assert (config.modes.spherical.d_min_m, config.modes.spherical.d_max_m) == (0.2, 0.4)
    assert config.modes.cartesian.d_thresh_m == 0.15
    assert config.modes.cartesian.delta_d_m == 0.01
    assert config.glove.patterns.operation == "CECCC"
    assert config.safety.geofence_max_m[0] - config.safety.geofence_min_m[0] == 7.0
    assert config.mpc.steps == 20 and config.mpc.horizon_s == 2.0


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("[mocap]\nservr = '1.2.3.4'\n", "mocap.servr", "1.2.3.4"),
        ("[glove]\nport = 'nine'\n", "glove.port", "nine"),
        ("[mocap]\ndata_port = 70000\n", "mocap.data_port", "70000"),
        ("[mavlink]\nprofile = 'thrust'\n", "mavlink.profile", "thrust"),
        ("[mocap]\nup_axis = 'x'\n", "mocap.up_axis", "'x'"),
        ("[modes.spherical]\nr_min_m = -1.0\n", "modes.spherical.r_min_m", "-1.0"),
        ("[telemetry]\ntargets = ['nohost']\n", "telemetry.targets", "nohost"),
        ("[mocap]\nallowed_sources = ['not-an-ip']\n", "mocap.allowed_sources", "not-an-ip"),
        ("[safety]\nmax_speed_m_s = nan\n", "safety.max_speed_m_s", "nan"),
        ("[robot]\nrotor_spin = [1, 2, 1, -1]\n", "robot.rotor_spin", "2"),
        ("[telemetry]\nrobot_name = '" + "r" * 65 + "'\n", "telemetry.robot_name", "r" * 65),
        ("[telemetry]\nrobot_name = 7\n", "telemetry.robot_name", "7"),
    ],
)
def test_errors_name_file_key_and_value(tmp_path: Path, text: str, key: str, value: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message
    assert key in message
    assert value in message


def test_duplicate_gesture_patterns_rejected() -> None:
    with pytest.raises(ConfigError, match=r"glove\.patterns.*same pattern"):
        parse_config({"glove": {"patterns": {"locking": "CECCC"}}})


def test_toml_syntax_error_names_file_and_line(tmp_path: Path) -> None:
    path = _write(tmp_path, "[mocap]\nserver = '1.2.3.4'\nport = = 3\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value)
    assert "line 3" in str(info.value)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")


@dataclass(frozen=True)
class _Ran:
    """What `teleopd ARGS` returned and printed."""

    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., _Ran]:
    """`teleopd ARGS` in this process (the console script's main)."""

    def run(*args: str) -> _Ran:
        code = main(list(args))
        captured = capsys.readouterr()
        return _Ran(code, captured.out, captured.err)

    return run


def test_check_config_prints_effective_values(tmp_path: Path, cli: Callable[..., _Ran]) -> None:
    path = _write(tmp_path, "[modes.spherical]\ndelta_r_m = 0.02\n")
    result = cli("check-config", str(path))
    assert result.returncode == 0, result.stderr
    printed = tomllib.loads(result.stdout)
    assert printed["modes"]["spherical"]["delta_r_m"] == 0.02
    assert printed["glove"]["port"] == 9400  # a default, filled in


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[mocap]\nbogus = 1\n", "mocap.bogus"),
        ("[mocap]\ncommand_port = true\n", "mocap.command_port"),
        ("[glove]\nport = 0\n", "glove.port"),
        ("[mocap]\ntransport = 'tcp'\n", "mocap.transport"),
    ],
)
def test_check_config_exits_nonzero_naming_the_key(
    tmp_path: Path, text: str, key: str, cli: Callable[..., _Ran]
) -> None:
    result = cli("check-config", str(_write(tmp_path, text)))
    assert result.returncode != 0
    assert key in result.stderr


def test_check_config_names_file_for_syntax_error(tmp_path: Path, cli: Callable[..., _Ran]) -> None:
    path = _write(tmp_path, "[mocap\n")
    result = cli("check-config", str(path))
    assert result.returncode != 0
    assert str(path) in result.stderr and "TOML syntax error" in result.stderr


def test_the_old_control_rate_key_is_read_as_the_minimum_rate() -> None:
    """mpc.rate_hz (configs and flight logs from before the tick ran on the frames) loads as
    mpc.min_rate_hz; both at once is an error naming the key."""
    assert parse_config({"mpc": {"rate_hz": 120.0}}, "<old>").mpc.min_rate_hz == 120.0
    with pytest.raises(ConfigError, match=r"mpc.*min_rate_hz"):
        parse_config({"mpc": {"rate_hz": 120.0, "min_rate_hz": 100.0}}, "<both>")
