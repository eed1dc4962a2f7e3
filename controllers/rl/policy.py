"""The PPO policy and critic: observation normaliser, MLPs, and the torchrl modules around them.

    obs -> RunningNorm -> MLP(256, 256, tanh) -> loc; exp(log_std) -> scale; TanhNormal(loc, scale)

``loc`` is bounded as ``b tanh(loc / b)`` with policy.loc_bound. The deterministic action is
``tanh(loc)``. :class:`DeterministicPolicy` is that path as one plain ``nn.Module`` (normaliser
included), the unit that is exported to TorchScript and ONNX and that :class:`RLController` flies.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import Bounded
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

from controllers.rl.config import ACTION_AXES, PolicyConfig

ACTION_DIM = len(ACTION_AXES)


class RunningNorm(nn.Module):
    """Running mean and variance of observations (parallel Welford), applied as (x - mean) / std."""

    def __init__(self, dim: int, *, clip: float = 10.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.clip = clip
        self.eps = eps

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).to(self.mean.dtype)
        n = x.shape[0]
        if n == 0:
            return
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        frac = float(n / total)
        self.mean += delta * frac
        self.var.copy_(self.var * (1 - frac) + batch_var * frac + delta.square() * frac * (1 - frac))
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        return ((x - self.mean) / torch.sqrt(self.var + self.eps)).clamp(-self.clip, self.clip)


ACTIVATIONS = {"tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU, "relu": nn.ReLU}


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, *, out_gain: float, activation: str = "tanh") -> nn.Sequential:
    layers: list[nn.Module] = []
    dim = in_dim
    for width in hidden:
        linear = nn.Linear(dim, width)
        nn.init.orthogonal_(linear.weight, math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers += [linear, ACTIVATIONS[activation]()]
        dim = width
    head = nn.Linear(dim, out_dim)
    nn.init.orthogonal_(head.weight, out_gain)
    nn.init.zeros_(head.bias)
    layers.append(head)
    return nn.Sequential(*layers)


class ActorNet(nn.Module):
    """observation -> (loc, scale) of the pre-tanh Gaussian."""

    def __init__(self, norm: RunningNorm, obs_dim: int, config: PolicyConfig, *, initial_action: Tensor | None) -> None:
        super().__init__()
        self.norm = norm
        self.body = mlp(obs_dim, config.actor_hidden, ACTION_DIM, out_gain=0.01, activation=config.activation)
        if initial_action is not None:  # start at e.g. hover thrust instead of half of the maximum
            with torch.no_grad():
                self.body[-1].bias.copy_(torch.atanh(initial_action.clamp(-0.95, 0.95)))
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), float(config.init_log_std)))
        self.squash_mean = config.distribution == "normal_tanh_mean"
        self.loc_bound = 0.0 if config.loc_bound is None else float(config.loc_bound)  # 0: unbounded

    def loc(self, observation: Tensor) -> Tensor:
        """The pre-tanh mean (before normal_tanh_mean's squashing): what the deterministic policy acts on."""
        loc = self.body(self.norm(observation)).float()  # fp32 out of a bf16 autocast region
        return bounded(loc, self.loc_bound)

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor]:
        loc = self.loc(observation)
        if self.squash_mean:
            loc = torch.tanh(loc)
        return loc, self.log_std.exp().expand_as(loc)


def bounded(loc: Tensor, bound: float) -> Tensor:
    """``bound * tanh(loc / bound)`` (policy.loc_bound); ``loc`` itself for a bound of 0."""
    return bound * torch.tanh(loc / bound) if bound > 0.0 else loc


class CriticNet(nn.Module):
    def __init__(self, norm: RunningNorm, obs_dim: int, config: PolicyConfig) -> None:
        super().__init__()
        self.norm = norm
        self.body = mlp(obs_dim, config.critic_hidden, 1, out_gain=1.0, activation=config.activation)

    def forward(self, observation: Tensor) -> Tensor:
        # always fp32, also inside a bf16 autocast region: bf16 resolves values of magnitude 4-8
        # only to 0.03, the size of one step's reward, which would drown the advantages in rounding
        with torch.autocast("cpu", enabled=False):
            return self.body(self.norm(observation).float())


class DeterministicPolicy(nn.Module):
    """observation [B, D] -> action tanh(loc) [B, 4] in [-1, 1]: what deployment runs."""

    def __init__(self, actor: ActorNet) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, observation: Tensor) -> Tensor:
        return torch.tanh(self.actor.loc(observation))


def autocast(precision: str) -> torch.autocast:
    """The autocast region of a PPO precision setting ("auto" | "fp32" | "bf16")."""
    if precision == "auto":
        precision = "bf16" if bf16_is_fast() else "fp32"
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


def bf16_is_fast() -> bool:
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(probe()) if probe is not None else False


class ActorCritic(nn.Module):
    """The trainable parts of one PPO run; ``state_dict`` holds everything needed to act and resume."""

    def __init__(self, obs_dim: int, config: PolicyConfig, *, initial_action: Tensor | None = None) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.norm = RunningNorm(obs_dim, clip=config.obs_clip)
        self.actor_net = ActorNet(self.norm, obs_dim, config, initial_action=initial_action)
        self.critic_net = CriticNet(self.norm, obs_dim, config)
        # torchrl modules (not registered again: they wrap the nets above)
        squashed = config.distribution == "tanh_normal"
        self.__dict__["actor"] = ProbabilisticActor(
            TensorDictModule(self.actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            spec=Bounded(low=-1.0, high=1.0, shape=(ACTION_DIM,)),
            # normal_tanh_mean: samples may leave [-1, 1]; the env clips them, the loss sees them as drawn
            distribution_class=TanhNormal if squashed else IndependentNormal,
            distribution_kwargs={"low": -1.0, "high": 1.0} if squashed else {},
            return_log_prob=True,
        )
        self.__dict__["critic"] = ValueOperator(self.critic_net, in_keys=["observation"])

    def deterministic(self) -> DeterministicPolicy:
        return DeterministicPolicy(self.actor_net)
