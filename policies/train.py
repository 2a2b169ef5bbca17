"""One training loop for every algorithm: TorchRL collector -> update -> log -> checkpoint.

A run directory holds::

    config.json            resolved TrainConfig
    checkpoints/last.pt    everything to continue bit-exactly (atomic write)
    progress.csv           one row per batch, stable column names (see METRICS)
    tb/                    TensorBoard logs (TorchRL TensorboardLogger), same names
    learning_curve.png     training success and return vs frames
    metrics.json           final deterministic evaluation + training wall time

``--resume`` reloads the checkpoint (networks, optimisers, replay buffer,
observation-normalisation statistics, RNG states, the collector's in-flight
env states) and continues as if never stopped: on CPU with a fixed seed the
parameters equal an uninterrupted run's (tested). With ``collectors > 1``
(TorchRL ``MultiSyncCollector``, one process per worker) the worker envs
restart their episodes on resume, so such a resume is statistically, not
bit-exactly, the same run.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from .algorithms import make_algorithm
from .configs import TrainConfig, load_config, save_config

__all__ = ["train", "build_env", "load_run", "read_progress", "METRICS", "RunDirError"]

#: columns of progress.csv (and TensorBoard scalar names), in order
METRICS = (
    "batch", "frames", "time_s", "fps", "train/success_rate", "train/episode_return", "train/episode_length",
    "train/episodes",
)


class RunDirError(ValueError):
    """A run directory that is missing, incomplete or of the wrong kind."""


def _obs_norm_stats(cfg: TrainConfig, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Observation location and scale from a random-action rollout (seeded, 50 steps)."""
    env = cfg.env.make(min(cfg.num_envs, 1024), seed + 7919)
    gen_state = torch.get_rng_state()
    torch.manual_seed(seed + 7919)
    roll = env.rollout(50, break_when_any_done=False)
    torch.set_rng_state(gen_state)
    obs = roll["observation"].reshape(-1, roll["observation"].shape[-1]).double()
    return obs.mean(0).float(), obs.std(0).clamp_min(1e-3).float()


def build_env(cfg: TrainConfig, batch_size: int, seed: int, loc, scale, train: bool = True):
    """The task env wrapped in TorchRL transforms: ObservationNorm (+ RewardScaling when training)."""
    from torchrl.envs import Compose, ObservationNorm, RewardScaling, TransformedEnv

    base = cfg.env.make(batch_size, seed)
    loc = loc.to(base.device, base.dtype_)
    scale = scale.to(base.device, base.dtype_)
    # standard_normal=True: the transform computes (obs - loc) / scale
    transforms = [ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True)]
    if train:
        transforms.append(RewardScaling(loc=0.0, scale=cfg.reward_scale))
    return TransformedEnv(base, Compose(*transforms))


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _batch_stats(data, reward_scale: float) -> dict:
    done = data["next", "done"].squeeze(-1)
    n = int(done.sum())
    if n == 0:
        return {"train/success_rate": math.nan, "train/episode_return": math.nan,
                "train/episode_length": math.nan, "train/episodes": 0}
    success = data["next", "success"].squeeze(-1)[done].float().mean()
    # episode return/length of episodes that ended in this batch, from the env's own counters
    length = data["next", "step_count"].squeeze(-1)[done].float().mean()
    ret = data["next", "episode_reward"].squeeze(-1)[done].mean() / reward_scale  # RewardSum of scaled rewards
    return {"train/success_rate": float(success), "train/episode_return": float(ret),
            "train/episode_length": float(length), "train/episodes": n}


def _make_collector(cfg: TrainConfig, env_fn, policy, remaining_frames: int):
    from torchrl.collectors import Collector, MultiSyncCollector

    if cfg.backend == "ray":
        try:
            from torchrl.collectors.distributed import RayCollector
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("backend 'ray' needs the 'distributed' extra: pip install 'torchsub[distributed]'") from None
        # worker logs stay on the workers: the driver's stdout carries the run's JSON
        init = {"address": cfg.ray_address} if cfg.ray_address else {"num_cpus": cfg.collectors, "include_dashboard": False}
        init["log_to_driver"] = False
        # RayCollector stops at once with total_frames=-1: give it the remaining budget
        total = remaining_frames + cfg.frames_per_batch
        return RayCollector([env_fn] * cfg.collectors, policy, frames_per_batch=cfg.frames_per_batch, total_frames=total,
                            sync=True, ray_init_config=init, remote_configs={"num_cpus": 1, "memory": 1024**3})
    if cfg.collectors == 1:
        return Collector(env_fn(), policy, frames_per_batch=cfg.frames_per_batch, total_frames=-1,
                         auto_register_policy_transforms=False)
    collector = MultiSyncCollector([env_fn] * cfg.collectors, policy, frames_per_batch=cfg.frames_per_batch,
                                   total_frames=-1)
    collector.set_seed(cfg.seed)  # TorchRL gives each worker its own seed derived from this one
    return collector


