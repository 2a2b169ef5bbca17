import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import torchsub.envs.gym as tsgym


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

    code = ("import gymnasium as gym; env = gym.make('torchsub.envs:torchsub/Waypoint-BlueROV2-4DOF-v0'); "
            "obs, info = env.reset(seed=0); print(obs.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "(8,)", out.stderr


# ---------------------------------------------------------------- vector env
from gymnasium.vector import AutoresetMode  # noqa: E402

from torchsub.envs.gym import TorchsubVectorEnv  # noqa: E402

WAYPOINT = "torchsub/Waypoint-BlueROV2-4DOF-v0"


def _vec(mode="next_step", n=6, **kw):
    kw.setdefault("preset", "report_code")
    return gym.make_vec(WAYPOINT, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)


@pytest.mark.parametrize("env_id", sorted(tsgym.GYM_IDS))
def test_make_vec_builds_one_batched_env(env_id):
    vec = gym.make_vec(env_id, num_envs=3)  # the id's vector_entry_point, no copies
    assert isinstance(vec, TorchsubVectorEnv) and tuple(vec.torchrl_env.batch_size) == (3,)
    assert isinstance(vec.metadata["autoreset_mode"], AutoresetMode)
    single = gym.make(env_id)
    torch_env = vec.torchrl_env
    assert vec.single_observation_space.shape == (torch_env.observation_dim,) == single.observation_space.shape
    assert vec.single_action_space.shape == (torch_env.action_dim,) and (vec.single_action_space.high == 1).all()
    obs, info = vec.reset(seed=0)
    assert obs in vec.observation_space and obs.dtype == np.float32 and obs.flags["C_CONTIGUOUS"]
    _, info_single = single.reset(seed=0)
    assert set(info) == set(info_single) | {"_" + k for k in info_single}
    obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample())
    assert obs.shape == (3, single.observation_space.shape[0]) and reward.shape == (3,) and reward.dtype == np.float64
    assert terminated.dtype == bool and truncated.dtype == bool
    assert all(v.shape == (3,) for v in info.values())


def test_auto_reset_modes_follow_gymnasium():
    # three envs on one seed meet the same episodes; max_steps 3 ends every episode at step 3
    n, steps = 6, 7
    runs = {}
    for mode in ("next_step", "same_step", "disabled"):
        vec = _vec(mode, n, max_steps=3)
        out = [vec.reset(seed=4)]
        rng = np.random.default_rng(0)
        for _ in range(steps):
            out.append(vec.step(rng.uniform(-0.2, 0.2, (n, 4)).astype(np.float32)))
        runs[mode] = out
    same, nxt, off = runs["same_step"], runs["next_step"], runs["disabled"]
    for t in (1, 2):  # before any episode ends: identical
        np.testing.assert_array_equal(same[t][0], nxt[t][0])
        np.testing.assert_array_equal(same[t][0], off[t][0])
    # step 3: every episode ends (truncated)
    for run in (same, nxt, off):
        assert run[3][3].all() and not run[3][2].any()
    # same_step: the step that ends returns the fresh episode, the last observation in final_obs
    info = same[3][4]
    assert info["_final_obs"].all() and info["_final_info"].all()
    np.testing.assert_array_equal(np.stack(info["final_obs"]), off[3][0])
    np.testing.assert_array_equal(info["final_info"]["distance"], off[3][4]["distance"])
    # next_step: the ending step returns the last observation; the next step the fresh episode, reward 0
    np.testing.assert_array_equal(nxt[3][0], off[3][0])
    np.testing.assert_array_equal(nxt[4][0], same[3][0])
    assert (nxt[4][1] == 0).all() and not nxt[4][2].any() and not nxt[4][3].any()
    np.testing.assert_array_equal(nxt[4][4]["distance"], same[3][4]["distance"])
    assert not nxt[5][3].any() and not same[5][3].any()
    # disabled: no reset; the finished episodes keep reporting their time limit
    assert off[4][3].all()


