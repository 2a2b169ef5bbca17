import math

import torch

from torchsub.envs.gnc import (
    cross, euler_to_quat, m2c, quat_kinematics, quat_multiply, quat_rotate, quat_rotate_inverse,
    quat_to_euler, quat_to_rotmat, skew, ssa,
)


def rand_quat(n, gen):
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def test_ssa_wraps_to_minus_pi_pi():
    a = torch.linspace(-20, 20, 1001, dtype=torch.float64)
    w = ssa(a)
    assert (w >= -math.pi).all() and (w < math.pi).all()
    assert torch.allclose(torch.sin(w), torch.sin(a), atol=1e-12) and torch.allclose(torch.cos(w), torch.cos(a), atol=1e-12)
    assert abs(float(ssa(torch.tensor(4 * math.pi - 0.05, dtype=torch.float64))) + 0.05) < 1e-9


def test_cross_and_skew_match_linalg():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(50, 3, generator=g), torch.randn(50, 3, generator=g)
    ref = torch.linalg.cross(a, b)
    assert torch.allclose(cross(a, b), ref, atol=1e-6)
    assert torch.allclose(cross(a.T, b.T, dim=0).T, ref, atol=1e-6)
    assert torch.allclose((skew(a) @ b.unsqueeze(-1)).squeeze(-1), ref, atol=1e-6)


def test_quaternion_rotation_matches_matrix_and_euler_roundtrip():
    g = torch.Generator().manual_seed(1)
    q = rand_quat(100, g)
    v = torch.randn(100, 3, generator=g, dtype=torch.float64)
    R = quat_to_rotmat(q)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(100, 3, 3), atol=1e-12)
    assert torch.allclose(quat_rotate(q, v), (R @ v.unsqueeze(-1)).squeeze(-1), atol=1e-12)
    assert torch.allclose(quat_rotate_inverse(q, v), (R.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1), atol=1e-12)
    e = quat_to_euler(q)
    q2 = euler_to_quat(e)
    assert torch.allclose(quat_to_rotmat(q2), R, atol=1e-9)


def test_quat_kinematics_equals_half_product():
    g = torch.Generator().manual_seed(2)
    q = rand_quat(20, g)
    w = torch.randn(20, 3, generator=g, dtype=torch.float64)
    ref = 0.5 * quat_multiply(q, torch.cat((torch.zeros(20, 1, dtype=torch.float64), w), -1))
    assert torch.allclose(quat_kinematics(q, w), ref, atol=1e-12)
    assert torch.allclose(quat_kinematics(q.T, w.T, dim=0).T, ref, atol=1e-12)


def test_m2c_is_skew_symmetric_and_energy_neutral():
    g = torch.Generator().manual_seed(3)
    A = torch.randn(10, 6, 6, generator=g, dtype=torch.float64)
    M = A @ A.transpose(-1, -2) + 6 * torch.eye(6, dtype=torch.float64)
    nu = torch.randn(10, 6, generator=g, dtype=torch.float64)
    C = m2c(M, nu)
    assert torch.allclose(C, -C.transpose(-1, -2), atol=1e-12)
    assert torch.allclose((nu.unsqueeze(-2) @ C @ nu.unsqueeze(-1)).squeeze(), torch.zeros(10, dtype=torch.float64), atol=1e-10)
