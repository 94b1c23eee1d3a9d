"""Tests of the agent and its drivers, against virtual devices in this process."""
