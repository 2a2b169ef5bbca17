"""Pipeline following by the 6-DOF BlueROV2 (envs.tasks.pipeline_rov): camera geometry, rules, supervisor, bad input."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchsub import envs
from torchsub.envs.gnc import euler_to_quat
from torchsub.envs.tasks.pipeline_rov import PipelineROVEnv, camera_footprint, search_action
from torchsub.perception.camera import PinholeCamera
from torchsub.perception.render import visible_endpoints
from torchsub.policies.baselines import PipelineSupervisor
from torchsub.envs.tasks.pipeline_rov import pipeline_rov_metrics
from torchsub.policies.evaluate import episode_metrics, run_episodes

HEAVY_ALT_HOLD = dict(model="bluerov2_6dof", frame="vectored_6dof", mode="alt_hold")


def make(batch=4, **kw):
    return envs.make("pipeline_rov", **{**HEAVY_ALT_HOLD, **kw}, batch_size=[batch])


def test_specs_and_shapes():
    env = make(3, seed=0)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "observation"].shape == (3, 5, 9)
    assert env.spec()["camera"]["tilt_deg"] == 70.0


def _numpy_footprint(cam: PinholeCamera, roll, pitch, yaw, depth, seabed):
    """Corners from the camera model itself: body rays rotated by R(roll, pitch, yaw) onto the seabed plane."""
    W, H = cam.width, cam.height
    rays = cam.pixel_rays(np.array([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]]))
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    R = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                  [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                  [-sp, cp * sr, cp * cr]])  # ZYX, body -> NED (Fossen eq. 2.18)
    d = rays @ R.T
    t = (seabed - depth) / d[:, 2]
    return d[:, :2] * t[:, None]


@pytest.mark.parametrize("roll,pitch,yaw", [(0.0, 0.0, 0.0), (0.15, 0.0, 0.4), (0.0, -0.1, -1.2), (0.1, 0.12, 2.5)])
def test_footprint_follows_attitude(roll, pitch, yaw):
    cam = PinholeCamera()
    W, H = cam.width, cam.height
    rays = torch.tensor(cam.pixel_rays(np.array([[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]])), dtype=torch.float64)
    q = euler_to_quat(torch.tensor([[roll, pitch, yaw]], dtype=torch.float64))
    pos = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    got = camera_footprint(pos, q, rays, torch.zeros(3, dtype=torch.float64), 3.0, 50.0)[0].numpy()
    want = _numpy_footprint(cam, roll, pitch, yaw, 1.0, 3.0)
    assert np.allclose(got, want, atol=1e-6)
    if (roll, pitch, yaw) == (0.0, 0.0, 0.0):  # the camera module's figures: 0.48 m behind to 2.71 m ahead
        assert got[:, 0].min() == pytest.approx(-0.48, abs=0.02) and got[:, 0].max() == pytest.approx(2.71, abs=0.02)


def test_footprint_range_is_capped():
    cam = PinholeCamera()
    rays = torch.tensor(cam.pixel_rays(np.array([[0.0, 0.0], [640.0, 0.0], [640.0, 480.0], [0.0, 480.0]])))
    q = euler_to_quat(torch.tensor([[0.0, math.radians(40), 0.0]]))  # pitched up: the top rays near the horizon
    corners = camera_footprint(torch.tensor([[0.0, 0.0, 1.0]]), q, rays, torch.zeros(3), 3.0, 4.0)[0]
    assert float(corners.norm(dim=-1).max()) <= 4.0 + 1e-5


def test_view_matches_the_renderers_ground_truth():
    """The batched clip against the footprint and the renderer's sampled centre-line agree (level vehicle)."""
    env = make(1, seed=0, track="analysis", start_noise=0.0)
    track = env.tracks[0].numpy()
    for n, e, psi in ((0.0, 0.1, 0.0), (1.5, -0.2, 0.3), (2.5, 0.3, -0.4), (0.5, 0.6, 0.2)):
        state = env.model.initial_state(torch.tensor([[n, e, 1.0]]), torch.tensor([psi]))
        view = env._view(state)
        ends = visible_endpoints((n, e, psi), 2.0, track, env.camera, step=0.002)
        assert bool(view["visible"][0]) == (ends is not None)
        (nf, ns), (ff, fs) = ends
        assert view["near"][0].tolist() == pytest.approx([ns, nf], abs=0.02)
        assert view["far"][0].tolist() == pytest.approx([fs, ff], abs=0.02)


