"""mdk-mav: a MAVLink digital twin built on a multi-layer deep Koopman model."""

__version__ = "0.1.0"

# The 10-D state, in this order everywhere (arrays, CSV columns, checkpoints).
STATE_FIELDS = ("m1", "m2", "m3", "m4", "x", "y", "z", "roll", "pitch", "yaw")
MOTORS = slice(0, 4)
POSE = slice(4, 10)
