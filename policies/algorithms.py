"""PPO, A2C, SAC, TD3 and DDPG on TorchRL's losses, value estimators and buffers.

Two update shapes, because the logic really differs:

* :class:`OnPolicy` (PPO, A2C): GAE over the collected ``[envs, steps]``
  batch (TorchRL's ``GAE``, which bootstraps on ``terminated`` and cuts on
  ``done``, so a time-limit truncation is not treated as a terminal state),
  then PPO's epochs of minibatches or A2C's single step.
* :class:`OffPolicy` (SAC, TD3, DDPG): a TorchRL ``ReplayBuffer`` on a
  ``LazyTensorStorage``, several sampled updates per batch, ``SoftUpdate``
  target networks.

Each algorithm exposes ``collect_policy`` (what the collector runs),
``actor`` (the deterministic policy for evaluation and export), ``update``
(one batch -> scalar logs) and ``state_dict``/``load_state_dict`` (everything
a bit-exact resume needs, replay buffer included).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.envs.transforms import MultiStepTransform
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import A2CLoss, ClipPPOLoss, DDPGLoss, SACLoss, SoftUpdate, TD3Loss
from torchrl.objectives.value import GAE

from .configs import TrainConfig
from .models import make_deterministic_actor, make_qvalue, make_stochastic_actor, make_value

__all__ = ["make_algorithm", "OnPolicy", "OffPolicy", "NStep"]


def _mean_logs(logs: list[dict]) -> dict:
    if not logs:
        return {}
    return {k: float(sum(d[k] for d in logs) / len(logs)) for k in logs[0]}


class OnPolicy:
    """PPO (epochs x minibatches of ClipPPOLoss) or A2C (one A2CLoss step per batch)."""

    def __init__(self, cfg: TrainConfig, obs_dim: int, action_spec):
        a = cfg.algo_config
        self.cfg, self.a = cfg, a
        self.actor = make_stochastic_actor(obs_dim, action_spec, cfg.net)
        self.critic = make_value(obs_dim, cfg.net)
        self.gae = GAE(gamma=a.gamma, lmbda=a.lmbda, value_network=self.critic, average_gae=True)
        if cfg.algo == "ppo":
            self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=a.clip_epsilon,
                                    entropy_coeff=a.entropy_coeff, critic_coeff=a.critic_coeff)
        else:
            self.loss = A2CLoss(self.actor, self.critic, entropy_coeff=a.entropy_coeff, critic_coeff=a.critic_coeff)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=a.lr)
        self.collect_policy = self.actor
        self._keys = None  # the loss's input keys, read off the first batch (_loss_keys)

    def _step(self, batch: TensorDictBase) -> dict:
        out = self.loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        grad = nn.utils.clip_grad_norm_(self.loss.parameters(), self.a.max_grad_norm)
        self.optim.step()
        logs = {k: float(v.detach()) for k, v in out.items() if k.startswith("loss_")}
        logs["grad_norm"] = float(grad)
        return logs

    def update(self, data: TensorDictBase, progress: float = 0.0) -> dict:
        """One batch; ``progress`` is the fraction of the frame budget done (for the lr schedule)."""
        if self.a.anneal_lr:
            for group in self.optim.param_groups:
                group["lr"] = self.a.lr * max(1.0 - progress, 0.0)
        with torch.no_grad():
            self.gae(data)
        # only what the loss reads: indexing every env entry of the batch was ~14 % of a PPO run (cProfile)
        flat = data.select(*self._loss_keys(data)).reshape(-1)
        if self.cfg.algo == "a2c":
            return self._step(flat)
        logs = []
        n, mb = flat.numel(), min(self.a.minibatch, flat.numel())
        for _ in range(self.a.epochs):
            shuffled = flat[torch.randperm(n, device=flat.device)]  # one gather per epoch, then contiguous slices
            for i in range(0, n - mb + 1, mb):
                logs.append(self._step(shuffled[i : i + mb]))
        return _mean_logs(logs)

    def _loss_keys(self, data: TensorDictBase) -> list:
        keys = self._keys
        if keys is None:  # the loss's inputs once GAE has written advantage and value target ("next" not needed)
            present = set(data.keys(True, True))
            wanted = [k for k in self.loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
            wanted += [self.loss.tensor_keys.advantage, self.loss.tensor_keys.value_target]
            keys = self._keys = [k for k in dict.fromkeys(wanted) if k in present]
        return keys

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])


class NStep(MultiStepTransform):
    """TorchRL's n-step transform, with the end flags moved with the next observation.

    ``MultiStepTransform`` sums n rewards and moves every ``"next"`` entry to
    step t + n − 1, but leaves the done keys at step t (its documented
    behaviour), so a window that runs into a terminal state keeps
    ``terminated=False`` and the loss would bootstrap from the terminal
    observation (tests/test_offpolicy.py shows the fix). The flags travel
    here under another name, gathered like the observation, and are put
    back. Input ``[envs, steps]`` batches in collection order; output the
    same layout, ``n`` steps late (held in ``_buffer``, which
    :meth:`OffPolicy.state_dict` saves).
    """

    _FLAGS = ("done", "terminated", "truncated")

    def _inv_call(self, tensordict):
        nxt = tensordict.get("next")
        moved = tensordict.clone(False)
        for k in self._FLAGS:
            if k in nxt.keys():
                moved.set(("next", f"_end_{k}"), nxt.get(k).clone())
        out = super()._inv_call(moved)
        if out is not None:
            for k in self._FLAGS:
                if ("next", f"_end_{k}") in out.keys(True):
                    out.set(("next", k), out.get(("next", f"_end_{k}")))
                    del out["next", f"_end_{k}"]
        return out


class OffPolicy:
    """SAC, TD3 or DDPG with a replay buffer and soft target updates."""

    def __init__(self, cfg: TrainConfig, obs_dim: int, action_spec):
        a = cfg.algo_config
        self.cfg, self.a = cfg, a
        act_dim = action_spec.shape[-1]
        # losses and noise want the spec of one action, not of the env batch
        # (SAC's automatic target entropy is −prod(shape))
        action_spec = action_spec[(0,) * (len(action_spec.shape) - 1)]
        self.updates = 0
        loss_kw = {} if a.loss_function is None else {"loss_function": a.loss_function}
        if cfg.algo == "sac":
            self.actor = make_stochastic_actor(obs_dim, action_spec, cfg.net)
            qnet = make_qvalue(obs_dim, act_dim, cfg.net)
            self.loss = SACLoss(self.actor, qnet, num_qvalue_nets=2, alpha_init=a.alpha_init, action_spec=action_spec,
                                target_entropy="auto" if a.target_entropy is None else a.target_entropy, **loss_kw)
            self.collect_policy = self.actor
        else:
            self.actor = make_deterministic_actor(obs_dim, action_spec, cfg.net)
            qnet = make_qvalue(obs_dim, act_dim, cfg.net)
            if cfg.algo == "td3":
                self.loss = TD3Loss(self.actor, qnet, bounds=(-1.0, 1.0), num_qvalue_nets=2, policy_noise=a.policy_noise,
                                    noise_clip=a.noise_clip, **loss_kw)
            else:
                self.loss = DDPGLoss(self.actor, qnet, delay_actor=True, delay_value=True, **loss_kw)  # target actor and critic
            # constant Gaussian exploration noise (sigma in action units), clipped to the spec
            self.noise = AdditiveGaussianModule(action_spec, sigma_init=a.exploration_sigma,
                                                sigma_end=a.exploration_sigma, annealing_num_steps=1)
            self.collect_policy = TensorDictSequential(self.actor, self.noise)
        self.loss.make_value_estimator(gamma=a.gamma)
        self.target = SoftUpdate(self.loss, tau=a.tau)
        actor_params = [p for n, p in self.loss.named_parameters() if n.startswith("actor_network")]
        other = [p for n, p in self.loss.named_parameters() if not n.startswith("actor_network")]
        self.optim_actor = torch.optim.Adam(actor_params, lr=a.lr)
        self.optim_critic = torch.optim.Adam(other, lr=a.lr)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(a.buffer_size), sampler=RandomSampler(),
                                   batch_size=a.batch_size)
        self.nstep = NStep(a.n_steps, a.gamma) if a.n_steps > 1 else None

    def _actor_step(self) -> bool:
        if self.cfg.algo == "td3":
            return self.updates % self.a.policy_delay == 0
        return True

    def update(self, data: TensorDictBase, progress: float = 0.0) -> dict:
        if self.nstep is not None:  # [envs, steps] in time order -> n-step transitions, n steps late
            data = self.nstep.inv(data)
        if data is not None:
            self.buffer.extend(data.reshape(-1))
        if len(self.buffer) < max(self.a.init_random_frames, self.a.batch_size):
            return {}
        logs = []
        for _ in range(self.a.updates_per_batch):
            sample = self.buffer.sample()
            out = self.loss(sample)
            critic_keys = [k for k in out.keys() if k.startswith("loss_") and k != "loss_actor"]
            critic_loss = sum(out[k] for k in critic_keys)
            do_actor = self._actor_step()
            self.optim_critic.zero_grad(set_to_none=True)
            self.optim_actor.zero_grad(set_to_none=True)
            (critic_loss + (out["loss_actor"] if do_actor else 0.0)).backward()
            self.optim_critic.step()
            if do_actor:
                self.optim_actor.step()
                self.target.step()  # TD3 moves its targets with the delayed actor steps
            self.updates += 1
            logs.append({k: float(out[k].detach()) for k in out.keys() if k.startswith("loss_")})
        return _mean_logs(logs)

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(), "optim_actor": self.optim_actor.state_dict(),
            "optim_critic": self.optim_critic.state_dict(), "buffer": self.buffer.state_dict(),
            "updates": self.updates, "nstep_window": None if self.nstep is None else self.nstep._buffer,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim_actor.load_state_dict(state["optim_actor"])
        self.optim_critic.load_state_dict(state["optim_critic"])
        self.buffer.load_state_dict(state["buffer"])
        self.updates = int(state["updates"])
        if self.nstep is not None:
            self.nstep._buffer = state.get("nstep_window")


def make_algorithm(cfg: TrainConfig, obs_dim: int, action_spec):
    return (OnPolicy if cfg.algo in ("ppo", "a2c") else OffPolicy)(cfg, obs_dim, action_spec)
