"""The paper's heuristic supervisor with and without perception in the loop.

    python benchmarks/pipeline_perception.py

Runs the heuristic on :class:`torchsub.envs.tasks.pipeline.PipelineEnv` (seed 0):
5 episodes of the analysis track (random start) and one run of the
validation track (exact start, up to 200 decisions), first with the
geometric camera rectangle, then with ``perception=True`` (rendered frames
through the OpenCV detector; clear water, 2 m altitude). Prints JSON: mean
accumulated reward, lost decisions per episode, decisions run.
"""

from __future__ import annotations

import json
import math

import torch

from torchsub.envs.tasks.pipeline import PipelineEnv


def heuristic_run(track: str, batch: int, steps: int, perception: bool) -> dict:
    env = PipelineEnv([batch], track=track, perception=perception, seed=0, max_steps=steps,
                      start_noise=1.0 if track == "analysis" else 0.0)
    td = env.reset()
    total = torch.zeros(batch)
    alive = torch.ones(batch, dtype=torch.bool)
    k = 0
    for k in range(steps):
        td["action"] = td["supervisor_action"] / (math.pi / 2)
        td = env.step(td)["next"]
        total += torch.where(alive, td["reward"].squeeze(-1), torch.zeros(batch))
        alive &= ~td["done"].squeeze(-1)
        if not alive.any():
            break
    return {"mean_accumulated_reward": round(float(total.mean()), 2), "lost_decisions": td["lost_steps"].squeeze(-1).tolist(),
            "decisions": k + 1}


def main() -> None:
    torch.set_num_threads(1)
    out = {}
    for perception in (False, True):
        key = "perception" if perception else "geometric"
        out[key] = {"analysis": heuristic_run("analysis", 5, 20, perception),
                    "validation": heuristic_run("validation", 1, 200, perception)}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
