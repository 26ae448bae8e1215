"""Tests of the lftrain package, one module per lftrain module."""
