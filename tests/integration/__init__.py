"""Tests of whole processes: routers, agents, fleets, firmware in simavr, an armhf userland."""
