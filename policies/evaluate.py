"""Batched evaluation: one episode per batch element, metrics as a dict.

Every batch element of the env runs exactly one episode (its first), so
``episodes`` episodes take ``max_steps`` batched steps, not ``episodes`` times
that. Metrics follow SPEC B: success rate (with and without the heading
condition), return and episode length (mean and standard deviation).
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase

__all__ = ["run_episodes", "episode_metrics", "evaluate", "tracking_metrics"]


@torch.no_grad()
def run_episodes(env, policy, max_steps: int | None = None) -> TensorDictBase:
    """Roll ``env`` (batch ``[B]``) for ``max_steps`` steps without auto-reset.

    Returns the rollout ``[B, T]``; steps after an element's first ``done`` are
    masked out by :func:`episode_metrics`.
    """
    steps = max_steps or getattr(env, "base_env", env).max_steps
    return env.rollout(steps, policy=policy, break_when_any_done=False, auto_reset=True)


def episode_metrics(rollout: TensorDictBase) -> dict:
    """Per-episode success, return and length from a ``[B, T]`` rollout."""
    done = rollout["next", "done"].squeeze(-1)  # [B, T]
    B, T = done.shape
    any_done = done.any(-1)
    first = torch.where(any_done, done.float().argmax(-1), torch.full((B,), T - 1, device=done.device))
    t = torch.arange(T, device=done.device).expand(B, T)
    alive = t <= first.unsqueeze(-1)
    reward = rollout["next", "reward"].squeeze(-1)
    returns = (reward * alive).sum(-1).double()
    lengths = (first + 1).double()
    idx = first.unsqueeze(-1)
    success = rollout["next", "success"].squeeze(-1).gather(-1, idx).squeeze(-1)
    success_pos = rollout["next", "success_position"].squeeze(-1)
    # position-only success: the position condition was met at some step of the episode
    success_pos = (success_pos & alive).any(-1)

    def std(x):
        return float(x.std(unbiased=False)) if x.numel() > 1 else 0.0

    return {
        "episodes": int(B),
        "success_rate": float(success.double().mean()),
        "success_rate_position_only": float(success_pos.double().mean()),
        "mean_return": float(returns.mean()),
        "std_return": std(returns),
        "mean_length": float(lengths.mean()),
        "std_length": std(lengths),
        "unfinished": int((~any_done).sum()),
    }


def evaluate(env, policy) -> dict:
    """Run one episode per batch element and return :func:`episode_metrics` plus wall time."""
    start = time.perf_counter()
    rollout = run_episodes(env, policy)
    metrics = episode_metrics(rollout)
    metrics["wall_time_s"] = round(time.perf_counter() - start, 3)
    return metrics


def tracking_metrics(rollout: TensorDictBase, ref_len: torch.Tensor, dt: float | None = None) -> dict:
    """Per-episode tracking figures of a ``[B, T]`` rollout of :class:`envs.tasks.tracking.TrackingEnv`.

    ``success_rate`` (path completed), ``completion`` (fraction of the path's
    points reached before the episode ended), ``cross_track_rms_m`` and
    ``cross_track_max_m`` (means over episodes of each episode's RMS and
    maximum), ``heading_rms_rad``, ``mean_length`` (decisions) and, given
    the control period ``dt``, ``time_s``; the per-episode tensors under
    ``"per_episode"``.
    """
    done = rollout["next", "done"].squeeze(-1)
    B, T = done.shape
    first = torch.where(done.any(-1), done.float().argmax(-1), torch.full((B,), T - 1, device=done.device))
    ct = rollout["next", "cross_track"].squeeze(-1).detach()
    alive = torch.arange(T, device=done.device).expand(B, T) <= first.unsqueeze(-1)
    rms = ((ct**2 * alive).sum(-1) / alive.sum(-1)).sqrt()
    at = first.unsqueeze(-1)
    success = rollout["next", "success"].squeeze(-1).gather(1, at).squeeze(-1)
    completion = rollout["next", "progress"].squeeze(-1).gather(1, at).squeeze(-1).float() / (ref_len - 1).float()
    ct_max = torch.where(alive, ct, torch.zeros_like(ct)).max(-1).values
    out = {"success_rate": float(success.float().mean()), "completion": round(float(completion.mean()), 4),
           "cross_track_rms_m": round(float(rms.mean()), 4), "cross_track_max_m": round(float(ct_max.mean()), 4),
           "mean_length": float((first + 1).float().mean()),
           "per_episode": {"success": success, "cross_track_rms_m": rms, "completion": completion}}
    if ("next", "heading_error") in rollout.keys(include_nested=True):
        he = rollout["next", "heading_error"].squeeze(-1).detach()
        out["heading_rms_rad"] = round(float(((he**2 * alive).sum(-1) / alive.sum(-1)).sqrt().mean()), 4)
    if dt is not None:
        out["time_s"] = round(out["mean_length"] * dt, 2)
    return out
