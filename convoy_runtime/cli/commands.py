"""Commands registered on the ``convoy`` app beyond the setup ones in :mod:`.main`."""

from __future__ import annotations
