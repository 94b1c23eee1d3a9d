"""Tests of the mapper, the pose graph, the planner and the map files."""
