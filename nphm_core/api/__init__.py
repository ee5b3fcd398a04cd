"""Using a trained model: load it, sample it, mesh it, fit it (:mod:`nphm_core.api.head_model`)."""

from nphm_core.api.head_model import HeadModel

__all__ = ["HeadModel"]
