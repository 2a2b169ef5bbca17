"""One base for every task env: seed streams, specs, options, done/truncation and a masked auto-reset.

A task subclasses :class:`TaskEnv` and writes only its glue to the physics,
its observation, its reward and its termination, as pure tensor functions:

* :meth:`TaskEnv._carry_specs`: the entries (besides ``state`` and
  ``step_count``) a step reads back at the next step, e.g. the waypoint
  task's ``goal``; and :meth:`TaskEnv._output_specs`, the per-step figures
  that are observed but not read back (e.g. the pipeline's ``lost``).
* :meth:`TaskEnv._draw_reset` / :meth:`TaskEnv._draw_step`: every random
  number a reset / a step needs, drawn eagerly from the env's generators
  (``self.rng`` for episodes, ``self.noise_rng`` for per-step noise).
* :meth:`TaskEnv._initial` ``(draws, params) -> dict``: a fresh episode for
  every element (``state``, the carried entries, ``observation``).
* :meth:`TaskEnv._transition` ``(carry, action, draws, params, flags) -> dict``:
  one decision. ``carry`` holds the carried entries with ``step_count``
  already incremented, ``action`` is sanitised
  (:func:`~torchsub.envs.vehicles.base.sanitize_action`). It returns the next
  carried entries, ``observation``, ``reward``, ``terminated``, ``success``,
  ``success_position`` (all ``[B, 1]`` where scalar per element) and may
  return ``truncated`` (default: ``step_count >= max_steps`` and not
  terminated).

The base turns these into TorchRL's ``_reset``/``_step`` and overrides
``step_and_maybe_reset`` with a masked auto-reset: the finished elements'
entries are replaced by fresh ones with one ``where`` per entry, computed out
of place, so the step data a collector holds is never rewritten.

``compile=True`` (TorchRL's constructor keyword of every env, which calls
:meth:`TaskEnv.compile`) runs the step, the reset and the reset merge each as
one ``torch.compile`` graph of plain tensors (``dynamic=False``: one compile
per batch shape, seconds for the 4-DOF model, about a minute for the 6-DOF
model), while the TensorDict plumbing around them stays eager. This replaces
TorchRL's default, which traces the whole ``step_and_maybe_reset`` with its
TensorDict operations; the compiled graphs also serve the ``_step`` and
``_reset`` that a :class:`~torchrl.envs.TransformedEnv` calls.

Physical parameters are the env's, not the tensordict's: ``env.params`` (a
TensorDict of ``batch_size``, one set per element) is read by every step;
an in-place edit changes that element's physics from the next step on.
Domain randomisation (``randomise``) and random currents (``current_max``)
redraw them in place at each element's reset.

Memory layout: every per-element tensor the env makes (``state``, ``goal``,
``observation``, ``env.params``, ...) has the usual batch-first shape
``[B, k]`` but batch-innermost memory (strides ``(1, B)``, as
:func:`~torchsub.envs.vehicles.base.batch_inner` makes): one component of the whole
batch, ``x[:, i]``, is a contiguous row, so the elementwise physics
vectorises (strided columns measured several times slower on CPU, eager and
compiled). Shapes and values are unaffected; use ``.reshape``, not
``.view``, to flatten them.

Seeds: ``set_seed(s)`` seeds two ``torch.Generator`` streams, episode draws
(``rng``) and per-step noise (``noise_rng``, drawn for the whole batch every
step so that every controller evaluated on the same seed meets the same
noise at the same step of its first episode, however other elements end).
``set_seed(None)`` seeds them from the operating system's entropy (not
reproducible). :meth:`TaskEnv.rng_state` captures both and the parameters.
"""

from __future__ import annotations

import math
import os
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..checks import check_range
from ..vehicles.base import VehicleModel, batch_inner, sanitize_action

__all__ = ["TaskEnv", "RANDOMISED", "done_spec", "masked_where", "DEFAULT_MAX_TILT", "resolve_max_tilt", "last_steps",
           "episode_outcomes", "config_names", "tilt_and_spread"]

#: the attitude limit of the tasks in ArduSub's assisted modes (rad): |roll| and |pitch| above it end the episode
#: as a failure. 20°: a pilot's working envelope (a BlueROV2 flown in STABILIZE or depth hold stays near level).
DEFAULT_MAX_TILT = math.radians(20.0)


