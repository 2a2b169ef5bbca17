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


@pytest.fixture
def cli_in_process():
    """``torchsub ARGS`` through ``torchsub.cli.main`` in this process: the same parsing and the same one-line errors
    (exit 2) without a new interpreter's 3-4 s of imports per call, for the tests that check many bad values. The
    console script itself is run as a user runs it by tests/test_cli.py and the end-to-end training tests."""
    import contextlib
    import io
    import subprocess

    from torchsub.cli import main

    def run(*args) -> subprocess.CompletedProcess:
        out, err, code = io.StringIO(), io.StringIO(), 0
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main([str(a) for a in args])
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        torch.set_num_threads(1)  # what a command set stays with the command
        return subprocess.CompletedProcess(["torchsub", *map(str, args)], code, out.getvalue(), err.getvalue())

    return run
