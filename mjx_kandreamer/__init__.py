"""mjx-kandreamer: DreamerV3 with swappable KAN / FastKAN modules."""
