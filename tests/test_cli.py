"""The installed ``torchsub`` console command, end to end."""

import json
import shutil
import subprocess

import pytest

EXE = shutil.which("torchsub")
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(EXE is None, reason="torchsub console script not installed (pip install -e .)")]


def run(*args, check=True):
    proc = subprocess.run([EXE, *args], capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_envs_lists_the_registry():
    out = json.loads(run("envs").stdout)
    assert out["models"] == ["bluerov2_4dof", "bluerov2_6dof"]
    assert "torchsub/Waypoint-BlueROV2-4DOF-v0" in out["gymnasium_ids"]
    assert set(out["presets"]) == {"report", "report_code", "usbl"}


@pytest.mark.parametrize("preset", ["report", "report_code"])
def test_rollout_prints_evaluation_json_and_plots(tmp_path, preset):
    png = tmp_path / "traj.png"
    out = json.loads(run("rollout", "--preset", preset, "--episodes", "50", "--plot", str(png)).stdout)
    for key in ("success_rate", "success_rate_position_only", "mean_return", "std_return", "mean_length", "std_length", "episodes"):
        assert key in out
    assert out["episodes"] == 50 and out["preset"] == preset
    assert png.stat().st_size > 10_000


def test_rollout_on_the_heavy_6dof_frame():
    import torch

    from torchsub.policies import make_controller
    from torchsub.policies.configs import EnvConfig
    from torchsub.policies.evaluate import episode_metrics, run_episodes

    out = json.loads(run("rollout", "--model", "bluerov2_6dof", "--frame", "vectored_6dof", "--episodes", "20").stdout)
    assert out["frame"] == "vectored_6dof"
    # the command's figures are the library's on the same seed (seed 0 is the command's default)
    env = EnvConfig(model="bluerov2_6dof", frame="vectored_6dof").make(20, 0)
    torch.manual_seed(0)
    ref = episode_metrics(run_episodes(env, make_controller("report_pid", env)))
    assert out["success_rate"] == ref["success_rate"] and out["mean_length"] == ref["mean_length"]
    assert out["success_rate"] >= 0.9  # the PID's 99.8 % on 1000 episodes (README); 20 episodes of that


def test_bad_values_give_one_clear_line():
    proc = run("rollout", "--episodes", "0", check=False)
    assert proc.returncode == 2 and "--episodes must be >= 1, got 0" in proc.stderr and "Traceback" not in proc.stderr
    proc = run("rollout", "--preset", "easy", check=False)
    assert proc.returncode != 0 and "easy" in proc.stderr and "Traceback" not in proc.stderr
    proc = run("rollout", "--threads", "0", check=False)
    assert proc.returncode == 2 and "--threads" in proc.stderr
    proc = run("rollout", "--frame", "vectored_6dof", check=False)  # 4-DOF model: the option would be lost
    assert proc.returncode == 2 and "--frame applies to bluerov2_6dof only" in proc.stderr
