"""Camera model, renderer, OpenCV detector and its bad-input handling (perception issue)."""

import math

import numpy as np
import pytest

from torchsub.envs.tasks.pipeline import TRACKS
from torchsub.perception.camera import PinholeCamera
from torchsub.perception.pipeline import FrameError, detect
from torchsub.perception.render import WATER, render, visible_endpoints

CAM = PinholeCamera()
STRAIGHT = np.array([(-5.0, 0.0), (20.0, 0.0)])


def test_projection_unprojection_round_trip():
    rng = np.random.default_rng(0)
    px = np.stack((rng.uniform(0, CAM.width, 200), rng.uniform(CAM.height * 0.1, CAM.height, 200)), -1)
    ground, valid = CAM.unproject_to_seabed(px, 2.0)
    assert valid.all() and np.allclose(ground[:, 2], 2.0)
    # orientation against fixed references: starboard is image right, farther ahead is higher up
    (ur, vr), = CAM.project(np.array([[1.0, 0.5, 2.0]]))[0]
    (uf, vf), = CAM.project(np.array([[2.0, 0.0, 2.0]]))[0]
    assert ur > CAM.width / 2 and vf < vr
    back, inside = CAM.project(ground)
    assert inside.all() and np.allclose(back, px, atol=1e-6)
    # the optical centre looks 70° down: it meets a 2 m-deep seabed 2/tan(70°) ahead
    g, _ = CAM.unproject_to_seabed(np.array([[CAM.width / 2, CAM.height / 2]]), 2.0)
    assert g[0, 0] == pytest.approx(2 / math.tan(math.radians(70)), rel=1e-9) and abs(g[0, 1]) < 1e-9
    assert CAM.fx == pytest.approx(320 / math.tan(math.radians(41.5)))


def test_renderer_frames_and_water():
    img = render((0.0, 0.0, 0.0), 2.0, STRAIGHT)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    # the pipe is yellower ((R+G)/2 - B) than the seabed beside it, in the middle row
    def contrast(frame):
        row = frame[300].astype(float)
        yellow = 0.5 * (row[:, 2] + row[:, 1]) - row[:, 0]
        return yellow[305:335].mean() - yellow[:100].mean()

    assert contrast(img) > 30
    turbid = render((0.0, 0.0, 0.0), 2.0, STRAIGHT, water="turbid_9C")
    assert contrast(turbid) < 0.5 * contrast(img)  # turbid water washes the pipe out
    assert set(WATER) == {"clear", "coastal_3C", "coastal_5C", "turbid_9C"}
    with pytest.raises(ValueError, match="altitude"):
        render((0, 0, 0), -1.0, STRAIGHT)


def _endpoint_errors(pose, alt, track, water="clear"):
    d = detect(render(pose, alt, track, water=water), alt)
    gt = visible_endpoints(pose, alt, track)
    assert d.found, d.reason
    return np.linalg.norm(np.array(d.near_body) - gt[0]), np.linalg.norm(np.array(d.far_body) - gt[1]), d


def test_detector_finds_a_straight_pipe():
    e_near, e_far, d = _endpoint_errors((0.0, 0.2, 0.1), 2.0, STRAIGHT)
    assert e_near < 0.05 and e_far < 0.15, (e_near, e_far)
    x1, y1, x2 = d.task_state
    assert y1 > 2.0 and x2 == pytest.approx(d.near_body[1])
    assert 0.0 < d.confidence <= 1.0


def test_detector_finds_a_corner():
    e_near, e_far, d = _endpoint_errors((2.0, 0.1, 0.05), 2.0, np.array(TRACKS["analysis"]))  # the turn 1.5 m ahead
    assert e_near < 0.05 and e_far < 0.15, (e_near, e_far)
    assert d.far_body[1] < -1.0  # the pipe leaves the view to port after the left turn


def test_detector_says_none_on_empty_seabed():
    d = detect(render((0.0, 40.0, 0.3), 2.0, STRAIGHT, marine_snow=30), 2.0)
    assert not d.found and d.reason and d.task_state is None


def test_a_lamp_lit_patch_of_empty_seabed_is_not_a_pipe():
    """A frame received in the camera loop (JPEG, the vehicle spinning above an empty seabed): its lamp-lit middle
    passed the contrast test; it covers more seabed than a 0.3 m pipe can in the view."""
    from pathlib import Path

    import cv2

    frame = cv2.imread(str(Path(__file__).parent / "data" / "empty_seabed_lamp.jpg"))
    assert detect(frame, 2.0, max_area_factor=1e9).found  # without the area test it is a "pipe"
    d = detect(frame, 2.0)
    assert not d.found and "m² of seabed" in d.reason


