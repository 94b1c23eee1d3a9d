"""The laptop tools: the simulated world, the launcher and demos, benchmarks, operator tools.

They stand above ``robots`` and ``offboard`` (a demo starts agents and the offboard service, a
benchmark steps their code) and run on the laptop or in CI, never on a robot. Only
:mod:`convoy_runtime.cli` stands above them (``tests/repo/test_layers.py``).
"""
