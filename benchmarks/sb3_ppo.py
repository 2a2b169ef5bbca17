"""SB3's PPO with its default hyper-parameters on the 4-DOF waypoint id: batched adapter against DummyVecEnv.

    python benchmarks/sb3_ppo.py [--steps 1000000] [--n-envs 16] [--episodes 1000] [--seed 0] [--arms batched dummy wide]

Arms in one run, one torch thread, SB3's ``PPO("MlpPolicy", env)``:

* ``batched``: SB3's default hyper-parameters (``n_steps=2048`` per env,
  ``batch_size=64``, ``n_epochs=10``) on :func:`torchsub.envs.sb3.make_vec_env` (one
  batched torch env of ``--n-envs`` vehicles, in ``VecMonitor``);
* ``dummy``: the same on SB3's own ``make_vec_env`` (``DummyVecEnv`` of
  ``--n-envs`` copies of our single Gymnasium env, each in ``Monitor``);
* ``wide`` (not SB3's defaults, what many vehicles allow): 256 vehicles with
  ``n_steps=128`` (the same 32 768-step rollout as 16 × 2048) and
  ``batch_size=512`` (``--wide-batch-size``), the rest default, on :func:`torchsub.envs.sb3.make_vec_env`.

For each: wall time of ``learn``, the part of it spent inside the env's
``step_wait``/``reset`` (a timing ``VecEnvWrapper``), and the success rate
of the deterministic policy over ``--episodes`` evaluation episodes (the
first episode of each of that many vehicles of the batched vector env,
seeded apart from training). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch


def _timed(venv):
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class Timed(VecEnvWrapper):
        """Seconds spent inside the wrapped env's reset and step."""

        seconds = 0.0

        def reset(self):
            t = time.perf_counter()
            out = self.venv.reset()
            Timed.seconds += time.perf_counter() - t
            return out

        def step_wait(self):
            t = time.perf_counter()
            out = self.venv.step_wait()
            Timed.seconds += time.perf_counter() - t
            return out

    return Timed(venv), Timed


def evaluate(model, env_id: str, episodes: int, seed: int) -> dict:
    """Success rate and mean length of the first episode of each of ``episodes`` vehicles (deterministic policy)."""
    import gymnasium as gym

    vec = gym.make_vec(env_id, num_envs=episodes, autoreset_mode="same_step")
    obs, _ = vec.reset(seed=seed)
    running = np.ones(episodes, dtype=bool)
    success = np.zeros(episodes, dtype=bool)
    length = np.zeros(episodes, dtype=np.int64)
    while running.any():
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = vec.step(action)
        length += running
        done = (terminated | truncated) & running
        if done.any():
            success[done] = info["final_info"]["success"][done]
            running &= ~done
    return {"success_rate": float(success.mean()), "mean_length": float(length.mean()), "episodes": episodes}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--wide-batch-size", type=int, default=512, help="minibatch of the wide arm")
    parser.add_argument("--env-id", default="torchsub/Waypoint-BlueROV2-4DOF-v0")
    parser.add_argument("--arms", nargs="+", default=["batched", "dummy"], choices=["batched", "dummy", "wide"])
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from torchsub import envs  # noqa: F401  (registers the ids)
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

    from torchsub.envs.sb3 import make_vec_env

    result = {"benchmark": "sb3_ppo", "env_id": args.env_id, "steps": args.steps, "n_envs": args.n_envs,
              "threads": args.threads, "seed": args.seed, "machine": platform.machine(), "arms": {}}
    for arm in args.arms:
        maker = sb3_make_vec_env if arm == "dummy" else make_vec_env
        n_envs, kw = (256, dict(n_steps=128, batch_size=args.wide_batch_size)) if arm == "wide" else (args.n_envs, {})
        env, timer = _timed(maker(args.env_id, n_envs=n_envs, seed=args.seed))
        model = PPO("MlpPolicy", env, seed=args.seed, verbose=0, **kw)
        start = time.perf_counter()
        model.learn(args.steps, progress_bar=True)
        wall = time.perf_counter() - start
        ev = evaluate(model, args.env_id, args.episodes, seed=10_000 + args.seed)
        result["arms"][arm] = {"n_envs": n_envs, **kw, "learn_s": round(wall, 1), "env_s": round(timer.seconds, 1),
                               "env_steps_per_s": round(args.steps / max(timer.seconds, 1e-9)), **ev}
        print(json.dumps({arm: result["arms"][arm]}), flush=True)
    if "dummy" in result["arms"]:  # how many times less wall (env) time than the DummyVecEnv arm
        b = result["arms"]["dummy"]
        for arm in set(result["arms"]) - {"dummy"}:
            a = result["arms"][arm]
            result[f"{arm}_wall_time_ratio"] = round(b["learn_s"] / a["learn_s"], 2)
            result[f"{arm}_env_time_ratio"] = round(b["env_s"] / max(a["env_s"], 1e-9), 1)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
