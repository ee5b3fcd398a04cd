"""Using a trained model: load it, sample it, mesh it, fit it (:mod:`nphm_core.api.head_model`)."""

from nphm_core.api.head_model import FitResult, HeadModel
from nphm_core.api.observations import DepthMap

__all__ = ["DepthMap", "FitResult", "HeadModel"]
