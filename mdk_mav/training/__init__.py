"""Training: logs -> cached segments -> windows -> one gradient loop -> gate -> calibration -> checkpoint."""