def test_disabled_mode_resets_the_masked_elements_only():
    vec = _vec("disabled", 4)
    vec.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(3):
        obs, *_ = vec.step(rng.uniform(-1, 1, (4, 4)).astype(np.float32))
    mask = np.array([True, False, True, False])
    fresh, info = vec.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(fresh[~mask], obs[~mask])
    assert not np.allclose(fresh[mask], obs[mask])
    np.testing.assert_array_equal(info["_distance"], mask)  # Gymnasium's masks: the info is about the reset ones
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.ones(3, dtype=bool)})
    with pytest.raises(ValueError, match="unknown reset option"):
        vec.reset(options={"nope": 1})
    with pytest.raises(ValueError, match="reset_mask is for autoreset_mode='disabled'"):
        _vec("next_step", 4).reset(options={"reset_mask": mask})


def test_vector_env_seeds_and_returns_fresh_arrays():
    def run(seed):
        vec = _vec(n=4)
        out = [vec.reset(seed=seed)[0]]
        rng = np.random.default_rng(0)
        for _ in range(60):  # through resets
            out.append(vec.step(rng.uniform(-1, 1, (4, 4)).astype(np.float32))[0])
        return out

    a, b, c = run(2), run(2), run(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])
    with pytest.raises(ValueError, match="one seed seeds the whole batch"):
        _vec(n=4).reset(seed=[0, 1, 2, 3])


def test_vector_env_bad_input():
    for bad in (0, -2, 2.5, True, "4"):
        with pytest.raises(ValueError, match="num_envs"):
            TorchsubVectorEnv(bad)
    with pytest.raises(ValueError, match="autoreset_mode"):
        TorchsubVectorEnv(2, autoreset_mode="sometimes")
    vec = _vec(n=3)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros((3, 4), np.float32))
    vec.reset(seed=0)
    for shape in ((3, 3), (2, 4), (4,), (3, 4, 1)):
        with pytest.raises(ValueError, match=r"expected \(3, 4\)"):
            vec.step(np.zeros(shape, np.float32))
    with pytest.raises(ValueError, match="numeric"):
        vec.step([["a"] * 4] * 3)
    with pytest.raises(ValueError, match="unknown preset"):
        gym.make_vec(WAYPOINT, num_envs=2, preset="nope")


def test_nan_actions_are_neutralised_as_in_the_torch_env():
    a, b = _vec(n=3), _vec(n=3)
    a.reset(seed=5), b.reset(seed=5)
    act = np.full((3, 4), 0.7, np.float32)
    nan = act.copy()
    nan[1, 2] = np.nan
    zero = act.copy()
    zero[1, 2] = 0.0
    np.testing.assert_array_equal(a.step(nan)[0], b.step(zero)[0])


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_gymnasium_vector_wrappers_work_over_it(mode):
    from gymnasium.wrappers.vector import NormalizeObservation, RecordEpisodeStatistics

    vec = RecordEpisodeStatistics(_vec(mode, 4, max_steps=5))
    if mode == "next_step":  # Gymnasium's stateful observation wrappers accept next_step only
        vec = NormalizeObservation(vec)
    vec.reset(seed=0)
    returns, episodes = np.zeros(4), []
    for _ in range(12):
        _, r, te, tr, info = vec.step(np.zeros((4, 4), np.float32))
        returns += r
        if "episode" in info:
            done = info["_episode"]
            np.testing.assert_allclose(info["episode"]["r"][done], returns[done], rtol=1e-5)
            assert (info["episode"]["l"][done] == 5).all()
            episodes.append(int(done.sum()))
            returns[done] = 0.0
    assert sum(episodes) >= 8


