"""Evaluation: fitting every model to single-view depth maps, surface metrics, reports."""
