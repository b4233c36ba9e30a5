"""The network a :class:`~posereg.models.config.ModelConfig` names: DCP-MN or an IDAM variant."""

from __future__ import annotations

from torch import nn

from posereg.models.config import IDAM_TYPES, ModelConfig


def build_model(config: ModelConfig) -> nn.Module:
    """The network for ``config.model``."""
    if config.model == "dcp-mn":
        from posereg.models.dcp import DCPNet

        return DCPNet(config)
    if config.model in IDAM_TYPES:
        from posereg.models.idam import IDAMNet  # lazy: IDAM(FPFH) loads Open3D

        return IDAMNet(config)
    raise ValueError(f"no network for model type {config.model!r}")
