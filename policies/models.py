"""Actor and critic networks as TorchRL modules.

Networks are plain ``nn.Sequential`` stacks (not torchrl's ``MLP``) so that
:mod:`torchsub.deploy.export` can script them with TorchScript.

* :func:`make_stochastic_actor`: ``ProbabilisticActor`` with a ``TanhNormal``
  head (PPO, A2C, SAC); deterministic mode is the tanh of the mean.
* :func:`make_deterministic_actor`: tanh-bounded deterministic actor (TD3, DDPG).
* :func:`make_value`: state-value ``V(s)``; :func:`make_qvalue`: ``Q(s, a)``.
"""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from .configs import NetConfig

__all__ = ["mlp", "make_stochastic_actor", "make_deterministic_actor", "make_value", "make_qvalue"]

_ACT = {"tanh": nn.Tanh, "relu": nn.ReLU}


def mlp(n_in: int, n_out: int, net: NetConfig, out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(net.layers):
        layers += [nn.Linear(width, net.hidden), _ACT[net.activation]()]
        width = net.hidden
    layers.append(nn.Linear(width, n_out))
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


def make_stochastic_actor(obs_dim: int, action_spec, net: NetConfig) -> ProbabilisticActor:
    act_dim = action_spec.shape[-1]
    body = nn.Sequential(mlp(obs_dim, 2 * act_dim, net), NormalParamExtractor())
    module = TensorDictModule(body, in_keys=["observation"], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module, in_keys=["loc", "scale"], spec=action_spec, distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True,
    )


def make_deterministic_actor(obs_dim: int, action_spec, net: NetConfig) -> TensorDictModule:
    return TensorDictModule(mlp(obs_dim, action_spec.shape[-1], net, nn.Tanh()), in_keys=["observation"], out_keys=["action"])


def make_value(obs_dim: int, net: NetConfig) -> ValueOperator:
    return ValueOperator(mlp(obs_dim, 1, net), in_keys=["observation"])


class _ConcatMLP(nn.Module):
    """``Q(s, a)``: an MLP on the concatenated observation and action."""

    def __init__(self, n_in: int, net: NetConfig):
        super().__init__()
        self.net = mlp(n_in, 1, net)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((observation, action), -1))


def make_qvalue(obs_dim: int, act_dim: int, net: NetConfig) -> ValueOperator:
    return ValueOperator(_ConcatMLP(obs_dim + act_dim, net), in_keys=["observation", "action"])
