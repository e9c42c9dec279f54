"""How far a float32 forward pass of an actor may lie from exact arithmetic, so that a test's tolerance comes from
the arithmetic and not from one CPU's bits (another CPU sums a dot product in another order: AVX2 against AVX-512
blocks, another BLAS kernel, another thread count).

Probabilistic rounding-error analysis (Higham & Mary, "A new approach to probabilistic rounding error analysis",
SIAM J. Sci. Comput. 41(5), 2019): each floating-point operation's relative error is a random variable of mean 0
and magnitude at most u = 2^-24 (float32), independent of the others. Then
- a dot product of n terms, summed in any order, errs by a sum of n such terms, each at most u times a partial
  sum, which is at most sum|w_j x_j|: standard deviation <= u sqrt(n / 3) sum|w_j x_j| (uniform errors in
  [-u, u] have variance u^2 / 3);
- an error already in a layer's input goes through the layer's Jacobian at the exact point, first order: a linear
  map W sends independent errors of deviations s to deviations sqrt(W^2 s^2); LayerNorm's Jacobian
  g / sigma (I - 1/n - x_hat x_hat^T / n) is dominated by its diagonal; SiLU and tanh scale by their derivative;
- each elementwise function (exp, division, tanh, the affine of LayerNorm) adds ELEMENTWISE_OPS roundings of its
  value.
`actor_deviation` returns the exact actions (float64 beside the float32 weights, which are exact numbers) and the
standard deviation of a float32 evaluation's error from them. A float32 evaluation on any CPU lies within
``SIGMAS`` deviations of the exact actions (a Gaussian tail of 6 sigma: 2e-9 per action); two evaluations on two
CPUs within sqrt(2) times that of each other. The deviation is 5e-8 to 2e-5 of an action for the shipped files: a
changed layer or a lossy checkpoint format moves them by one to four orders of magnitude more."""

from __future__ import annotations

import math

import torch
from torch import nn

from cpo_agent.algorithms.checkpoints import MeanActor
from cpo_agent.algorithms.networks import Actor, PerChargerActor, TanhActor

UNIT_ROUNDOFF_FLOAT32 = 2.0**-24
ELEMENTWISE_OPS = 4
"""Roundings per elementwise function: SiLU's exp, add, divide and multiply; LayerNorm's subtract, divide,
multiply and add (a libm tanh is within 2 ulps)."""
SIGMAS = 6.0
"""How many standard deviations a tolerance allows: the chance that a correct evaluation exceeds it is 2e-9."""

U_SD = UNIT_ROUNDOFF_FLOAT32 / math.sqrt(3)
"""Standard deviation of one rounding's relative error (uniform in [-u, u])."""


