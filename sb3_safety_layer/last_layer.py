"""
The safety layer as the policy's last layer (Dalal et al. 2018, Sec. 4: "an additional, last layer" that is
"differentiable (almost everywhere)"), so that the actor learns through the correction.

The paper assumes the constraint values ``c(s)`` are part of the state: :class:`ConstraintObservationWrapper`
appends them to the observation, and :class:`SafetyCorrection` reads them there, with the frozen safety-signal model's
rows, to correct a batch of actions. Its value is the solver's (:func:`~sb3_safety_layer.active_set.solve_batch`, the
same point as the env's layer); its gradient is that of the projection on the active set: ``∂a*/∂mu`` is the projector
onto the null space of the active rows and bounds (Gros et al. 2020), and for the closed form ``I - g gᵀ/‖g‖²`` on the
components the box left free.

An optional penalty on the proposal beyond the linearised constraints, ``κ · mean_b ‖[(c + h + margin + g mu) / ‖g‖ + ε]₊‖₂``
(the "+" variants of Kasaura et al. 2023, with ε = 0), is added to the actor loss by its gradient, taken before the
tanh squashing of a deterministic actor where it pulls the proposal inwards (a saturated tanh would otherwise pass
none of it), through the tanh's slope where it pushes it further out. With ε > 0 it starts a distance ε inside each row,
so that a proposal the critic pushes against a row settles inside it rather than on it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from sb3_safety_layer.active_set import inverse_norms, packed_rows, solve_batch
from sb3_safety_layer.infos import constraint_values
from sb3_safety_layer.layer import SafetyLayer

#: How the actor penalty's weight is scaled: ``constant`` (κ), or ``critic`` (κ times the batch's mean ``‖∂Q/∂a‖``,
#: so that κ = 1 pulls a proposal back as hard as the critic pulls on the action, whatever the reward's scale)
PENALTY_SCALES = ("constant", "critic")


class ConstraintObservationWrapper(gym.Wrapper[np.ndarray, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """
    Append the constraint values ``info["constraint_values"]`` (K floats) to every observation, so that a policy
    with :class:`SafetyCorrection` as its last layer can correct its actions (the paper's ``c̄_i(s)`` in the state).

    Put it outside the safety layer's wrapper, which keeps reading the inner env's observation.

    :param env: an env whose ``reset`` and ``step`` infos carry ``constraint_values`` and whose observations are a
        flat float Box
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise TypeError(f"ConstraintObservationWrapper needs a flat Box observation space, got {space}")
        self._space = space
        self._num_constraints: int | None = getattr(env.unwrapped, "num_constraints", None)
        if self._num_constraints is None:
            _, info = env.reset()
            self._num_constraints = len(constraint_values(info, "reset info"))
        inf = np.full(self._num_constraints, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(
            np.concatenate([space.low, -inf]).astype(np.float32), np.concatenate([space.high, inf]).astype(np.float32)
        )

    def _append(self, obs: Any, info: dict[str, Any], where: str) -> np.ndarray:
        values = constraint_values(info, where)
        if len(values) != self._num_constraints:
            raise ValueError(f"{where} has {len(values)} constraint values, expected {self._num_constraints}")
        return np.concatenate([np.asarray(obs, dtype=np.float32), values.astype(np.float32)])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return self._append(obs, info, "reset info"), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._append(obs, info, "step info"), reward, terminated, truncated, info


def _inverse(lhs: np.ndarray) -> np.ndarray:
    """:return: the inverse of each matrix of a batch, the pseudo-inverse if some is singular"""
    try:
        return np.linalg.inv(lhs)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(lhs)


def _before_tanh(gradient: np.ndarray, squashed: np.ndarray) -> np.ndarray:
    """
    :param gradient: a gradient with respect to the squashed actions ``tanh(x)`` (B, d)
    :param squashed: those actions
    :return: the gradient to add to ``x``: the same where a descent step moves ``x`` towards 0, times the tanh's slope
        where it moves ``x`` further out. Straight through both ways, a row that no action in the box can meet pushed
        a saturated ``x`` out without bound, past any slope the critic's gradient could bring back (TD3 on Hopper:
        ``x`` in the thousands, a constant action, episodes of 7 steps; ``docs/VELOCITY.md``)
    """
    return np.where(gradient * squashed < 0, gradient * (1.0 - squashed * squashed), gradient)


class SafetyCorrection:
    """
    The safety layer on a batch of torch actions in SB3's scaled action space ([-1, 1]), differentiable on the
    active set. Not an ``nn.Module``: the safety-signal model stays frozen, out of the policy's parameters and
    optimizer.

    >>> import gymnasium as gym, torch as th
    >>> import sb3_safety_layer
    >>> from sb3_safety_layer import SafetyLayer, SafetySignalModel
    >>> env = gym.make("Ball1D-v0")
    >>> layer = SafetyLayer(SafetySignalModel(env.observation_space, env.action_space, 2), env.action_space)
    >>> correction = SafetyCorrection(layer)
    >>> obs = th.zeros(4, 3 + 2)  # the observation and the 2 constraint values
    >>> correction(obs, th.zeros(4, 1, requires_grad=True)).shape
    torch.Size([4, 1])

    :param safety_layer: the layer whose model, mode and margin are used (the env's own, so that both correct alike),
        or None until :meth:`bind` gives it (until then the actions pass unchanged)
    :param last_layer: correct the actions (else only the penalty acts)
    :param penalty: κ, the weight of the penalty on the proposal's normalised violation (0: none)
    :param penalty_scale: how κ is scaled, one of :data:`PENALTY_SCALES`
    :param penalty_margin: ε, the distance inside each row (in the scaled action space) where the penalty starts
    """

    def __init__(
        self,
        safety_layer: SafetyLayer | None = None,
        last_layer: bool = True,
        penalty: float = 0.0,
        penalty_scale: str = "constant",
        penalty_margin: float = 0.0,
    ) -> None:
        if penalty_scale not in PENALTY_SCALES:
            raise ValueError(f"penalty_scale must be one of {PENALTY_SCALES}, got {penalty_scale!r}")
        if not (isinstance(penalty_margin, int | float) and penalty_margin >= 0 and np.isfinite(penalty_margin)):
            raise ValueError(f"penalty_margin must be a finite number >= 0, got {penalty_margin!r}")
        self.penalty_margin = float(penalty_margin)
        self.penalty_scale = penalty_scale
        #: the penalty's scale in the last backward pass (1 unless ``penalty_scale="critic"``)
        self.last_scale = 1.0
        if not (isinstance(penalty, int | float) and penalty >= 0 and np.isfinite(penalty)):
            raise ValueError(f"penalty must be a finite number >= 0, got {penalty!r}")
        self.last_layer = bool(last_layer)
        self.penalty = float(penalty)
        self.layer: SafetyLayer | None = None
        if safety_layer is not None:
            self.bind(safety_layer)
        #: the mean penalty of the last call that computed it, for logging
        self.last_penalty = 0.0
        #: while True (the policy's ``predict``), calls count their proposals, how many of them were corrected and
        #: the sum of the corrections' norms (``‖a - mu‖₂`` in [-1, 1]^d)
        self.counting = False
        self.proposals = 0
        self.corrected = 0
        self.correction_norm = 0.0

    def bind(self, safety_layer: SafetyLayer) -> None:
        """
        :param safety_layer: the layer to apply from now on (its model is read at every call, so refits apply)
        """
        self.layer = safety_layer
        model = safety_layer.model
        self.obs_dim, self.num_constraints = model.obs_dim, model.num_constraints
        low, high = safety_layer.action_space.low, safety_layer.action_space.high
        self._mid = (0.5 * (high + low)).astype(np.float64).reshape(-1)
        self._half = (0.5 * (high - low)).astype(np.float64).reshape(-1)

    def rows(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param obs: observations with the constraint values appended (B, obs_dim + K), float64
        :return: the linearised rows in the scaled action space: offsets ``c + h + margin + g·mid`` (B, H * K) and
            gradients ``g·half`` (B, H * K, d), float64 from the model's float32 pass (its errors, ~1e-7, are below
            those of the float32 observations the replay buffer stores)
        """
        if self.layer is None:
            raise RuntimeError("the correction has no safety layer yet: bind() one (LastLayerCallback does at training start)")
        if obs.shape[1] != self.obs_dim + self.num_constraints:
            raise ValueError(
                f"expected observations of size {self.obs_dim} + {self.num_constraints} constraint values "
                f"(ConstraintObservationWrapper), got {obs.shape[1]}"
            )
        model = self.layer.model
        g32, h = model.predict(obs[:, : self.obs_dim], dtype=np.float32)  # half the time of float64 on a batch
        g = g32.astype(np.float64)
        offset = model.tile(obs[:, self.obs_dim :]) + self.layer.margin
        if model.drift:
            offset = offset + h
        return offset + g @ self._mid, g * self._half

    def __call__(self, obs: th.Tensor, actions: th.Tensor, pre_squash: th.Tensor | None = None) -> th.Tensor:
        """
        :param obs: observations with the constraint values appended (B, obs_dim + K)
        :param actions: the proposed actions in [-1, 1] (B, d)
        :param pre_squash: the actions before the tanh (``actions`` is their tanh), where the penalty's gradient is
            added: straight through the tanh where it pulls a proposal inwards, times the tanh's slope where it would
            push one further out; ``actions`` itself to add it to the squashed actions (SAC's sample, whose tanh
            autograd then passes); None: no penalty
        :return: the corrected actions (B, d), differentiable with respect to ``actions``; ``actions`` itself before
            :meth:`bind`
        """
        if self.layer is None:
            return actions
        offset, g = self.rows(obs.detach().cpu().double().numpy())
        mu = actions.detach().cpu().double().numpy().reshape(len(offset), -1)
        extra = None
        if self.penalty and pre_squash is not None and pre_squash.requires_grad:
            extra = self._penalty_gradient(mu, offset, g)
            if pre_squash is not actions:
                extra = _before_tanh(extra, mu)
        corrected = self._correct(actions, mu, offset, g) if self.last_layer else actions
        if extra is not None:
            self._add_penalty(corrected, pre_squash, extra)  # type: ignore[arg-type]
        return corrected

    def _correct(self, actions: th.Tensor, mu: np.ndarray, offset: np.ndarray, g: np.ndarray) -> th.Tensor:
        """:return: the solver's actions, with the active set's Jacobian as their gradient when ``actions`` has one"""
        bounds = -np.ones(mu.shape[1]), np.ones(mu.shape[1])
        solved = solve_batch(mu, offset, g, *bounds, self.layer.mode, few_to_daqp=True)  # type: ignore[union-attr]
        if self.counting:
            change = solved.action - mu
            self.proposals += len(mu)
            self.corrected += int(np.count_nonzero(np.abs(change).max(axis=1) > 1e-9))
            self.correction_norm += float(np.linalg.norm(change, axis=1).sum())
        executed = th.as_tensor(solved.action, dtype=actions.dtype, device=actions.device)
        if not actions.requires_grad:
            return executed
        return executed + self._project(actions - actions.detach(), g, solved.rows, solved.fixed)

    def _add_penalty(self, corrected: th.Tensor, pre_squash: th.Tensor, extra: np.ndarray) -> None:
        """
        Add the penalty's gradient ``extra`` to that of ``pre_squash`` in the backward pass, times the critic's scale
        (``penalty_scale="critic"``): the batch's mean ``‖∂loss/∂a‖`` times its size, read from the gradient that
        reaches the corrected actions first.
        """
        scale = {"value": 1.0}
        if self.penalty_scale == "critic":

            def record(grad: th.Tensor) -> None:
                scale["value"] = float(grad.detach().norm(dim=1).sum())

            corrected.register_hook(record)

        def add(grad: th.Tensor) -> th.Tensor:
            self.last_scale = scale["value"]
            self.last_penalty *= scale["value"]
            return grad + th.as_tensor(scale["value"] * extra, dtype=grad.dtype, device=grad.device)

        pre_squash.register_hook(add)

    def _project(self, y: th.Tensor, g: np.ndarray, rows: np.ndarray, fixed: np.ndarray) -> th.Tensor:
        """
        :param y: a batch of vectors (B, d) with their graph
        :param g: the rows' gradients (B, R, d)
        :param rows: the active rows (B, R)
        :param fixed: the components at a bound (B, d)
        :return: ``y`` projected onto the null space of the active rows and bounds (the closed form: of its row,
            then the bounds), the Jacobian of the correction
        """
        d = g.shape[2]
        if self.layer is not None and self.layer.mode == "qp":  # the box's bounds are rows of the exact QP
            g, rows = np.concatenate([g, np.broadcast_to(np.eye(d), (len(g), d, d))], axis=1), np.concatenate([rows, fixed], 1)
        _, _, gp, gram = packed_rows(g, rows)
        factor = th.as_tensor(gp.transpose(0, 2, 1) @ _inverse(gram), dtype=y.dtype, device=y.device)  # (B, d, m)
        gp_t = th.as_tensor(gp, dtype=y.dtype, device=y.device)
        projected = y - (factor @ (gp_t @ y.unsqueeze(-1))).squeeze(-1)
        return projected * th.as_tensor(~fixed, dtype=y.dtype, device=y.device)

    def _penalty_gradient(self, mu: np.ndarray, offset: np.ndarray, g: np.ndarray) -> np.ndarray:
        """
        :return: the gradient of ``κ · mean_b ‖[(offset + g mu) / ‖g‖ + ε]₊‖₂`` with respect to ``mu`` (B, d), over the
            rows an action can move (``g ≠ 0``); the penalty's value goes to :attr:`last_penalty`
        """
        inv_norm = inverse_norms(g)
        distance = (offset + (g @ mu[:, :, None])[:, :, 0]) * inv_norm
        excess = np.maximum(distance + self.penalty_margin * (inv_norm > 0), 0.0)
        size = np.sqrt((excess * excess).sum(axis=1))
        self.last_penalty = self.penalty * float(size.mean())
        weight = np.where(size > 0, 1.0 / np.where(size > 0, size, 1.0), 0.0)[:, None] * excess * inv_norm
        return self.penalty / len(mu) * (weight[:, None, :] @ g)[:, 0, :]


class LastLayerCallback(BaseCallback):
    """
    Bind the last layer of a policy of :mod:`sb3_safety_layer.policies` built without a safety model (an RL Zoo
    config, a loaded agent) to the training env's own layer (``SafetyLayerWrapper.safety_layer``: its model, mode and
    margin) when training starts. A policy that already has its layer is left as it is. With the actor penalty, it
    records ``train/actor_penalty`` (the penalty of the last gradient step) at every step.

    :param verbose: verbosity level
    """

    def _on_training_start(self) -> None:
        policy = self.model.policy
        correction = getattr(policy, "correction", None)
        if not isinstance(correction, SafetyCorrection):
            raise TypeError(f"LastLayerCallback needs a policy of sb3_safety_layer.policies, got {type(policy).__name__}")
        if correction.layer is None:
            try:
                layer = self.training_env.get_attr("safety_layer")[0]
            except AttributeError:
                raise ValueError("LastLayerCallback needs the training env wrapped in SafetyLayerWrapper") from None
            policy.bind_safety_layer(layer)  # type: ignore[operator]
        self._correction = correction

    def _on_step(self) -> bool:
        if self._correction.penalty:
            self.logger.record("train/actor_penalty", self._correction.last_penalty)
            if self._correction.penalty_scale == "critic":
                self.logger.record("train/actor_penalty_scale", self._correction.last_scale)
        return True
