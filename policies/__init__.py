"""Policies: classic baselines (and, with the training issue, TorchRL actor-critics)."""

from .baselines import BASELINES, ReportPID, make_baseline

__all__ = ["BASELINES", "ReportPID", "make_baseline"]
