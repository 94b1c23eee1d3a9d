"""``python -m convoy_runtime.cli`` is ``convoy`` (used to start child processes)."""

from convoy_runtime.cli.main import main

main()
