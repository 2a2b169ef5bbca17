"""The SB3 VecEnv adapter (envs.sb3): SB3's contract, its wrappers and algorithms over the batched env."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3", reason="the optional 'sb3' extra is not installed (pip install 'torchsub[sb3]')")

import gymnasium as gym  # noqa: E402
from stable_baselines3 import PPO, SAC, TD3  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize  # noqa: E402

import torchsub.envs.gym as tsgym  # noqa: E402
from torchsub.envs.sb3 import TorchsubVecEnv, make_vec_env  # noqa: E402

WAYPOINT = "torchsub/Waypoint-BlueROV2-4DOF-v0"


@pytest.mark.parametrize("env_id", sorted(tsgym.GYM_IDS))
def test_sb3_env_checker_passes_on_the_single_envs(env_id):
    check_env(gym.make(env_id).unwrapped, warn=False)


def test_adapter_follows_sb3_vec_env_contract():
    env = make_vec_env(WAYPOINT, n_envs=5, seed=1, env_kwargs=dict(preset="report_code", max_steps=4))
    assert isinstance(env, VecMonitor) and isinstance(env.venv, TorchsubVecEnv) and env.num_envs == 5
    obs = env.reset()
    assert obs.shape == (5, 8) and obs.dtype == np.float32
    reference = gym.make_vec(WAYPOINT, num_envs=5, autoreset_mode="disabled", preset="report_code", max_steps=4)
    np.testing.assert_array_equal(reference.reset(seed=1)[0], obs)  # seed(s) then reset(): the batch seeded with s
    zeros = np.zeros((5, 4), np.float32)
    for t in range(4):
        obs, reward, dones, infos = env.step(zeros)
        last, *_ = reference.step(zeros)
        assert reward.dtype == np.float32 and dones.dtype == bool and len(infos) == 5
    assert dones.all()  # max_steps 4: every episode ends by its time limit
    for i, info in enumerate(infos):
        np.testing.assert_array_equal(info["terminal_observation"], last[i])
        assert info["TimeLimit.truncated"] is True and info["is_success"] is False and "distance" in info
        assert info["episode"]["l"] == 4  # VecMonitor's episode record
    assert not np.array_equal(obs, last)  # the returned observation is the fresh episode's


def test_adapter_seeds_like_sb3():
    first = make_vec_env(WAYPOINT, n_envs=3, seed=2, start_index=1).reset()
    venv = TorchsubVecEnv(WAYPOINT, 3)
    venv.seed(np.int64(3))  # seed + start_index seeds the batch
    np.testing.assert_array_equal(venv.reset(), first)
    assert not np.array_equal(make_vec_env(WAYPOINT, n_envs=3, seed=2).reset(), first)


def test_adapter_attribute_access_and_refusals():
    venv = TorchsubVecEnv(WAYPOINT, 3)
    assert venv.get_attr("num_envs") == [3, 3, 3] and venv.env_is_wrapped(gym.Wrapper) == [False] * 3
    venv.env_method("set_seed", 7)  # reaches the one batched TorchRL env
    assert venv.torchrl_env.seed == 7
    with pytest.raises(ValueError, match="every index"):
        venv.set_attr("x", 1, indices=[0])
    with pytest.raises(ValueError, match="do not apply"):
        make_vec_env(WAYPOINT, n_envs=2, vec_env_cls=object)
    with pytest.raises(ValueError, match="not a torchsub id"):
        TorchsubVecEnv("CartPole-v1", 2)
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()
    with pytest.raises(ValueError, match="autoreset_mode"):
        TorchsubVecEnv(WAYPOINT, 2, autoreset_mode="next_step")
    with pytest.raises(ValueError, match="monitor_kwargs"):
        make_vec_env(WAYPOINT, n_envs=2, monitor_kwargs={"reset_keywords": ("x",)})
    venv.set_options({"x": 1})
    with pytest.raises(ValueError, match="reset options"):
        venv.reset()
    venv.set_options(None)
    venv.reset()
    with pytest.raises(ValueError, match="expected"):
        venv.step(np.zeros((3, 5), np.float32))


@pytest.mark.parametrize("algo", [PPO, SAC, TD3])
def test_sb3_algorithms_train_on_it_unchanged(algo):
    env = VecNormalize(make_vec_env(WAYPOINT, n_envs=8, seed=0))
    kw = dict(n_steps=32, batch_size=64) if algo is PPO else dict(learning_starts=64, batch_size=64)
    model = algo("MlpPolicy", env, seed=0, **kw).learn(512)
    assert len(model.ep_info_buffer) > 0  # VecMonitor's episodes reached SB3's logger
    action, _ = model.predict(env.reset(), deterministic=True)
    assert action.shape == (8, 4)


@pytest.mark.learning
def test_sb3_ppo_learns_on_the_batched_env():
    # 200 k steps of SB3's PPO (64 vehicles, n_steps 64, minibatches of 1024, 5 epochs, γ 0.98), ~10 s here.
    # Measured with this script over seeds 0, 1, 2: 64 %, 29 %, 20 % of 500 report_code episodes; the
    # untrained policy 0 %. The threshold sits below the worst seed.
    env = make_vec_env(WAYPOINT, n_envs=64, seed=0, env_kwargs=dict(preset="report_code"))
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=1024, n_epochs=5, gamma=0.98, seed=0).learn(200_000)
    vec = gym.make_vec(WAYPOINT, num_envs=500, autoreset_mode="same_step", preset="report_code")
    obs, _ = vec.reset(seed=10)
    running, success = np.ones(500, dtype=bool), np.zeros(500, dtype=bool)
    while running.any():
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = vec.step(action)
        done = (terminated | truncated) & running
        if done.any():
            success[done] = info["final_info"]["success"][done]
            running &= ~done
    assert success.mean() >= 0.15, success.mean()
