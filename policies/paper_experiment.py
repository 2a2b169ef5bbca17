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
   kept, the σ schedule restarting at 1 (a new 500-episode trial).
3. **Validation** on the two unseen tracks of
   :data:`~torchsub.envs.tasks.pipeline.VALIDATION_TRACKS` (``paper_validation``: 90°
   turns of both signs, as the paper trained on; ``validation``: ours, with
   45° turns), from exactly on the pipe until the track's end or 200
   decisions: the greedy actor of each repeat (actor alone, and still
   blended with the supervisor through k(s)), the heuristic supervisor, the
   tabula-rasa learners trained on left turns only, and PPO (TorchRL,
   trained on left and right tracks). ``table1.json`` holds the accumulated
   rewards, over the whole run and over its first 20 decisions.

Every choice the text leaves open is a :class:`~torchsub.policies.paper.Reading`;
each row of the batch learns and flies under its own, so
:func:`run_readings` runs the experiment under many readings at once
(``torchsub paper --ablate``, :mod:`torchsub.policies.paper_ablation`), and
:func:`assess` states which of the paper's results hold under each.

Writes ``DIR/curves.json`` (per-episode returns and lost decisions of every
learner), ``DIR/table1.json``, ``DIR/fig5.png``, ``fig6.png``, ``fig7.png``,
``mirror.png``, ``DIR/paper_validation.png`` and ``DIR/validation.png``
(paths on the validation tracks) and ``DIR/summary.json`` (with the reading,
its deviations and what holds).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from .paper import CACLA, DEFAULT_READING, HALF_PI, SARSA, PaperConfig, Reading, deviations, sigma_schedule, state_features

__all__ = ["VARIANTS", "lost_masks", "run_learners", "validate", "run_paper", "FIGURES"]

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
    """Batched learners of several variants and readings: rows ``[0, Lc)`` CACLA, ``[Lc, Lc + Ls)`` SARSA."""

    names: list[str]  # per row: variant name
    cacla: CACLA | None
    sarsa: SARSA | None
    n_cacla: int
    readings: list[Reading]  # per row: the reading it learns under
    reading_index: list[int]  # per row: index into the readings passed to make_learners

    def rows(self, variant: str, reading: int = 0) -> list[int]:
        """Row indices of ``variant`` under reading number ``reading``."""
        return [i for i, (n, r) in enumerate(zip(self.names, self.reading_index)) if n == variant and r == reading]

    @cached_property
    def _width_rows(self) -> dict[str, torch.Tensor]:
        """RBF width reading -> the rows that read it (built once: :meth:`features` runs every decision)."""
        kinds = sorted({r.widths for r in self.readings})
        return {k: torch.tensor([i for i, r in enumerate(self.readings) if r.widths == k]) for k in kinds}

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """ψ(s) ``[L, 1764]`` for observations ``[L, 4]``, each row with its reading's RBF widths."""
        groups = self._width_rows
        if len(groups) == 1:
            return state_features(obs, next(iter(groups)))
        out = torch.empty(obs.shape[0], 1764, dtype=obs.dtype)
        for k, idx in groups.items():
            out[idx] = state_features(obs[idx], k)
        return out

    def env_options(self) -> dict:
        """Per-row :class:`~torchsub.envs.tasks.pipeline.PipelineEnv` options of the readings."""
        return env_options(self.readings)

    def take(self, rows: list[int]) -> "Learners":
        """A copy of some rows, all CACLA or all SARSA (their weights and readings), as a new batch of learners."""
        readings, index = [self.readings[i] for i in rows], [self.reading_index[i] for i in rows]
        names = [self.names[i] for i in rows]
        if self.cacla is not None and all(i < self.n_cacla for i in rows):
            c = self.cacla
            new = CACLA(c.skew_step[rows], c.supervised[rows], c.critic.shape[1], c.cfg, readings)
            for name in ("critic", "actor", "skew", "trust"):
                getattr(new, name).copy_(getattr(c, name)[rows])
            return Learners(names, new, None, len(rows), readings, index)
        if self.sarsa is not None and all(i >= self.n_cacla for i in rows):
            new = SARSA(len(rows), self.sarsa.weights.shape[1], self.sarsa.cfg, readings)
            new.weights.copy_(self.sarsa.weights[[i - self.n_cacla for i in rows]])
            return Learners(names, None, new, 0, readings, index)
        raise ValueError("take() copies rows of one kind: all CACLA or all SARSA")


