"""The reachability lower bound of benchmarks/waypoint_time_bound.py holds for flown trajectories."""

import importlib.util
import math
from pathlib import Path

import torch

from torchsub.envs.vehicles.bluerov2_4dof import BlueROV2_4DOF

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "waypoint_time_bound.py"
_spec = importlib.util.spec_from_file_location("waypoint_time_bound", _PATH)
bound = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bound)


def _fly(actions: torch.Tensor):
    """States [N + 1, G, 8] of the disturbance-free model from rest at the origin under actions [N, G, 4]."""
    model = BlueROV2_4DOF(disturbance=False)
    params = model.default_params([actions.shape[1]], dtype=torch.float64)
    s = torch.zeros(actions.shape[1], 8, dtype=torch.float64)
    out = [s]
    for a in actions:
        s = model.step(s, a, params)
        out.append(s)
    return torch.stack(out), model, params


def test_boxes_contain_flown_velocities_and_bound_is_below_flown_horizon():
    g = torch.Generator().manual_seed(0)
    n, G = 20, 2000
    # bang-bang with random switching, and smooth random sequences: both drive the edges of the reachable set
    bang = torch.where(torch.rand(n, G // 2, 4, generator=g, dtype=torch.float64) < 0.5, -1.0, 1.0)
    bang[:, : G // 8] = bang[:1, : G // 8]  # some held constant all the way
    smooth = torch.tanh(3 * torch.randn(n, G // 2, 4, generator=g, dtype=torch.float64))
    states, model, params = _fly(torch.cat((bang, smooth), 1))
    lo, hi = bound.velocity_boxes(params[0], model.dt, n)
    vel = states[..., 4:8]
    assert (vel >= lo.unsqueeze(1) - 1e-12).all() and (vel <= hi.unsqueeze(1) + 1e-12).all()
    # each flown end pose, taken as a goal, was reached in n steps: the proven bound may not exceed n
    for steps in (5, 12, 20):
        goal = torch.cat((states[steps, :, :3], states[steps, :, 3:4]), -1)
        reached = goal[:, :3].norm(dim=-1) > 0.1  # goals within the success radius need no motion
        b = bound.lower_bound_steps(goal, lo, hi, model.dt, 0.1, 0.2, n)
        assert (b["bound"][reached] <= steps).all()
        # and it is not vacuous: for the most direct of these flights it is within a step or two of the truth
        assert b["bound"][reached].max() >= steps - 2, (steps, b["bound"][reached].max())


def test_bound_matches_full_yaw_for_a_pure_heading_goal():
    n = 30
    states, model, params = _fly(torch.tensor([[[0.0, 0.0, 0.0, 1.0]]], dtype=torch.float64).expand(n, 1, 4))
    lo, hi = bound.velocity_boxes(params[0], model.dt, n)
    # a goal at the start position, heading π/2: full yaw from rest is the fastest pure turn. The bound
    # lies below it (it must) but not far: its ω box also holds a_vxy·vx·vy from the translation boxes,
    # which a turn on the spot does not get (measured: 22 against 25 steps)
    goal_yaw = torch.tensor([[0.0, 0.0, 0.0, math.pi / 2]], dtype=torch.float64)
    flown = int((states[:, 0, 3] > math.pi / 2 - 0.2).nonzero()[0])
    got = bound.lower_bound_steps(goal_yaw, lo, hi, model.dt, 0.1, 0.2, n)["bound"].item()
    assert flown - 4 <= got <= flown, (got, flown)
