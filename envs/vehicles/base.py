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

    #: whether :meth:`roll_pitch` exists (False for the 4-DOF models: no roll or pitch state)
    has_roll_pitch: ClassVar[bool] = False

    def roll_pitch(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Roll and pitch ``[...]`` each (rad, ZYX Euler), for models with :attr:`has_roll_pitch`."""
        raise NotImplementedError(f"{self.name} has no roll or pitch")

    @abc.abstractmethod
    def navigation(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{"position_ned", "velocity_ned", "euler", "body_rates"}`` (each ``[..., 3]``) of a state."""

    def step_flags(self, params) -> tuple:
        """Host-side flags of one step (Python values computed eagerly, e.g. "is there a current?"); default none.

        Computed once per step outside any compiled region and passed to :meth:`advance`.
        """
        return ()

    @abc.abstractmethod
    def advance(self, state: torch.Tensor, action: torch.Tensor, params, noise: torch.Tensor | None, flags: tuple) -> torch.Tensor:
        """The pure step behind :meth:`step`: no checks, no host syncs, no data-dependent Python branches.

        ``params`` is a TensorDict or a plain dict of its tensors, ``flags``
        come from :meth:`step_flags`. Safe inside ``torch.compile`` (the task
        envs' ``compile=True`` traces it as part of the whole step).
        """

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
    # NaN is the one value unequal to itself; clamp saturates ±inf (written with a comparison rather than
    # nan_to_num, whose NaN test torch.compile's CPU backend runs lane by lane)
    return torch.where(action != action, torch.zeros_like(action), action).clamp(-1.0, 1.0)


def stack_last(rows) -> torch.Tensor:
    """``[..., k]`` from ``k`` tensors ``[...]``, each component one contiguous block of memory.

    The same values as ``torch.stack(rows, -1)``, laid out component-first
    (batch innermost): reading one component of a batch, ``x[..., i]``, is
    then a contiguous row, which is what makes elementwise physics over a
    large batch vectorise (strided ``[B, k]`` columns run several times slower
    on CPU, eager or compiled).
    """
    return torch.stack(tuple(rows), 0).movedim(0, -1)


def batch_inner(x: torch.Tensor) -> torch.Tensor:
    """``x`` with its leading (batch) dimension innermost in memory (a copy unless it already is); same values and shape."""
    if x.dim() < 2 or x.stride(0) == 1:
        return x
    return x.movedim(0, -1).contiguous().movedim(-1, 0)
