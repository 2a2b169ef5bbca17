"""The paper's learners (docs/spec.md §A3–A4) as batched update modules on TensorDicts, and its experiments.

Every learner is one row of a batch: ``L`` learners (5 repeats × several
variants) fly ``L`` vehicles of one :class:`~envs.tasks.pipeline.PipelineEnv`
together, each with its own weights, so the paper's whole experiment is one
batched loop. Networks are linear in normalised RBF features
(:class:`policies.rbf.NormalisedRBF`, the paper's grid of 1764 centres), so
every update is the paper's rule on the weights ``[L, n]``:

* :class:`CACLA` (van Hasselt & Wiering): critic ``θ += α_V δ ψ(s)``, actor
  ``φ += α_A [k·max(sgn δ, 0)(a_RL − A(s)) + (1 − k)(a_sup − A(s))] ψ(s)``
  (eq. 12; with ``k ≡ 1`` it is plain CACLA, eq. 7). Exploration: a
  skew-normal around ``A(s)`` with scale σ and shape ``γ(s)``
  (:class:`policies.skewnormal.SkewNormal`; γ ≡ 0 is the Gaussian), whose
  network is updated so that ``γ(s)`` moves by ``sgn(δ) sgn(a_RL − A(s)) Δγ``
  (weights ``+= step·ψ(s)/‖ψ(s)‖²``), clipped to ``|γ| ≤ γ_max = 1``
  (weights clipped; features sum to 1). Supervised learners execute
  ``a = k a_RL + (1 − k) a_sup`` with ``k(s)`` an RBF net starting at 0
  and growing by ``Δk = 0.05`` per visit at the visited state (the same
  normalised step), capped at 1.
* :class:`SARSA`: ``Q(s, a)`` on the state grid × 12 action centres (21 168
  features), greedy action by scanning −90°..90° in 9° steps, Gaussian
  exploration around it with the same σ schedule, ``Q += α_Q δ ψ(s, a)``.

Choices the text leaves open (docs/spec.md §A2), stated here and in the README: σ in
radians, linear from 1 to 0.01 over the episodes; actions clipped to ±90°;
``a`` in eq. 12 is the RL action (Rosenstein & Barto); SARSA's rate
``α_Q = 0.4`` (the critic's); a decision whose next state has lost the pipe
is a terminal transition with reward ``h`` (no bootstrap), and the decisions
flown by the search behaviour are not learnt from (their ``h`` still counts
in the episode return); episode truncation bootstraps; the greedy validation
run uses the actor alone (no supervisor blend).

The update modules read and write TensorDict keys (``features``,
``next_features``, ``reward``, ``terminal``, ``active``, ``action_rl``,
``supervisor_action``, ``k``, ``delta``), in the spirit of TorchRL's loss
modules; they hold their weights as buffers and update in place (these are
the paper's semi-gradient rules on linear nets, not losses to differentiate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn

from .rbf import PAPER_STATE_CENTRES, NormalisedRBF, paper_action_centres_rad
from .skewnormal import SkewNormal

__all__ = ["PaperConfig", "CACLA", "SARSA", "sigma_schedule", "state_features", "HALF_PI"]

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


def sigma_schedule(episode: int, episodes: int, cfg: PaperConfig) -> float:
    """σ of ``episode`` (0-based) of ``episodes``: linear from ``sigma_start`` to ``sigma_end``."""
    if episodes <= 1:
        return cfg.sigma_end
    return cfg.sigma_start + (cfg.sigma_end - cfg.sigma_start) * episode / (episodes - 1)


_STATE_RBF: NormalisedRBF | None = None


def state_features(obs: torch.Tensor) -> torch.Tensor:
    """ψ(s) ``[..., 1764]`` on the paper's grid (x1, y1, x2, u)."""
    global _STATE_RBF
    if _STATE_RBF is None:
        _STATE_RBF = NormalisedRBF(PAPER_STATE_CENTRES)
    return _STATE_RBF.to(obs.device)(obs.to(torch.float64)).to(obs.dtype)


