"""Tests of what robots import: bus, config, control laws and guard, the follower core, safety, topology."""