def resolve_max_tilt(model: VehicleModel, max_tilt: float | None) -> float | None:
    """The attitude limit (rad) a task applies, or None.

    ``None`` (the tasks' default): :data:`DEFAULT_MAX_TILT` when the model flies an assisted mode
    (``mode="stabilize"``/``"alt_hold"``), off in MANUAL (the report's vehicle had no limit, and the
    MANUAL figures of the docs were made without one, docs/assisted-modes.md). ``math.inf``: off. A limit on a model without
    roll and pitch (the 4-DOF ones) is refused.
    """
    has_tilt = model.has_roll_pitch
    if max_tilt is None:
        return DEFAULT_MAX_TILT if has_tilt and getattr(model, "assisted", False) else None
    if isinstance(max_tilt, bool) or not isinstance(max_tilt, (int, float)) or math.isnan(max_tilt) or max_tilt <= 0:
        raise ValueError(f"max_tilt must be a positive angle in rad (math.inf: off), got {max_tilt!r}")
    if math.isinf(max_tilt):
        return None
    if not has_tilt:
        raise ValueError(f"max_tilt: model {model.name} has no roll or pitch to limit")
    if max_tilt > math.pi:
        raise ValueError(f"max_tilt must be at most pi rad, got {max_tilt!r}")
    return float(max_tilt)

#: physical parameters scaled by the domain randomisation, per model
RANDOMISED = {"bluerov2_6dof": ("mass", "linear_damping", "quadratic_damping", "thrust_scale"),
              "bluerov2_4dof": ("lin", "quad", "gain")}

_DONE_KEYS = ("done", "terminated", "truncated")


def done_spec(batch_size, device) -> Composite:
    """``done``, ``terminated``, ``truncated``: boolean ``[*B, 1]`` each."""
    return Composite({k: Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device) for k in _DONE_KEYS},
                     shape=batch_size, device=device)


