"""Off-policy learning: n-step transitions, evaluation during training, defaults that learn."""

import csv
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from torchsub.policies.algorithms import NStep
from torchsub.policies.algorithms import make_algorithm
from torchsub.policies.configs import EnvConfig, SACConfig, TD3Config, TrainConfig
from torchsub.policies.train import load_run, train


def _trajectory(T=8, terminal=3, truncation=6):
    """One env, T steps: observation t, reward 1, terminated after step ``terminal``, truncated after ``truncation``."""
    term = torch.zeros(1, T, 1, dtype=torch.bool)
    term[0, terminal] = True
    trunc = torch.zeros(1, T, 1, dtype=torch.bool)
    trunc[0, truncation] = True
    obs = torch.arange(T, dtype=torch.float32).view(1, T, 1)
    return TensorDict({"observation": obs, "next": {"observation": obs + 1, "reward": torch.ones(1, T, 1),
                                                     "terminated": term, "truncated": trunc, "done": term | trunc}}, [1, T])


def test_nstep_transitions_end_where_their_window_ends():
    td = _trajectory()
    nstep = NStep(3, 0.9)
    out = [nstep.inv(td[:, t : t + 1]) for t in range(8)]  # one collector step at a time, as in training
    assert all(o is None for o in out[:3])  # the window fills first: output is n steps late
    d = torch.cat([o for o in out if o is not None], -1)
    assert d["observation"].flatten().tolist() == [0, 1, 2, 3, 4]
    # steps 0..2 -> obs 3; step 1's window reaches the terminal step 3 (next obs 4) and stops there
    assert d["next", "observation"].flatten().tolist() == [3, 4, 4, 4, 7]
    assert d["steps_to_next_obs"].flatten().tolist() == [3, 3, 2, 1, 3]
    assert torch.allclose(d["next", "reward"].flatten(), torch.tensor([2.71, 2.71, 1.9, 1.0, 2.71]))
    # a window that runs into the terminal state is terminal (TorchRL's transform alone leaves step t's False)
    assert d["next", "terminated"].flatten().tolist() == [False, True, True, True, False]
    # a window that ends at a time-limit truncation bootstraps (terminated False) but is done
    assert d["next", "truncated"].flatten().tolist() == [False, False, False, False, True]
    assert d["next", "done"].flatten().tolist() == [False, True, True, True, True]
    assert not any(k.startswith("_end_") for k in d["next"].keys())


def test_nstep_batches_of_several_steps_match_one_step_at_a_time():
    td = _trajectory(T=12, terminal=4, truncation=9)
    a, b = NStep(4, 0.95), NStep(4, 0.95)
    one = torch.cat([o for o in (a.inv(td[:, t : t + 1]) for t in range(12)) if o is not None], -1)
    many = torch.cat([o for o in (b.inv(td[:, t : t + 3]) for t in range(0, 12, 3)) if o is not None], -1)
    assert (one == many).all()


def _tiny_sac(**kw):
    sac = SACConfig(init_random_frames=200, batch_size=64, updates_per_batch=2, steps_per_env=2, **kw)
    return TrainConfig(algo="sac", num_envs=32, eval_episodes=10, seed=5, checkpoint_every=1, sac=sac)


@pytest.mark.slow
def test_nstep_sac_resumes_exactly_and_evaluation_during_training_changes_nothing(tmp_path):
    per_batch = 32 * 2
    cfg = _tiny_sac(n_steps=3)
    straight, split, evaluated = tmp_path / "straight", tmp_path / "split", tmp_path / "evaluated"
    train(dataclasses.replace(cfg, frames=8 * per_batch), straight, progress=False)
    train(dataclasses.replace(cfg, frames=4 * per_batch), split, progress=False)
    train(dataclasses.replace(cfg, frames=8 * per_batch), split, resume=True, progress=False)
    train(dataclasses.replace(cfg, frames=8 * per_batch, eval_every=2 * per_batch, eval_every_episodes=16), evaluated,
          progress=False)
    _, a, *_ = load_run(straight)
    for other in (split, evaluated):
        _, b, *_ = load_run(other)
        for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items()):
            assert na == nb and torch.equal(pa, pb), (other.name, na)
    rows = list(csv.DictReader((evaluated / "progress.csv").open()))
    evaluated_rows = [r["eval/success_rate"] not in ("", "nan") for r in rows]
    assert evaluated_rows == [False, True, False, True, False, True, False, True]  # every 2 batches
    assert all(0.0 <= float(r["eval/success_rate"]) <= 1.0 for r, e in zip(rows, evaluated_rows) if e)
    assert "eval/success_rate" not in (straight / "progress.csv").read_text().splitlines()[0]


