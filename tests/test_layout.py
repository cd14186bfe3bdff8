"""The layers are installed inside `spinemotion`: no generic top-level import names."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LAYERS = ["drivers", "control", "perception", "fusion", "mock_hw"]


@pytest.mark.parametrize("cwd", [REPO, Path("/")], ids=["repo-root", "elsewhere"])
@pytest.mark.parametrize("layer", LAYERS)
def test_generic_name_does_not_import_but_the_package_does(layer, cwd):
    bare = subprocess.run([sys.executable, "-c", f"import {layer}"], cwd=cwd, capture_output=True, text=True)
    assert bare.returncode != 0
    assert "Error" in bare.stderr
    ok = subprocess.run([sys.executable, "-c", f"import spinemotion.{layer}"], cwd=cwd,
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
