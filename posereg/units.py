"""Units, stated once.

Everything in posereg outside the networks is in **millimetres** (as BOP files are):
clouds, poses, thresholds, CSVs and metrics. The networks see **metres**, as in the official
code; the learned registration method converts at its edge with :data:`M_PER_MM`.
"""

M_PER_MM = 1e-3
MM_PER_M = 1e3
# --- depth and mesh files in other units (register: --depth-units, --mesh-units) --------------------------

MM_PER = {"mm": 1.0, "cm": 10.0, "m": 1000.0}  # millimetres per unit
