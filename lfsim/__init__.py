"""lfsim."""
