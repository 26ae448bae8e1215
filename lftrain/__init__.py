"""lftrain."""
