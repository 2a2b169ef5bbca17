"""Training through the CLI and the library: every algorithm end to end, learning, exact resume, bad input."""

import json
import shutil
import subprocess

import pytest
import torch

from torchsub.policies.configs import EnvConfig, PPOConfig, TrainConfig
from torchsub.policies.train import RunDirError, load_run, train

EXE = shutil.which("torchsub")
needs_cli = pytest.mark.skipif(EXE is None, reason="torchsub console script not installed (pip install .)")

TINY = ["--num-envs", "64", "--eval-episodes", "20", "--quiet", "--checkpoint-every", "1"]


def cli(*args, check=True):
    proc = subprocess.run([EXE, *args], capture_output=True, text=True, timeout=600)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.slow
@needs_cli
@pytest.mark.parametrize("algo", ["ppo", "a2c", "sac", "td3", "ddpg"])
def test_train_eval_plot_end_to_end(tmp_path, algo):
    run = tmp_path / algo
    frames = "4096" if algo in ("ppo", "a2c") else "3000"
    extra = [f"--{algo}.init-random-frames", "500", f"--{algo}.batch-size", "256"] if algo in ("sac", "td3", "ddpg") else []
    out = json.loads(cli("train", "waypoint", "--algo", algo, "--out", str(run), "--frames", frames, *TINY, *extra).stdout)
    assert out["algo"] == algo and out["episodes"] == 20 and out["frames"] >= int(frames)
    for name in ("config.json", "checkpoints/last.pt", "progress.csv", "metrics.json", "learning_curve.png"):
        assert (run / name).is_file(), name
    assert any((run / "tb").iterdir())
    header = (run / "progress.csv").read_text().splitlines()[0].split(",")
    assert header[:8] == ["batch", "frames", "time_s", "fps", "train/success_rate", "train/episode_return",
                          "train/episode_length", "train/episodes"]
    ev = json.loads(cli("eval", str(run), "--episodes", "30", "--json", "--baselines", "report_pid").stdout)
    for key in ("success_rate", "success_rate_position_only", "mean_return", "std_return", "mean_length", "std_length", "episodes"):
        assert key in ev and key in ev["baselines"]["report_pid"]
    assert ev["episodes"] == 30 and ev["deterministic"] is True
    paths = json.loads(cli("plot", str(run), "--episodes", "4").stdout)
    assert (run / "trajectories.png").stat().st_size > 10_000 and paths["trajectories"].endswith("trajectories.png")


@pytest.mark.slow
def test_ppo_learns_the_report_code_task_on_a_small_budget(ppo_run):
    _, m = ppo_run  # 400 k frames, 512 envs, seed 0 (tests/conftest.py)
    assert m["success_rate"] >= 0.9, m  # 100 % at the default 655 k frames (docs/reproductions/report.md, "Training on the waypoint task"); 400 k is enough for 90 %
    assert m["mean_length"] < 30


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, algo):
    common = dict(algo=algo, num_envs=32, eval_episodes=10, seed=3, checkpoint_every=1)
    if algo == "sac":
        from torchsub.policies.configs import SACConfig

        common["sac"] = SACConfig(init_random_frames=200, batch_size=64, updates_per_batch=2, steps_per_env=4)
        per_batch = 32 * 4
    else:
        common["ppo"] = PPOConfig(steps_per_env=16, minibatch=256, epochs=2)
        per_batch = 32 * 16
    straight = tmp_path / "straight"
    train(TrainConfig(frames=6 * per_batch, **common), straight, progress=False)
    split = tmp_path / "split"
    train(TrainConfig(frames=3 * per_batch, **common), split, progress=False)
    train(TrainConfig(frames=6 * per_batch, **common), split, resume=True, progress=False)
    _, a, *_ = load_run(straight)
    _, b, *_ = load_run(split)
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert na == nb and torch.equal(pa, pb), na
    rows_a = (straight / "progress.csv").read_text().splitlines()
    rows_b = (split / "progress.csv").read_text().splitlines()
    assert len(rows_a) == len(rows_b) == 7


def test_bad_configs_and_missing_runs_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="frames must be"):
        TrainConfig(frames=0).validate()
    with pytest.raises(ValueError, match="ppo.lr"):
        TrainConfig(ppo=PPOConfig(lr=float("nan"))).validate()
    with pytest.raises(ValueError, match="divisible"):
        TrainConfig(num_envs=10, collectors=3).validate()
    with pytest.raises(ValueError, match="--frame applies to bluerov2_6dof only"):
        TrainConfig(env=EnvConfig(frame="vectored")).validate()
    with pytest.raises(RunDirError, match="does not exist"):
        load_run(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_run(tmp_path / "empty")
    with pytest.raises(RunDirError, match="no checkpoint"):
        train(TrainConfig(frames=10), tmp_path / "empty", resume=True, progress=False)


@pytest.mark.slow
def test_cli_errors_name_the_problem(tmp_path, cli_in_process):
    proc = cli_in_process("eval", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "does not exist" in proc.stderr and "Traceback" not in proc.stderr
    proc = cli_in_process("train", "waypoint", "--out", str(tmp_path / "r"), "--ppo.lr", "-1")
    assert proc.returncode == 2 and "ppo.lr" in proc.stderr
    proc = cli_in_process("train", "waypoint", "--out", str(tmp_path / "r"), "--algo", "dqn")
    assert proc.returncode != 0 and "dqn" in proc.stderr


@pytest.mark.slow
def test_multi_process_collection(tmp_path):
    cfg = TrainConfig(algo="ppo", frames=8192, num_envs=128, collectors=2, eval_episodes=20,
                      ppo=PPOConfig(steps_per_env=16, minibatch=1024, epochs=1))
    m = train(cfg, tmp_path / "mc", progress=False)
    assert m["frames"] >= 8192 and m["episodes"] == 20
    rows = (tmp_path / "mc" / "progress.csv").read_text().splitlines()
    assert len(rows) == 1 + 4  # 4 batches of 2048 frames from two worker processes


@pytest.mark.slow
def test_ray_backend_on_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray", reason="the 'distributed' extra (ray) is not installed: pip install '.[distributed]'")
    cfg = TrainConfig(algo="ppo", frames=4096, num_envs=64, collectors=2, backend="ray", eval_episodes=10,
                      ppo=PPOConfig(steps_per_env=16, minibatch=512, epochs=1))
    try:
        m = train(cfg, tmp_path / "ray", progress=False)
    finally:
        import ray

        ray.shutdown()
    assert m["frames"] >= 4096 and m["episodes"] == 10


@pytest.mark.slow
def test_resume_keeps_the_saved_budget_and_refuses_a_smaller_one(tmp_path):
    cfg = TrainConfig(algo="ppo", frames=1024, num_envs=32, eval_episodes=5, ppo=PPOConfig(steps_per_env=16, minibatch=256, epochs=1))
    train(cfg, tmp_path / "r", progress=False)
    m = train(TrainConfig(), tmp_path / "r", resume=True, progress=False)  # frames=None: keep the run's 1024
    assert m["frames"] == 1024
    with pytest.raises(RunDirError, match="below"):
        train(TrainConfig(frames=512), tmp_path / "r", resume=True, progress=False)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_request_without_cuda_is_a_clear_error():
    with pytest.raises(ValueError, match="CUDA is not available"):
        EnvConfig(device="cuda").make(4, 0)
    with pytest.raises(ValueError, match="not a torch device"):
        EnvConfig(device="gpu0").make(4, 0)
