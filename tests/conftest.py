import torch

# one thread on purpose: torch's default count is 5-25x slower for this work on 2 cores
torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def ppo_run(tmp_path_factory):
    """A small PPO run on the 4-DOF report_code task, trained once per session: ``(run_dir, metrics)``.

    The learning test asserts on it and the deployment tests export and fly it.
    """
    from torchsub.policies.configs import EnvConfig, TrainConfig
    from torchsub.policies.train import train

    run = tmp_path_factory.mktemp("ppo") / "run"
    cfg = TrainConfig(algo="ppo", frames=400_000, num_envs=512, eval_episodes=500, seed=0, env=EnvConfig(preset="report_code"))
    return run, train(cfg, run, progress=False)
