"""The names calib's functions accept, as plain data: methods, set-ups, built-in phantoms, orders.

Defined here, once, and imported by the modules that use them (which load
numpy, SciPy and OpenCV), so that the ``usnav`` parsers can offer them as
``choices`` without importing the library. This module imports nothing.
"""

__all__ = [
    "PROBE_METHODS",
    "BUILTIN_PHANTOM_NAMES",
    "DEPTH_ORDERS",
    "LATERAL_ORDERS",
    "LABELLINGS",
    "HAND_EYE_METHODS",
    "ROBOT_WORLD_METHODS",
    "ALL_HAND_EYE_METHODS",
    "HAND_EYE_SETUPS",
]

# calib.probe_calibration.calibrate_probe(method=...): seed 003, PLUS, seed 001, seed 004
PROBE_METHODS = ("svd", "linear", "lm", "five-wire")

# calib.phantoms_builtin.BUILTIN_PHANTOMS, in this order
BUILTIN_PHANTOM_NAMES = ("fcal-1.2", "fcal-2.0", "seed003-multilayer", "seed004-five-wire")

# calib.wire_segmentation: the patterns' order along the depth, the wires' order across
DEPTH_ORDERS = ("as-listed", "reversed")
LATERAL_ORDERS = ("left-to-right", "right-to-left")
# calib.probe_recording.run_probe_calibration(labelling=...)
LABELLINGS = ("auto",) + tuple(f"{d}/{lat}" for d in DEPTH_ORDERS for lat in LATERAL_ORDERS)

# calib.hand_eye: OpenCV's calibrateHandEye (AX = XB), calibrateRobotWorldHandEye (AX = ZB),
# and seed 004's trajectory method
HAND_EYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
ROBOT_WORLD_METHODS = ("shah", "li")
ALL_HAND_EYE_METHODS = (*HAND_EYE_METHODS, *ROBOT_WORLD_METHODS, "trajectory")
HAND_EYE_SETUPS = ("eye-to-hand", "eye-in-hand")
