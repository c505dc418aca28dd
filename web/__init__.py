"""gazetable.web layer."""
