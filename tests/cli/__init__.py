"""Tests of the convoy command line."""
