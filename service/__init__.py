"""gazetable.service layer."""
