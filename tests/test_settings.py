"""shared.settings: the layering of the three programs' settings, one line per bad value."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel, ConfigDict, Field

from shared.settings import Invalid, Layers, SettingsError, read_toml


class Demo(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    rate: float = Field(default=1.0, gt=0)
    name: str = "x"


def test_each_layer_overrides_the_one_below_and_is_remembered(tmp_path: Path) -> None:
    f = tmp_path / "d.toml"
    f.write_text('rate = 2.0\nname = "file"\n')
    layers = Layers("DEMO_", Demo.model_fields)
    layers.add_file(f)
    layers.add_env({"DEMO_RATE": "3", "OTHER": "1"}, numbers=("rate",))
    assert layers.build(Demo) == Demo(rate=3.0, name="file")
    assert layers.source == {"rate": "DEMO_RATE", "name": str(f)}
    layers.add_flags({"name": "flag"})
    assert layers.build(Demo).name == "flag" and layers.source["name"] == "--name"
    assert layers.origins == "DEMO_RATE / --name"  # the sources of the values in effect
    layers.drop(["name"])
    assert layers.build(Demo).name == "x"


def test_bad_values_are_one_line_naming_where_and_what(tmp_path: Path) -> None:
    layers = Layers("DEMO_", Demo.model_fields)
    with pytest.raises(SettingsError, match=r"^DEMO_RATE: 'fast' is not a number$"):
        layers.add_env({"DEMO_RATE": "fast"}, numbers=("rate",))
    layers.add_flags({"rate": -1.0})
    with pytest.raises(Invalid) as e:
        layers.build(Demo)
    assert str(e.value).startswith("--rate: rate: ") and "\n" not in str(e.value)
    assert e.value.field == "rate" and e.value.where == "--rate"
    f = tmp_path / "d.toml"
    f.write_text("speed = 1\n")
    with pytest.raises(SettingsError, match=r"d\.toml: speed: unknown setting$"):
        Layers("DEMO_", Demo.model_fields).add_file(f)


def test_unreadable_files_are_one_line(tmp_path: Path) -> None:
    f = tmp_path / "d.toml"
    with pytest.raises(SettingsError, match=r"d\.toml: cannot read: No such file"):
        read_toml(f)
    f.write_bytes(b'name = "\xff"\n')
    with pytest.raises(SettingsError, match=r"d\.toml: not UTF-8 text \(byte 8\)$"):
        read_toml(f)
    f.write_text("name = = 1\n")
    with pytest.raises(SettingsError, match=r"d\.toml: .*line 1"):
        read_toml(f)
