"""Test-session settings: the per-model disk cache goes to a fresh folder, never the user's own."""

from __future__ import annotations

import os
import tempfile


def pytest_configure(config) -> None:
    os.environ["POSEREG_CACHE_DIR"] = tempfile.mkdtemp(prefix="posereg-test-cache-")
