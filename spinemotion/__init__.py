"""spinemotion: radiation-reduced, real-time 3D visualisation of spinal motion.

Robotic ultrasound at maximal bending is registered to a single neutral CBCT; live 2D ultrasound on
L1 then drives every vertebra in 3D. See DESIGN.md (in the shared folder) and docs/.
"""

__version__ = "0.1.0"
