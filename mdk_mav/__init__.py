"""mdk-mav: a MAVLink digital twin built on a multi-layer deep Koopman model."""

__version__ = "0.1.0"

from mdk_mav import layout  # noqa: E402  (after __version__: checkpoint.py reads it)

# The quad's 10-D state, in this order everywhere (arrays, CSV columns, checkpoints); other frames:
# mdk_mav.layout.state_fields(n_motors) - N motors first, then the six pose channels.
STATE_FIELDS = layout.state_fields(4)
MOTORS = layout.motors(4)
POSE = layout.pose(4)
