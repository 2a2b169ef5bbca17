"""Batched, TensorDict-based underwater-vehicle environments (pure torch physics).

``envs.make(task, model=..., batch_size=[B], device=..., **overrides)`` builds a
TorchRL env; ``envs.list_tasks()`` / ``envs.list_models()`` list the registry.
Importing :mod:`torchsub.envs` registers the Gymnasium ids of :mod:`torchsub.envs.gym`, so
``import envs`` then ``gym.make("torchsub/Waypoint-BlueROV2-4DOF-v0")`` works,
and so does ``gym.make("torchsub.envs:torchsub/Waypoint-BlueROV2-4DOF-v0")`` with no
import of ours (Gymnasium imports the module named before the colon).
``gym.make_vec(id, num_envs=N)`` builds a native Gymnasium vector env over one
batched torch env, and :mod:`torchsub.envs.sb3` an SB3 ``VecEnv`` (optional extra).
Gymnasium 1.x has no entry-point plugin loading (the ``gymnasium.envs``
group of Gymnasium 0.2x was removed in 1.0), so nothing registers the ids
before one of these imports.
"""

from . import gym as _gym  # noqa: F401  (registers the Gymnasium ids)
from .registry import MODELS, TASKS, list_models, list_tasks, make, make_model

__all__ = ["make", "make_model", "MODELS", "TASKS", "list_models", "list_tasks", "describe"]


def describe() -> dict:
    """The registry as data: tasks, models, the waypoint task's presets and rewards, the Gymnasium ids (``torchsub envs``)."""
    from .tasks.waypoint import PRESETS, REWARDS

    return {"tasks": list_tasks(), "models": list_models(), "presets": sorted(PRESETS), "rewards": sorted(REWARDS),
            "gymnasium_ids": sorted(_gym.GYM_IDS)}
