"""The engine: what every process imports, on a robot as on the laptop.

The bus (typed pub/sub over Zenoh), settings, the clock map, the follower's control core, the
safety state machine, the topology core and the error tree. It imports only :mod:`protocols`
and its own modules; ``robots``, ``offboard`` and the laptop tools stand on it, never under it
(``tests/repo/test_layers.py``).
"""
