"""The synthetic intervention table (issue 3): rendered sensors with exact ground truth."""