def _linear(layer: nn.Linear, x: torch.Tensor, sd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    w, b = layer.weight.double(), layer.bias.double()
    y = x @ w.T + b
    rounding = U_SD * math.sqrt(w.shape[1] + 1) * (x.abs() @ w.abs().T + b.abs())
    return y, torch.sqrt(rounding**2 + sd**2 @ (w**2).T)


def _layer_norm(layer: nn.LayerNorm, x: torch.Tensor, sd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n = x.shape[-1]
    mean = x.mean(-1, keepdim=True)
    std = torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + layer.eps)
    x_hat = (x - mean) / std
    g, beta = layer.weight.double(), layer.bias.double()
    y = x_hat * g + beta
    # The input's own error and that of the mean and variance (sums of n terms) through the normalisation's
    # Jacobian: its diagonal 1 and the rank-one terms (1 + x_hat_i x_hat_j) / n over the other inputs.
    mean_sd = U_SD * math.sqrt(n) * x.abs().mean(-1, keepdim=True)
    var_sd = U_SD * math.sqrt(n) * (x - mean).pow(2).mean(-1, keepdim=True) / std  # error of sigma itself
    spread = (sd**2).mean(-1, keepdim=True) / n
    normalised = torch.sqrt(sd**2 + spread * (1 + x_hat**2) + mean_sd**2 + (x_hat * var_sd) ** 2) / std
    rounding = U_SD * math.sqrt(ELEMENTWISE_OPS) * (x_hat.abs() * g.abs() + beta.abs())
    return y, torch.sqrt((g.abs() * normalised) ** 2 + rounding**2)


def _silu(x: torch.Tensor, sd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    sigmoid = torch.sigmoid(x)
    y = x * sigmoid
    slope = sigmoid * (1 + x * (1 - sigmoid))
    return y, torch.sqrt((slope * sd) ** 2 + (U_SD * math.sqrt(ELEMENTWISE_OPS) * y.abs()) ** 2)


def sequential(module: nn.Module, x: torch.Tensor, sd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(exact value, deviation of the float32 error) of a Sequential of Linear, LayerNorm and SiLU."""
    for layer in module if isinstance(module, nn.Sequential) else [module]:
        if isinstance(layer, nn.Sequential):
            x, sd = sequential(layer, x, sd)
        elif isinstance(layer, nn.Linear):
            x, sd = _linear(layer, x, sd)
        elif isinstance(layer, nn.LayerNorm):
            x, sd = _layer_norm(layer, x, sd)
        elif isinstance(layer, nn.SiLU):
            x, sd = _silu(x, sd)
        else:
            raise TypeError(f"no rounding rule for {type(layer).__name__}")
    return x, sd


def _port_split(actor: PerChargerActor, x: torch.Tensor, sd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``sd`` split as ``x`` is: its p and q entries gathered at the buses that ``x``'s ports name (the context's
    ``sd`` is `PerChargerActor.context_inputs` of it)."""
    layout = actor.layout
    with_x_buses = sd.clone()
    with_x_buses[:, layout.block("bus")] = x[:, layout.block("bus")]
    context_sd, ports_sd = layout.split(with_x_buses)
    ports_sd[:, :, 2] = sd[:, layout.block("bus")]
    return context_sd, ports_sd


def actor_deviation(actor: TanhActor | MeanActor, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(the actions in exact arithmetic, the standard deviation of a float32 evaluation's error), both
    [batch, n_chargers], at the observation rounded to float32 as `ActorPolicy.act` rounds it (that rounding is
    the same on every CPU)."""
    if isinstance(actor, MeanActor):
        return _mean_deviation(actor, observation)
    x = observation.float().double()
    sd = torch.zeros_like(x)
    with torch.no_grad():
        if isinstance(actor, Actor):
            pre, pre_sd = sequential(actor.body, x, sd)
        elif isinstance(actor, PerChargerActor):
            _, ports = actor.layout.split(x)
            context, context_sd = actor.context_inputs(x), actor.context_inputs(sd)
            _, ports_sd = _port_split(actor, x, sd)
            c, c_sd = sequential(actor.context, context, context_sd)
            p, p_sd = _linear(actor.port, ports, ports_sd)
            features = c[:, None, :] + p
            features_sd = torch.sqrt(c_sd[:, None, :] ** 2 + p_sd**2 + (U_SD * features) ** 2)
            pre, pre_sd = sequential(actor.head, features, features_sd)
            pre, pre_sd = pre.squeeze(2), pre_sd.squeeze(2)
        else:
            raise TypeError(f"no rounding rule for {type(actor).__name__}")
        actions = torch.tanh(pre)
        return actions, torch.sqrt(((1 - actions**2) * pre_sd) ** 2 + (U_SD * math.sqrt(2) * actions) ** 2)


def _mean_deviation(actor: MeanActor, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An ensemble's: the members' exact actions averaged; their float32 errors are independent, so the mean's
    deviation is the root of their summed variances over the count, plus the mean's own sum of n terms and its
    division."""
    exact, deviations = zip(*(actor_deviation(member, observation) for member in actor.members), strict=True)
    actions, n = torch.stack(exact), len(exact)
    members_sd = torch.sqrt(sum(sd**2 for sd in deviations)) / n
    rounding = U_SD * math.sqrt(n + 1) * actions.abs().mean(dim=0)
    return actions.mean(dim=0), torch.sqrt(members_sd**2 + rounding**2)
