"""render_mode="rgb_array" on every Gymnasium id: Gymnasium's RecordVideo (single and vector), SB3's
VecVideoRecorder, `torchsub eval --video`, and no cost without a render mode."""

import cv2
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import torchsub.envs.gym as tsgym
from torchsub.envs.render import RENDER_SIZE, Renderer

W, H = RENDER_SIZE
# a few decisions per id (the pipeline's frame renders its camera view: tens of ms)
STEPS = 6


def _frames(path) -> tuple[int, tuple[int, int]]:
    cap = cv2.VideoCapture(str(path))
    n, shape = 0, None
    while True:
        ok, f = cap.read()
        if not ok:
            break
        n, shape = n + 1, f.shape[:2]
    cap.release()
    return n, shape


@pytest.mark.parametrize("env_id", sorted(tsgym.GYM_IDS))
def test_record_video_writes_every_id(env_id, tmp_path):
    env = gym.make(env_id, render_mode="rgb_array", max_episode_steps=STEPS)
    check_env(env.unwrapped, skip_render_check=False)
    env = gym.wrappers.RecordVideo(gym.make(env_id, render_mode="rgb_array", max_episode_steps=STEPS), str(tmp_path),
                                   episode_trigger=lambda e: e == 0, disable_logger=True)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (H, W, 3) and frame.dtype == np.uint8 and frame.std() > 5  # a picture, not a blank
    done = False
    while not done:
        _, _, te, tr, _ = env.step(env.action_space.sample())
        done = te or tr
    env.close()
    (video,) = tmp_path.glob("*.mp4")
    n, shape = _frames(video)
    assert shape == (H, W) and 2 <= n <= STEPS + 1  # the reset's frame and one per step (an earlier end: fewer)


def test_frames_follow_the_vehicle_and_show_the_camera_where_there_is_one():
    env = gym.make("torchsub/Waypoint-BlueROV2-4DOF-v0", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(5):
        env.step(np.ones(4, dtype=np.float32))
    assert np.abs(env.render().astype(int) - first).sum() > 0  # moved, trail drawn
    trail = env.unwrapped._renderer.trail(0)
    assert trail.shape == (6, 3) and np.linalg.norm(trail[-1] - trail[0]) > 0.05
    env.reset(seed=1)
    assert env.unwrapped._renderer.trail(0).shape == (1, 3)  # a reset starts the trail afresh
    # the pipeline's frame carries the camera view in its lower right panel; the waypoint's has none
    pipe = gym.make("torchsub/PipelineFollowing-BlueROV2Heavy-AltHold-v0", render_mode="rgb_array")
    pipe.reset(seed=0)
    corner = (slice(H // 2 + 20, H), slice(H + 10, W - 70))  # left of the depth bar and its label
    spread = lambda img: img.reshape(-1, 3).std(0).max()  # noqa: E731  (per channel: the background is one colour)
    assert spread(pipe.render()[corner]) > 5 and spread(first[corner]) == 0


def test_vector_record_video_tiles_the_vehicles(tmp_path):
    from gymnasium.wrappers.vector import RecordVideo

    envs = gym.make_vec("torchsub/Waypoint-BlueROV2-4DOF-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        render_mode="rgb_array", preset="report_code")
    assert len(envs.reset(seed=0)[0]) == 2 and len(envs.render()) == 2
    envs = RecordVideo(envs, str(tmp_path), step_trigger=lambda s: s == 0, video_length=8, disable_logger=True)
    envs.reset(seed=0)
    for _ in range(8):
        envs.step(envs.action_space.sample())
    envs.close()
    (video,) = tmp_path.glob("*.mp4")
    n, shape = _frames(video)
    assert 7 <= n <= 8 and shape[0] * shape[1] >= 2 * H * W  # the two frames tiled (the reset's frame: 8)


def test_sb3_vec_video_recorder(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    from torchsub.envs.sb3 import make_vec_env

    venv = make_vec_env("torchsub/Waypoint-BlueROV2-4DOF-v0", n_envs=2, seed=0, env_kwargs={"render_mode": "rgb_array"})
    assert venv.render_mode == "rgb_array"
    venv = VecVideoRecorder(venv, str(tmp_path), record_video_trigger=lambda s: s == 0, video_length=6)
    venv.reset()
    for _ in range(8):
        venv.step(np.stack([venv.action_space.sample() for _ in range(2)]))
    venv.close()
    (video,) = tmp_path.glob("*.mp4")
    n, shape = _frames(video)
    assert n == 6 and shape[0] * shape[1] >= 2 * H * W  # SB3's tile of the two vehicles


def test_without_a_render_mode_nothing_is_drawn_or_recorded(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("the renderer ran without a render mode")

    monkeypatch.setattr(Renderer, "record", boom)
    monkeypatch.setattr(Renderer, "frame", boom)
    env = gym.make("torchsub/Tracking-BlueROV2-6DOF-v0")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert env.render() is None and env.unwrapped._renderer is None
    vec = gym.make_vec("torchsub/Waypoint-BlueROV2-4DOF-v0", num_envs=3, vectorization_mode="vector_entry_point")
    vec.reset(seed=0)
    vec.step(vec.action_space.sample())
    assert vec.render() is None


def test_bad_render_modes_and_sizes_are_refused():
    with pytest.raises(TypeError, match="rgb_array"):  # (gym.make would wrap "human" in its HumanRendering)
        tsgym.TorchsubGymEnv(render_mode="ansi")
    with pytest.raises(TypeError, match="rgb_array"):
        tsgym.TorchsubVectorEnv(2, render_mode="human")
    env = tsgym.TorchsubGymEnv(render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="reset"):
        env.render()
    with pytest.raises(ValueError, match="multiples of 16"):
        Renderer(env.torchrl_env, size=(641, 384))


def test_eval_writes_a_video_of_the_runs_episodes(tmp_path, ppo_run, capsys):
    import json

    from torchsub.cli import main

    run, _ = ppo_run
    out = tmp_path / "v.mp4"
    main(["eval", str(run), "--episodes", "8", "--video", str(out), "--video-episodes", "2", "--json"])
    video = json.loads(capsys.readouterr().out)["video"]
    n, shape = _frames(out)
    assert shape == (H, W) and n == video["frames"] == sum(video["steps"]) + 2 * (1 + video["fps"])
    assert video["success"] == [True, True]  # the trained policy reaches both goals on film
    with pytest.raises(SystemExit):
        main(["eval", str(run), "--video", str(tmp_path / "v.avi")])
