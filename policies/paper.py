"""The paper's learners (docs/spec.md §A3–A4) as batched update modules on TensorDicts, and its experiments.

Every learner is one row of a batch: ``L`` learners (5 repeats × several
variants) fly ``L`` vehicles of one :class:`~torchsub.envs.tasks.pipeline.PipelineEnv`
together, each with its own weights, so the paper's whole experiment is one
batched loop. Networks are linear in normalised RBF features
(:class:`torchsub.policies.rbf.NormalisedRBF`, the paper's grid of 1764 centres), so
every update is the paper's rule on the weights ``[L, n]``:

* :class:`CACLA` (van Hasselt & Wiering): critic ``θ += α_V δ ψ(s)``, actor
  ``φ += α_A [k·max(sgn δ, 0)(a_RL − A(s)) + (1 − k)(a_sup − A(s))] ψ(s)``
  (eq. 12; with ``k ≡ 1`` it is plain CACLA, eq. 7). Exploration: a
  skew-normal around ``A(s)`` with scale σ and shape ``γ(s)``
  (:class:`torchsub.policies.skewnormal.SkewNormal`; γ ≡ 0 is the Gaussian), whose
  network is updated so that ``γ(s)`` moves by ``sgn(δ) sgn(a_RL − A(s)) Δγ``
  (weights ``+= step·ψ(s)/‖ψ(s)‖²``), clipped to ``|γ| ≤ γ_max = 1``
  (weights clipped; features sum to 1). Supervised learners execute
  ``a = k a_RL + (1 − k) a_sup`` with ``k(s)`` an RBF net starting at 0
  and growing by ``Δk = 0.05`` per visit at the visited state (the same
  normalised step), capped at 1.
* :class:`SARSA`: ``Q(s, a)`` on the state grid × 12 action centres (21 168
  features), greedy action by scanning −90°..90° in 9° steps, Gaussian
  exploration around it with the same σ schedule, ``Q += α_Q δ ψ(s, a)``.

Choices the text leaves open (docs/spec.md §A2) are a :class:`Reading`, one per
learner row, so that several readings train in one batch (``torchsub paper
--ablate``). The default reading: σ in radians, linear from 1 to 0.01 over the
episodes; RL actions clipped to ±90°; ``a`` in eq. 12 is the RL action
(Rosenstein & Barto); a lost pipe is no terminal state (the paper's episodes
run their 20 s with the search flying and ``h`` per decision): a decision into
a lost pipe gets ``h`` and bootstraps, and the critic learns on the search's
decisions too (the actor does not: their action is ignored); k capped at 1;
RBF widths half the largest gap between neighbouring centres. Fixed:
SARSA's rate ``α_Q = 0.4`` (the critic's); episode truncation bootstraps.

The update modules read and write TensorDict keys (``features``,
``next_features``, ``reward``, ``terminal``, ``active``, ``action_rl``,
``supervisor_action``, ``k``, ``delta``), in the spirit of TorchRL's loss
modules; they hold their weights as buffers and update in place (these are
the paper's semi-gradient rules on linear nets, not losses to differentiate).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from torchsub.envs.tasks.pipeline import SEARCHES

from .rbf import PAPER_STATE_CENTRES, NormalisedRBF, default_widths, paper_action_centres_rad
from .skewnormal import SkewNormal

__all__ = ["PaperConfig", "Reading", "READING_CHOICES", "parse_ablation", "reading_from", "CACLA", "SARSA", "sigma_schedule", "state_features",
           "HALF_PI", "WIDTHS", "DEFAULT_READING", "deviations"]

HALF_PI = math.pi / 2


@dataclass(frozen=True)
class PaperConfig:
    """Hyper-parameters of docs/spec.md §A2–A4 (paper values unless said)."""

    alpha_v: float = 0.4  # critic rate (paper)
    alpha_a: float = 0.2  # actor rate (paper)
    alpha_q: float = 0.4  # SARSA rate (not given: the critic's)
    gamma: float = 0.8  # discount (paper)
    sigma_start: float = 1.0  # exploration σ, rad (paper: 1 -> 0.01, linear per episode)
    sigma_end: float = 0.01
    gamma_max: float = 1.0  # skew cap (paper)
    delta_k: float = 0.05  # supervisor trust growth per visit (paper)


#: per reading of the RBF width (docs/spec.md §A3 "half the largest distance between centres"): σ_d per state dimension
WIDTHS: dict[str, tuple[float, ...]] = {
    "half_gap": tuple(default_widths(PAPER_STATE_CENTRES)),  # half the largest gap between neighbouring centres (default)
    "gap": tuple(2 * w for w in default_widths(PAPER_STATE_CENTRES)),  # the largest neighbouring gap
    "half_range": tuple(0.5 * (c[-1] - c[0]) for c in PAPER_STATE_CENTRES),  # half the largest distance between any two
}
#: σ unit -> radians per unit of the schedule's 1 -> 0.01 (docs/spec.md §A2: the unit is not given)
SIGMA_UNITS = {"rad": 1.0, "deg": math.pi / 180, "action": HALF_PI}


@dataclass(frozen=True)
class Reading:
    """One reading of the choices the paper leaves open (docs/spec.md §A2); the defaults are ``torchsub paper``'s.

    Learner: ``sigma`` the unit of the σ schedule (``rad``, ``deg``, or ``action``: units of the ±90° range);
    ``clip`` whether the RL action is clipped to ±90° before it is learnt from (the executed action always is);
    ``eq12`` the ``a`` of eq. 12, the ``rl`` action or the ``executed`` blend; ``lost`` how a decision into a
    lost pipe enters learning: ``bootstrap`` (h, then bootstrap from the lost state; the critic also learns on
    search decisions), ``terminal`` (reward h, no bootstrap; search decisions not learnt from) or
    ``ignore`` (not learnt from; h only in the return); ``k_cap`` the cap of k(s); ``widths`` the RBF widths
    (:data:`WIDTHS`). Environment (:class:`~torchsub.envs.tasks.pipeline.PipelineEnv`): ``radius`` the waypoint circle
    (m), ``camera`` the camera rectangle's half-width (m), ``search`` the safety behaviour.
    """

    sigma: str = "rad"
    clip: bool = True
    eq12: str = "rl"
    lost: str = "bootstrap"
    k_cap: float = 1.0
    widths: str = "half_gap"
    radius: float = 2.5
    camera: float = 1.0
    search: str = "rotate"

    def __post_init__(self):
        for name, value in vars(self).items():
            READING_CHOICES[name][0](value)  # raises on a bad value

    def changed(self) -> dict:
        """The fields that differ from the default reading."""
        d = Reading()
        return {k: v for k, v in vars(self).items() if getattr(d, k) != v}

    def label(self) -> str:
        """``default`` or ``name=value,...`` of the changed fields."""
        ch = self.changed()
        return ",".join(f"{k}={_fmt(v)}" for k, v in ch.items()) or "default"

    def env_options(self) -> dict:
        return {"radius": self.radius, "camera_lateral": self.camera, "search": self.search}


def _fmt(v) -> str:
    return ("on" if v else "off") if isinstance(v, bool) else str(v)


def _choice(name, known):
    def check(v):
        if v not in known:
            raise ValueError(f"reading {name}: unknown value {v!r}; known: {list(known)}")
        return v
    return check


def _number(name, lo, hi):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"reading {name}: must be a number in [{lo}, {hi}], got {v!r}")
        return float(v)
    return check


def _switch(name):
    def check(v):
        if not isinstance(v, bool):
            raise ValueError(f"reading {name}: must be on or off, got {v!r}")
        return v
    return check


#: reading field -> (check, parse from text, what it is)
READING_CHOICES = {
    "sigma": (_choice("sigma", SIGMA_UNITS), str, "unit of the exploration σ schedule 1 -> 0.01 (rad, deg, action = ×90°)"),
    "clip": (_switch("clip"), lambda t: {"on": True, "off": False}.get(t, t), "RL action clipped to ±90° before learning"),
    "eq12": (_choice("eq12", ("rl", "executed")), str, "the a of eq. 12: the RL action or the executed blend"),
    "lost": (_choice("lost", ("bootstrap", "terminal", "ignore")), str, "how a decision into a lost pipe is learnt"),
    "k_cap": (_number("k_cap", 0.0, 1.0), float, "cap of the supervisor trust k(s)"),
    "widths": (_choice("widths", WIDTHS), str, "RBF widths per state dimension"),
    "radius": (_number("radius", 0.5, 10.0), float, "waypoint circle radius (m)"),
    "camera": (_number("camera", 0.1, 10.0), float, "camera rectangle half-width (m)"),
    "search": (_choice("search", SEARCHES), str, "safety behaviour while the pipe is lost"),
}


#: the reading ``torchsub paper`` runs by default (docs/reproductions/paper.md, "What the paper's results depend on": why this one)
DEFAULT_READING = Reading()

#: choices the text leaves open that are not ablated (fixed in every reading)
FIXED_CHOICES = (
    "SARSA's rate α_Q = 0.4 (the critic's) and its exploration: Gaussian around the greedy action, the same σ schedule",
    "episode truncation after 20 decisions bootstraps",
    "right-turn training continues from the left-turn learners (weights, γ(s), k(s) kept; σ restarts at 1)",
    "start: 1 m along the first segment, lateral U(±0.3) m, heading U(±10°), surge U(0.2, 0.35) m/s; validation starts exactly on the pipe",
    "integration: RK4 at 0.1 s, 10 PD steps per 1 s decision",
    "validation tracks: ours (the paper's Fig. 4 geometry is not given), run to the track's end or 200 decisions",
)


def deviations(reading: Reading) -> list[str]:
    """Every choice of ``reading`` the text leaves open, ``name = value: what it is``, then the fixed ones."""
    return [f"{k} = {_fmt(v)}: {READING_CHOICES[k][2]}" for k, v in vars(reading).items()] + list(FIXED_CHOICES)


def parse_ablation(spec: str, flag: str = "--ablate") -> tuple[str, list]:
    """``"NAME=v1,v2"`` -> ``(NAME, [v1, v2])`` with typed, checked values (a clear ValueError naming ``flag`` otherwise)."""
    name, sep, values = spec.partition("=")
    name = name.strip()
    if not sep or not values.strip():
        raise ValueError(f"{flag} takes NAME=v1,v2,..., got {spec!r}")
    if name not in READING_CHOICES:
        raise ValueError(f"{flag}: unknown reading {name!r}; known: {sorted(READING_CHOICES)}")
    check, parse, _ = READING_CHOICES[name]
    out = []
    for text in values.split(","):
        text = text.strip()
        try:
            v = parse(text)
        except ValueError:
            raise ValueError(f"{flag} {name}: cannot read {text!r}") from None
        out.append(check(v))
    return name, out


def reading_from(specs) -> "Reading":
    """The default reading with ``torchsub paper --reading NAME=value`` changes laid over it (one value per name)."""
    changes = {}
    for spec in specs:
        name, values = parse_ablation(spec, "--reading")
        if name in changes:
            raise ValueError(f"--reading names {name!r} twice")
        if len(values) != 1:
            raise ValueError(f"--reading takes one value per name (NAME=value), got {spec!r}; use --ablate to vary it")
        changes[name] = values[0]
    return dataclasses.replace(DEFAULT_READING, **changes)


def sigma_schedule(episode: int, episodes: int, cfg: PaperConfig) -> float:
    """σ of ``episode`` (0-based) of ``episodes``: linear from ``sigma_start`` to ``sigma_end``."""
    if episodes <= 1:
        return cfg.sigma_end
    return cfg.sigma_start + (cfg.sigma_end - cfg.sigma_start) * episode / (episodes - 1)


_STATE_RBF: dict[str, NormalisedRBF] = {}


def state_features(obs: torch.Tensor, widths: str = "half_gap") -> torch.Tensor:
    """ψ(s) ``[..., 1764]`` on the paper's grid (x1, y1, x2, u), with the RBF widths :data:`WIDTHS` ``[widths]``."""
    if widths not in _STATE_RBF:
        _STATE_RBF[widths] = NormalisedRBF(PAPER_STATE_CENTRES, WIDTHS[widths])
    return _STATE_RBF[widths].to(obs.device)(obs.to(torch.float64)).to(obs.dtype)


