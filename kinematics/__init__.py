"""Kinematics of the 8-rope CDPR: pure numpy/scipy/numba on arrays and plain dicts (no files, no CAN)."""
