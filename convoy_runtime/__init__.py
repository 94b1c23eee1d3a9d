"""convoy-runtime: a Zenoh-based runtime for a convoy of small wheeled robots.

The public engine lives in submodules: :mod:`convoy_runtime.engine.bus` (typed pub/sub over Zenoh),
:mod:`convoy_runtime.engine.config` (settings), :mod:`convoy_runtime.engine.control` (follower laws, history,
safety), :mod:`convoy_runtime.tools.sim` (world simulator and lockstep harness).
"""

__version__ = "0.1.0"