def test_search_then_failure_when_the_pipe_is_lost():
    env = make(2, seed=1, track="analysis", max_lost=20)
    td = env.reset()
    state = td["state"].clone()
    state[:, 1] += torch.tensor([6.0, -6.0])  # 6 m to starboard / port: the pipe is out of view
    td["state"] = state
    td["seen"] = torch.zeros_like(td["seen"])
    td["last_side"] = torch.tensor([[1.0], [-1.0]])
    td["action"] = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2)  # full ahead: ignored while searching
    yaw0 = env.model.yaw(state)
    for k in range(20):
        out = env.step(td)["next"]
        assert not bool(out["seen"].any())
        assert torch.equal(out["a_prev"], search_action(td["last_side"].squeeze(-1), env.model.action_names, env.search_yaw))
        assert bool((out["reward"][:, 0] < 0).all())
        td = out.set("action", td["action"])
        if k < 19:
            assert not bool(out["done"].any())
    assert bool(out["terminated"].all()) and not bool(out["success"].any())
    dyaw = env.model.yaw(out["state"]) - yaw0
    assert float(dyaw[0]) > 0.05 and float(dyaw[1]) < -0.05  # turned towards the side last seen
    assert float(out["state"][:, 7].abs().max()) < 0.05  # no surge


def test_progress_is_credited_along_the_pipe_and_not_across_it():
    env = make(1, seed=0, track="analysis", start_noise=0.0)
    prev = torch.tensor([[1.0]])
    p, ct = env._progress(torch.tensor([[2.0, 0.2, 1.0]]), prev)
    assert float(p) == pytest.approx(3.0) and float(ct) == pytest.approx(0.2)
    p, ct = env._progress(torch.tensor([[3.3, -1.0, 1.0]]), torch.tensor([[4.0]]))  # cut the corner onto the second leg
    assert float(p) == pytest.approx(4.5 + 1.0, abs=1e-5) and float(ct) == pytest.approx(0.2, abs=1e-5)
    p, _ = env._progress(torch.tensor([[-5.0, -3.0, 1.0]]), torch.tensor([[1.0]]))  # over the far leg, 15 m on: no jump
    assert float(p) <= 1.0


def test_supervisor_follows_the_analysis_track():
    env = make(8, seed=3, track=["analysis", "mirror"])
    rollout = run_episodes(env, PipelineSupervisor(env.model))
    m = episode_metrics(rollout)
    figs = pipeline_rov_metrics(rollout, env)
    # 7 of 8 on the corrected vehicle (issue 35's geometry and default set): on the mirror track one episode's
    # first corner turns it 173° onto the pipe's far leg, where the env's progress does not credit it, and it
    # runs out of time (cross-track up to 9 m); every other episode completes with cross-track <= 2 m
    assert m["success_rate"] >= 0.875
    finished = rollout["next", "success"].any(1).squeeze(-1)
    assert bool(finished.sum() >= 7)
    assert figs["seen_fraction"] > 0.95 and figs["completion"] > 0.88


def test_zero_policy_is_not_success():
    env = make(4, seed=0, max_steps=100)
    rollout = run_episodes(env, lambda td: td.set("action", torch.zeros(4, 4)))
    assert episode_metrics(rollout)["success_rate"] == 0.0


def test_perception_in_the_loop_sees_what_the_geometry_sees():
    env = make(1, seed=0, track="analysis", perception=True)
    geo = make(1, seed=0, track="analysis")
    td, tg = env.reset(), geo.reset()
    obs, ref = td["observation"][0], tg["observation"][0]
    assert obs[4] == 1.0 and ref[4] == 1.0
    assert obs[:4].tolist() == pytest.approx(ref[:4].tolist(), abs=0.25)
    with pytest.raises(ValueError, match="compile"):
        env.compile()


@pytest.mark.parametrize("kw,match", [
    (dict(model="bluerov2_4dof"), "6-DOF"),
    (dict(track="nowhere"), "unknown track"),
    (dict(altitude=3.5, seabed_depth=3.0), "above the surface"),
    (dict(action_mode="thrusters"), "pilot"),
    (dict(max_range=float("nan")), "max_range"),
])
def test_bad_options(kw, match):
    base = {**HEAVY_ALT_HOLD, **kw}
    if base["model"] != "bluerov2_6dof":
        base.pop("frame"), base.pop("mode")
    with pytest.raises(ValueError, match=match):
        envs.make("pipeline_rov", batch_size=[2], **base)


def test_wrong_action_shape_is_refused():
    env = make(2, seed=0)
    td = env.reset().set("action", torch.zeros(2, 3))
    with pytest.raises(ValueError):
        env.step(td)


def test_detection_to_observation():
    from torchsub.perception.pipeline import Detection

    assert PipelineROVEnv.observation_from_detection(Detection(False)) is None
    d = Detection(True, near_body=(0.1, -0.2), far_body=(2.5, 0.3))
    assert PipelineROVEnv.observation_from_detection(d) == (0.3, 2.5, -0.2, 0.1)