def test_offpolicy_defaults_resolve_and_bad_values_are_refused():
    cfg = TrainConfig(algo="sac").validate()
    assert cfg.num_envs == 256 and cfg.sac.target_entropy is None
    assert TrainConfig(algo="ppo").validate().num_envs == 1024
    assert TrainConfig(algo="sac", num_envs=64).validate().num_envs == 64
    with pytest.raises(ValueError, match="sac.n_steps"):
        TrainConfig(algo="sac", sac=SACConfig(n_steps=0)).validate()
    with pytest.raises(ValueError, match="eval_every"):
        TrainConfig(eval_every=-1).validate()
    with pytest.raises(ValueError, match="td3.loss_function"):
        TrainConfig(algo="td3", td3=TD3Config(loss_function="huber")).validate()
    # the critic losses the defaults build: TD3 on l2 (its smooth_l1 reached 23 %), SAC and DDPG on TorchRL's own
    env = TrainConfig().env.make(1, 0)
    for algo, loss in (("td3", "l2"), ("sac", "smooth_l1"), ("ddpg", "l2")):
        built = make_algorithm(TrainConfig(algo=algo).validate(), env.observation_dim, env.action_spec)
        assert built.loss.loss_function == loss, algo
    # per-preset training defaults: the report preset's PPO frames and epochs are its own, the rest the model's
    report = TrainConfig(env=EnvConfig(preset="report")).validate()
    code = TrainConfig().validate()
    assert (report.frames, report.ppo.epochs, code.frames, code.ppo.epochs) == (2_097_152, 4, 655_360, 2)
    assert (report.ppo.gamma, report.ppo.steps_per_env) == (code.ppo.gamma, code.ppo.steps_per_env) == (0.98, 16)


@pytest.mark.learning
def test_sac_defaults_learn_the_report_code_task(tmp_path):
    # The shipped SAC defaults (256 envs, 1 step each, 4 updates of 256, 5-step returns), seed 0. Measured
    # curves (docs/results/waypoint.md, "Off-policy learning", --eval-every 32000 on 256 fixed goals): seed 0 evaluates at
    # 100 % from 384 k frames on, seed 1 from 352 k; before that both pass through 10-90 %. 448 k leaves a
    # margin past the transition; the old defaults gave 0.1 % at 1 M frames, so this fails if they return.
    m = train(TrainConfig(algo="sac", frames=448_000, eval_episodes=500, seed=0), tmp_path / "sac", progress=False)
    assert m["success_rate"] >= 0.95, m
    assert m["mean_length"] < 25, m


def test_time_penalty_reaches_the_waypoint_reward_and_is_refused_elsewhere():
    cfg = EnvConfig(time_penalty=3.0)
    a, b = EnvConfig().make(4, 0), cfg.make(4, 0)
    assert b.time_penalty == 3.0
    action = torch.zeros(4, a.action_spec.shape[-1])
    ra = a.step(a.reset().set("action", action))["next", "reward"]
    rb = b.step(b.reset().set("action", action))["next", "reward"]
    assert torch.allclose(rb, ra - 3.0)  # same seed, same goals: the penalty is subtracted once per step
    with pytest.raises(ValueError, match="--time-penalty applies to the waypoint task"):
        EnvConfig(task="tracking", model="bluerov2_6dof", time_penalty=3.0).make(2, 0)
    with pytest.raises(ValueError, match="time_penalty"):
        EnvConfig(time_penalty=-1.0).make(2, 0)
