"""Policies: classic baselines, TorchRL actor-critics and their training, the paper's RBF learners."""

from .baselines import BASELINES, ReportPID, make_baseline, make_controller

__all__ = ["BASELINES", "ReportPID", "make_baseline", "make_controller"]
