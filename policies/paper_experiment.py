"""The paper's experiments (docs/spec.md §A5) in one batched run: ``torchsub paper --out DIR``.

1. **Analysis** (left-turn track, 500 episodes × 5 repeats, all variants in
   one batch of vehicles): SARSA, CACLA, CACLA with skew Δγ = 11.25°, 22.5°,
   45° (shape steps 0.25, 0.5, 1), supervised CACLA with and without skew
   22.5°. Figures: Fig. 5 (SARSA vs CACLA vs supervised CACLA), Fig. 6
   (tabula-rasa CACLA by skew), Fig. 7 (supervised CACLA with/without skew):
   mean of the repeats, 10-episode moving average.
2. **Right turns**: the supervised CACLA (skew 22.5°) learners continue for
   the same number of episodes on the mirrored track (the text suggests
   training continues from the left-turn policy), their weights and k(s)
   kept, the σ schedule restarting at 1 rad (a new 500-episode trial).
3. **Validation** on the unseen ``validation`` track (start exactly on the
   pipe, until the track's end or 200 decisions): the greedy actor of each
   repeat (actor alone, and still blended with the supervisor through k(s)),
   the heuristic supervisor, the tabula-rasa learners trained on left turns
   only, and PPO (TorchRL, trained on left and right tracks).
   ``table1.json`` holds the accumulated rewards.

Writes ``DIR/curves.json`` (per-episode returns of every learner),
``DIR/table1.json``, ``DIR/fig5.png``, ``fig6.png``, ``fig7.png``,
``DIR/validation.png`` (paths on the validation track) and ``DIR/summary.json``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from .paper import CACLA, HALF_PI, SARSA, PaperConfig, sigma_schedule, state_features

__all__ = ["VARIANTS", "run_learners", "validate", "run_paper", "FIGURES"]

#: name -> (algorithm, skew step Δγ in shape units, supervised)
VARIANTS: dict[str, tuple[str, float, bool]] = {
    "sarsa": ("sarsa", 0.0, False),
    "cacla": ("cacla", 0.0, False),
    "cacla_skew_11.25": ("cacla", 0.25, False),
    "cacla_skew_22.5": ("cacla", 0.5, False),
    "cacla_skew_45": ("cacla", 1.0, False),
    "sup_cacla": ("cacla", 0.0, True),
    "sup_cacla_skew_22.5": ("cacla", 0.5, True),
}
#: figure -> (title, variants drawn)
FIGURES = {
    "fig5": ("Fig. 5: SARSA vs CACLA vs supervised CACLA (left turns)", ["sarsa", "cacla", "sup_cacla"]),
    "fig6": ("Fig. 6: tabula-rasa CACLA, skew Δγ", ["cacla", "cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45"]),
    "fig7": ("Fig. 7: supervised CACLA with and without skew", ["sup_cacla", "sup_cacla_skew_22.5"]),
}


@dataclass
class Learners:
    """Batched learners of several variants: rows ``[0, Lc)`` CACLA, ``[Lc, Lc + Ls)`` SARSA."""

    names: list[str]  # per row: variant name
    cacla: CACLA | None
    sarsa: SARSA | None
    n_cacla: int


def make_learners(variants: list[str], repeats: int, cfg: PaperConfig) -> Learners:
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}; known: {sorted(VARIANTS)}")
    rows_c = [v for v in variants for _ in range(repeats) if VARIANTS[v][0] == "cacla"]
    rows_s = [v for v in variants for _ in range(repeats) if VARIANTS[v][0] == "sarsa"]
    n = 1764
    cacla = None
    if rows_c:
        cacla = CACLA(torch.tensor([VARIANTS[v][1] for v in rows_c]), torch.tensor([VARIANTS[v][2] for v in rows_c]), n, cfg)
    sarsa = SARSA(len(rows_s), n, cfg) if rows_s else None
    return Learners(rows_c + rows_s, cacla, sarsa, len(rows_c))


def run_learners(learners: Learners, episodes: int, track: str, seed: int, cfg: PaperConfig = PaperConfig(),
                 progress: bool = True, desc: str = "", schedule_episodes: int | None = None) -> torch.Tensor:
    """Train every learner for ``episodes`` episodes on ``track``; return the returns ``[L, episodes]``.

    ``schedule_episodes``: the length the σ schedule runs over (default ``episodes``); a shorter run
    with a longer schedule is the start of a full-length trial.
    """
    from envs.tasks.pipeline import PipelineEnv

    L, Lc = len(learners.names), learners.n_cacla
    env = PipelineEnv([L], track=track, seed=seed, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed + 1)
    returns = torch.zeros(L, episodes, dtype=torch.float64)
    bar = tqdm(range(episodes), desc=desc or f"paper {track}", unit="ep", disable=not progress)
    for ep in bar:
        sigma = sigma_schedule(ep, schedule_episodes or episodes, cfg)
        td = env.reset()
        feats = state_features(td["observation"])
        alive = torch.ones(L, dtype=torch.bool)
        sarsa_next = learners.sarsa.act(feats[Lc:], sigma, gen) if learners.sarsa is not None else None
        for _ in range(env.max_steps):
            sup = td["supervisor_action"].squeeze(-1)
            lost = td["lost"].squeeze(-1)
            parts = []
            if learners.cacla is not None:
                c_act = learners.cacla.act(feats[:Lc], sup[:Lc], sigma, gen)
                parts.append(c_act["action"])
            if learners.sarsa is not None:
                s_act = sarsa_next
                parts.append(s_act["action"])
            action = torch.cat(parts)
            td["action"] = (action / HALF_PI).clamp(-1, 1).unsqueeze(-1)
            nxt = env.step(td)["next"]
            reward = nxt["reward"].squeeze(-1)
            returns[:, ep] += torch.where(alive, reward, torch.zeros_like(reward))
            nfeats = state_features(nxt["observation"])
            terminal = nxt["lost"].squeeze(-1) | nxt["terminated"].squeeze(-1)
            active = alive & ~lost
            if learners.cacla is not None:
                learners.cacla.update(TensorDict({
                    "features": feats[:Lc], "next_features": nfeats[:Lc], "reward": reward[:Lc], "terminal": terminal[:Lc],
                    "active": active[:Lc], "action_rl": c_act["action_rl"], "supervisor_action": sup[:Lc], "k": c_act["k"],
                }, [Lc]))
            if learners.sarsa is not None:
                sarsa_next = learners.sarsa.act(nfeats[Lc:], sigma, gen)
                learners.sarsa.update(TensorDict({
                    "features": feats[Lc:], "next_features": nfeats[Lc:], "reward": reward[Lc:], "terminal": terminal[Lc:],
                    "active": active[Lc:], "action_rl": s_act["action_rl"], "next_action": sarsa_next["action_rl"],
                }, [L - Lc]))
            alive = alive & ~nxt["done"].squeeze(-1)
            feats, td = nfeats, nxt
            if not alive.any():
                break
        if progress and ep % 10 == 9:
            bar.set_postfix(mean_return=f"{float(returns[:, max(0, ep - 9):ep + 1].mean()):.1f}")
    bar.close()
    return returns


@torch.no_grad()
def validate(policy, track: str = "validation", max_steps: int = 200, seed: int = 0, batch: int = 1, env=None) -> dict:
    """Run ``policy(td) -> angle [B] (rad)`` greedily from the exact start; accumulated reward and path.

    ``env``: a ready env to run instead (e.g. wrapped in the transforms a TorchRL policy needs);
    by default a float64 :class:`~envs.tasks.pipeline.PipelineEnv` on ``track``.
    """
    from envs.tasks.pipeline import PipelineEnv

    if env is None:
        env = PipelineEnv([batch], track=track, max_steps=max_steps, start_noise=0.0, seed=seed, dtype=torch.float64)
    batch = env.batch_size[0]
    td = env.reset()
    total = torch.zeros(batch, dtype=torch.float64)
    path = [td["state"][:, 0:2].clone()]
    lost_steps = torch.zeros(batch, dtype=torch.long)
    alive = torch.ones(batch, dtype=torch.bool)
    steps = torch.zeros(batch, dtype=torch.long)
    reached = torch.zeros(batch, dtype=torch.bool)
    for _ in range(max_steps):
        td["action"] = (policy(td) / HALF_PI).clamp(-1, 1).reshape(batch, 1).to(td["observation"].dtype)
        nxt = env.step(td)["next"]
        r = nxt["reward"].squeeze(-1)
        total += torch.where(alive, r, torch.zeros_like(r))
        lost_steps += (alive & nxt["lost"].squeeze(-1)).long()
        steps += alive.long()
        reached |= alive & nxt["terminated"].squeeze(-1)  # termination is the track's end
        # finished elements keep stepping with the batch: their path is frozen at their last pose
        path.append(torch.where(alive[:, None], nxt["state"][:, 0:2], path[-1]))
        alive = alive & ~nxt["done"].squeeze(-1)
        td = nxt
        if not alive.any():
            break
    return {"accumulated_reward": total.tolist(), "lost_steps": lost_steps.tolist(), "decisions": steps.tolist(),
            "reached_end": reached.tolist(), "path": torch.stack(path, 1).tolist()}


def _moving_average(x: torch.Tensor, w: int = 10) -> torch.Tensor:
    c = torch.cumsum(torch.nn.functional.pad(x, (1, 0)), -1)
    idx = torch.arange(x.shape[-1])
    lo = (idx - w + 1).clamp_min(0)
    return (c[..., idx + 1] - c[..., lo]) / (idx + 1 - lo)


def plot_curves(curves: dict[str, list[list[float]]], out: Path, title: str, names: list[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for n in names:
        r = torch.tensor(curves[n], dtype=torch.float64)  # [repeats, episodes]
        ax.plot(_moving_average(r.mean(0)).numpy(), label=f"{n} (mean of {r.shape[0]})")
    ax.set_xlabel("episode")
    ax.set_ylabel("accumulated reward (10-episode moving average)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_validation(paths: dict[str, list], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs.tasks.pipeline import TRACKS

    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    t = TRACKS["validation"]
    ax.plot([p[1] for p in t], [p[0] for p in t], "k-", lw=4, alpha=0.3, label="pipeline")
    for name, path in paths.items():
        ax.plot([p[1] for p in path], [p[0] for p in path], lw=1.2, label=name)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title("validation track (never trained on)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _ppo_validation(out: Path, frames: int, seed: int, progress: bool) -> dict:
    """TorchRL PPO (the training issue's loop) on left + right tracks, then greedy on the validation track."""
    from torchrl.envs import ObservationNorm, TransformedEnv
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from envs.tasks.pipeline import PipelineEnv

    from .configs import EnvConfig, TrainConfig
    from .train import load_run, train

    run = out / "ppo"
    cfg = TrainConfig(algo="ppo", frames=frames, num_envs=256, eval_episodes=100, seed=seed,
                      env=EnvConfig(task="pipeline", model="auv_3dof", preset="report_code", track="analysis,mirror"))
    if (run / "checkpoints" / "last.pt").exists():
        metrics = json.loads((run / "metrics.json").read_text())
    else:
        metrics = train(cfg, run, progress=progress)
    _, actor, loc, scale = load_run(run)
    env = TransformedEnv(PipelineEnv([1], track="validation", max_steps=200, start_noise=0.0, seed=seed),
                         ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        result = validate(lambda td: actor(td.clone())["action"].squeeze(-1) * HALF_PI, env=env)
    return {**result, "train_time_s": metrics.get("train_time_s"), "frames": metrics.get("frames"),
            "train_eval_success_rate": metrics.get("success_rate")}


def run_paper(out: Path, repeats: int = 5, episodes: int = 500, seed: int = 0, ppo_frames: int = 300_000,
              progress: bool = True, cfg: PaperConfig = PaperConfig()) -> dict:
    """All of docs/spec.md §A5 (module docstring); returns the summary (also written to ``out/summary.json``)."""
    if repeats < 1 or episodes < 1:
        raise ValueError(f"--repeats and --episodes must be >= 1, got {repeats}, {episodes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    variants = list(VARIANTS)
    learners = make_learners(variants, repeats, cfg)
    returns = run_learners(learners, episodes, "analysis", seed, cfg, progress, desc="analysis (left turns)")
    curves = {v: [returns[i].tolist() for i, n in enumerate(learners.names) if n == v] for v in variants}
    t_analysis = time.perf_counter() - t0
    # right turns: continue the supervised CACLA (skew 22.5°) learners on the mirrored track
    rows = [i for i, n in enumerate(learners.names) if n == "sup_cacla_skew_22.5"]
    sup = make_learners(["sup_cacla_skew_22.5"], repeats, cfg)
    for name in ("critic", "actor", "skew", "trust"):
        getattr(sup.cacla, name).copy_(getattr(learners.cacla, name)[rows])
    mirror_returns = run_learners(sup, episodes, "mirror", seed + 17, cfg, progress, desc="mirror (right turns)")
    curves["sup_cacla_skew_22.5_mirror"] = mirror_returns.tolist()
    t_mirror = time.perf_counter() - t0 - t_analysis

    def greedy_sup_cacla(td):
        feats = state_features(td["observation"])
        return sup.cacla.act(feats, td["supervisor_action"].squeeze(-1), 0.0, None, explore=False)["action"]

    def blended_sup_cacla(td):  # the same learners, still blending with the supervisor through k(s)
        feats = state_features(td["observation"])
        v = sup.cacla.values(feats)
        k = v["k"]
        return k * v["mean"].clamp(-HALF_PI, HALF_PI) + (1 - k) * td["supervisor_action"].squeeze(-1)

    def heuristic(td):
        return td["supervisor_action"].squeeze(-1)

    table = {"supervised_cacla_skew_22.5": validate(greedy_sup_cacla, batch=repeats, seed=seed),
             "supervised_cacla_skew_22.5_blend_k": validate(blended_sup_cacla, batch=repeats, seed=seed),
             "heuristic_supervisor": validate(heuristic, seed=seed)}
    # the other analysis learners, greedy, on the same unseen track (not in the paper's table)
    for v in ("cacla", "cacla_skew_22.5", "sarsa"):
        idx = [i for i, n in enumerate(learners.names) if n == v]
        if v == "sarsa":
            k0 = learners.n_cacla
            w = learners.sarsa.weights[[i - k0 for i in idx]]
            s = SARSA(len(idx), 1764, cfg)
            s.weights.copy_(w)
            table[f"{v}_left_only"] = validate(lambda td, s=s: s.act(state_features(td["observation"]), 0.0, None, explore=False)["action"],
                                               batch=len(idx), seed=seed)
        else:
            c = make_learners([v], len(idx), cfg).cacla
            for name in ("critic", "actor", "skew", "trust"):
                getattr(c, name).copy_(getattr(learners.cacla, name)[idx])
            table[f"{v}_left_only"] = validate(lambda td, c=c: c.act(state_features(td["observation"]), td["supervisor_action"].squeeze(-1),
                                                                     0.0, None, explore=False)["action"], batch=len(idx), seed=seed)
    t_ppo = time.perf_counter()
    if ppo_frames > 0:
        table["ppo"] = _ppo_validation(out, ppo_frames, seed, progress)
    t_ppo = time.perf_counter() - t_ppo

    def last_mean(v, n=50):
        r = torch.tensor(curves[v], dtype=torch.float64)
        return round(float(r[:, -n:].mean()), 3)

    def first_mean(v, n=50):
        r = torch.tensor(curves[v], dtype=torch.float64)
        return round(float(r[:, :n].mean()), 3)

    table1 = {name: {"accumulated_reward_mean": round(sum(r["accumulated_reward"]) / len(r["accumulated_reward"]), 4),
                     "accumulated_reward": [round(x, 4) for x in r["accumulated_reward"]],
                     "lost_steps": r["lost_steps"], "decisions": r["decisions"]}
              for name, r in table.items()}
    table1["_about"] = ("accumulated reward (eq. 19, h = -100 per lost decision) on the unseen validation track, greedy, from "
                        "the exact start, until the track's end or 200 decisions; paper: supervised CACLA -23.2349 vs "
                        "heuristic -27.8590 on its own geometry")
    (out / "table1.json").write_text(json.dumps(table1, indent=2) + "\n")
    _atomic_json(out / "curves.json", {"episodes": episodes, "repeats": repeats, "curves": curves})
    figs = {k: str(plot_curves(curves, out / f"{k}.png", title, names)) for k, (title, names) in FIGURES.items()}
    figs["mirror"] = str(plot_curves(curves, out / "mirror.png", "supervised CACLA (skew 22.5°) continued on right turns",
                                     ["sup_cacla_skew_22.5_mirror"]))
    paths = {"heuristic": table["heuristic_supervisor"]["path"][0], "supervised CACLA (repeat 0)": table["supervised_cacla_skew_22.5"]["path"][0]}
    if "ppo" in table:
        paths["PPO"] = table["ppo"]["path"][0]
    figs["validation"] = str(plot_validation(paths, out / "validation.png"))
    summary = {
        "repeats": repeats, "episodes": episodes, "seed": seed,
        "mean_return_first_50": {v: first_mean(v) for v in curves},
        "mean_return_last_50": {v: last_mean(v) for v in curves},
        "table1": {k: v["accumulated_reward_mean"] for k, v in table1.items() if not k.startswith("_")},
        "time_s": {"analysis": round(t_analysis, 1), "mirror": round(t_mirror, 1), "ppo": round(t_ppo, 1),
                   "total": round(time.perf_counter() - t0, 1)},
        "figures": figs, "out": str(out),
    }
    _atomic_json(out / "summary.json", summary)
    return summary


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj) + "\n")
    os.replace(tmp, path)