def test_single_env_compiled_matches_eager():
    def run(compile_env):
        env = gym.make(WAYPOINT, preset="report_code", compile=compile_env)
        obs, _ = env.reset(seed=3)
        out = [obs]
        rng = np.random.default_rng(0)
        for _ in range(20):
            obs, r, te, tr, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            out.append(np.append(obs, [r, info["distance"]]))
            if te or tr:
                out.append(env.reset()[0])
        return np.concatenate(out)

    np.testing.assert_allclose(run(True), run(False), rtol=1e-4, atol=1e-5)


def test_next_step_and_same_step_agree_element_by_element():
    # episodes ending at different steps: each element's first episode is the same in both modes, and
    # next_step returns, one step after the end, the fresh observation same_step returned at the end
    n, steps = 16, 60
    rng = np.random.default_rng(3)
    actions = [rng.uniform(-1, 1, (n, 4)).astype(np.float32) for _ in range(steps)]
    runs = {}
    for mode in ("same_step", "next_step"):
        vec = _vec(mode, n)
        out = [vec.reset(seed=8)]
        out += [vec.step(a) for a in actions]
        runs[mode] = out
    same, nxt = runs["same_step"], runs["next_step"]
    ends = {}
    for t in range(1, steps + 1):
        done = same[t][2] | same[t][3]
        for i in np.flatnonzero(done):
            ends.setdefault(i, t)
    assert len(set(ends.values())) >= 3 and len(ends) == n  # the episodes ended at different steps
    for i, t_end in ends.items():
        for t in range(1, t_end):
            np.testing.assert_array_equal(nxt[t][0][i], same[t][0][i])
        np.testing.assert_array_equal(nxt[t_end][0][i], same[t_end][4]["final_obs"][i])
        assert nxt[t_end][2][i] == same[t_end][2][i] and nxt[t_end][3][i] == same[t_end][3][i]
        np.testing.assert_array_equal(nxt[t_end + 1][0][i], same[t_end][0][i])  # the fresh episode
        assert nxt[t_end + 1][1][i] == 0.0 and not (nxt[t_end + 1][2][i] or nxt[t_end + 1][3][i])


def test_next_step_redraws_parameters_once_per_episode():
    # with randomise, a reset redraws the element's parameters; the discarded step of next_step must not
    vec = gym.make_vec("torchsub/Tracking-BlueROV2-6DOF-v0", num_envs=3, shapes="line", randomise=0.2, max_steps=1)
    vec.reset(seed=0)
    mass = lambda: vec.torchrl_env.params["mass"].clone()  # noqa: E731
    zeros = np.zeros((3, 4), np.float32)
    vec.step(zeros)  # every episode ends (max_steps 1): fresh episodes and parameters drawn
    drawn = mass()
    vec.step(zeros)  # next_step: the fresh episodes are returned, nothing is reset again
    assert (mass() == drawn).all()
    vec.step(zeros)  # those episodes' one step: they end and are reset
    assert not (mass() == drawn).all()


def test_a_seed_given_at_construction_is_kept():
    a = gym.make_vec(WAYPOINT, num_envs=3, seed=5).reset()[0]
    b = gym.make_vec(WAYPOINT, num_envs=3, seed=5).reset()[0]
    c = gym.make(WAYPOINT, seed=5).reset()[0]
    d = gym.make(WAYPOINT, seed=5).reset()[0]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c, d)
    np.testing.assert_array_equal(gym.make_vec(WAYPOINT, num_envs=3).reset(seed=np.int64(5))[0], a)


def test_the_pipeline_task_steps_through_both_envs():
    vec = TorchsubVectorEnv(2, task="pipeline")
    obs, _ = vec.reset(seed=0)
    assert vec.single_action_space.shape == (1,) and obs.shape == (2, vec.torchrl_env.observation_dim)
    obs, reward, *_ = vec.step(np.zeros((2, 1), np.float32))
    assert np.isfinite(reward).all()
    single = tsgym.TorchsubGymEnv(task="pipeline")
    single.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected \(1,\)"):
        single.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="unknown reset option"):
        single.reset(options={"reset_mask": [True]})