class CACLA(nn.Module):
    """``L`` CACLA learners (module docstring); per learner a skew step ``Δγ`` and a supervised flag.

    Args:
        skew_step: ``[L]`` Δγ in shape units (the paper's 11.25°, 22.5°, 45° are 0.25, 0.5, 1); 0: Gaussian.
        supervised: ``[L]`` bool: blend with the supervisor through ``k(s)`` (supervised CACLA).
        n_features: RBF size (1764 for the paper's grid).
    """

    def __init__(self, skew_step: torch.Tensor, supervised: torch.Tensor, n_features: int, cfg: PaperConfig = PaperConfig()):
        super().__init__()
        L = skew_step.shape[0]
        self.cfg = cfg
        self.register_buffer("skew_step", skew_step.double().clone())
        self.register_buffer("supervised", supervised.bool().clone())
        for name in ("critic", "actor", "skew", "trust"):
            self.register_buffer(name, torch.zeros(L, n_features, dtype=torch.float64))

    def values(self, feats: torch.Tensor) -> dict:
        """V(s), A(s), γ(s), k(s), each ``[L]``, for features ``[L, n]``."""
        k = (feats * self.trust).sum(-1).clamp(0.0, 1.0)
        return {"value": (feats * self.critic).sum(-1), "mean": (feats * self.actor).sum(-1),
                "skew": (feats * self.skew).sum(-1).clamp(-self.cfg.gamma_max, self.cfg.gamma_max),
                "k": torch.where(self.supervised, k, torch.ones_like(k))}

    def act(self, feats: torch.Tensor, supervisor: torch.Tensor, sigma: float, generator: torch.Generator,
            explore: bool = True) -> dict:
        """RL action (sampled, or the mean if not ``explore``), executed action and k, each ``[L]`` rad."""
        v = self.values(feats)
        if explore:
            dist = SkewNormal(v["mean"], torch.full_like(v["mean"], sigma), v["skew"])
            a_rl = dist.sample_with(generator).clamp(-HALF_PI, HALF_PI)
            k = v["k"]
        else:
            a_rl, k = v["mean"].clamp(-HALF_PI, HALF_PI), torch.ones_like(v["k"])
        return {"action_rl": a_rl, "action": k * a_rl + (1 - k) * supervisor, "k": k}

    @torch.no_grad()
    def update(self, td: TensorDict) -> TensorDict:
        """One step of the rules on the learners where ``td["active"]``; writes ``td["delta"]``."""
        c = self.cfg
        f, nf = td["features"].double(), td["next_features"].double()
        active = td["active"]
        v = self.values(f)
        v_next = torch.where(td["terminal"], torch.zeros_like(v["value"]), (nf * self.critic).sum(-1))
        delta = torch.where(active, td["reward"].double() + c.gamma * v_next - v["value"], torch.zeros_like(v_next))
        a_rl = td["action_rl"].double()
        k = td["k"].double()
        self.critic += c.alpha_v * delta[:, None] * f
        err = k * (delta > 0) * (a_rl - v["mean"]) + (1 - k) * (td["supervisor_action"].double() - v["mean"])
        self.actor += c.alpha_a * torch.where(active, err, torch.zeros_like(err))[:, None] * f
        # γ(s) and k(s) move by exactly Δγ and Δk at the visited state: the weight step is
        # Δ·ψ(s)/‖ψ(s)‖² (a plain Δ·ψ(s) moves the net's output by only Δ·‖ψ(s)‖², 0.2–0.3 Δ here)
        g = f / (f * f).sum(-1, keepdim=True).clamp_min(1e-12)
        step = torch.sign(delta) * torch.sign(a_rl - v["mean"]) * self.skew_step
        self.skew.add_(step[:, None] * g).clamp_(-c.gamma_max, c.gamma_max)
        visit = (active & self.supervised).double() * c.delta_k
        self.trust.add_(visit[:, None] * g).clamp_(0.0, 1.0)
        td["delta"] = delta
        return td


class SARSA(nn.Module):
    """``L`` continuous-SARSA learners: RBF ``Q(s, a)`` with the action as a fifth input (module docstring)."""

    def __init__(self, L: int, n_state_features: int, cfg: PaperConfig = PaperConfig()):
        super().__init__()
        self.cfg = cfg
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
        a = (greedy + sigma * noise).clamp(-HALF_PI, HALF_PI)
        return {"action_rl": a, "action": a}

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
