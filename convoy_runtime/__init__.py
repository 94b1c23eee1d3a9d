"""convoy-runtime: a Zenoh-based runtime for a convoy of small wheeled robots.

The packages, bottom to top (each imports only those below it; ``tests/repo/test_layers.py``):

- :mod:`protocols`: the wire (messages, key space, codecs of the Arduino and scanner links);
- :mod:`convoy_runtime.engine`: what every process imports (bus, config, control, safety,
  topology, clock);
- :mod:`robots` (the agent on each robot) and :mod:`offboard` (the laptop's mapper and planner);
- :mod:`convoy_runtime.tools`: the laptop tools (simulated world, launcher, demos, benchmarks,
  operator tools, reports);
- :mod:`convoy_runtime.cli`: the ``convoy`` command.
"""

__version__ = "0.1.0"
