"""The TOML configuration: defaults, validation, one-line errors naming the key."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.config import ConfigError, load_config
from onboard.configparam import ParamError
from onboard.sim import Simulation
from shared.ids import Module


def test_default_config_hovers_near_half_power() -> None:
    cfg = load_config()
    assert cfg.rates.control_hz == 500 and cfg.rates.plant_hz >= 1000
    assert cfg.plant.hover_command == pytest.approx(0.5, abs=0.01)
    assert cfg.plant.mass_kg == pytest.approx(1.0)


def test_partial_file_keeps_defaults(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[plant]\nmass_kg = 1.2\n[controller.ATTITUDE_CTRL]\nangle_kp = 4.0\n")
    cfg = load_config(p)
    assert cfg.plant.mass_kg == 1.2 and cfg.plant.arm_m == 0.30
    sim = Simulation(cfg)
    assert sim.fc.att.angle_kp == 4.0
    assert sim.fc.params.defaults[Module.ATTITUDE_CTRL]["angle_kp"] == 4.0


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[plant]\nmass_kg = -1\n", "plant.mass_kg"),
        ("[plant]\nmas_kg = 1\n", "plant.mas_kg"),
        ("[rates]\ncontrol_hz = 500\nplant_hz = 1200\n", "rates"),
        ("[sensor]\ndlpf_hz = 'x'\n", "sensor.dlpf_hz"),
        ("[plant\n", "c.toml"),
    ],
)
def test_bad_values_name_the_key(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_bad_controller_override(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[controller.ATTITUDE_CTRL]\nrate_kp = 7.0\n")
    with pytest.raises(ParamError):
        Simulation(load_config(p))
    p.write_text("[controller.NOPE]\nx = 1.0\n")
    with pytest.raises(ParamError):
        Simulation(load_config(p))


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config("/nonexistent/quad.toml")


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_fuzz_config_file_is_loaded_or_refused_in_one_line(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c.toml"
        p.write_bytes(data)
        try:
            cfg = load_config(p)
        except ConfigError as exc:
            assert "\n" not in str(exc)
            return
        with contextlib.suppress(ParamError):
            Simulation(cfg)


@settings(max_examples=300)
@given(
    st.dictionaries(
        st.sampled_from(["rates", "plant", "sensor", "controller", "x"]),
        st.dictionaries(
            st.sampled_from(["mass_kg", "control_hz", "plant_hz", "dlpf_hz", "ATTITUDE_CTRL"]),
            st.one_of(
                st.floats(allow_nan=True),
                st.integers(),
                st.text(max_size=3),
                st.dictionaries(st.sampled_from(["rate_kp", "zz"]), st.floats()),
            ),
        ),
    )
)
def test_fuzz_config_tables(data: dict[str, object]) -> None:
    from onboard.config import parse_config

    try:
        cfg = parse_config(data)
    except ConfigError as exc:
        assert "\n" not in str(exc)
        return
    with contextlib.suppress(ParamError):
        Simulation(cfg)
