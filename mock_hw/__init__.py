"""Mock hardware: phantom, CBCT and B-mode simulators, wire-level device emulators."""

# This folder is installed as `spinemotion.mock_hw` (see setup.py); importing it under its folder name
# would give a second copy of every module, with its own globals, so refuse that early.
if __name__ != "spinemotion.mock_hw":
    raise ImportError("import spinemotion.mock_hw, not mock_hw: "
                      "the layer folders are mapped into the spinemotion package")
