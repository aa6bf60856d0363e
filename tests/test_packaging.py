"""The wheel is a complete install: every package folder is listed in pyproject.toml, the shipped
robot YAMLs are its package data, and `--config` finds them by name or as config/NAME.yaml from any
folder. (CI builds the wheel and runs it from another folder: tools/wheel_smoke.sh.)"""
from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bridge import config as config_mod
from bridge.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed() -> None:
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {str(p.parent.relative_to(ROOT)).replace("/", ".")
             for top in ("kinematics", "drivers", "bridge", "tools") for p in (ROOT / top).rglob("__init__.py")
             if "build" not in p.parts}
    assert found - listed == set(), f"add to [tool.setuptools] packages: {sorted(found - listed)}"
    assert "bridge.configs" in listed
    assert PYPROJECT["tool"]["setuptools"]["package-dir"]["bridge.configs"] == "config"


def test_shipped_configs_are_package_data() -> None:
    data = PYPROJECT["tool"]["setuptools"]["package-data"]["bridge.configs"]
    shipped = sorted(p.name for p in (ROOT / "config").glob("*.yaml"))
    assert data == ["*.yaml"] and "skatebot.yaml" in shipped and "paper.yaml" in shipped


def test_installed_layout_is_preferred(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With bridge/configs/ beside the module (as a wheel installs it), that folder is the shipped one."""
    pkg = tmp_path / "bridge"
    (pkg / "configs").mkdir(parents=True)
    monkeypatch.setattr(config_mod, "_PACKAGE_DIR", pkg)
    assert config_mod.shipped_config_dir() == pkg / "configs"
    (pkg / "configs").rmdir()
    assert config_mod.shipped_config_dir() == tmp_path / "config"


@pytest.mark.parametrize("given", ["skatebot", "paper", "config/skatebot.yaml", "config/paper.yaml"])
def test_config_found_from_any_folder(given: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    path = config_mod.resolve_config_path(given)
    assert path.is_file() and path.parent == config_mod.shipped_config_dir()


def test_a_local_file_beats_the_shipped_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "config").mkdir()
    mine = tmp_path / "config" / "skatebot.yaml"
    mine.write_text("name: mine\n")
    assert config_mod.resolve_config_path("config/skatebot.yaml") == Path("config/skatebot.yaml")
    with pytest.raises(ConfigError, match=r"nothere: config file not found \(shipped configs: paper, skatebot\)"):
        config_mod.resolve_config_path("nothere")


def test_cdpr_ik_default_config_from_another_folder(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "tools.cli", "ik", "--pose", "0", "0", "1500", "0", "0", "0", "--json"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert '"lengths_mm"' in p.stdout
