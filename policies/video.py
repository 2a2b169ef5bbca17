"""A video of a run's evaluation episodes (``torchsub eval RUN --video out.mp4``).

The run's deterministic policy flies ``episodes`` episodes side by side in one
batch (the evaluation's env, seed and overrides); each element is drawn at every
decision until its episode ends (:class:`torchsub.envs.render.Renderer`: chart,
state and, where the task has one, camera panels), and the episodes are
written one after another into one mp4 at the task's decision rate (OpenCV's
``VideoWriter``, MPEG-4 Part 2), its last frame held for a second.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["run_video"]


@torch.no_grad()
def run_video(run, out, *, episodes: int = 4, seed: int = 12345, **overrides) -> dict:
    """Write ``out`` (``.mp4``) of ``episodes`` deterministic episodes of the run directory ``run``.

    ``overrides``: as :func:`torchsub.policies.evaluate.eval_setup` (``trajectory=``, ``shapes=``, ...).
    Returns ``{"video", "episodes", "frames", "fps", "seed", "success": [per episode], "steps": [...]}``.
    """
    import dataclasses

    import cv2
    import numpy as np
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from torchsub.envs.render import Renderer

    from .evaluate import eval_setup
    from .train import build_env, load_run

    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"--video writes an mp4: give a path ending in .mp4, got {str(out)!r}")
    if not 1 <= int(episodes) <= 64:
        raise ValueError(f"--video-episodes must be in [1, 64], got {episodes}")
    cfg, policy, loc, scale = load_run(run)
    overrides = {k: v for k, v in overrides.items() if k not in ("baselines",)}
    env_cfg, _ = eval_setup(cfg.env, episodes=episodes, **overrides)
    cfg = dataclasses.replace(cfg, env=env_cfg)
    env = build_env(cfg, episodes, seed, loc, scale, train=False)
    base = env.base_env
    renderer = Renderer(base, title=f"{env_cfg.task} ({cfg.algo})")
    frames: list[list] = [[] for _ in range(episodes)]
    ended = torch.zeros(episodes, dtype=torch.bool)
    success = [False] * episodes
    steps = [0] * episodes
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        renderer.record(td)
        for i in range(episodes):
            frames[i].append(renderer.frame(td, i))
        for _ in range(base.max_steps):
            td = env.step(policy(td))
            nxt = td["next"]
            renderer.record(nxt, np.zeros(episodes, bool))
            done = nxt["done"].reshape(-1).cpu()
            for i in range(episodes):
                if not bool(ended[i]):
                    frames[i].append(renderer.frame(nxt, i))
                    steps[i] += 1
                    if bool(done[i]):
                        success[i] = bool(nxt["success"].reshape(-1)[i])
            ended |= done
            if bool(ended.all()):
                break
            td = step_mdp(td)
    fps = max(1, round(1.0 / base.model.dt))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.mp4")  # atomic: a reader never sees half a video
    w, h = renderer.size
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise OSError(f"OpenCV cannot write an mp4 at {tmp} (its FFmpeg backend is missing?)")
    n = 0
    try:
        for ep in frames:
            for f in ep + [ep[-1]] * fps:
                writer.write(np.ascontiguousarray(f[..., ::-1]))  # OpenCV writes BGR
                n += 1
    finally:
        writer.release()
    tmp.replace(out)
    return {"video": str(out), "episodes": episodes, "frames": n, "fps": fps, "seed": seed, "size": [w, h],
            "success": success, "steps": steps}
