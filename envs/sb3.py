"""Stable-Baselines3 ``VecEnv`` over one batched torch env (the optional ``sb3`` extra).

An SB3 user's script changes in one line, the import of ``make_vec_env``::

    from stable_baselines3 import PPO
    # from stable_baselines3.common.env_util import make_vec_env   # before: N copies of one env
    from torchsub.envs.sb3 import make_vec_env                                # after: N vehicles in one torch batch

    env = make_vec_env("torchsub/Waypoint-BlueROV2-4DOF-v0", n_envs=16, seed=0)
    model = PPO("MlpPolicy", env).learn(1_000_000)

:func:`make_vec_env` takes SB3's arguments, in SB3's order, and returns
:class:`TorchsubVecEnv` wrapped in SB3's ``VecMonitor``, as SB3's own wraps
every copy in ``Monitor`` (episode returns and lengths in ``infos``).
``VecNormalize``, ``VecFrameStack`` and SB3's other ``VecEnv`` wrappers work
over it unchanged.

Semantics (SB3's ``VecEnv`` contract, https://stable-baselines3.readthedocs.io/en/master/guide/vec_envs.html):

* auto-reset in the same step: a finished element's observation is its fresh
  episode's first, its last is ``infos[i]["terminal_observation"]``;
  ``dones = terminated | truncated`` and ``infos[i]["TimeLimit.truncated"]``
  marks a time limit, for SB3's bootstrapping;
* a finished element's info also carries the task's figures of its last step
  (``success``, ``is_success`` (SB3's name, logged as ``rollout/success_rate``),
  ``distance``, ...; :mod:`torchsub.envs.gym`); the others' infos are empty dicts
  (building the figures for every element every step would cost more than
  the step);
* ``seed(s)`` then ``reset()`` seeds the whole batch with ``s`` (the
  elements share the env's generators; SB3's per-element ``s + i`` is
  therefore not used); reset options (``set_options``) are refused, and
  ``reset_infos`` are empty dicts;
* the sub-envs are not separate objects: ``get_attr``/``set_attr`` reach the
  one :class:`~torchsub.envs.gym.TorchsubVectorEnv` (same value for every index),
  ``env_method`` calls its batched TorchRL env's method once (for all
  elements), ``env_is_wrapped`` is False.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

try:
    from stable_baselines3.common.vec_env import VecEnv, VecMonitor
except ImportError as exc:  # the optional extra
    raise ImportError("envs.sb3 needs Stable-Baselines3: pip install 'torchsub[sb3]'") from exc

from .gym import TorchsubVectorEnv

__all__ = ["TorchsubVecEnv", "make_vec_env"]


class TorchsubVecEnv(VecEnv):
    """``num_envs`` vehicles of one registered id (or task) as an SB3 ``VecEnv`` (module docstring).

    Args:
        env_id: a Gymnasium id of :mod:`torchsub.envs.gym` (``"torchsub/..."``) or a task name of :func:`torchsub.envs.make`.
        num_envs: vehicles stepped together.
        **make_kwargs: options of :func:`torchsub.envs.make` (``preset=``, ``compile=``, ...), over the id's own.
    """

    def __init__(self, env_id: str = "torchsub/Waypoint-BlueROV2-4DOF-v0", num_envs: int = 1, **make_kwargs):
        if env_id in gym.registry:
            spec = gym.registry[env_id]
            if spec.vector_entry_point is not TorchsubVectorEnv:
                raise ValueError(f"{env_id!r} is not a torchsub id; known: {sorted(k for k in gym.registry if k.startswith('torchsub/'))}")
            make_kwargs = {**spec.kwargs, **make_kwargs}
        else:
            make_kwargs = {"task": env_id, **make_kwargs}
        if make_kwargs.pop("autoreset_mode", "same_step") not in ("same_step",):
            raise ValueError("SB3's VecEnv resets finished elements in the same step: autoreset_mode cannot be changed")
        self.venv = TorchsubVectorEnv(num_envs, autoreset_mode="same_step", **make_kwargs)
        self.env_id = env_id
        self._actions = None
        super().__init__(self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space)

    @property
    def torchrl_env(self):
        """The underlying batched TorchRL env."""
        return self.venv.torchrl_env

    def reset(self):
        if any(self._options):
            raise ValueError(f"reset options are not supported by these envs, got {self._options[0]!r}")
        obs, info = self.venv.reset(seed=self._seeds[0])
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_async(actions) must come before step_wait()")
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if "final_obs" in info:
            final_obs, final = info["final_obs"], info["final_info"]
            keys = [k for k in final if not k.startswith("_")]
            for i in np.flatnonzero(dones):
                d = infos[i]
                d["terminal_observation"] = final_obs[i]
                d["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                for k in keys:
                    d[k] = final[k][i].item()
                d["is_success"] = d["success"]
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def _all(self, indices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self.venv, attr_name)] * len(self._all(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        if len(self._all(indices)) != self.num_envs:
            raise ValueError("set_attr reaches the one batched env: it can only set an attribute for every index")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        if len(self._all(indices)) != self.num_envs:
            raise ValueError("env_method calls the one batched TorchRL env: it can only be called for every index")
        result = getattr(self.venv.torchrl_env, method_name)(*method_args, **method_kwargs)
        return [result] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._all(indices))

    def get_images(self):
        """Each vehicle's frame with ``render_mode="rgb_array"`` (SB3's ``render()`` tiles them; its
        ``VecVideoRecorder`` records that), else None for each."""
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs


def make_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None, start_index: int = 0,
                 monitor_dir: str | None = None, wrapper_class=None, env_kwargs: dict | None = None,
                 vec_env_cls=None, vec_env_kwargs: dict | None = None, monitor_kwargs: dict | None = None,
                 wrapper_kwargs: dict | None = None) -> VecMonitor:
    """SB3's ``make_vec_env`` for the torchsub ids: one batched env of ``n_envs`` vehicles, in ``VecMonitor``.

    The same parameters, in SB3's order. ``env_kwargs`` go to :func:`torchsub.envs.make`; the batch is seeded
    with ``seed + start_index`` (its elements share the env's generators). ``monitor_dir`` and
    ``monitor_kwargs``' ``info_keywords`` go to ``VecMonitor`` (which always allows early resets, so
    ``allow_early_resets`` has nothing to change). The per-copy and process arguments
    (``wrapper_class``, ``vec_env_cls``, ``vec_env_kwargs``, ``wrapper_kwargs``) have no meaning for one
    batched env and are refused by name.
    """
    per_copy = {"wrapper_class": wrapper_class, "vec_env_cls": vec_env_cls, "vec_env_kwargs": vec_env_kwargs,
                "wrapper_kwargs": wrapper_kwargs}
    given = sorted(k for k, v in per_copy.items() if v)
    if given:
        raise ValueError(f"make_vec_env: {given} do not apply to one batched env "
                         "(there are no sub-processes or per-element wrappers)")
    monitor_kwargs = dict(monitor_kwargs or {})
    monitor_kwargs.pop("allow_early_resets", None)
    unknown = set(monitor_kwargs) - {"info_keywords"}
    if unknown:
        raise ValueError(f"make_vec_env: monitor_kwargs {sorted(unknown)} are not VecMonitor's (info_keywords)")
    venv = TorchsubVecEnv(env_id, n_envs, **(env_kwargs or {}))
    if seed is not None:
        venv.seed(seed + start_index)
    if monitor_dir is not None:
        import os

        os.makedirs(monitor_dir, exist_ok=True)
        monitor_kwargs["filename"] = os.path.join(monitor_dir, "monitor.csv")
    return VecMonitor(venv, **monitor_kwargs)
