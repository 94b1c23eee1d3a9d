"""The ``convoy`` command line (``convoy_runtime.cli.main:main``)."""
