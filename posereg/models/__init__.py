"""Registration networks: Match Normalization, DGCNN, DCP transformer, Sinkhorn matcher, DCP-MN."""

from posereg.models.build import build_model
from posereg.models.config import ModelConfig
from posereg.models.dcp import DCPNet
from posereg.models.matchnorm import MatchNorm, match_norm
from posereg.models.prediction import Prediction
from posereg.models.sinkhorn import log_sinkhorn, log_softmax_matcher

__all__ = [
    "DCPNet",
    "MatchNorm",
    "ModelConfig",
    "Prediction",
    "build_model",
    "log_sinkhorn",
    "log_softmax_matcher",
    "match_norm",
]
