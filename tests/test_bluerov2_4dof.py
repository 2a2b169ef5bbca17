"""The 4-DOF model against an independent scalar transcription of docs/spec.md §B1."""

import math

import numpy as np
import pytest
import torch

from torchsub.envs.vehicles.bluerov2_4dof import DISTURBANCE_COV, DISTURBANCE_MEAN, BlueROV2_4DOF

# docs/spec.md §B1, typed in again here (not imported) so that a wrong constant in the
# model cannot also be wrong in the reference.
SPEC = dict(
    a_vx=-0.5265, a_vy=-0.5357, a_vz=-1.0653, a_vw=-4.2579,
    a_vx2=-1.1984, a_vy2=-5.1626, a_vz2=-1.7579e-5, a_vw2=-2.4791e-8,
    a_vyw=-0.5350, a_vwx=-1.2633, a_vxy=-0.9808,
    b_vx=1.2810, b_vy=0.9512, b_vz=0.7820, b_vw=2.6822,
)


def reference_step(s, w, d, dt=0.1):
    """Plain-Python transcription of the docs/spec.md §B1 equations (explicit Euler, old state on the right)."""
    x, y, z, th, vx, vy, vz, om = s
    p = SPEC
    return [
        x + (vx * math.cos(th) - vy * math.sin(th)) * dt,
        y + (vx * math.sin(th) + vy * math.cos(th)) * dt,
        z + vz * dt,
        th + om * dt,
        vx + (p["a_vx"] * vx + p["a_vx2"] * vx * abs(vx) + p["a_vyw"] * vy * om + p["b_vx"] * w[0] + d[0]) * dt,
        vy + (p["a_vy"] * vy + p["a_vy2"] * vy * abs(vy) + p["a_vwx"] * vx * om + p["b_vy"] * w[1] + d[1]) * dt,
        vz + (p["a_vz"] * vz + p["a_vz2"] * vz * abs(vz) + p["b_vz"] * w[2] + d[2]) * dt,
        om + (p["a_vw"] * om + p["a_vw2"] * om * abs(om) + p["a_vxy"] * vx * vy + p["b_vw"] * w[3] + d[3]) * dt,
    ]


@pytest.mark.parametrize("disturbance", [False, True])
def test_matches_spec_step_by_step(disturbance):
    model = BlueROV2_4DOF(disturbance=disturbance)
    params = model.default_params([1], dtype=torch.float64)
    rng = np.random.default_rng(0)
    chol = np.linalg.cholesky(np.array(DISTURBANCE_COV))
    s = [0.3, -0.2, 0.1, 2.5, 0.2, -0.1, 0.05, 0.3]
    state = torch.tensor([s], dtype=torch.float64)
    for k in range(300):
        w = rng.uniform(-1, 1, 4)
        z = rng.standard_normal(4)
        d = (np.array(DISTURBANCE_MEAN) + chol @ z) if disturbance else np.zeros(4)
        s = reference_step(s, w, d)
        state = model.step(state, torch.from_numpy(w[None]), params, torch.from_numpy(z[None]) if disturbance else None)
        np.testing.assert_allclose(state[0].numpy(), s, rtol=1e-10, atol=1e-12, err_msg=f"step {k}")


def test_disturbance_has_the_identified_distribution():
    model = BlueROV2_4DOF(disturbance=True)
    n = 200_000
    params = model.default_params([n], dtype=torch.float64)
    zero = torch.zeros(n, 8, dtype=torch.float64)
    noise = torch.randn(n, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    nxt = model.step(zero, torch.zeros(n, 4, dtype=torch.float64), params, noise)
    d = (nxt[:, 4:] / model.dt).numpy()  # from rest with zero command the velocity step is d·dt
    np.testing.assert_allclose(d.mean(0), DISTURBANCE_MEAN, atol=4 * math.sqrt(0.372 / n))
    np.testing.assert_allclose(np.cov(d.T), DISTURBANCE_COV, atol=5e-3)


def test_batched_equals_per_element_and_any_batch_shape():
    model = BlueROV2_4DOF()
    g = torch.Generator().manual_seed(1)
    state = torch.randn(3, 5, 8, generator=g)
    action = torch.rand(3, 5, 4, generator=g) * 2 - 1
    noise = torch.randn(3, 5, 4, generator=g)
    params = model.default_params([3, 5])
    batched = model.step(state, action, params, noise)
    for i in range(3):
        for j in range(5):
            single = model.step(state[i, j], action[i, j], model.default_params([]), noise[i, j])
            assert torch.allclose(batched[i, j], single, atol=1e-6)


def test_top_speeds_match_spec():
    # docs/spec.md §B1: 0.84 m/s surge, 0.38 m/s sway, 0.73 m/s heave, 0.63 rad/s yaw at full command
    model = BlueROV2_4DOF(disturbance=False)
    params = model.default_params([4], dtype=torch.float64)
    state = torch.zeros(4, 8, dtype=torch.float64)
    action = torch.eye(4, dtype=torch.float64)
    for _ in range(600):
        state = model.step(state, action, params)
    speeds = state[:, 4:].diagonal()
    np.testing.assert_allclose(speeds.numpy(), [0.84, 0.38, 0.73, 0.63], atol=0.006)


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="dt"):
        BlueROV2_4DOF(dt=0.0)
    with pytest.raises(ValueError, match="noise"):
        BlueROV2_4DOF().step(torch.zeros(1, 8), torch.zeros(1, 4), BlueROV2_4DOF().default_params([1]), None)