@pytest.mark.parametrize("frame, match", [
    (np.zeros((480, 640, 3), dtype=np.float32), "uint8"),
    (np.zeros((480, 640), dtype=np.uint8), r"\[H, W, 3\]"),
    (np.zeros((0, 0, 3), dtype=np.uint8), "too small"),
    (np.zeros((240, 320, 3), dtype=np.uint8), "camera model is 640"),
    ([[1, 2, 3]], "numpy array"),
])
def test_bad_frames_give_clear_errors(frame, match):
    with pytest.raises(FrameError, match=match):
        detect(frame, 2.0)


def test_black_and_saturated_frames_are_none_not_errors():
    for value in (0, 255):
        d = detect(np.full((480, 640, 3), value, dtype=np.uint8), 2.0)
        assert not d.found and "flat" in d.reason
    with pytest.raises(FrameError, match="altitude"):
        detect(np.zeros((480, 640, 3), dtype=np.uint8), math.nan)


def test_perception_demo_writes_strip_video_and_plot(tmp_path):
    from torchsub.perception_demo import estimate_plot, flight_strip

    r = flight_strip(tmp_path, decisions=5, every=2)
    assert r["frames"] == 5 and r["detected"] >= 4
    for name in ("strip.png", "flight.avi"):
        assert (tmp_path / name).stat().st_size > 10_000
    e = estimate_plot(tmp_path, seconds=120.0)
    assert (tmp_path / "estimate.png").stat().st_size > 10_000 and e["estimate_rmse_m"] < e["usbl_rmse_m"]


# ------------------------------------------------------------------ wiring into the envs
def test_pipeline_env_with_perception_in_the_loop():
    import torch
    from torchrl.envs.utils import check_env_specs

    from torchsub.envs.tasks.pipeline import PipelineEnv

    env = PipelineEnv([2], track="analysis", perception=True, start_noise=0.0, seed=0)
    check_env_specs(env)
    td = env.reset()
    geometric = PipelineEnv([2], track="analysis", start_noise=0.0, seed=0).reset()
    assert not td["lost"].any()
    assert torch.allclose(td["observation"][:, 2], geometric["observation"][:, 2], atol=0.05)  # near lateral x2
    for _ in range(5):
        td["action"] = td["supervisor_action"] / (math.pi / 2)
        td = env.step(td)["next"]
    assert not td["lost"].any() and torch.isfinite(td["reward"]).all()
    # the reward is the true view of the rendered camera: a pipe 1.4 m to port (outside the geometric
    # ±1 m rectangle, inside the camera) is in view and pays its real e_dist, not a free maximum
    s = torch.tensor([[1.0, 1.4, 0.0, 0.3, 0.0, 0.0], [1.0, 1.4, 0.0, 0.3, 0.0, 0.0]])
    view = env.view(s)
    assert not view["reward_lost"].any() and (view["e_dist"] < -1.0).all()
    with pytest.raises(ValueError, match="water type"):
        PipelineEnv([1], perception=True, water="milk")


def test_waypoint_env_observing_the_filtered_estimate():
    import torch
    from torchrl.envs.utils import check_env_specs

    from torchsub import envs

    check_env_specs(envs.make("waypoint", batch_size=[4], estimate=True, seed=0, preset="report_code"))
    env = envs.make("waypoint", batch_size=[4], estimate=True, seed=0, preset="report_code")
    truth = envs.make("waypoint", batch_size=[4], seed=0, preset="report_code")
    td, tt = env.reset(), truth.reset()
    assert torch.equal(td["goal"], tt["goal"])  # same episodes; only the observation differs
    assert not torch.equal(td["observation"], tt["observation"])
    env = envs.make("waypoint", batch_size=[6], estimate=True, seed=1, preset="report_code", max_steps=300)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):  # 30 s of random commands
        td["action"] = torch.rand(6, 4, generator=gen) * 2 - 1
        td = env.step(td)["next"]
    err = env.navigation_filter.position_error(env.model.navigation(td["state"]))
    assert (err < 3.0).all(), err  # USBL σ is ≥ 0.5 m per axis; the filter stays near the truth
    with pytest.raises(ValueError, match="1-D batch"):
        envs.make("waypoint", batch_size=[2, 2], estimate=True)
