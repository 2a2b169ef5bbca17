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


def test_the_command_line_has_eleven_commands_and_two_groups():
    # issue 36: at most 12 commands; `fly` for every flight, `serve` and `perception` groups of their own
    import re

    top = run("--help").stdout
    names = re.findall(r"• ([a-z][a-z-]*)", top)
    assert names == ["envs", "rollout", "train", "eval", "plot", "export", "fly", "fit", "paper", "serve", "perception"]
    assert re.findall(r"• ([a-z][a-z-]*)", run("serve", "--help").stdout) == ["test-vehicle", "sitl-bridge"]
    assert re.findall(r"• ([a-z][a-z-]*)", run("perception", "--help").stdout) == ["bench", "demo"]
    proc = run("perception", "bench", "--frames", "0", check=False)
    assert proc.returncode == 2 and "--frames must be >= 1" in proc.stderr and "Traceback" not in proc.stderr


def test_an_unknown_task_or_another_task_s_option_is_one_line_naming_the_valid_ones(tmp_path, cli_in_process):
    proc = cli_in_process("train", "nope", "--out", str(tmp_path / "r"))
    assert proc.returncode == 2 and "hydrobatics" in proc.stderr and "waypoint" in proc.stderr
    proc = cli_in_process("train", "waypoint", "--shapes", "line", "--out", str(tmp_path / "r"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert "--shapes applies to the tracking task only" in line and "--preset, --reward" in line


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
    assert out["success_rate"] >= 0.9  # the PID's 99.7 % on 1000 episodes (docs/reproductions/report.md, "The report's PID baseline"); 20 episodes of that


def test_bad_values_give_one_clear_line(cli_in_process):
    proc = cli_in_process("rollout", "--episodes", "0")
    assert proc.returncode == 2 and "--episodes must be >= 1, got 0" in proc.stderr and "Traceback" not in proc.stderr
    proc = cli_in_process("rollout", "--preset", "easy")
    assert proc.returncode != 0 and "easy" in proc.stderr and "Traceback" not in proc.stderr
    proc = cli_in_process("rollout", "--threads", "0")
    assert proc.returncode == 2 and "--threads" in proc.stderr
    proc = cli_in_process("rollout", "--frame", "vectored_6dof")  # 4-DOF model: the option would be lost
    assert proc.returncode == 2 and "--frame applies to bluerov2_6dof only" in proc.stderr