def train(cfg: TrainConfig, out: Path, resume: bool = False, progress: bool = True) -> dict:
    """Train ``cfg`` into run directory ``out``; return the final metrics dict."""
    from torchrl.envs import RewardSum
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from .evaluate import evaluate
    from .plots import plot_learning_curve

    out = Path(out)
    ckpt_path = out / "checkpoints" / "last.pt"
    if resume:
        if not ckpt_path.is_file():
            raise RunDirError(f"--resume: no checkpoint at {ckpt_path}")
        # the saved config wins; only the frame budget may be changed (--frames), never below what is done
        saved = load_config(out / "config.json")
        cfg = dataclasses.replace(saved, frames=cfg.frames if cfg.frames is not None else saved.frames).validate()
    else:
        cfg = cfg.validate()
        if ckpt_path.exists():
            raise RunDirError(f"{out} already holds a run (checkpoints/last.pt); pass --resume or choose another --out")
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.json")

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    state = torch.load(ckpt_path, weights_only=False, map_location="cpu") if resume else None
    if state is not None:
        loc, scale = state["obs_loc"], state["obs_scale"]
    else:
        loc, scale = _obs_norm_stats(cfg, cfg.seed)

    def env_fn():
        e = build_env(cfg, cfg.num_envs // cfg.collectors, cfg.seed, loc, scale)
        e.append_transform(RewardSum())
        return e

    probe = env_fn()
    algo = make_algorithm(cfg, probe.base_env.observation_dim, probe.action_spec)
    batch, frames, elapsed = 0, 0, 0.0
    if state is not None:
        algo.load_state_dict(state["algo"])
        batch, frames, elapsed = state["batch"], state["frames"], state["time_s"]
        if cfg.frames < frames:
            raise RunDirError(f"--resume: --frames {cfg.frames} is below the {frames} frames already trained")
        save_config(cfg, out / "config.json")  # the (possibly raised) budget
    collector = _make_collector(cfg, env_fn, algo.collect_policy, cfg.frames - frames)
    if state is not None:
        _restore_collector(collector, state)
        torch.set_rng_state(state["rng"]["torch"])
    csv_path = out / "progress.csv"
    rows = read_progress(csv_path)[:batch] if resume else []
    _write_rows(csv_path, rows)
    tb = _tensorboard(out)

    bar = tqdm(total=cfg.frames, initial=frames, unit="frames", unit_scale=True, disable=not progress,
               desc=f"{cfg.algo} {cfg.env.model} {cfg.env.preset}")
    start = time.perf_counter() - elapsed

    def sync_weights():
        # Ray workers hold copies: hand the learner's policy over explicitly
        if cfg.backend == "ray":
            collector.update_policy_weights_(algo.collect_policy)
        else:
            collector.update_policy_weights_()

    sync_weights()
    progress_eval = _ProgressEval(cfg, loc, scale, algo.actor)
    it = iter(collector)
    try:
        while frames < cfg.frames:
            data = next(it)
            logs = algo.update(data, progress=frames / cfg.frames)
            sync_weights()
            batch += 1
            frames += data.numel()
            now = time.perf_counter() - start
            row = {"batch": batch, "frames": frames, "time_s": round(now, 3), "fps": round(frames / max(now, 1e-9)),
                   **_batch_stats(data, cfg.reward_scale), **{(f"loss/{k[5:]}" if k.startswith("loss_") else f"opt/{k}"): v for k, v in logs.items()}}
            if progress_eval.due(frames - data.numel(), frames):
                evaluated = progress_eval()
                start += evaluated.pop("eval/time_s")  # evaluation time is not training time
                row.update(evaluated)
            rows.append(row)
            _append_row(csv_path, row)
            for k, v in row.items():
                if k not in ("batch", "frames") and isinstance(v, (int, float)) and math.isfinite(v):
                    tb.log_scalar(k, v, step=frames)
            bar.update(data.numel())
            sr = row["train/success_rate"]
            bar.set_postfix(success=f"{sr:.3f}" if math.isfinite(sr) else "-", fps=row["fps"])
            if batch % cfg.checkpoint_every == 0 or frames >= cfg.frames:
                _checkpoint(ckpt_path, cfg, algo, collector, loc, scale, batch, frames, now)
    finally:
        bar.close()
        collector.shutdown()
    train_time = time.perf_counter() - start

    eval_env = build_env(cfg, cfg.eval_episodes, cfg.seed + 1_000_003, loc, scale, train=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        metrics = evaluate(eval_env, algo.actor)
    metrics["eval_time_s"] = metrics.pop("wall_time_s")
    metrics.update(algo=cfg.algo, model=cfg.env.model, preset=cfg.env.preset, frames=frames,
                   train_time_s=round(train_time, 2), seed=cfg.seed)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    plot_learning_curve(rows, out / "learning_curve.png", title=f"{cfg.algo} on {cfg.env.model} ({cfg.env.preset})")
    return metrics


class _ProgressEval:
    """Deterministic evaluation during training (``cfg.eval_every`` frames apart; off at 0).

    The same ``eval_every_episodes`` goals each time (the env is re-seeded), on
    an env of its own, so the training envs' streams and the global torch RNG
    are untouched and a run with evaluations trains exactly as one without.
    """

    def __init__(self, cfg: TrainConfig, loc, scale, actor):
        self.every, self.actor, self.seed = cfg.eval_every, actor, cfg.seed + 2_000_003
        self.env = build_env(cfg, cfg.eval_every_episodes, self.seed, loc, scale, train=False) if self.every else None

    def due(self, frames_before: int, frames_after: int) -> bool:
        return bool(self.every) and frames_after // self.every > frames_before // self.every

    def __call__(self) -> dict:
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        from .evaluate import evaluate

        self.env.set_seed(self.seed)
        gen_state = torch.get_rng_state()
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            m = evaluate(self.env, self.actor)
        torch.set_rng_state(gen_state)
        return {"eval/success_rate": m["success_rate"], "eval/mean_length": m["mean_length"],
                "eval/time_s": m["wall_time_s"]}


def _checkpoint(path, cfg, algo, collector, loc, scale, batch, frames, time_s):
    carrier = getattr(collector, "_carrier", None)
    _atomic_save({
        "version": 1, "algo_name": cfg.algo, "algo": algo.state_dict(), "obs_loc": loc, "obs_scale": scale,
        "batch": batch, "frames": frames, "time_s": time_s,
        "rng": {"torch": torch.get_rng_state()},
        # The collector's in-flight env states (our envs are stateless: the whole
        # state is this tensordict) and the env generator; TorchRL's collector
        # state_dict does not carry them, so an exact resume needs them here.
        "carrier": carrier.clone() if carrier is not None else None,
        "env_rng": collector.env.base_env.rng_state() if hasattr(collector, "env") else None,
        "actor": algo.actor.state_dict(),
    }, path)


def _restore_collector(collector, state):
    if state.get("carrier") is None or not hasattr(collector, "_carrier"):
        return  # multi-process collectors restart their episodes (documented)
    collector._carrier.update_(state["carrier"].exclude("collector"))
    collector.env.base_env.set_rng_state(state["env_rng"])


def _tensorboard(out: Path):
    from torchrl.record.loggers import TensorboardLogger  # needs the `tensorboard` package (a dependency)

    return TensorboardLogger(exp_name="tb", log_dir=str(out))


def read_progress(path: Path) -> list[dict]:
    """Rows of a run's progress.csv (ints stay ints, empty cells are NaN)."""
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: _parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _parse(v: str):
    if v in ("", "nan"):
        return math.nan
    try:
        return int(v)
    except ValueError:
        return float(v)


def _columns(rows) -> list[str]:
    cols = list(METRICS)
    for r in rows:
        cols += [k for k in r if k not in cols]
    return cols


def _write_rows(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=_columns(rows), restval="")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def _append_row(path: Path, row: dict) -> None:
    with path.open() as f:
        header = f.readline().strip().split(",")
    if any(k not in header for k in row):
        _write_rows(path, read_progress(path) + [row])
        return
    with path.open("a", newline="") as f:
        csv.DictWriter(f, fieldnames=header, restval="").writerow(row)


def load_run(run_dir: Path):
    """(config, actor, obs loc, obs scale) of a finished or checkpointed run."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"run directory {run_dir} does not exist")
    cfg = load_config(run_dir / "config.json")
    ckpt = run_dir / "checkpoints" / "last.pt"
    if not ckpt.is_file():
        raise RunDirError(f"run directory {run_dir} has no checkpoint (checkpoints/last.pt)")
    state = torch.load(ckpt, weights_only=False, map_location="cpu")
    env = build_env(cfg, 1, cfg.seed, state["obs_loc"], state["obs_scale"], train=False)
    algo = make_algorithm(cfg, env.base_env.observation_dim, env.action_spec)
    algo.actor.load_state_dict(state["actor"])
    return cfg, algo.actor, state["obs_loc"], state["obs_scale"]

