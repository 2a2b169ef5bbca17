"""The task pages' pictures: each Gymnasium id flown by its task's classic baseline, drawn by its own renderer.

    python docs/pictures.py [--out docs/images]

For every id of :data:`torchsub.envs.gym.GYM_IDS`: one vehicle, seed 0, the
task's first classic baseline (:attr:`torchsub.envs.registry.TaskSpec.baselines`;
zero actions where a task has none) for up to ``--steps`` decisions or the
episode's end, and the last frame of ``render_mode="rgb_array"``
(:mod:`torchsub.envs.render`) written to ``<out>/<id's name>.png``. CI runs this
before it builds the docs, so the pictures the pages show come from the code
being built.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import torch
from torchrl.envs.utils import step_mdp


def main(argv=None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "images")
    p.add_argument("--steps", type=int, default=120)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from torchsub import envs
    from torchsub.envs.gym import GYM_IDS
    from torchsub.envs.registry import task_spec
    from torchsub.envs.render import Renderer
    from torchsub.policies.baselines import make_controller

    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for gym_id, kwargs in GYM_IDS.items():
        kwargs = dict(kwargs)
        task = kwargs.pop("task")
        env = envs.make(task, batch_size=[1], seed=0, **kwargs)
        baselines = task_spec(task).baselines
        controller = make_controller(baselines[0] if baselines else "zero", env)
        renderer = Renderer(env, title=f"{task} ({baselines[0] if baselines else 'zero actions'})")
        with torch.no_grad():
            td = env.reset()
            renderer.record(td)
            shown = td
            for _ in range(args.steps):
                td = env.step(controller(td))
                shown = td["next"]
                renderer.record(shown, [False])
                if bool(shown["done"].any()):
                    break
                td = step_mdp(td)
        path = args.out / f"{gym_id.split('/')[1]}.png"
        cv2.imwrite(str(path), renderer.frame(shown, 0)[..., ::-1])
        written.append(path)
        print(path)
    return written


if __name__ == "__main__":
    main()
