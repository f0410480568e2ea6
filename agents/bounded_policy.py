"""`BoundedMeanPolicy`: PPO's Gaussian policy with its mean squashed into [-bound, bound].

SB3's PPO samples a Gaussian around an unbounded mean and clips the sample to the action space
only when it reaches the env. Where an action at the bound is best (the robot's top speed is
``action[0] = 1``), nothing holds the mean there: every sample above 1 is the same action, so the
mean drifts past it and the policy stops trying anything else. Measured on the shipped plaza
policies (`ppo-dilong-plaza-v3`, and the 1M-step run it was picked beside), the forward
component's mean lies above 1 + its std in 82-96 % of the states of held-apart episodes (median
1.5-1.7, std 0.26-0.30), so a sample slower than top speed is drawn in well under 1 % of those
states and PPO gets almost no advantage estimate of braking, which is what its collisions with
crossing and head-on pedestrians lack.

Here the action head is ``bound * tanh(linear(latent))``, as Tianshou's ``ActorProb`` bounds its
mean: the sample is still Gaussian and clipped as before, PPO's likelihood ratios are unchanged
in form, and a policy that wants top speed keeps its mean just past 1, where a share of its
samples is slower (about 37 % at bound 1.1 and std 0.3). An untrained policy acts as SB3's, its
mean scaled by the bound: the head starts near 0 (orthogonal init, gain 0.01), where tanh is
linear.
"""

from __future__ import annotations

from typing import Any

import torch as th
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn


class BoundedMean(nn.Module):
    """``bound * tanh(x)``: a mean that can come near, but not pass, +-bound."""

    def __init__(self, bound: float):
        super().__init__()
        if not bound > 0:
            raise ValueError(f"the action mean's bound must be positive, got {bound!r}")
        self.bound = float(bound)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.bound * th.tanh(x)

    def extra_repr(self) -> str:
        return f"bound={self.bound}"


class BoundedMeanPolicy(MultiInputActorCriticPolicy):
    """SB3's ``MultiInputPolicy`` whose Gaussian mean is ``action_mean_bound * tanh(.)``."""

    def __init__(self, *args: Any, action_mean_bound: float = 1.1, **kwargs: Any):
        # set before super().__init__, which builds the networks (`_build`)
        self.action_mean_bound = float(action_mean_bound)
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # the wrapper has no parameters, so the optimizer super() built over the linear head's
        # parameters is still the complete one
        self.action_net = nn.Sequential(self.action_net, BoundedMean(self.action_mean_bound))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        # saved with the model, so a loaded policy is built with the same bound
        data = super()._get_constructor_parameters()
        data["action_mean_bound"] = self.action_mean_bound
        return data
