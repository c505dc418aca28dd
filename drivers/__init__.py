"""gazetable.drivers layer."""
