"""What a test needs from the machine: skipped with the package to install outside CI, a failure
in CI (CI=true), where `tools/system_deps.sh` has installed everything the suite uses."""
from __future__ import annotations

import os
import shutil

import pytest


def in_ci() -> bool:
    """True when CI=true (or 1/yes)."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def need_tool(name: str, package: str) -> str:
    """The path of program `name`; skip (CI: fail) naming the Debian package when it is missing."""
    path = shutil.which(name)
    if path is None:
        msg = f"{name} is not installed (Debian package {package}: bash tools/system_deps.sh installs it)"
        if in_ci():
            pytest.fail(f"CI: {msg}", pytrace=False)
        pytest.skip(msg)
    return path
