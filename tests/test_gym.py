import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs.gym as tsgym


@pytest.mark.parametrize("env_id", sorted(tsgym.GYM_IDS))
def test_gymnasium_check_env_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", sorted(tsgym.GYM_IDS))
def test_same_seed_same_episode(env_id):
    def run(seed):
        env = gym.make(env_id, **({"preset": "report"} if "Waypoint" in env_id else {}))
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        out = [obs]
        for _ in range(30):
            obs, r, te, tr, info = env.step(env.action_space.sample())
            out.append(np.append(obs, r))
            if te or tr:
                break
        return np.concatenate(out)

    assert np.array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def test_options_reach_the_torch_env_and_bad_actions_are_refused():
    env = gym.make("torchsub/Waypoint-BlueROV2Heavy-6DOF-v0", preset="report_code")
    assert env.unwrapped.torchrl_env.preset_name == "report_code"
    assert env.action_space.shape == (6,)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="expected"):
        env.step(np.zeros(4, dtype=np.float32))
    with pytest.raises(ValueError, match="unknown preset"):
        gym.make("torchsub/Waypoint-BlueROV2-4DOF-v0", preset="nope")


def test_task_figures_reach_info():
    env = gym.make("torchsub/Hydrobatics-BlueROV2Heavy-v0", manoeuvres="roll")
    _, info = env.reset(seed=0)
    assert {"twist", "tilt", "heading", "drift", "attitude_error", "success"} <= set(info)
    _, _, _, _, info = env.step(np.zeros(6, dtype=np.float32))
    assert info["drift"] >= 0.0 and np.isfinite(info["attitude_error"])
    env = gym.make("torchsub/Tracking-BlueROV2-6DOF-v0", shapes="square")
    _, info = env.reset(seed=0)
    assert "cross_track" in info and "distance" not in info


def test_gym_make_needs_no_import_of_ours():
    # Gymnasium 1.x has no entry-point plugins: the "module:id" form imports the package, which registers the ids
    import subprocess
    import sys

    code = ("import gymnasium as gym; env = gym.make('envs:torchsub/Waypoint-BlueROV2-4DOF-v0'); "
            "obs, info = env.reset(seed=0); print(obs.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "(8,)", out.stderr
