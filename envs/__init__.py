"""Batched, TensorDict-based underwater-vehicle environments (pure torch physics).

``envs.make(task, model=..., batch_size=[B], device=..., **overrides)`` builds a
TorchRL env; ``envs.list_tasks()`` / ``envs.list_models()`` list the registry.
Gymnasium ids are registered by importing :mod:`envs.gym`.
"""

from .registry import MODELS, TASKS, list_models, list_tasks, make, make_model

__all__ = ["make", "make_model", "MODELS", "TASKS", "list_models", "list_tasks"]
