"""The layering contracts (pyproject.toml [tool.importlinter]) hold, and they bite.

The project's own contracts, copied verbatim, are run with ``lint-imports`` over a small
package tree in a temporary directory that has the four packages' names and one deliberate
bad import (``relay`` -> ``onboard``, the leak the relay image once had): the contract fails and its
report names the importing module, the imported one and the line.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _contracts() -> dict[str, object]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    config: dict[str, object] = data["tool"]["importlinter"]
    return config


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(value)


def _write_config(path: Path) -> None:
    config = _contracts()
    lines = ["[tool.importlinter]"]
    for key, value in config.items():
        if key != "contracts":
            lines.append(f"{key} = {_toml_value(value)}")
    contracts = config["contracts"]
    assert isinstance(contracts, list)
    for contract in contracts:
        lines.append("[[tool.importlinter.contracts]]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in contract.items()]
    path.write_text("\n".join(lines) + "\n")


def _lint(tree: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--config", str(tree / "contracts.toml")],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name in ("shared", "relay", "onboard", "groundstation", "reflector"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text("")
    for rel, text in files.items():
        (tmp_path / rel).write_text(text)
    _write_config(tmp_path / "contracts.toml")
    return tmp_path


GOOD = {
    "shared/checker.py": "CAPACITY = 64\n",
    "onboard/sim.py": "from shared.checker import CAPACITY\n",
    "onboard/betaflight_sitl.py": "import shared.checker\n",
    "relay/betaflight.py": "from shared.checker import CAPACITY\n",
    "groundstation/preflight.py": "from onboard.sim import CAPACITY\n",
    "groundstation/simstack.py": "import onboard.betaflight_sitl\n",
    "onboard/config.py": "import shared.checker\n",
    "groundstation/airframe.py": "import onboard.betaflight_sitl\nimport onboard.config\n",
    "reflector/core.py": "import shared.checker\n",
}


def test_the_project_keeps_its_contracts() -> None:
    result = subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_a_good_fixture_tree_passes(tmp_path: Path) -> None:
    result = _lint(_tree(tmp_path, GOOD))
    assert result.returncode == 0, result.stdout + result.stderr


def test_a_bad_import_fails_its_contract_and_is_named(tmp_path: Path) -> None:
    bad = dict(GOOD)
    bad["relay/betaflight.py"] = '"""The leak."""\n\nfrom onboard.sim import CAPACITY\n'
    result = _lint(_tree(tmp_path, bad))
    assert result.returncode == 1, result.stdout + result.stderr
    assert "relay imports only shared" in result.stdout
    assert "BROKEN" in result.stdout
    assert "relay.betaflight -> onboard.sim (l.3)" in result.stdout


def test_the_reflector_reaching_into_the_relay_fails(tmp_path: Path) -> None:
    bad = dict(GOOD)
    bad["reflector/core.py"] = "import shared.checker\nfrom relay.betaflight import CAPACITY\n"
    result = _lint(_tree(tmp_path, bad))
    assert result.returncode == 1, result.stdout + result.stderr
    assert "reflector.core -> relay.betaflight (l.2)" in result.stdout


def test_groundstation_beyond_its_simulator_modules_fails(tmp_path: Path) -> None:
    bad = dict(GOOD)
    bad["groundstation/flight.py"] = "import onboard.sim\n"
    result = _lint(_tree(tmp_path, bad))
    assert result.returncode == 1, result.stdout + result.stderr
    assert "groundstation.flight -> onboard.sim (l.1)" in result.stdout
