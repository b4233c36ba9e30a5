"""Weights that ship with the package: a general DCP-MN, so the learned method runs without training first.

``dcp-mn.pt`` is a checkpoint like any ``best.pt`` (weights and configs only, no optimizer state);
``dcp-mn.json`` beside it records how it was made (recipe, steps, data, hours) and the bench figures it
reached. Continue training from it with ``posereg train --init $(python -m posereg.weights dcp-mn)``.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

SHIPPED = {"dcp-mn": "dcp-mn.pt"}  # model type → file in this package


def shipped_checkpoint(model: str) -> Path | None:
    """The shipped checkpoint of ``model`` as a file path, or None when none ships."""
    name = SHIPPED.get(model)
    if name is None:
        return None
    ref = resources.files(__name__) / name
    if not ref.is_file():
        return None
    return Path(str(ref))  # the package is installed as files (pip, editable or a checkout)


def shipped_info(model: str) -> dict:
    """The record beside the shipped checkpoint (empty when none ships)."""
    name = SHIPPED.get(model)
    ref = resources.files(__name__) / (name or "").replace(".pt", ".json")
    return json.loads(ref.read_text(encoding="utf-8")) if name and ref.is_file() else {}