def _reading_buffers(module: nn.Module, readings, L: int) -> None:
    """Per-row buffers of the learner-side readings (one :class:`Reading` per row; default: all default)."""
    readings = list(readings) if readings is not None else [Reading()] * L
    if len(readings) != L:
        raise ValueError(f"got {len(readings)} readings for {L} learners")
    module.register_buffer("sigma_scale", torch.tensor([SIGMA_UNITS[r.sigma] for r in readings], dtype=torch.float64))
    module.register_buffer("clip", torch.tensor([r.clip for r in readings]))
    module.register_buffer("eq12_executed", torch.tensor([r.eq12 == "executed" for r in readings]))
    module.register_buffer("k_cap", torch.tensor([r.k_cap for r in readings], dtype=torch.float64))


class CACLA(nn.Module):
    """``L`` CACLA learners (module docstring); per learner a skew step ``Δγ`` and a supervised flag.

    Args:
        skew_step: ``[L]`` Δγ in shape units (the paper's 11.25°, 22.5°, 45° are 0.25, 0.5, 1); 0: Gaussian.
        supervised: ``[L]`` bool: blend with the supervisor through ``k(s)`` (supervised CACLA).
        n_features: RBF size (1764 for the paper's grid).
        readings: one :class:`Reading` per learner (its σ unit, clipping, eq. 12 action and k cap); default: the default.
    """

    def __init__(self, skew_step: torch.Tensor, supervised: torch.Tensor, n_features: int, cfg: PaperConfig = PaperConfig(),
                 readings=None):
        super().__init__()
        L = skew_step.shape[0]
        self.cfg = cfg
        _reading_buffers(self, readings, L)
        self.register_buffer("skew_step", skew_step.double().clone())
        self.register_buffer("supervised", supervised.bool().clone())
        for name in ("critic", "actor", "skew", "trust"):
            self.register_buffer(name, torch.zeros(L, n_features, dtype=torch.float64))

    def values(self, feats: torch.Tensor) -> dict:
        """V(s), A(s), γ(s), k(s), each ``[L]``, for features ``[L, n]``."""
        k = torch.minimum((feats * self.trust).sum(-1).clamp_min(0.0), self.k_cap)
        return {"value": (feats * self.critic).sum(-1), "mean": (feats * self.actor).sum(-1),
                "skew": (feats * self.skew).sum(-1).clamp(-self.cfg.gamma_max, self.cfg.gamma_max),
                "k": torch.where(self.supervised, k, torch.ones_like(k))}

    def act(self, feats: torch.Tensor, supervisor: torch.Tensor, sigma: float, generator: torch.Generator,
            explore: bool = True) -> dict:
        """RL action (sampled, or the mean if not ``explore``), executed action and k, each ``[L]`` rad.

        ``sigma``: the schedule's value, in each row's unit (:class:`Reading` ``sigma``). The RL action is
        clipped to ±90° in rows that read ``clip``; the executed action always is.
        """
        v = self.values(feats)
        if explore:
            dist = SkewNormal(v["mean"], sigma * self.sigma_scale.to(v["mean"].dtype), v["skew"])
            a = dist.sample_with(generator)
            a_rl = torch.where(self.clip, a.clamp(-HALF_PI, HALF_PI), a)
            k = v["k"]
        else:
            a_rl, k = v["mean"].clamp(-HALF_PI, HALF_PI), torch.ones_like(v["k"])
        return {"action_rl": a_rl, "action": (k * a_rl + (1 - k) * supervisor).clamp(-HALF_PI, HALF_PI), "k": k}

    @torch.no_grad()
    def update(self, td: TensorDict) -> TensorDict:
        """One step of the rules; writes ``td["delta"]``.

        The critic learns where ``td["active"]``; the actor, γ(s) and k(s) where ``td["actor_active"]``
        (default: the same). ``td["action"]`` (the executed action) is eq. 12's ``a`` in rows reading
        ``eq12="executed"``; elsewhere ``td["action_rl"]`` is. The skew rule always uses the sampled RL action.
        """
        c = self.cfg
        f, nf = td["features"].double(), td["next_features"].double()
        active = td["active"]
        learn = td.get("actor_active", active)
        v = self.values(f)
        v_next = torch.where(td["terminal"], torch.zeros_like(v["value"]), (nf * self.critic).sum(-1))
        delta = torch.where(active, td["reward"].double() + c.gamma * v_next - v["value"], torch.zeros_like(v_next))
        a_rl = td["action_rl"].double()
        a12 = torch.where(self.eq12_executed, td["action"].double(), a_rl) if bool(self.eq12_executed.any()) else a_rl
        k = td["k"].double()
        self.critic += c.alpha_v * delta[:, None] * f
        d_actor = torch.where(learn, delta, torch.zeros_like(delta))
        err = k * (d_actor > 0) * (a12 - v["mean"]) + (1 - k) * (td["supervisor_action"].double() - v["mean"])
        self.actor += c.alpha_a * torch.where(learn, err, torch.zeros_like(err))[:, None] * f
        # γ(s) and k(s) move by exactly Δγ and Δk at the visited state: the weight step is
        # Δ·ψ(s)/‖ψ(s)‖² (a plain Δ·ψ(s) moves the net's output by only Δ·‖ψ(s)‖², 0.2–0.3 Δ here)
        g = f / (f * f).sum(-1, keepdim=True).clamp_min(1e-12)
        step = torch.sign(d_actor) * torch.sign(a_rl - v["mean"]) * self.skew_step
        self.skew.add_(step[:, None] * g).clamp_(-c.gamma_max, c.gamma_max)
        visit = (learn & self.supervised).double() * c.delta_k
        self.trust.add_(visit[:, None] * g)
        self.trust.copy_(torch.minimum(self.trust.clamp_min(0.0), self.k_cap[:, None]))  # each row's cap (Reading.k_cap)
        td["delta"] = delta
        return td