def env_options(readings) -> dict:
    """Per-row :class:`~torchsub.envs.tasks.pipeline.PipelineEnv` options (name -> list) of one reading per row."""
    opts = [r.env_options() for r in readings]
    return {k: [o[k] for o in opts] for k in opts[0]}


def make_learners(variants: list[str], repeats: int, cfg: PaperConfig, readings=(Reading(),)) -> Learners:
    """``repeats`` learners of every variant under every reading (reading-major), CACLA rows first."""
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}; known: {sorted(VARIANTS)}")
    readings = list(readings)
    if not readings:
        raise ValueError("make_learners needs at least one reading")
    rows = [(v, j) for j in range(len(readings)) for v in variants for _ in range(repeats)]
    rows_c = [r for r in rows if VARIANTS[r[0]][0] == "cacla"]
    rows_s = [r for r in rows if VARIANTS[r[0]][0] == "sarsa"]
    n = 1764
    cacla = None
    if rows_c:
        cacla = CACLA(torch.tensor([VARIANTS[v][1] for v, _ in rows_c]), torch.tensor([VARIANTS[v][2] for v, _ in rows_c]), n, cfg,
                      [readings[j] for _, j in rows_c])
    sarsa = SARSA(len(rows_s), n, cfg, [readings[j] for _, j in rows_s]) if rows_s else None
    ordered = rows_c + rows_s
    return Learners([v for v, _ in ordered], cacla, sarsa, len(rows_c), [readings[j] for _, j in ordered],
                    [j for _, j in ordered])


def lost_masks(bootstrap, ignore, alive, lost, next_lost, ended):
    """``(terminal, active, actor_active)`` per row, each ``[L]`` bool, for :class:`~torchsub.policies.paper.Reading` ``lost``.

    ``bootstrap``/``ignore``: the rows reading so (the others read ``terminal``); ``lost``: the decision was
    flown by the search; ``next_lost``: it ended with the pipe lost; ``ended``: at the track's end.
    ``terminal`` ends the learnt trajectory at a lost pipe (no bootstrap) and learns nothing from the search;
    ``bootstrap`` learns on through the search (its critic only: the search ignores the action); ``ignore``
    learns nothing from a decision into a lost pipe, nor from the search.
    """
    terminal = torch.where(bootstrap | ignore, ended, next_lost | ended)
    actor_active = alive & ~lost & ~(ignore & next_lost)
    active = torch.where(bootstrap, alive, actor_active)
    return terminal, active, actor_active


