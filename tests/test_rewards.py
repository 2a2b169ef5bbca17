"""Each task's reward against a hand computation (plain ``math``, not the env's functions).

The vehicle starts at rest with zero action and no disturbance, so its state
after the step is its state before (4-DOF model: every acceleration term is
zero), and the distances and heading errors are known in closed form.
"""

import math

import pytest
import torch

from torchsub import envs


def _waypoint_step(reward, goal, yaw=0.0, d0=None, d_min=None, time_penalty=0.0, preset="report_code"):
    env = envs.make("waypoint", batch_size=[1], seed=0, preset=preset, reward=reward, disturbance=False,
                    time_penalty=time_penalty)
    td = env.reset()
    state = env.model.initial_state(torch.zeros(1, 3), torch.tensor([yaw]))
    g = torch.tensor([goal], dtype=torch.float32)
    d = math.dist((0.0, 0.0, 0.0), goal[:3])
    td.update({"state": state, "goal": g, "d0": torch.tensor([d if d0 is None else d0]),
               "d_min": torch.tensor([d if d_min is None else d_min]), "action": torch.zeros(1, 4)})
    nxt = env.step(td)["next"]
    return float(nxt["reward"]), bool(nxt["success"]), bool(nxt["terminated"])


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


@pytest.mark.parametrize("reward", ["l2", "exponential", "progress", "report_code"])
def test_waypoint_rewards_away_from_the_goal(reward):
    goal = (0.6, -0.3, 0.2, 0.5)
    d, e = math.dist((0, 0, 0), goal[:3]), _wrap(goal[3])
    expected = {
        "l2": -d * d - 0.1 * e * e,
        "exponential": math.exp(-d * d) + 0.1 * math.exp(-e * e),
        "progress": math.exp(-d * d) + math.exp(-e * e) + 20.0 * 0.0,  # d_prev = d: no progress
        "report_code": math.exp(-d**3) + math.exp(-e * e) + 15.0 * (0.9 - d),  # d_min given as 0.9
    }[reward]
    r, success, terminated = _waypoint_step(reward, goal, d_min=0.9)
    assert not success and not terminated
    assert r == pytest.approx(expected, rel=1e-5, abs=1e-5)


@pytest.mark.parametrize("reward", ["l2", "exponential", "progress", "report_code"])
def test_waypoint_rewards_at_the_goal(reward):
    goal = (0.05, 0.02, -0.03, 0.1)  # inside 0.1 m and 0.2 rad (report_code preset)
    d, e = math.dist((0, 0, 0), goal[:3]), goal[3]
    expected = {
        "l2": -d * d - 0.1 * e * e + 1000.0,
        "exponential": math.exp(-d * d) + 0.1 * math.exp(-e * e) + 1000.0,
        "progress": 1000.0 + math.exp(-d * d) + math.exp(-e * e),
        "report_code": math.exp(-d**3) + math.exp(-e * e) + 15.0 * (d - d) - 500.0 + 1500.0,
    }[reward]
    r, success, terminated = _waypoint_step(reward, goal)
    assert success and terminated
    assert r == pytest.approx(expected, rel=1e-6)


def test_waypoint_failure_and_time_penalty():
    goal = (1.5, 0.0, 0.0, -2.0)  # d = 1.5 > d0 + 0.5 with d0 = 0.8: moved away, a failure
    d, e = 1.5, _wrap(-2.0)
    r, success, terminated = _waypoint_step("progress", goal, d0=0.8, time_penalty=0.25)
    assert terminated and not success
    assert r == pytest.approx(math.exp(-d * d) + math.exp(-e * e) - 500.0 - 0.25, rel=1e-6)
    r, _, _ = _waypoint_step("report_code", goal, d0=0.8)
    assert r == pytest.approx(math.exp(-d**3) + math.exp(-e * e) - 500.0, rel=1e-6)


def test_tracking_reward_on_the_path_at_rest():
    env = envs.make("tracking", batch_size=[1], seed=0, shapes="line", disturbance=False)
    td = env.reset()
    heading_error = float(td["heading_error"])  # the start heading is drawn within ±0.2 rad of the path's
    td["state"] = env.model.initial_state(env.ref_pos[:, 0], env.ref_yaw[:, 0] - heading_error)
    nxt = env.step(td.set("action", torch.zeros(1, 4)))["next"]
    # w_p·Δprogress·spacing − 2e² − 0.1ψ² − 0.01‖a‖² − c_t with Δprogress 0, e 0 (on the line), a 0
    assert float(nxt["cross_track"]) == pytest.approx(0.0, abs=1e-6)
    assert float(nxt["reward"]) == pytest.approx(-0.1 * heading_error**2 - 0.05, rel=1e-5)


def test_hydrobatics_reward_from_its_measured_figures():
    env = envs.make("hydrobatics", model="bluerov2_6dof", frame="vectored_6dof", batch_size=[3], seed=4)
    td = env.reset()
    action = torch.tensor([[0.2, -0.1, 0.0, 0.3, 0.5, -0.4]]).expand(3, 6).contiguous()
    nxt = env.step(td.set("action", action))["next"]
    for i in range(3):
        e, d = float(nxt["attitude_error"][i]), float(nxt["drift"][i])
        rates = nxt["state"][i, 10:13].tolist()
        ref = nxt["observation"][i, 9:12].tolist()  # the reference rate in the body frame
        rate_err2 = sum((a - b) ** 2 for a, b in zip(rates, ref))
        act2 = sum(a * a for a in action[i].tolist())
        expected = (math.exp(-(e / 0.3) ** 2) + 0.5 * math.exp(-(e / 0.05) ** 2) - 0.5 * e + math.exp(-(d / 0.3) ** 2) - d
                    - 0.05 * min(rate_err2, 100.0) - 0.01 * act2)
        assert float(nxt["reward"][i]) == pytest.approx(expected, rel=1e-5, abs=1e-6)
