"""Fusion: calibration chain, CBCT spine model, kinematic model, registration, bend tracking."""

# This folder is installed as `spinemotion.fusion` (see setup.py); importing it under its folder name
# would give a second copy of every module, with its own globals, so refuse that early.
if __name__ != "spinemotion.fusion":
    raise ImportError(
        "import spinemotion.fusion, not fusion: the layer folders are mapped into the spinemotion package"
    )
