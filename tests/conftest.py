"""Test-session settings: the per-model disk cache goes to a fresh folder, never the user's own (one for the
whole run: `make test`'s parallel workers, pytest-xdist, inherit the controller's, as concurrent runs may
share it); each worker uses one thread, so that two workers share two cores."""

from __future__ import annotations

import os
import tempfile


def pytest_configure(config) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER"):  # one of `make test`'s parallel workers: a core each
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    else:  # the controller (or a run without workers): its workers start after this, with its environment
        os.environ["POSEREG_CACHE_DIR"] = tempfile.mkdtemp(prefix="posereg-test-cache-")
