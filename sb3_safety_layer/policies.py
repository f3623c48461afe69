"""
The DDPG of Dalal et al. 2018 (Sec. 6): actor [100, 100], critic [500, 500], actor learning rate a tenth of the
critic's, L2 weight decay 0.01 on the critic only, Ornstein-Uhlenbeck exploration noise (θ 0.15, σ 0.2). SB3 gives
both networks one learning rate and one optimizer configuration, so this policy class carries the differences; the
noise class gives the OU process a settable time step (SB3's default is 0.01; the paper's public reproduction uses 1).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.sac.policies import Actor as SACActor
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import Actor, TD3Policy

from sb3_safety_layer.last_layer import SafetyCorrection
from sb3_safety_layer.layer import SafetyLayer
from sb3_safety_layer.model import SafetySignalModel

#: The OU time step of ``paper_ddpg_kwargs`` and the zoo configs: 1, as in the paper's public reproduction
#: (kollerlukas/safe-explorer, whose process comes from rlkit); the paper does not state it. OpenAI baselines' process,
#: which SB3's follows, defaults to 0.01. See docs/RESULTS.md for the measurement.
PAPER_OU_DT = 1.0


class ScaledLrAdam(th.optim.Adam):
    """
    Adam whose step uses ``lr_scale`` times the learning rate in its parameter groups. SB3 rewrites every
    group's ``lr`` from the algorithm's schedule before each update; the scale survives that.

    :param params: the parameters to optimise
    :param lr_scale: factor applied to the learning rate at each step
    :param kwargs: keyword arguments of ``torch.optim.Adam``
    """

    def __init__(self, params: Iterable[th.nn.Parameter], lr_scale: float = 1.0, **kwargs: Any):
        if not lr_scale > 0:
            raise ValueError(f"lr_scale must be > 0, got {lr_scale}")
        super().__init__(params, **kwargs)
        self.lr_scale = lr_scale

    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        rates = [group["lr"] for group in self.param_groups]
        for group in self.param_groups:
            group["lr"] = group["lr"] * self.lr_scale
        try:
            return super().step(closure)
        finally:
            for group, rate in zip(self.param_groups, rates, strict=True):
                group["lr"] = rate


class OrnsteinUhlenbeckNoise(OrnsteinUhlenbeckActionNoise):
    """
    SB3's Ornstein-Uhlenbeck action noise, ``x += θ (μ - x) dt + σ √dt N(0, 1)``, built from YAML-scalar keyword
    arguments, zero mean, with the paper's θ and σ and :data:`PAPER_OU_DT` by default. With ``dt = 1``
    the process is ``x += θ (μ - x) + σ N(0, 1)`` (rlkit, kollerlukas/safe-explorer): it reaches
    its stationary spread ``σ / √(1 - (1 - θ)²)`` ≈ 0.38 within ~7 steps. With SB3's ``dt = 0.01`` it moves by
    ``σ √dt`` = 0.02 per step and needs ~1 / (θ dt) ≈ 670 steps to spread. Like SB3's, it restarts from 0 when SB3
    calls :meth:`reset` at the end of every episode (kollerlukas/safe-explorer and OpenAI baselines reset it per episode too).

    :param n_actions: size of the action
    :param sigma: scale of the noise (paper: 0.2)
    :param theta: rate of mean reversion (paper: 0.15)
    :param dt: time step of the process
    """

    def __init__(self, n_actions: int, sigma: float = 0.2, theta: float = 0.15, dt: float = PAPER_OU_DT):
        if isinstance(n_actions, bool) or not isinstance(n_actions, int) or n_actions < 1:
            raise ValueError(f"n_actions must be an integer >= 1, got {n_actions!r}")
        for name, value in (("sigma", sigma), ("theta", theta), ("dt", dt)):
            if not (isinstance(value, int | float) and value > 0 and np.isfinite(value)):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        super().__init__(mean=np.zeros(n_actions), sigma=float(sigma) * np.ones(n_actions), theta=float(theta), dt=float(dt))

    def __repr__(self) -> str:
        return f"OrnsteinUhlenbeckNoise(n_actions={self._mu.size}, sigma={self._sigma[0]}, theta={self._theta}, dt={self._dt})"


class PaperDDPGPolicy(TD3Policy):
    """
    The DDPG policy of Dalal et al. 2018. The algorithm's ``learning_rate`` is the critic's (paper: 1e-3); the
    actor's is ``actor_lr_scale`` times it (paper: 1e-4). By default creating it turns on
    ``torch.set_flush_denormal(True)`` and sets torch to one thread, for the whole process (see ``flush_denormal``).

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: the algorithm's learning rate schedule (the critic's)
    :param net_arch: defaults to the paper's ``dict(pi=[100, 100], qf=[500, 500])``
    :param actor_lr_scale: actor learning rate over critic learning rate
    :param critic_weight_decay: L2 weight decay of the critic's optimizer (the actor has none)
    :param decoupled_weight_decay: decay the critic's weights apart from Adam's step (``torch.optim.AdamW``: each step
        shrinks them by ``lr * critic_weight_decay``) instead of adding the L2 term to the gradient. Coupled, Adam
        divides the sum by its running scale, so where the TD errors are small the decay term sets the step and the
        weights shrink by up to ``lr`` a step whatever the coefficient (Ball-3D's critic decayed to a constant)
    :param critic_layer_norm: a ``LayerNorm`` after each hidden layer of the critic, before its activation (Ba et al.
        2016; Ball et al. 2023 use it against the critic's extrapolation): the features keep one norm however far an
        observation lies from the data, so Q cannot grow without bound along an unbounded coordinate (the Corridor's y)
    :param n_critics: number of critics (DDPG: 1)
    :param final_layer_init: draw the weights and biases of the actor's and the critics' last linear layers from
        ``U[-final_layer_init, final_layer_init]`` (Lillicrap et al. 2016, DDPG: 3e-3, "to ensure the initial outputs
        for the policy and value estimates were near zero"); None keeps torch's default (``U[±1/sqrt(fan_in)]``:
        ±0.1 for the actor's 100 units, so the initial policy pushes each state its own way)
    :param flush_denormal: call ``torch.set_flush_denormal(True)`` and ``torch.set_num_threads(1)``, process-wide
        settings. Under the critic's weight decay the weights of dead units, Adam's moments and the products of the
        backward pass become subnormal floats after ~1500 steps, and each DDPG step became ~20x slower on CPU
        (12 ms to 236 ms); the flag flushes them only in the calling thread, so torch runs on that one thread
        (a second thread also oversubscribes a machine whose other core is busy: an RL Zoo run of 3000 steps did
        not end in 11 minutes with two threads)
    :param kwargs: keyword arguments of ``TD3Policy``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Callable[[float], float],
        net_arch: list[int] | dict[str, list[int]] | None = None,
        actor_lr_scale: float = 0.1,
        critic_weight_decay: float = 0.01,
        decoupled_weight_decay: bool = False,
        critic_layer_norm: bool = False,
        n_critics: int = 1,
        final_layer_init: float | None = None,
        flush_denormal: bool = True,
        **kwargs: Any,
    ):
        if critic_weight_decay < 0:
            raise ValueError(f"critic_weight_decay must be >= 0, got {critic_weight_decay}")
        if final_layer_init is not None and not (final_layer_init > 0 and np.isfinite(final_layer_init)):
            raise ValueError(f"expected final_layer_init to be None or a finite number > 0, got {final_layer_init!r}")
        self.final_layer_init = final_layer_init
        self.flush_denormal = flush_denormal
        if flush_denormal:
            # Subnormal floats made each step ~20x slower after ~1500 steps: flush them to zero, on the one thread
            # where the flag holds.
            th.set_flush_denormal(True)
            th.set_num_threads(1)
        self.actor_lr_scale = actor_lr_scale
        self.critic_weight_decay = critic_weight_decay
        self.decoupled_weight_decay = decoupled_weight_decay
        self.critic_layer_norm = critic_layer_norm
        net_arch = dict(pi=[100, 100], qf=[500, 500]) if net_arch is None else net_arch
        super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch, n_critics=n_critics, **kwargs)

    def _build(self, lr_schedule: Callable[[float], float]) -> None:
        super()._build(lr_schedule)
        if self.final_layer_init is not None:
            with th.no_grad():
                for net in (self.actor.mu, *self.critic.q_networks):
                    last = [m for m in net.modules() if isinstance(m, th.nn.Linear)][-1]
                    for parameter in (last.weight, last.bias):
                        parameter.uniform_(-self.final_layer_init, self.final_layer_init)
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.critic_target.load_state_dict(self.critic.state_dict())
        kwargs = {key: value for key, value in self.optimizer_kwargs.items() if key != "weight_decay"}
        self.actor.optimizer = ScaledLrAdam(self.actor.parameters(), lr_scale=self.actor_lr_scale, lr=lr_schedule(1), **kwargs)
        critic_optimizer = th.optim.AdamW if self.decoupled_weight_decay else th.optim.Adam
        self.critic.optimizer = critic_optimizer(
            self.critic.parameters(), lr=lr_schedule(1), weight_decay=self.critic_weight_decay, **kwargs
        )

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        critic = super().make_critic(features_extractor)
        if self.critic_layer_norm:
            for i, q_net in enumerate(critic.q_networks):
                critic.q_networks[i] = _with_layer_norm(q_net)
                critic.add_module(f"qf{i}", critic.q_networks[i])  # replaces the module of that name
        return critic

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            actor_lr_scale=self.actor_lr_scale,
            critic_weight_decay=self.critic_weight_decay,
            decoupled_weight_decay=self.decoupled_weight_decay,
            critic_layer_norm=self.critic_layer_norm,
            final_layer_init=self.final_layer_init,
            flush_denormal=self.flush_denormal,
        )
        return data


def _with_layer_norm(q_net: th.nn.Module) -> th.nn.Sequential:
    """:return: a critic's ``Sequential`` with the same modules and a ``LayerNorm`` after each hidden ``Linear``"""
    layers: list[th.nn.Module] = []
    linear = [m for m in q_net.children() if isinstance(m, th.nn.Linear)]
    for module in q_net.children():
        layers.append(module)
        if isinstance(module, th.nn.Linear) and module is not linear[-1]:
            layers.append(th.nn.LayerNorm(module.out_features))
    return th.nn.Sequential(*layers)


def paper_ddpg_kwargs(action_dim: int, noise_dt: float = PAPER_OU_DT) -> dict[str, Any]:
    """
    The DDPG hyper-parameters of Dalal et al. 2018 (SPEC §3) as keyword arguments of SB3's ``DDPG``.

    :param action_dim: size of the action, for the Ornstein-Uhlenbeck noise
    :param noise_dt: time step of the Ornstein-Uhlenbeck noise (SB3's own default is 0.01)
    :return: keyword arguments (policy class, learning rate, tau, batch size, buffer size, gamma, noise)
    """
    noise = OrnsteinUhlenbeckNoise(n_actions=action_dim, sigma=0.2, theta=0.15, dt=noise_dt)
    return dict(
        policy=PaperDDPGPolicy,
        learning_rate=1e-3,
        tau=0.001,
        batch_size=256,
        buffer_size=1_000_000,
        gamma=0.99,
        action_noise=noise,
    )


class SafeActor(Actor):
    """
    TD3's (and DDPG's) actor with the safety layer as its last layer: ``layer(tanh(net(s)))`` (see
    :class:`~sb3_safety_layer.last_layer.SafetyCorrection`). Its observations carry the constraint values
    (:class:`~sb3_safety_layer.last_layer.ConstraintObservationWrapper`).

    :param correction: the differentiable correction
    :param kwargs: keyword arguments of SB3's TD3 ``Actor``
    """

    def __init__(self, *args: Any, correction: SafetyCorrection, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.correction = correction

    def forward(self, obs: th.Tensor) -> th.Tensor:
        pre_squash = self.mu[:-1](self.extract_features(obs, self.features_extractor))
        return self.correction(obs, th.tanh(pre_squash), pre_squash)


class SquashedGaussianLastLayer:
    """
    The safety layer as the last layer of a squashed-Gaussian actor (SAC's, TQC's: put this class first among the
    bases), on the sampled (squashed) action; the log-probability is that of the sample, as SB3 computes it (see
    :class:`~sb3_safety_layer.last_layer.SafetyCorrection`). The actor penalty acts on the squashed sample, not
    before the tanh as for the deterministic actors.

    :param correction: the differentiable correction
    :param kwargs: keyword arguments of the actor
    """

    action_dist: Any

    def __init__(self, *args: Any, correction: SafetyCorrection, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.correction = correction

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(obs, th.Tensor), "the safety layer reads a flat observation"
        return self.correction(obs, super().forward(obs, deterministic))  # type: ignore[misc]

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        assert isinstance(obs, th.Tensor), "the safety layer reads a flat observation"
        actions, log_prob = super().action_log_prob(obs)  # type: ignore[misc]
        # The penalty acts on the squashed sample (tanh's slope scales it): on the pre-tanh sample, as for the
        # deterministic actors, a row that no action can meet pushed it outwards without bound and SAC's critic
        # diverged on Hopper (docs/VELOCITY.md).
        return self.correction(obs, actions, actions), log_prob


class SafeSACActor(SquashedGaussianLastLayer, SACActor):
    """SAC's actor with the safety layer as its last layer (:class:`SquashedGaussianLastLayer`)."""


class SafetyPolicyMixin:
    """
    What the policies with the safety layer as the actor's last layer share: the correction, built from the
    safety-signal model before the networks, its settings saved with the policy.

    :param observation_space: the observation space: the env's observation, then its K constraint values
        (:class:`~sb3_safety_layer.last_layer.ConstraintObservationWrapper`)
    :param action_space: the action space
    :param lr_schedule: the learning rate schedule
    :param safety_model: the frozen safety-signal model of the env's layer (or its file); None: the layer comes
        later, from :meth:`bind_safety_layer` (:class:`~sb3_safety_layer.last_layer.LastLayerCallback` binds the
        training env's own), and until then the actor's actions pass unchanged (the env's layer still corrects them)
    :param safety_mode: ``"qp"`` (exact) or ``"dalal"`` (the paper's closed form), as the env's layer
    :param safety_margin: None for the model's calibrated margin, as the env's layer
    :param last_layer: the actor's output goes through the correction (else only ``actor_penalty`` acts)
    :param actor_penalty: κ, the weight of the penalty on the proposal beyond the linearised constraints
    :param actor_penalty_scale: how κ is scaled, one of :data:`~sb3_safety_layer.last_layer.PENALTY_SCALES`
    :param actor_penalty_margin: ε, the distance inside each linearised row where the penalty starts (0: on the row)
    :param kwargs: keyword arguments of the algorithm's policy
    """

    actor_class: type[BasePolicy]
    actor_kwargs: dict[str, Any]
    device: th.device

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Callable[[float], float],
        safety_model: SafetySignalModel | str | Path | None = None,
        safety_mode: str = "qp",
        safety_margin: float | list[float] | None = None,
        last_layer: bool = True,
        actor_penalty: float = 0.0,
        actor_penalty_scale: str = "constant",
        actor_penalty_margin: float = 0.0,
        **kwargs: Any,
    ):
        self.correction = SafetyCorrection(
            last_layer=last_layer,
            penalty=actor_penalty,
            penalty_scale=actor_penalty_scale,
            penalty_margin=actor_penalty_margin,
        )
        self.safety_kwargs = dict(
            safety_model=safety_model,
            safety_mode=safety_mode,
            safety_margin=safety_margin,
            last_layer=last_layer,
            actor_penalty=actor_penalty,
            actor_penalty_scale=actor_penalty_scale,
            actor_penalty_margin=actor_penalty_margin,
        )
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)  # type: ignore[call-arg]
        if safety_model is not None:
            model = safety_model if isinstance(safety_model, SafetySignalModel) else SafetySignalModel.load(safety_model)
            self.bind_safety_layer(SafetyLayer(model, action_space, mode=safety_mode, margin=safety_margin))

    def bind_safety_layer(self, layer: SafetyLayer) -> None:
        """
        :param layer: the safety layer the actor ends in from now on (the env's own, or one like it)
        :raises ValueError: the observations do not carry the layer's constraint values
        """
        model, space = layer.model, self.observation_space  # type: ignore[attr-defined]
        expected = model.obs_dim + model.num_constraints
        if not isinstance(space, spaces.Box) or space.shape != (expected,):
            raise ValueError(
                f"the safety layer as the last layer needs observations of {model.obs_dim} values followed by the "
                f"{model.num_constraints} constraint values (wrap the env in ConstraintObservationWrapper), "
                f"got {space}"
            )
        self.correction.bind(layer)

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Any:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)  # type: ignore[attr-defined]
        return self.actor_class(**actor_kwargs, correction=self.correction).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()  # type: ignore[misc]
        data.update(self.safety_kwargs)
        return data

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """``predict``'s actions, counted by the correction (``proposals``, ``corrected``)."""
        self.correction.counting = True
        try:
            return super()._predict(observation, deterministic)  # type: ignore[misc]
        finally:
            self.correction.counting = False


class SafeTD3Policy(SafetyPolicyMixin, TD3Policy):
    """TD3's (and DDPG's) policy whose actor ends in the safety layer (:class:`SafeActor`); see ``SafetyPolicyMixin``."""

    actor_class = SafeActor


class SafePaperDDPGPolicy(SafetyPolicyMixin, PaperDDPGPolicy):
    """:class:`PaperDDPGPolicy` whose actor ends in the safety layer (:class:`SafeActor`); see ``SafetyPolicyMixin``."""

    actor_class = SafeActor


class SafeSACPolicy(SafetyPolicyMixin, SACPolicy):
    """SAC's policy whose actor ends in the safety layer (:class:`SafeSACActor`); see ``SafetyPolicyMixin``."""

    actor_class = SafeSACActor
