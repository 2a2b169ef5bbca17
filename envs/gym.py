"""Gymnasium registrations over the same torch code (no second physics copy).

>>> import gymnasium as gym
>>> import envs  # registers the ids below
>>> env = gym.make("torchsub/Waypoint-BlueROV2-4DOF-v0")
>>> obs, info = env.reset(seed=0)

(``gym.make("envs:torchsub/Waypoint-BlueROV2-4DOF-v0")`` imports the package
itself.) Each Gymnasium env wraps a TorchRL env of batch size 1 built
by :func:`envs.make`; keyword arguments of ``gym.make`` go to
:func:`envs.make` (``preset=``, ``reward=``, ``frame=``, ...).

Registered ids (v0 = first release; a behaviour change gets a new version):

============================================  ======================================
``torchsub/Waypoint-BlueROV2-4DOF-v0``        report's 4-DOF model, ``report`` preset
``torchsub/Waypoint-BlueROV2-6DOF-v0``        6-DOF, standard ``vectored`` frame
``torchsub/Waypoint-BlueROV2Heavy-6DOF-v0``   6-DOF, Heavy ``vectored_6dof`` frame
``torchsub/Tracking-BlueROV2-6DOF-v0``        trajectory tracking, 6-DOF ``vectored`` (``shapes=``, ...)
``torchsub/Hydrobatics-BlueROV2Heavy-v0``     360° manoeuvres, Heavy frame (``manoeuvres=``, ...)
============================================  ======================================

Observation and action spaces are ``Box`` float32 with the layouts of the
task env (:mod:`envs.tasks`); ``info`` carries ``success``,
``success_position`` and the task's figures: ``distance`` (m, waypoint),
``cross_track`` and ``heading_error`` (tracking), ``twist``, ``tilt``,
``heading``, ``drift`` and ``attitude_error`` (hydrobatics).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torchrl.envs.utils import step_mdp

from .registry import make

__all__ = ["TorchsubGymEnv", "GYM_IDS"]


#: per-step figures of each task copied into ``info`` (m, rad)
_INFO_KEYS = {"tracking": ("cross_track", "heading_error"), "hydrobatics": ("twist", "tilt", "heading", "drift", "attitude_error")}


class TorchsubGymEnv(gym.Env):
    """A single-vehicle Gymnasium view of a torchsub TorchRL env."""

    metadata = {"render_modes": []}

    def __init__(self, task: str = "waypoint", **make_kwargs):
        make_kwargs.setdefault("device", "cpu")
        self._task = task
        self._env = make(task, batch_size=[1], **make_kwargs)
        n_obs = self._env.observation_dim
        n_act = self._env.model.action_dim
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self._td = None

    @property
    def torchrl_env(self):
        """The underlying batched TorchRL env (batch size 1)."""
        return self._env

    def _obs(self, td) -> np.ndarray:
        return td["observation"][0].to(torch.float32).numpy()

    def _info(self, td) -> dict:
        info = {"success": bool(td["success"][0, 0]), "success_position": bool(td["success_position"][0, 0])}
        if self._task == "waypoint":
            info["distance"] = float((td["goal"][0, :3] - self._env.model.position(td["state"][0])).norm())
        for key in _INFO_KEYS.get(self._task, ()):
            info[key] = float(td[key][0, 0])
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        elif self._td is None:
            self._env.set_seed(int(self.np_random.integers(0, 2**62)))
        self._td = self._env.reset()
        return self._obs(self._td), self._info(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action has shape {a.shape}, expected {self.action_space.shape}")
        self._td["action"] = torch.as_tensor(a).unsqueeze(0).to(self._env.dtype_)
        out = self._env.step(self._td)
        nxt = out["next"]
        reward = float(nxt["reward"][0, 0])
        terminated, truncated = bool(nxt["terminated"][0, 0]), bool(nxt["truncated"][0, 0])
        self._td = step_mdp(out)
        return self._obs(nxt), reward, terminated, truncated, self._info(nxt)


GYM_IDS = {
    "torchsub/Waypoint-BlueROV2-4DOF-v0": dict(task="waypoint", model="bluerov2_4dof"),
    "torchsub/Waypoint-BlueROV2-6DOF-v0": dict(task="waypoint", model="bluerov2_6dof", frame="vectored"),
    "torchsub/Waypoint-BlueROV2Heavy-6DOF-v0": dict(task="waypoint", model="bluerov2_6dof", frame="vectored_6dof"),
    "torchsub/Tracking-BlueROV2-6DOF-v0": dict(task="tracking", model="bluerov2_6dof", frame="vectored"),
    "torchsub/Hydrobatics-BlueROV2Heavy-v0": dict(task="hydrobatics", model="bluerov2_6dof", frame="vectored_6dof"),
}

for _id, _kwargs in GYM_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=TorchsubGymEnv, kwargs=_kwargs, max_episode_steps=None)
