"""Tests of the laptop tools: simulator, lockstep harnesses, operator tools, reports, the Pi bundle."""
