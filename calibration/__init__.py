"""gazetable.calibration layer."""
