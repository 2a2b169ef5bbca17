"""The interface every vehicle model implements.

A vehicle model is a small, stateless object that describes the shapes of its
state and action and exposes *pure* batched torch functions. It never owns a
random generator: where the dynamics need noise (the 4-DOF model's identified
disturbance) the caller draws standard-normal samples of ``noise_dim`` and
passes them in, so the task env keeps the one ``torch.Generator``.

Shapes: ``state: [..., state_dim]``, ``action: [..., action_dim]`` in
``[-1, 1]``, physical parameters a :class:`tensordict.TensorDict` with the same
leading batch shape (so every batch element can differ: domain randomisation).
"""

from __future__ import annotations

import abc
from typing import ClassVar, Sequence

import torch
from tensordict import TensorDict


class VehicleModel(abc.ABC):
    """Abstract batched vehicle model (see module docstring)."""

    #: registry name, e.g. ``"bluerov2_4dof"``
    name: ClassVar[str]
    #: length of the state vector
    state_dim: int
    #: names of the action axes, in order; every axis is in ``[-1, 1]``
    action_names: tuple[str, ...]
    #: control (decision) period in seconds
    dt: float
    #: standard-normal samples per step the dynamics consume (0: deterministic)
    noise_dim: int = 0
    #: names of the entries of :meth:`motion_features`
    motion_feature_names: tuple[str, ...]
    #: the vertical axis convention of :meth:`position` (documentation only)
    vertical: ClassVar[str] = "z down (NED)"
    #: +1 if a positive heave/throttle command drives :meth:`position` z up the
    #: axis (4-DOF report frame), −1 if it drives z negative (NED, throttle + is up)
    heave_sign: ClassVar[float] = -1.0

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @abc.abstractmethod
    def default_params(
        self, batch_shape: Sequence[int], device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
    ) -> TensorDict:
        """Physical parameters, one copy per batch element."""

    @abc.abstractmethod
    def initial_state(self, position: torch.Tensor, yaw: torch.Tensor, velocity: torch.Tensor | None = None) -> torch.Tensor:
        """State at rest (or with body ``velocity``) at ``position [..., 3]`` (m) and ``yaw [...]`` (rad)."""

    @abc.abstractmethod
    def position(self, state: torch.Tensor) -> torch.Tensor:
        """Earth-frame position ``[..., 3]`` (m)."""

    @abc.abstractmethod
    def yaw(self, state: torch.Tensor) -> torch.Tensor:
        """Heading ``[...]`` (rad, not wrapped)."""

    @abc.abstractmethod
    def motion_features(self, state: torch.Tensor) -> torch.Tensor:
        """Pose-free part of the observation: body velocities (and attitude where modelled)."""

    @abc.abstractmethod
    def step(
        self, state: torch.Tensor, action: torch.Tensor, params: TensorDict, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Advance ``dt`` seconds under ``action`` (already finite and in ``[-1, 1]``)."""

    @abc.abstractmethod
    def state_from_navigation(
        self, position_ned: torch.Tensor, velocity_ned: torch.Tensor, euler: torch.Tensor, body_rates: torch.Tensor
    ) -> torch.Tensor:
        """The model's state from a navigation solution (what an autopilot reports).

        Args (all ``[..., 3]``): position (m, NED from home), velocity (m/s,
        NED), ``[roll, pitch, yaw]`` (rad, ZYX Euler angles body->NED) and body
        angular rates ``[p, q, r]`` (rad/s) — MAVLink ``LOCAL_POSITION_NED``
        and ``ATTITUDE``. The inverse of :meth:`navigation`.
        """

    def pose_from_ned(self, position_ned: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """``[..., 4]`` = model-frame position and yaw of NED points ``[..., 3]`` with headings ``[...]`` (goals, references)."""
        zero = torch.zeros_like(position_ned)
        euler = torch.cat((zero[..., :2], yaw.unsqueeze(-1)), -1)
        state = self.state_from_navigation(position_ned, zero, euler, zero)
        return torch.cat((self.position(state), yaw.unsqueeze(-1)), -1)

    @abc.abstractmethod
    def navigation(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"position_ned", "velocity_ned", "euler", "body_rates"}`` (each ``[..., 3]``) of a state."""

    def kernel(self):
        """The model's pure step kernel, through ``torch.compile`` if ``self.compile``.

        Subclasses implement ``_kernel(state, action, params, *flags)`` with no
        host syncs or data-dependent Python branches, so that it compiles to one
        graph; ``step`` computes any flags eagerly and calls this.
        """
        if not getattr(self, "compile", False):
            return self._kernel
        cache = self._cache  # a non-compared dataclass field of every model
        if "fn" not in cache:
            kernel = self._kernel

            def pure_kernel(state, action, params, *flags):  # a plain function: dynamo captures this frame only
                return kernel(state, action, params, *flags)

            compiled = torch.compile(pure_kernel, dynamic=False)
            # TensorDict params enter as a plain dict of tensors (no TensorDict guards)
            cache["fn"] = lambda state, action, params, *flags: compiled(
                state, action, params if isinstance(params, dict) else dict(params.items()), *flags
            )
        return cache["fn"]

    def check_action(self, action: torch.Tensor, batch_shape: Sequence[int]) -> None:
        """Raise a clear ``ValueError`` if ``action`` has the wrong shape."""
        expected = (*batch_shape, self.action_dim)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{self.name}: action has shape {tuple(action.shape)}, expected {expected} "
                f"(axes {', '.join(self.action_names)})"
            )


def sanitize_action(action: torch.Tensor) -> torch.Tensor:
    """Neutralise NaN (-> 0, the neutral command) and saturate to ``[-1, 1]``.

    This is the documented policy for non-finite actions in every env of this
    project: a NaN axis is *neutralised* (treated as a centred stick),
    ``±inf`` saturates to ``±1`` like any out-of-range command. The physics
    therefore never sees a non-finite input.
    """
    return torch.nan_to_num(action, nan=0.0, posinf=1.0, neginf=-1.0).clamp(-1.0, 1.0)