class SARSA(nn.Module):
    """``L`` continuous-SARSA learners: RBF ``Q(s, a)`` with the action as a fifth input (module docstring)."""

    def __init__(self, L: int, n_state_features: int, cfg: PaperConfig = PaperConfig(), readings=None):
        super().__init__()
        self.cfg = cfg
        _reading_buffers(self, readings, L)
        self.action_rbf = NormalisedRBF([paper_action_centres_rad()], [math.radians(9.0)])
        n_a = self.action_rbf.n_features
        self.register_buffer("weights", torch.zeros(L, n_state_features, n_a, dtype=torch.float64))
        self.register_buffer("scan", torch.linspace(-HALF_PI, HALF_PI, 21, dtype=torch.float64))  # 9° steps

    def q(self, feats: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``Q(s, a)`` for features ``[L, n]`` and actions ``[L]`` (or ``[L, m]`` -> ``[L, m]``)."""
        a = actions if actions.dim() == 2 else actions[:, None]
        fa = self.action_rbf(a.double().unsqueeze(-1))  # [L, m, n_a]
        out = torch.einsum("ln,lna,lma->lm", feats.double(), self.weights, fa)
        return out if actions.dim() == 2 else out[:, 0]

    def act(self, feats: torch.Tensor, sigma: float, generator: torch.Generator, explore: bool = True) -> dict:
        qs = self.q(feats, self.scan.expand(feats.shape[0], -1))
        greedy = self.scan[qs.argmax(-1)]
        if not explore:
            return {"action_rl": greedy, "action": greedy}
        noise = torch.randn(greedy.shape, generator=generator, dtype=greedy.dtype, device=greedy.device)
        a = greedy + sigma * self.sigma_scale.to(greedy.dtype) * noise
        a = torch.where(self.clip, a.clamp(-HALF_PI, HALF_PI), a)
        return {"action_rl": a, "action": a.clamp(-HALF_PI, HALF_PI)}

    @torch.no_grad()
    def update(self, td: TensorDict) -> TensorDict:
        """SARSA step for (s, a, r, s', a'): keys features, action_rl, reward, next_features, next_action, terminal, active."""
        c = self.cfg
        f = td["features"].double()
        q_sa = self.q(f, td["action_rl"])
        q_next = torch.where(td["terminal"], torch.zeros_like(q_sa), self.q(td["next_features"], td["next_action"]))
        delta = torch.where(td["active"], td["reward"].double() + c.gamma * q_next - q_sa, torch.zeros_like(q_sa))
        fa = self.action_rbf(td["action_rl"].double()[:, None])  # [L, n_a]
        self.weights += c.alpha_q * delta[:, None, None] * f[:, :, None] * fa[:, None, :]
        td["delta"] = delta
        return td