def masked_where(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` where ``mask`` (``[*B]``) holds, else ``b`` (``[*B, ...]``; the mask broadcast over the trailing dims)."""
    return torch.where(mask.reshape(*mask.shape, *([1] * (b.dim() - mask.dim()))), a, b)


def last_steps(rollout: TensorDictBase) -> torch.Tensor:
    """Index ``[B]`` (int64) of each episode's last step in a ``[B, T]`` rollout: its first done, else T − 1."""
    done = rollout["next", "done"].squeeze(-1)  # [B, T]
    return torch.where(done.any(-1), done.float().argmax(-1), done.shape[1] - 1)


def episode_outcomes(rollout: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """``(length [B] int64, success [B] bool)`` of each episode of a ``[B, T]`` rollout (success at its last step)."""
    first = last_steps(rollout)
    success = rollout["next", "success"].squeeze(-1).gather(-1, first.unsqueeze(-1)).squeeze(-1)
    return first + 1, success


def config_names(value: str | None, default: str) -> list[str]:
    """A config's comma-separated names (``"helix,line"``) as a list; ``default`` when not given."""
    return (value or default).split(",")


def tilt_and_spread(cfg) -> dict:
    """The 6-DOF tasks' shared options from a config: ``max_tilt`` where given, ``spread`` where on."""
    return {**({} if cfg.max_tilt is None else {"max_tilt": cfg.max_tilt}), **({"spread": True} if cfg.spread else {})}


def _fresh_seed() -> int:
    return int.from_bytes(os.urandom(8), "little") % (2**63)


def _noise_seed(seed: int) -> int:
    # the per-step noise stream: a fixed odd-multiplier mix of the episode seed
    return (int(seed) * 0x9E3779B1 + 0x632BE5AB) % (2**63)


class TaskEnv(EnvBase):
    """Base of the task envs (module docstring gives the contract).

    Args:
        model: the vehicle model (its ``default_params`` give ``env.params``).
        batch_size: vehicles stepped together; ``[B]`` unless the task allows more dims.
        device: torch device (CPU or CUDA).
        dtype: float32 (default) or float64.
        params: physical parameters, a TensorDict of ``batch_size`` with every key of the
            model's defaults; default the model's.
        randomise: relative range U(1 ± randomise) of the :data:`RANDOMISED` parameters,
            redrawn at every reset (0: off).
        current_max: north and east ocean current U(±current_max) m/s redrawn at every reset
            (models with a ``current`` parameter; 0: the model's own).
        spread: draw each episode's vehicle from the published spread (6-DOF: the envelope of the
            published parameter sets plus the geometry's uncertainty,
            :func:`torchsub.envs.vehicles.bluerov2_6dof.published_spread` states the distribution), at every reset;
            ``randomise`` then scales that draw.

    TorchRL's ``compile=`` constructor keyword (True or a dict of
    ``torch.compile`` options) compiles the pure parts (:meth:`compile`).
    """

    batch_locked = True
    #: False for tasks whose step runs host code (rendering, numpy filters): ``compile=True`` is refused
    compilable: ClassVar[bool] = True
    #: batch shapes with more than one dimension allowed
    multi_dim_batch: ClassVar[bool] = False

    def __init__(self, model: VehicleModel, batch_size=(1,), device=None, *, dtype: torch.dtype = torch.float32,
                 params: TensorDictBase | None = None, randomise: float = 0.0, current_max: float = 0.0,
                 spread: bool = False):
        batch_size = torch.Size(batch_size)
        if self.multi_dim_batch:
            if len(batch_size) == 0 or any(b < 1 for b in batch_size):
                raise ValueError(f"batch_size must be a non-empty shape of positive sizes, got {list(batch_size)}")
        elif len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size must be [B] with B >= 1, got {list(batch_size)}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        super().__init__(device=device, batch_size=batch_size)
        self.model, self.dtype_ = model, dtype
        self.randomise = float(check_range("randomise", randomise, 0.0, 0.5))
        self.current_max = float(check_range("current_max", current_max, 0.0, 2.0))
        if not isinstance(spread, bool):
            raise ValueError(f"spread must be True or False, got {spread!r}")
        self._spread = None
        if spread:
            draw = getattr(model, "published_spread", None)
            if draw is None:
                raise ValueError(f"spread: model {model.name} has no published spread (the 6-DOF BlueROV2 has)")
            self._spread = draw()
        self.spread = spread
        default = model.default_params(batch_size, device=self.device, dtype=dtype)
        if params is None:
            params = default
        else:
            if not isinstance(params, TensorDictBase):
                raise ValueError(f"params must be a TensorDict of batch_size {list(batch_size)}, got {type(params).__name__}")
            if tuple(params.batch_size) != tuple(batch_size):
                raise ValueError(f"params batch_size {list(params.batch_size)} != env batch_size {list(batch_size)}")
            missing = set(default.keys()) - set(params.keys())
            if missing:
                raise ValueError(f"params lack {sorted(missing)} for model {model.name}")
            params = params.to(self.device)
            check = getattr(model, "check_params", None)
            if check is not None:
                check(params)
        params = params.apply(batch_inner)  # a copy, batch innermost (see "Memory layout")
        self.base_params = params  # what randomisation scales; never written
        self.params = params.clone()
        self.rng = self.noise_rng = None

    #: the attitude limit (rad) this task applies, or None (:func:`resolve_max_tilt`); a task sets it
    max_tilt: float | None = None
    #: per-step figures (m, rad) of the step's entries that Gymnasium's ``info`` carries and pictures show
    info_keys: ClassVar[tuple[str, ...]] = ()

    def scene(self, entries: dict, index: int = 0) -> dict:
        """What a picture of element ``index`` shows besides the vehicle (:class:`torchsub.envs.render.Scene`'s
        keys: ``goal``, ``path``, ``pipe``, ``start``, ``figures``, ``camera``); a task adds its own. Host values.
        This default: the task's :attr:`info_keys` figures."""
        return {"figures": {k: float(entries[k][index, 0]) for k in self.info_keys if k in entries}}

    def ned_pose(self, pose: torch.Tensor) -> torch.Tensor:
        """NED position and heading ``[..., 4]`` of model-frame poses ``[..., 4]`` (goals; the inverse of
        :meth:`~torchsub.envs.vehicles.base.VehicleModel.pose_from_ned`)."""
        nav = self.model.navigation(self.model.initial_state(pose[..., :3], pose[..., 3]))
        return torch.cat((nav["position_ned"], nav["euler"][..., 2:3]), -1)

    def _over_tilt(self, state: torch.Tensor) -> torch.Tensor | None:
        """``[*B]`` True where |roll| or |pitch| exceeds :attr:`max_tilt` (None without a limit)."""
        if self.max_tilt is None:
            return None
        roll, pitch = self.model.roll_pitch(state)
        return (roll.abs() > self.max_tilt) | (pitch.abs() > self.max_tilt)

    def _ready(self, seed: int | None) -> None:
        """Build the specs and seed the streams; a task calls this at the end of its ``__init__``."""
        check_range("max_steps", getattr(self, "max_steps", None), 1, 10_000_000, integer=True)
        self.max_steps = int(self.max_steps)
        self._make_specs()
        self._carry_keys = ("state", "step_count", *self._carry_specs(), *self._reads)
        self._bool_keys = tuple(k for k, spec in self.observation_spec.items() if spec.dtype == torch.bool) + _DONE_KEYS
        #: what a reset writes into the next step's input (every observed entry and the done flags)
        self._reset_keys = (*self.observation_spec.keys(), *_DONE_KEYS)
        # a reset with host-side work (parameter redraws, tracks) cannot be one graph with the step
        self._reset_on_host = bool(self.randomise or self.current_max or self.spread) or type(self)._on_reset is not TaskEnv._on_reset
        self.eager()
        self.set_seed(seed)

    def compile(self, *, warmup: int | None = None, **kwargs) -> "TaskEnv":
        """Compile the step, the reset and the auto-reset merge (pure tensor functions); return ``self``.

        ``kwargs`` go to ``torch.compile`` (default ``dynamic=False``). ``warmup``
        is accepted for TorchRL's signature and has no effect: the first call of
        each graph compiles it. :meth:`eager` undoes it.
        """
        if not self.compilable or self.host_hooks:
            raise ValueError(f"{type(self).__name__} runs host code in its step (rendering, numpy filters): "
                             "compile is not available")
        kwargs.setdefault("dynamic", False)
        # Every compiled env (task, batch shape, dtype) is one more compilation of the same functions, and
        # dynamo gives up on a function after `recompile_limit` of them (8 by default), silently running it
        # eagerly from then on (measured: a benchmark building 6 envs fell back). Allow 64 per process.
        import torch._dynamo

        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
        self._step_fn = torch.compile(self._step_pure, **kwargs)
        self._reset_fn = torch.compile(self._reset_pure, **kwargs)
        self._merge_fn = torch.compile(self._merge_pure, **kwargs)
        self._fused_fn = torch.compile(self._fused_pure, **kwargs)
        self.compiled = True
        return self

    def eager(self) -> "TaskEnv":
        """Run the pure parts eagerly again (the default); return ``self``."""
        self._step_fn, self._reset_fn, self._merge_fn = self._step_pure, self._reset_pure, self._merge_pure
        self._fused_fn = self._fused_pure
        self.compiled = False
        return self

    # ------------------------------------------------------------------ params
    @property
    def params(self) -> TensorDictBase:
        """Per-element physical parameters (read by every step; edit in place, or assign a new TensorDict)."""
        return self._params

    @params.setter
    def params(self, value: TensorDictBase) -> None:
        if tuple(value.batch_size) != tuple(self.batch_size):
            raise ValueError(f"params batch_size {list(value.batch_size)} != env batch_size {list(self.batch_size)}")
        self._params = value
        self._param_dict = {k: v for k, v in value.items()}  # plain tensors for the pure functions

    # ------------------------------------------------------------------ specs
    @property
    def observation_dim(self) -> int:
        raise NotImplementedError

    def _unbounded(self, *shape, dtype=None) -> Unbounded:
        return Unbounded(shape=(*self.batch_size, *shape), device=self.device, dtype=dtype or self.dtype_)

    def _flag(self) -> Unbounded:
        return Unbounded(shape=(*self.batch_size, 1), device=self.device, dtype=torch.bool)

    def _carry_specs(self) -> dict:
        """Entries (besides ``state``, ``step_count``) the next step reads back: name -> fresh spec."""
        return {}

    def _output_specs(self) -> dict:
        """Observed per-step entries that are not carried (besides observation, success, success_position)."""
        return {}

    #: entries of :meth:`_output_specs` that the next step reads (e.g. the pipeline's ``lost``)
    _reads: tuple[str, ...] = ()

    def _state_specs(self) -> dict:
        return dict(state=self._unbounded(self.model.state_dim), **self._carry_specs(),
                    step_count=Bounded(0, self.max_steps, shape=(*self.batch_size, 1), dtype=torch.int64,
                                       device=self.device))

    @property
    def action_dim(self) -> int:
        return self.model.action_dim

    def _make_specs(self) -> None:
        B, dev = self.batch_size, self.device
        self.observation_spec = Composite(observation=self._unbounded(self.observation_dim), success=self._flag(),
                                          success_position=self._flag(), **self._output_specs(), **self._state_specs(),
                                          shape=B, device=dev)
        self.state_spec = Composite(**self._state_specs(), shape=B, device=dev)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, self.action_dim), dtype=self.dtype_, device=dev)
        self.reward_spec = self._unbounded(1)
        self.done_spec = done_spec(B, dev)

    # ------------------------------------------------------------------ seeds
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = _fresh_seed()
        elif isinstance(seed, bool) or not isinstance(seed, int):
            try:
                seed = int(seed)  # numpy integers
            except (TypeError, ValueError):
                raise ValueError(f"seed must be an integer or None, got {seed!r}") from None
        self.seed = int(seed)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(self.seed % (2**63))
        self.noise_rng = torch.Generator(device=self.device)
        self.noise_rng.manual_seed(_noise_seed(self.seed))
        self._seed_host_streams(self.seed)

    def _seed_host_streams(self, seed: int) -> None:
        """Seed any host-side (numpy) stream a task keeps; default none."""

    def rng_state(self) -> dict:
        """Both generator states and the current per-element parameters (exact checkpoint/resume)."""
        return {"reset": self.rng.get_state(), "noise": self.noise_rng.get_state(), "params": self.params.clone()}

    def set_rng_state(self, state: dict) -> None:
        self.rng.set_state(state["reset"])
        if "noise" in state:
            self.noise_rng.set_state(state["noise"])
        if "params" in state:
            self.params.update_(state["params"])

    def _uniform(self, lo, hi, *shape, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[*B, *shape]`` draws from U(lo, hi) on ``generator`` (default the episode stream ``rng``)."""
        rand = torch.rand((*self.batch_size, *shape), generator=generator or self.rng, device=self.device, dtype=self.dtype_)
        return batch_inner(lo + (hi - lo) * rand)

    def _normal(self, *shape, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[*B, *shape]`` standard-normal draws on ``generator`` (default the per-step stream ``noise_rng``)."""
        return batch_inner(torch.randn((*self.batch_size, *shape), generator=generator or self.noise_rng,
                                       device=self.device, dtype=self.dtype_))

    # ------------------------------------------------------------ task hooks
    def _draw_reset(self) -> dict:
        """Random numbers of a reset of every element (from ``self.rng``); default none."""
        return {}

    def _draw_step(self) -> dict:
        """Random numbers of one step (from ``self.noise_rng``): the model's dynamics noise by default."""
        return {"noise": self._normal(self.model.noise_dim)} if self.model.noise_dim else {}

    def _initial(self, draws: dict, params: dict) -> dict:
        raise NotImplementedError

    def _transition(self, carry: dict, action: torch.Tensor, draws: dict, params: dict, flags: tuple) -> dict:
        raise NotImplementedError

    def _on_reset(self, mask: torch.Tensor | None) -> None:
        """Host-side work before a reset of the elements in ``mask [B]`` (None: all): redraw parameters."""
        if not (self.randomise or self.spread or (self.current_max and "current" in self.params.keys())):
            return
        B = self.batch_size[0]
        mask = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None else mask
        fresh = self.base_params.clone()
        if self._spread is not None:
            ratio = fresh["volume"] / fresh["mass"]
            for k, (lo, hi, kind) in self._spread.items():
                lo_t, hi_t = fresh[k].new_tensor(lo), fresh[k].new_tensor(hi)
                u = self._uniform(0.0, 1.0, len(lo))
                draw = lo_t * (hi_t / lo_t) ** u if kind == "log" else lo_t + (hi_t - lo_t) * u
                fresh[k] = draw.reshape(fresh[k].shape)
            fresh["volume"] = fresh["mass"] * ratio
        if self.randomise:
            for k in RANDOMISED.get(self.model.name, ()):
                v = fresh[k]
                fresh[k] = v * self._uniform(1 - self.randomise, 1 + self.randomise, *v.shape[1:])
        if self.current_max and "current" in fresh.keys():
            fresh["current"] = torch.cat((self._uniform(-self.current_max, self.current_max, 2),
                                          fresh["current"].new_zeros(B, 1)), -1)
        for k, new in fresh.items():
            old = self.params[k]
            old.copy_(torch.where(mask.reshape(-1, *([1] * (new.dim() - 1))), new, old))

    #: True where a task post-processes steps on the host (:meth:`_after_step`, :meth:`_after_reset`)
    host_hooks: bool = False

    def _after_step(self, carry: dict, out: dict) -> dict:
        return out

    def _after_reset(self, out: dict, mask: torch.Tensor | None) -> dict:
        return out

    # ------------------------------------------------------------ pure parts
    def _step_pure(self, carry: dict, action: torch.Tensor, draws: dict, params: dict, flags: tuple) -> dict:
        step_count = carry["step_count"] + 1
        out = self._transition({**carry, "step_count": step_count}, sanitize_action(action), draws, params, flags)
        terminated = out["terminated"]
        if "truncated" not in out:
            out["truncated"] = (step_count >= self.max_steps) & ~terminated
        out["step_count"] = step_count
        out["done"] = terminated | out["truncated"]
        return self._pack(out)

    def _reset_pure(self, draws: dict, params: dict) -> dict:
        out = self._initial(draws, params)
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        # every entry its own tensor: TorchRL's partial reset writes with ``where(..., out=...)``
        out.update(step_count=torch.zeros((*self.batch_size, 1), dtype=torch.int64, device=self.device),
                   success=false, success_position=false.clone(), done=false.clone(), terminated=false.clone(),
                   truncated=false.clone())
        return self._pack(out)

    def _merge_pure(self, prev: dict, draws: dict, params: dict, mask: torch.Tensor) -> dict:
        fresh = self._reset_pure(draws, params)  # flags packed as floats (see _pack)
        return {k: masked_where(mask, fresh[k], v.to(fresh[k].dtype)) for k, v in prev.items()}

    def _fused_pure(self, carry: dict, action, draws: dict, reset_draws: dict, params: dict, flags: tuple):
        """One step and the fresh episodes of the elements it finished: ``(next entries, next step's input entries)``."""
        out = self._step_pure(carry, action, draws, params, flags)
        mask = out["done"].squeeze(-1) != 0
        return out, self._merge_pure({k: out[k] for k in self._reset_keys}, reset_draws, params, mask)

    def _pack(self, out: dict) -> dict:
        # Outputs batch innermost (module docstring), and boolean flags as floats: torch.compile's CPU
        # backend writes boolean outputs lane by lane (measured ~30 us per [4096, 1] flag); _unpack turns
        # them back into booleans outside the graph. (Keeping only the carried entries batch-innermost
        # measured no faster eagerly and slower compiled.)
        return {k: batch_inner(v.to(self.dtype_) if v.dtype == torch.bool else v) for k, v in out.items()}

    def _unpack(self, out: dict) -> dict:
        for k in self._bool_keys:
            if k in out:
                out[k] = out[k] != 0
        return out

    # ------------------------------------------------------------ plain tensors
    # The steps below work on plain dicts of tensors (no TensorDict): TorchRL's ``_step``/``_reset``/
    # ``_step_and_maybe_reset`` wrap them, and the Gymnasium and SB3 envs (envs.gym, envs.sb3) call them
    # directly, which is what makes a single-vehicle step cheap.
    def step_entries(self, entries: dict, action: torch.Tensor) -> dict:
        """One step of every element, on plain tensors.

        Args:
            entries: at least the carried entries (``state``, ``step_count`` and the task's), tensors of the
                env's batch as :meth:`reset_entries` or a previous step returned them.
            action: ``[*B, action_dim]`` in ``[-1, 1]`` (NaN neutralised, out of range saturated).

        Returns every next entry: ``observation``, ``reward``, ``done``/``terminated``/``truncated``,
        ``success``, the task's figures and the carried entries (one that the step left unchanged is the
        input tensor itself, not a copy).
        """
        self._check_action(action)
        carry = {k: entries[k] for k in self._carry_keys}
        out = self._unpack(self._step_fn(carry, batch_inner(action), self._draw_step(), self._param_dict,
                                         self.model.step_flags(self._param_dict)))
        if self.host_hooks:
            out = self._after_step(carry, out)
        return out

    def reset_entries(self, mask: torch.Tensor | None = None) -> dict:
        """Fresh episodes on plain tensors, one per element.

        ``mask`` (boolean ``[*B]``, None for all) names the elements being reset: only theirs have their
        parameters redrawn and their host-side state (filters, tracks) reset. The entries returned are fresh
        for every element; keep them where ``mask`` holds (:meth:`step_and_reset_entries` does).
        """
        self._on_reset(mask)
        out = self._unpack(self._reset_fn(self._draw_reset(), self._param_dict))
        if self.host_hooks:
            out = self._after_reset(out, mask)
        return out

    def step_and_reset_entries(self, entries: dict, action: torch.Tensor,
                               keep: torch.Tensor | None = None) -> tuple[dict, dict]:
        """One step, then the finished elements reset: ``(next entries, next step's input)``.

        The first dict is :meth:`step_entries`' result. The second is the same with every observed
        entry and the done flags replaced by a fresh episode's where ``done`` (computed out of place:
        the first is never rewritten). Without host-side work this is one graph (:meth:`compile`),
        which draws the episode numbers for the whole batch every step, also when no element finishes
        (so this stream differs from TorchRL's generic partial reset, which draws only at steps with a
        reset; each is reproducible from the seed). ``keep`` (boolean ``[*B]``): elements whose step the
        caller discards (Gymnasium's next-step auto-reset); they get no host-side reset (parameters,
        tracks, filters), and their entries in the second dict are not to be used.
        """
        host = self.host_hooks or self._reset_on_host
        if self.compiled and not host:
            self._check_action(action)
            carry = {k: entries[k] for k in self._carry_keys}
            out, merged = self._fused_fn(carry, batch_inner(action), self._draw_step(), self._draw_reset(),
                                         self._param_dict, self.model.step_flags(self._param_dict))
            out = self._unpack(out)
            return out, {**out, **self._unpack(merged)}
        # Step, then a reset only where an element finished. Without host work the episode numbers are drawn
        # every step, as the fused graph draws them, so eager and compiled runs meet the same episodes.
        out = self.step_entries(entries, action)
        draws = None if host else self._draw_reset()
        mask = out["done"].squeeze(-1)
        if keep is not None:
            mask = mask & ~keep
        if not bool(mask.any()):
            return out, out
        prev = {k: out[k] for k in self._reset_keys}
        if self.host_hooks:
            fresh = self.reset_entries(mask)
            merged = {k: masked_where(mask, fresh[k], v) for k, v in prev.items()}
        else:  # parameters (or tracks) redrawn on the host first, then one merge graph
            self._on_reset(mask)
            merged = self._unpack(self._merge_fn(prev, self._draw_reset() if draws is None else draws,
                                                 self._param_dict, mask))
        return out, {**out, **merged}

    # ------------------------------------------------------------ TorchRL
    def _check_action(self, action: torch.Tensor) -> None:
        self.model.check_action(action, self.batch_size)

    def _new_td(self, out: dict) -> TensorDictBase:
        # every value is a tensor of this env's batch and device, made just above: skip TensorDict's validation
        return TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        carry = {k: tensordict.get(k) for k in self._carry_keys}
        out = self.step_entries(carry, tensordict.get("action"))
        for k, v in out.items():  # a passed-through entry is copied: TorchRL's partial reset writes in place later
            if v is carry.get(k):
                out[k] = v.clone()
        return self._new_td(out)

    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor | None:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        return None if mask is None else mask.reshape(self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        return self._new_td(self.reset_entries(self._reset_mask(tensordict)))

    def _step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        """TorchRL's step-then-partial-reset in one pass: the finished elements' entries replaced out of place.

        The same contract as :meth:`torchrl.envs.EnvBase.step_and_maybe_reset`
        (``tensordict`` gains ``"next"``; the second tensordict is the next
        step's input, reset where done), without its generic checks: this env's
        steps already return complete, correctly shaped entries
        (:meth:`step_and_reset_entries`). Inputs TorchRL treats specially
        (partial steps ``"_step"``, a preset ``"next"``) take TorchRL's own path.
        """
        if "_step" in tensordict.keys() or "next" in tensordict.keys():
            return super()._step_and_maybe_reset(tensordict)
        if tensordict.device != self.device:
            tensordict = tensordict.to(self.device)
        self._assert_tensordict_shape(tensordict)
        out, nxt = self.step_and_reset_entries({k: tensordict.get(k) for k in self._carry_keys}, tensordict.get("action"))
        tensordict._set_str("next", self._new_td(out), validated=True, inplace=False)
        tensordict_ = self._step_mdp(tensordict)
        if nxt is not out:
            for k in self._reset_keys:
                tensordict_._set_str(k, nxt[k], validated=True, inplace=False)
        return tensordict, tensordict_
