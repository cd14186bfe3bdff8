"""Robot control: iiwa kinematics, Ruckig sweeps, contact-force control, safety supervisor, scan protocol."""

# This folder is installed as `spinemotion.control` (see setup.py); importing it under its folder name
# would give a second copy of every module, with its own globals, so refuse that early.
if __name__ != "spinemotion.control":
    raise ImportError("import spinemotion.control, not control: "
                      "the layer folders are mapped into the spinemotion package")
