import pytest
import torch

from torchsub import envs
from torchsub.policies import ReportPID, make_baseline
from torchsub.policies.evaluate import evaluate


def test_report_pid_commands_follow_the_body_frame_error():
    env = envs.make("waypoint", batch_size=[1], seed=0)
    pid = ReportPID(env.model)
    td = env.reset()
    td["state"][0, 3] = torch.pi / 2  # facing +y
    td["goal"] = torch.tensor([[0.0, 0.5, -0.2, torch.pi / 2 + 0.5]])
    a = pid(td)["action"][0]
    assert torch.allclose(a, torch.tensor([0.5, 0.0, -0.2, 0.4]), atol=1e-6)


@pytest.mark.parametrize("model,opts,floor", [
    ("bluerov2_4dof", {"disturbance": False}, 0.85),
    ("bluerov2_6dof", {"frame": "vectored_6dof"}, 0.95),
])
def test_report_pid_reaches_most_report_code_goals(model, opts, floor):
    env = envs.make("waypoint", model=model, batch_size=[400], preset="report_code", seed=0, **opts)
    m = evaluate(env, ReportPID(env.model))
    assert m["episodes"] == 400 and m["unfinished"] == 0
    assert m["success_rate"] >= floor
    assert m["success_rate_position_only"] >= m["success_rate"]
    assert 1 <= m["mean_length"] <= 50


def test_zero_policy_never_succeeds_and_all_episodes_truncate():
    env = envs.make("waypoint", batch_size=[64], preset="report", disturbance=False, seed=0)

    def zero(td):
        return td.set("action", torch.zeros(64, 4))

    m = evaluate(env, zero)
    assert m["success_rate"] == 0.0 and m["mean_length"] == 50.0 and m["std_length"] == 0.0


def test_unknown_baseline_and_thruster_mode_are_refused():
    env = envs.make("waypoint", model="bluerov2_6dof", action_mode="thrusters", batch_size=[1])
    with pytest.raises(ValueError, match="pilot"):
        ReportPID(env.model)
    with pytest.raises(ValueError, match="unknown baseline 'lqr'"):
        make_baseline("lqr", env.model)
