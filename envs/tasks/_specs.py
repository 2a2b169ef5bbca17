"""Spec and generator pieces shared by the task envs."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


def done_spec(batch_size, device) -> Composite:
    """``done``, ``terminated``, ``truncated``: boolean ``[*B, 1]`` each."""
    return Composite({k: Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device)
                      for k in ("done", "terminated", "truncated")}, shape=batch_size, device=device)


#: physical parameters scaled by the domain randomisation, per model
RANDOMISED = {"bluerov2_6dof": ("mass", "linear_damping", "quadratic_damping", "thrust_scale"),
              "bluerov2_4dof": ("lin", "quad", "gain")}


def draw_params(model, base: TensorDict, target: TensorDict, mask: torch.Tensor, randomise: float, current_max: float,
                uniform) -> None:
    """Redraw the per-element parameters of the elements in ``mask [B]``, in place in ``target``.

    Each :data:`RANDOMISED` parameter of ``model`` is ``base`` scaled by
    U(1 ± ``randomise``); where the model has a ``current`` parameter and
    ``current_max > 0``, north and east current are U(±``current_max``) m/s
    (down 0). ``uniform(lo, hi, *shape)`` draws ``[B, *shape]`` from the
    env's own generator. Elements outside ``mask`` keep their values.
    """
    params = base.clone()
    if randomise:
        for k in RANDOMISED.get(model.name, ()):
            v = params[k]
            params[k] = v * uniform(1 - randomise, 1 + randomise, *v.shape[1:])
    if current_max and "current" in params.keys():
        B = mask.shape[0]
        params["current"] = torch.cat((uniform(-current_max, current_max, 2), params["current"].new_zeros(B, 1)), -1)
    for k in params.keys(include_nested=True, leaves_only=True):
        new, old = params[k], target[k]
        old.copy_(torch.where(mask.reshape(-1, *([1] * (new.dim() - 1))), new, old))


def generator(device, seed) -> torch.Generator:
    """A ``torch.Generator`` on ``device`` seeded with ``seed`` (0 if None)."""
    g = torch.Generator(device=device)
    g.manual_seed(int(seed) if seed is not None else 0)
    return g


class SeededTaskEnv(EnvBase):
    """What the BlueROV2 task envs share: one ``torch.Generator``, per-element ``params``, and their specs.

    Subclasses set ``self.model``, ``self.dtype_``, ``self.base_params``,
    ``self.params``, ``self.current_max``, ``self.randomise``,
    ``self.max_steps`` and ``self.observation_dim``, then call
    :meth:`_make_specs` with their own state entries.
    """

    def _unbounded(self, *shape, dtype=None) -> Unbounded:
        return Unbounded(shape=(*self.batch_size, *shape), device=self.device, dtype=dtype or self.dtype_)

    def _td_spec(self, td: TensorDictBase) -> Composite:
        return Composite({k: self._td_spec(v) if isinstance(v, TensorDictBase) else
                          Unbounded(shape=v.shape, dtype=v.dtype, device=self.device) for k, v in td.items()},
                         shape=td.shape, device=self.device)

    def _make_specs(self, entries) -> None:
        """Specs from ``entries()``: a function returning the task's state entries as fresh spec objects
        (called twice: a spec may belong to one Composite only); ``state``, ``step_count`` and ``params`` are added."""
        B, dev = self.batch_size, self.device

        def state():
            return dict(state=self._unbounded(self.model.state_dim), **entries(),
                        step_count=Bounded(0, self.max_steps, shape=(*B, 1), dtype=torch.int64, device=dev),
                        params=self._td_spec(self.params))

        self.observation_spec = Composite(observation=self._unbounded(self.observation_dim),
                                          success=self._unbounded(1, dtype=torch.bool),
                                          success_position=self._unbounded(1, dtype=torch.bool), **state(), shape=B, device=dev)
        self.state_spec = Composite(**state(), shape=B, device=dev)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, self.model.action_dim), dtype=self.dtype_, device=dev)
        self.reward_spec = self._unbounded(1)
        self.done_spec = done_spec(B, dev)

    def _uniform(self, lo, hi, *shape) -> torch.Tensor:
        """``[B, *shape]`` draws from U(lo, hi) on the env's generator."""
        rand = torch.rand((self.batch_size[0], *shape), generator=self.rng, device=self.device, dtype=self.dtype_)
        return lo + (hi - lo) * rand

    def _redraw_params(self, tensordict) -> torch.Tensor:
        """Redraw currents and randomised parameters (``self.current_max``, ``self.randomise``) of the elements
        being reset (``tensordict["_reset"]``, all if absent); return that mask ``[B]``."""
        B = self.batch_size[0]
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None else mask.reshape(B)
        draw_params(self.model, self.base_params, self.params, mask, self.randomise, self.current_max, self._uniform)
        return mask

    def _set_seed(self, seed):
        # Two streams, as the waypoint env: resets draw from ``rng``; per-step noise (dynamics, sensors) from
        # ``noise_rng``, one whole-batch draw per step, so every controller evaluated on the same seed sees the
        # same noise at the same step of its first episode, whenever other elements reset.
        self.rng = generator(self.device, seed)
        self.noise_rng = generator(self.device, (int(seed) * 0x9E3779B1 + 0x632BE5AB) % (2**63))

    def rng_state(self) -> dict:
        """Both generator states and the current per-element parameters (for exact checkpoint/resume)."""
        return {"reset": self.rng.get_state(), "noise": self.noise_rng.get_state(), "params": self.params.clone()}

    def set_rng_state(self, state: dict) -> None:
        self.rng.set_state(state["reset"])
        if "noise" in state:
            self.noise_rng.set_state(state["noise"])
        if "params" in state:
            self.params.update_(state["params"])