def run_learners(learners: Learners, episodes: int, track: str, seed: int, cfg: PaperConfig = PaperConfig(),
                 progress: bool = True, desc: str = "", schedule_episodes: int | None = None) -> TensorDict:
    """Train every learner for ``episodes`` episodes on ``track``, each row under its reading.

    Returns a TensorDict ``[L, episodes]``: ``return`` (accumulated reward) and ``lost_steps`` (decisions
    with the pipe lost). ``schedule_episodes``: the length the σ schedule runs over (default ``episodes``);
    a shorter run with a longer schedule is the start of a full-length trial.
    """
    from torchsub.envs.tasks.pipeline import PipelineEnv

    L, Lc = len(learners.names), learners.n_cacla
    env = PipelineEnv([L], track=track, seed=seed, dtype=torch.float64, **learners.env_options())
    gen = torch.Generator().manual_seed(seed + 1)
    returns = torch.zeros(L, episodes, dtype=torch.float64)
    lost_count = torch.zeros(L, episodes, dtype=torch.long)
    mode = torch.tensor([("terminal", "bootstrap", "ignore").index(r.lost) for r in learners.readings])
    bootstrap, ignore = mode == 1, mode == 2
    bar = tqdm(range(episodes), desc=desc or f"paper {track}", unit="ep", disable=not progress)
    for ep in bar:
        sigma = sigma_schedule(ep, schedule_episodes or episodes, cfg)
        td = env.reset()
        feats = learners.features(td["observation"])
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
            next_lost, ended = nxt["lost"].squeeze(-1), nxt["terminated"].squeeze(-1)
            lost_count[:, ep] += (alive & next_lost).long()
            nfeats = learners.features(nxt["observation"])
            terminal, active, actor_active = lost_masks(bootstrap, ignore, alive, lost, next_lost, ended)
            if learners.cacla is not None:
                learners.cacla.update(TensorDict({
                    "features": feats[:Lc], "next_features": nfeats[:Lc], "reward": reward[:Lc], "terminal": terminal[:Lc],
                    "active": active[:Lc], "actor_active": actor_active[:Lc], "action_rl": c_act["action_rl"],
                    "action": c_act["action"], "supervisor_action": sup[:Lc], "k": c_act["k"],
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
    return TensorDict({"return": returns, "lost_steps": lost_count}, [L, episodes])


@torch.no_grad()
def validate(policy, track: str = "validation", max_steps: int = 200, seed: int = 0, batch: int = 1, env=None,
             env_options: dict | None = None) -> dict:
    """Run ``policy(td) -> angle [B] (rad)`` greedily from the exact start; accumulated reward and path.

    ``env``: a ready env to run instead (e.g. wrapped in the transforms a TorchRL policy needs);
    by default a float64 :class:`~torchsub.envs.tasks.pipeline.PipelineEnv` on ``track`` with ``env_options``
    (e.g. per-row readings, :meth:`Learners.env_options`). Besides the whole run's accumulated reward,
    ``accumulated_reward_20`` is that of its first 20 decisions (one training episode's length).
    """
    from torchsub.envs.tasks.pipeline import PipelineEnv

    if env is None:
        env = PipelineEnv([batch], track=track, max_steps=max_steps, start_noise=0.0, seed=seed, dtype=torch.float64,
                          **(env_options or {}))
    batch = env.batch_size[0]
    td = env.reset()
    total = torch.zeros(batch, dtype=torch.float64)
    total_20 = total.clone()
    path = [td["state"][:, 0:2].clone()]
    lost_steps = torch.zeros(batch, dtype=torch.long)
    lost_20 = lost_steps.clone()
    first_lost = torch.full((batch,), -1, dtype=torch.long)  # the first decision (1-based) that lost the pipe; -1: never
    alive = torch.ones(batch, dtype=torch.bool)
    steps = torch.zeros(batch, dtype=torch.long)
    reached = torch.zeros(batch, dtype=torch.bool)
    for t in range(max_steps):
        td["action"] = (policy(td) / HALF_PI).clamp(-1, 1).reshape(batch, 1).to(td["observation"].dtype)
        nxt = env.step(td)["next"]
        r = nxt["reward"].squeeze(-1)
        total += torch.where(alive, r, torch.zeros_like(r))
        lost_now = alive & nxt["lost"].squeeze(-1)
        first_lost = torch.where(lost_now & (first_lost < 0), torch.full_like(first_lost, t + 1), first_lost)
        lost_steps += lost_now.long()
        if t == 19:
            total_20, lost_20 = total.clone(), lost_steps.clone()
        steps += alive.long()
        reached |= alive & nxt["terminated"].squeeze(-1)  # termination is the track's end
        # finished elements keep stepping with the batch: their path is frozen at their last pose
        path.append(torch.where(alive[:, None], nxt["state"][:, 0:2], path[-1]))
        alive = alive & ~nxt["done"].squeeze(-1)
        td = nxt
        if not alive.any():
            break
    if t < 19:
        total_20, lost_20 = total, lost_steps
    return {"accumulated_reward": total.tolist(), "accumulated_reward_20": total_20.tolist(), "lost_steps": lost_steps.tolist(),
            "lost_steps_20": lost_20.tolist(), "first_lost": first_lost.tolist(),
            "decisions": steps.tolist(), "reached_end": reached.tolist(), "path": torch.stack(path, 1).tolist()}


HORIZON = 60  # decisions of the greedy run on the training track that :func:`run_readings` adds (episodes are 20)


def _mean(x) -> float:
    return round(sum(x) / len(x), 4)


def run_readings(readings, repeats: int = 5, episodes: int = 500, seed: int = 0, cfg: PaperConfig = PaperConfig(),
                 progress: bool = True, left_only: bool = True) -> dict:
    """The paper's experiment (module docstring, phases 1-3) under each reading, all in one batch per phase.

    Returns ``{"readings": [...], "time_s": {...}}``: per reading its ``curves`` and ``lost`` (per variant,
    ``[repeats][episodes]`` returns and lost decisions; the right-turn continuation under
    ``sup_cacla_skew_22.5_mirror``), and ``validation``: per track of
    :data:`~torchsub.envs.tasks.pipeline.VALIDATION_TRACKS`, per controller, :func:`validate`'s result
    (``left_only``: also the greedy tabula-rasa learners trained on left turns only).
    """
    from torchsub.envs.tasks.pipeline import VALIDATION_TRACKS

    if repeats < 1 or episodes < 1:
        raise ValueError(f"--repeats and --episodes must be >= 1, got {repeats}, {episodes}")
    readings = list(readings)
    t0 = time.perf_counter()
    variants = list(VARIANTS)
    learners = make_learners(variants, repeats, cfg, readings)
    run = run_learners(learners, episodes, "analysis", seed, cfg, progress, desc="analysis (left turns)")
    t_analysis = time.perf_counter() - t0
    # right turns: continue the supervised CACLA (skew 22.5°) learners on the mirrored track
    sup_rows = [i for j in range(len(readings)) for i in learners.rows("sup_cacla_skew_22.5", j)]
    sup = learners.take(sup_rows)
    mirror = run_learners(sup, episodes, "mirror", seed + 17, cfg, progress, desc="mirror (right turns)")
    t_mirror = time.perf_counter() - t0 - t_analysis

    def greedy(lrn):
        if lrn.cacla is not None:
            return lambda td: lrn.cacla.act(lrn.features(td["observation"]), td["supervisor_action"].squeeze(-1), 0.0, None,
                                            explore=False)["action"]
        return lambda td: lrn.sarsa.act(lrn.features(td["observation"]), 0.0, None, explore=False)["action"]

    def blended(td):  # the same learners, still blending with the supervisor through k(s)
        v = sup.cacla.values(sup.features(td["observation"]))
        return v["k"] * v["mean"].clamp(-HALF_PI, HALF_PI) + (1 - v["k"]) * td["supervisor_action"].squeeze(-1)

    controllers = {"supervised_cacla_skew_22.5": (greedy(sup), sup.env_options(), sup.reading_index),
                   "supervised_cacla_skew_22.5_blend_k": (blended, sup.env_options(), sup.reading_index),
                   "heuristic_supervisor": (lambda td: td["supervisor_action"].squeeze(-1), env_options(readings),
                                            list(range(len(readings))))}
    if left_only:  # the other analysis learners, greedy, on the same unseen tracks (not in the paper's table)
        for v in ("cacla", "cacla_skew_22.5", "sarsa"):
            sub = learners.take([i for j in range(len(readings)) for i in learners.rows(v, j)])
            controllers[f"{v}_left_only"] = (greedy(sub), sub.env_options(), sub.reading_index)
    t_val = time.perf_counter()
    per_reading = [{"reading": vars(r), "label": r.label(), "curves": {}, "lost": {}, "validation": {}} for r in readings]
    for j, entry in enumerate(per_reading):
        for v in variants:
            rows = learners.rows(v, j)
            entry["curves"][v] = run["return"][rows].tolist()
            entry["lost"][v] = run["lost_steps"][rows].tolist()
        rows = [i for i, r in enumerate(sup.reading_index) if r == j]
        entry["curves"]["sup_cacla_skew_22.5_mirror"] = mirror["return"][rows].tolist()
        entry["lost"]["sup_cacla_skew_22.5_mirror"] = mirror["lost_steps"][rows].tolist()
    for track in VALIDATION_TRACKS:
        for name, (policy, options, index) in controllers.items():
            res = validate(policy, track, seed=seed, batch=len(index), env_options=options)
            for j, entry in enumerate(per_reading):
                rows = [i for i, r in enumerate(index) if r == j]
                entry["validation"].setdefault(track, {})[name] = {key: [val[i] for i in rows] for key, val in res.items()}
    # beyond the training horizon: the greedy actor on its own (left-turn) training track for HORIZON decisions, where
    # training episodes end after 20
    res = validate(greedy(sup), "analysis", max_steps=HORIZON, seed=seed, batch=len(sup.reading_index), env_options=sup.env_options())
    for j, entry in enumerate(per_reading):
        rows = [i for i, r in enumerate(sup.reading_index) if r == j]
        entry["horizon"] = {"track": "analysis", "decisions": HORIZON,
                            **{key: [res[key][i] for i in rows] for key in ("lost_steps", "lost_steps_20", "accumulated_reward")}}
    t_val = time.perf_counter() - t_val
    return {"readings": per_reading, "time_s": {"analysis": round(t_analysis, 1), "mirror": round(t_mirror, 1),
                                                 "validation": round(t_val, 1)}}


#: a repeat "converged to a successful policy" (paper Fig. 5-7) when at least this share of its last
#: CONVERGED_WINDOW episodes never lost the pipe (each lost decision costs h = -100)
CONVERGED_SHARE = 0.9
CONVERGED_WINDOW = 50
EARLY_EPISODES = 100  # "skew helps early" (Fig. 6): the mean return over the first 100 episodes


def assess(entry: dict) -> dict:
    """Which of the paper's results hold for one reading's results (an entry of :func:`run_readings`).

    * ``fig5``: SARSA converges in no repeat; CACLA and supervised CACLA in every repeat.
    * ``fig6``: every tabula-rasa CACLA (Gaussian and the three skews) converges in every repeat, and each
      skew's mean return over the first :data:`EARLY_EPISODES` episodes beats the Gaussian's.
    * ``fig7``: supervised CACLA with and without skew both converge in every repeat, and their mean
      returns over all episodes differ by less than twice the standard error of the difference (repeats).
    * ``table1``: per validation track, the greedy supervised CACLA (actor alone; mean of the repeats) is
      at least the heuristic supervisor, over the whole track (``holds``) and over its first 20 decisions
      (``holds_20``); ``holds_blend_k``: over the whole track with the actor still blended through k(s).
    A repeat converges when at least :data:`CONVERGED_SHARE` of its last :data:`CONVERGED_WINDOW` episodes
    never lost the pipe.
    """
    def converged(v):
        lost = torch.tensor(entry["lost"][v])[:, -CONVERGED_WINDOW:]
        return ((lost == 0).double().mean(-1) >= CONVERGED_SHARE).tolist()

    conv = {v: converged(v) for v in entry["lost"]}
    ret = {v: torch.tensor(r, dtype=torch.float64) for v, r in entry["curves"].items()}
    early = {v: round(float(r[:, :EARLY_EPISODES].mean()), 2) for v, r in ret.items()}
    skews = ["cacla_skew_11.25", "cacla_skew_22.5", "cacla_skew_45"]
    a, b = ret["sup_cacla"].mean(-1), ret["sup_cacla_skew_22.5"].mean(-1)
    n = a.numel()
    se = float((a.var(unbiased=True) / n + b.var(unbiased=True) / n) ** 0.5) if n > 1 else None  # no spread from one repeat
    diff = float(b.mean() - a.mean())
    out = {
        "converged": {v: sum(c) for v, c in conv.items()}, "repeats": n, "early_mean_return": early,
        "fig5": (not any(conv["sarsa"])) and all(conv["cacla"]) and all(conv["sup_cacla"]),
        "fig6": all(all(conv[v]) for v in ["cacla", *skews]) and all(early[v] > early["cacla"] for v in skews),
        "fig7": all(conv["sup_cacla"]) and all(conv["sup_cacla_skew_22.5"]) and se is not None and abs(diff) <= 2 * se,
        "fig7_difference": round(diff, 2), "fig7_se": None if se is None else round(se, 2),
        "table1": {},
    }
    if "horizon" in entry:  # lost decisions of the greedy actor on its training track: within 20 decisions, within HORIZON
        h = entry["horizon"]
        out["horizon"] = {"lost_steps_20": _mean(h["lost_steps_20"]), "lost_steps": _mean(h["lost_steps"]), "decisions": h["decisions"],
                          "repeats_losing_after_20": sum(int(a > b) for a, b in zip(h["lost_steps"], h["lost_steps_20"]))}
    for track, val in entry["validation"].items():
        sup = val["supervised_cacla_skew_22.5"]
        blend = val["supervised_cacla_skew_22.5_blend_k"]
        heur = val["heuristic_supervisor"]
        out["table1"][track] = {
            "supervised_cacla": _mean(sup["accumulated_reward"]), "blend_k": _mean(blend["accumulated_reward"]),
            "heuristic": _mean(heur["accumulated_reward"]),
            "supervised_cacla_20": _mean(sup["accumulated_reward_20"]), "blend_k_20": _mean(blend["accumulated_reward_20"]),
            "heuristic_20": _mean(heur["accumulated_reward_20"]),
            "supervised_cacla_lost": _mean(sup["lost_steps"]), "heuristic_lost": _mean(heur["lost_steps"]),
        }
        if "first_lost" in sup:  # the decision at which each greedy repeat first lost the pipe (-1: never)
            out["table1"][track]["supervised_cacla_first_lost"] = sup["first_lost"]
            out["table1"][track]["heuristic_first_lost"] = heur["first_lost"]
        t = out["table1"][track]
        t["holds"] = t["supervised_cacla"] >= t["heuristic"]
        t["holds_20"] = t["supervised_cacla_20"] >= t["heuristic_20"]
        t["holds_blend_k"] = t["blend_k"] >= t["heuristic"]
    return out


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


def plot_validation(paths: dict[str, list], out: Path, track: str = "validation") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchsub.envs.tasks.pipeline import TRACKS

    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    t = TRACKS[track]
    ax.plot([p[1] for p in t], [p[0] for p in t], "k-", lw=4, alpha=0.3, label="pipeline")
    for name, path in paths.items():
        ax.plot([p[1] for p in path], [p[0] for p in path], lw=1.2, label=name)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    ax.set_title(f"validation track {track!r} (never trained on)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _ppo_validation(out: Path, frames: int, seed: int, progress: bool) -> dict:
    """TorchRL PPO (the training issue's loop) on left + right tracks, then greedy on each validation track.

    Trained and validated with the env's own options (radius 2.5 m, camera ±1 m, search ``rotate``), whatever
    the learners' reading: ``torchsub train pipeline`` has no options for them.
    """
    from torchrl.envs import ObservationNorm, TransformedEnv
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchsub.envs.tasks.pipeline import VALIDATION_TRACKS, PipelineEnv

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
    results = {}
    for track in VALIDATION_TRACKS:
        env = TransformedEnv(PipelineEnv([1], track=track, max_steps=200, start_noise=0.0, seed=seed),
                             ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True))
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            results[track] = validate(lambda td: actor(td.clone())["action"].squeeze(-1) * HALF_PI, env=env)
    return {"validation": results, "train_time_s": metrics.get("train_time_s"), "frames": metrics.get("frames"),
            "train_eval_success_rate": metrics.get("success_rate")}


def run_paper(out: Path, repeats: int = 5, episodes: int = 500, seed: int = 0, ppo_frames: int = 300_000,
              progress: bool = True, cfg: PaperConfig = PaperConfig(), reading: Reading = DEFAULT_READING) -> dict:
    """All of docs/spec.md §A5 (module docstring) under ``reading``; returns the summary (also ``out/summary.json``)."""
    from torchsub.envs.tasks.pipeline import TRACKS, VALIDATION_TRACKS

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run_readings([reading], repeats, episodes, seed, cfg, progress)
    entry = res["readings"][0]
    curves = entry["curves"]
    t_ppo = time.perf_counter()
    ppo = _ppo_validation(out, ppo_frames, seed, progress) if ppo_frames > 0 else None
    t_ppo = time.perf_counter() - t_ppo
    checks = assess(entry)

    def mean_of(r, n, last):
        r = torch.tensor(r, dtype=torch.float64)
        return round(float((r[:, -n:] if last else r[:, :n]).mean()), 3)

    table1 = {"_about": ("accumulated reward (eq. 19, h = -100 per lost decision) on each unseen validation track, greedy, "
                         "from the exact start, until the track's end or 200 decisions (accumulated_reward_20: its first 20 "
                         "decisions); paper: supervised CACLA -23.2349 vs heuristic -27.8590 on its own geometry"),
              "reading": entry["reading"]}
    for track in VALIDATION_TRACKS:
        rows = dict(entry["validation"][track])
        if ppo is not None:
            rows["ppo"] = ppo["validation"][track]
        table1[track] = {name: {"accumulated_reward_mean": _mean(r["accumulated_reward"]),
                                "accumulated_reward_20_mean": _mean(r["accumulated_reward_20"]),
                                "accumulated_reward": [round(x, 4) for x in r["accumulated_reward"]],
                                "lost_steps": r["lost_steps"], "decisions": r["decisions"]} for name, r in rows.items()}
    (out / "table1.json").write_text(json.dumps(table1, indent=2) + "\n")
    _atomic_json(out / "curves.json", {"episodes": episodes, "repeats": repeats, "reading": entry["reading"], "curves": curves,
                                       "lost_steps": entry["lost"]})
    figs = {k: str(plot_curves(curves, out / f"{k}.png", title, names)) for k, (title, names) in FIGURES.items()}
    figs["mirror"] = str(plot_curves(curves, out / "mirror.png", "supervised CACLA (skew 22.5°) continued on right turns",
                                     ["sup_cacla_skew_22.5_mirror"]))
    for track in VALIDATION_TRACKS:
        val = entry["validation"][track]
        paths = {"heuristic": val["heuristic_supervisor"]["path"][0],
                 "supervised CACLA (repeat 0)": val["supervised_cacla_skew_22.5"]["path"][0]}
        if ppo is not None:
            paths["PPO"] = ppo["validation"][track]["path"][0]
        figs[track] = str(plot_validation(paths, out / f"{track}.png", track))
    summary = {
        "repeats": repeats, "episodes": episodes, "seed": seed,
        "reading": entry["reading"], "deviations": deviations(reading),
        "validation_tracks": {t: TRACKS[t] for t in VALIDATION_TRACKS},
        "mean_return_first_50": {v: mean_of(r, 50, False) for v, r in curves.items()},
        "mean_return_last_50": {v: mean_of(r, 50, True) for v, r in curves.items()},
        "holds": {k: checks[k] for k in ("fig5", "fig6", "fig7")} | {f"table1_{t}": checks["table1"][t]["holds"] for t in VALIDATION_TRACKS}
        | {f"table1_first_20_{t}": checks["table1"][t]["holds_20"] for t in VALIDATION_TRACKS},
        "assessment": checks,
        "table1": {t: {k: v["accumulated_reward_mean"] for k, v in table1[t].items()} for t in VALIDATION_TRACKS},
        "time_s": {**res["time_s"], "ppo": round(t_ppo, 1), "total": round(time.perf_counter() - t0, 1)},
        "figures": figs, "out": str(out),
    }
    if ppo is not None:
        summary["ppo"] = {**{k: ppo[k] for k in ("train_time_s", "frames", "train_eval_success_rate")},
                          "env": "PipelineEnv's own options (radius 2.5 m, camera ±1 m, search rotate), whatever the reading"}
    _atomic_json(out / "summary.json", summary)
    return summary


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj) + "\n")
    os.replace(tmp, path)

