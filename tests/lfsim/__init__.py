"""Tests of the lfsim package, one module per lfsim module."""
