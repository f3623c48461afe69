"""
The safety-signal model of Dalal et al. 2018, Eq. (2): ``c_i(s') ≈ c_i(s) + g_i(s; w_i)ᵀ a``. Its pre-training
on the policy-oblivious data set (Eq. (3)) is in :mod:`sb3_safety_layer.pretraining`, its file format in
:mod:`sb3_safety_layer.save_util`.

Optional extension (not in the paper): a drift head ``h_i(s)``, so that ``c_i(s') ≈ c_i(s) + h_i(s) + g_i(s)ᵀ a``,
which second-order dynamics (a ship that keeps drifting when it stops thrusting) need.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from sb3_safety_layer.save_util import read_model_file, space_from_dict, space_to_dict, write_model_file

ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
# The activations that map 1 to 1: a hidden unit held at 1 stays 1, so the numpy pass carries each layer's bias as a
# row of its weights (one product a layer, no sum).
_KEEP_ONE = frozenset({"relu", "elu"})
#: The numpy pass's layers: each weight, with the bias that is not a row of it (or None).
NumpyLayers = list[tuple[np.ndarray, np.ndarray | None]]
# From this many hidden values on, the numpy pass's relu is torch's in-place kernel on the same memory: on 10^6 float32
# values ~0.1 ms against ~0.53 ms for np.maximum (a training batch of the Corridor's 40 rows); numpy's is cheaper
# below ~4 800 (one env's step).
_TORCH_RELU_MIN = 4096
#: The spread (root mean square about the pre-training mean), in pre-training stds, beyond which a refit rescales an
#: input (:meth:`SafetySignalModel.restandardise`): in the paper envs' random-action data the farthest single input
#: lies 9.9 stds out (the Corridor's), the spread of each is 1 by construction.
RESTANDARDISE_FACTOR = 10.0
#: A pre-training input whose std is below this is constant there: it is standardised by 1 and its weights are zero, so
#: the model ignores it until a refit sees it move (:meth:`SafetySignalModel.restandardise`).
CONSTANT_STD = 1e-6


@lru_cache(maxsize=16)
def _ones(size: int) -> np.ndarray:
    """:return: a column of ``size`` ones (cached, read-only): the constant input that carries the first layer's bias"""
    ones = np.ones((size, 1))
    ones.flags.writeable = False
    return ones


def _check_box(space: gym.Space, what: str) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise TypeError(f"the safety-signal model needs a Box {what} space, got {space}")
    return space


class SafetySignalModel(nn.Module):
    """
    K safety-signal networks ``g_i(s; w_i)`` of Dalal et al. 2018 (Eq. (2)), one per constraint, evaluated
    together in one batched pass: each layer holds the weights of all K networks, shape (K, in, out).

    Observations are standardised with statistics of the pre-training data, and each network's output is
    scaled by the spread of its constraint's change, so that the same learning rate fits every env.

    >>> import gymnasium as gym
    >>> env = gym.make("Ball3D-v0")
    >>> model = SafetySignalModel(env.observation_space, env.action_space, num_constraints=6)  # then pre-train it
    >>> g, h = model.predict(env.reset(seed=0)[0])
    >>> g.shape, h.shape
    ((6, 3), (6,))

    :param observation_space: the env's observation space (a flat Box)
    :param action_space: the env's action space (a flat Box)
    :param num_constraints: K, the number of constraints
    :param net_arch: hidden layer sizes of each g_i (the paper: one hidden layer of 100 units)
    :param drift: also learn a drift term ``h_i(s)`` (not in the paper; needed for second-order dynamics)
    :param horizon: H (not in the paper): also predict the constraints 2..H steps ahead when the action is held,
        ``c_i(s_{t+j}) ≈ c_i(s_t) + h_ij(s_t) + g_ij(s_t)ᵀ a`` for j = 1..H; the layer then keeps all of them safe,
        which one-step prediction cannot do when the action changes the state only slowly (a ship's thrust).
        Output ``j * K + i`` is constraint i, j + 1 steps ahead
    :param activation: name of the hidden activation, one of ``relu``, ``tanh``, ``elu``
    :param env_id: id of the env the model is for, stored in the saved file and checked on load

    :ivar margin: the calibrated margin of each output row (see :mod:`sb3_safety_layer.calibration`), float64
        (H * K,); zero until calibrated. The layer's default margin; saved with the model
    :ivar margin_level: the quantile level it was calibrated at, or None
    """

    obs_mean: th.Tensor
    obs_std: th.Tensor
    delta_scale: th.Tensor

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        num_constraints: int,
        net_arch: tuple[int, ...] | list[int] = (100,),
        drift: bool = False,
        horizon: int = 1,
        activation: str = "relu",
        env_id: str | None = None,
    ) -> None:
        super().__init__()
        self.observation_space = _check_box(observation_space, "observation")
        self.action_space = _check_box(action_space, "action")
        if int(num_constraints) < 1:
            raise ValueError(f"num_constraints must be a positive integer, got {num_constraints}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        if int(horizon) < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon}")
        if any(int(size) < 1 for size in net_arch):
            raise ValueError(f"net_arch must hold positive layer sizes, got {net_arch}")
        self.num_constraints = int(num_constraints)
        self.obs_dim = int(np.prod(self.observation_space.shape))
        self.action_dim = int(np.prod(self.action_space.shape))
        self.net_arch = [int(size) for size in net_arch]
        self.drift = bool(drift)
        self.horizon = int(horizon)
        self.num_outputs = self.num_constraints * self.horizon
        self.activation = activation
        self.env_id = env_id
        sizes = [self.obs_dim, *self.net_arch, self.action_dim + int(self.drift)]
        self.weights = nn.ParameterList(
            nn.Parameter(th.empty(self.num_outputs, n_in, n_out)) for n_in, n_out in itertools.pairwise(sizes)
        )
        self.biases = nn.ParameterList(nn.Parameter(th.empty(self.num_outputs, 1, n_out)) for n_out in sizes[1:])
        self.activation_fn = ACTIVATIONS[activation]()
        self.register_buffer("obs_mean", th.zeros(self.obs_dim))
        self.register_buffer("obs_std", th.ones(self.obs_dim))
        self.register_buffer("delta_scale", th.ones(self.num_outputs))
        self.margin = np.zeros(self.num_outputs)
        self.margin_level: float | None = None
        self._numpy_params: dict[np.dtype, NumpyLayers] = {}
        self.reset_parameters()
        self.register_load_state_dict_post_hook(lambda module, _: module.invalidate_cache())

    def reset_parameters(self) -> None:
        """Initialise each layer like ``nn.Linear``: uniform in ``±1/sqrt(fan_in)``."""
        for weight, bias in zip(self.weights, self.biases, strict=True):
            bound = 1.0 / math.sqrt(weight.shape[1])
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)
        self._numpy_params = {}

    def forward(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: a batch of observations, shape (B, obs_dim)
        :return: ``g`` of shape (B, H * K, |A|) and the drift ``h`` of shape (B, H * K) (zero without drift)
        """
        x = ((obs.reshape(-1, self.obs_dim) - self.obs_mean) / self.obs_std).unsqueeze(0)  # (1, B, in)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = th.baddbmm(bias, x.expand(self.num_outputs, -1, -1), weight)  # (H * K, B, out)
            if i < last:
                x = self.activation_fn(x)
        out = x.permute(1, 0, 2) * self.delta_scale[:, None]  # (B, H * K, out)
        if self.drift:
            return out[..., : self.action_dim], out[..., self.action_dim]
        return out, th.zeros(out.shape[:2], dtype=out.dtype, device=out.device)

    def predict_delta(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        The predicted change of the constraints, ``h(s) + g(s)ᵀ a``.

        :param obs: observations, shape (B, obs_dim)
        :param actions: actions, shape (B, |A|)
        :return: predicted changes of the constraints 1..H steps ahead, shape (B, H * K)
        """
        g, h = self(obs)
        return h + th.einsum("bkd,bd->bk", g, actions.reshape(-1, self.action_dim))

    def predict(self, observation: np.ndarray, dtype: type[np.floating] = np.float64) -> tuple[np.ndarray, np.ndarray]:
        """
        The fast numpy path (no torch dispatch, with the input standardisation and the output scale folded into the
        first and last layers).

        :param observation: one observation (obs_dim,) or a batch (B, obs_dim)
        :param dtype: the precision of the pass: float64 (the layer's), or float32 (about half the time on a large
            batch, errors ~1e-7: the last layer's training batches)
        :return: ``g`` of shape (H * K, |A|) or (B, H * K, |A|) and ``h`` of shape (H * K,) or (B, H * K), of ``dtype``
        """
        obs = np.asarray(observation, dtype=dtype)
        single = obs.ndim <= 1
        if (obs.size if single else obs.shape[-1]) != self.obs_dim:
            raise ValueError(f"expected observations of size {self.obs_dim}, got shape {obs.shape}")
        g, h = self.predict_rows(obs.reshape(1, -1) if single else obs.reshape(-1, self.obs_dim))
        if h is None:
            h = np.zeros(g.shape[:-1], dtype=g.dtype)
        return (g[0], h[0]) if single else (g, h)

    def predict_rows(self, obs: np.ndarray, dtype: np.dtype | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """
        :meth:`predict` on trusted input, the layer's call at every step.

        :param obs: a batch of observations (B, obs_dim)
        :param dtype: the precision of the pass, a ``np.dtype`` (float64, or float32: see :meth:`predict`); None for
            that of ``obs``
        :return: ``g`` (B, H * K, |A|) and the drift ``h`` (B, H * K), or None without the drift term
        """
        dtype = obs.dtype if dtype is None else dtype
        layers = self._numpy_params.get(dtype) or self._numpy_parameters(dtype)  # by dtype: its .name costs µs
        size, rows = len(obs), self.num_outputs
        # all first layers at once, the bias carried by a column of ones (np.dot: less dispatch than @ on a 2d product)
        x = np.dot(np.concatenate((obs, _ones(size)), axis=1, dtype=dtype), layers[0][0])
        # (H * K, B, hidden): one product per network (for one sample a reshape, no transpose)
        x = x.reshape(rows, 1, -1) if size == 1 else x.reshape(size, rows, -1).transpose(1, 0, 2)
        relu = self.activation == "relu"
        for weight, bias in layers[1:]:
            if not relu:
                x = self._numpy_activation(x)
            elif x.size < _TORCH_RELU_MIN:
                np.maximum(x, 0.0, out=x)
            else:
                th.relu_(th.from_numpy(x))
            x = x @ weight  # (H * K, B, in) @ (H * K, in, out)
            if bias is not None:
                x += bias
        out = x.reshape(1, rows, -1) if size == 1 else x.transpose(1, 0, 2)
        d = self.action_dim
        return (out[..., :d], out[..., d]) if self.drift else (out, None)

    def tile(self, constraints: np.ndarray) -> np.ndarray:
        """
        :param constraints: current constraint values, shape (..., K)
        :return: the same repeated for each step of the horizon, shape (..., H * K), to match :meth:`predict`
        """
        return constraints if self.horizon == 1 else np.tile(constraints, (*[1] * (constraints.ndim - 1), self.horizon))

    def _numpy_activation(self, x: np.ndarray) -> np.ndarray:
        return self.activation_fn(th.from_numpy(x)).numpy()

    def _numpy_parameters(self, dtype: np.dtype) -> NumpyLayers:
        """
        :param dtype: their precision
        :return: each layer's weight and bias, the standardisation folded into the first layer (``W / std``,
            ``b - (mean / std) W``) and the output scale into the last; cached until the weights change. Each bias is
            a last row of its weight, the input's constant 1 (the first layer's: a column of ones beside the
            observations; a hidden layer's: one more unit per network, held at 1 where the activation keeps 1), else
            (tanh) added after the product; the first layers of the H * K networks side by side,
            (obs_dim + 1, H * K * width)
        """
        if dtype not in self._numpy_params:
            with th.no_grad():
                weights = [w.detach().cpu().double() for w in self.weights]
                biases = [b.detach().cpu().double() for b in self.biases]
                inv_std = 1.0 / self.obs_std.double()
                biases[0] = biases[0] - th.einsum("i,kio->ko", self.obs_mean.double() * inv_std, weights[0])[:, None, :]
                weights[0] = weights[0] * inv_std[None, :, None]
                scale = self.delta_scale.double()[:, None, None]
                weights[-1], biases[-1] = weights[-1] * scale, biases[-1] * scale
                layers = [self._folded(weights, biases, i) for i in range(len(weights))]
                first = layers[0][0]
                layers[0] = (first.permute(1, 0, 2).reshape(first.shape[1], -1), None)
                self._numpy_params[dtype] = [
                    (w.numpy().astype(dtype), None if b is None else b.numpy().astype(dtype)) for w, b in layers
                ]
        return self._numpy_params[dtype]

    def _folded(self, weights: list[th.Tensor], biases: list[th.Tensor], i: int) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :return: layer ``i``'s weight (H * K, in, out) with its bias as a last row where its input ends in a constant 1
            (and a last column that keeps a hidden unit at 1 for the next layer), else the weight and the bias
        """
        carry = self.activation in _KEEP_ONE
        if i > 0 and not carry:
            return weights[i], biases[i]
        weight = th.cat([weights[i], biases[i]], dim=1)  # (H * K, in + 1, out)
        if carry and i < len(weights) - 1:
            unit = th.zeros(weight.shape[0], weight.shape[1], 1, dtype=weight.dtype)
            unit[:, -1] = 1.0  # the constant unit: 1 from the input's constant 1
            weight = th.cat([weight, unit], dim=2)
        return weight, None

    @th.no_grad()
    def restandardise(self, observations: np.ndarray, factor: float = RESTANDARDISE_FACTOR) -> int:
        """
        Rescale the inputs that ``observations`` move far beyond the pre-training data: where their root mean square
        about the stored mean exceeds ``factor`` times the stored std, that spread becomes the std (the weights stay, so
        such an input's effect shrinks to the scale it was fitted at). A refit calls it before it fine-tunes: an input
        standardised by a std its new values exceed ten-thousandfold (a contact force that pre-training never saw
        move) makes the predictions and the fine-tuning's steps explode.

        :param observations: observations, shape (N, obs_dim)
        :param factor: the spread, in stored stds, above which an input is rescaled
        :return: the number of inputs rescaled
        """
        obs = th.as_tensor(observations, dtype=th.float64).reshape(-1, self.obs_dim)
        spread = (obs - self.obs_mean.double()).pow(2).mean(dim=0).sqrt()
        far = spread > factor * self.obs_std.double()
        self.obs_std[far] = spread[far].to(self.obs_std.dtype)
        self.invalidate_cache()
        return int(far.sum())

    def invalidate_cache(self) -> None:
        """Forget the numpy copies of the weights; call it after changing the weights by hand."""
        self._numpy_params = {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickled (an agent's zip holds its last layer's model): the numpy copies are rebuilt, whatever was saved."""
        super().__setstate__(state)
        self._numpy_params = {}

    def train(self, mode: bool = True) -> SafetySignalModel:
        self._numpy_params = {}
        return super().train(mode)

    def check_compatible(self, env: gym.Env | VecEnv) -> None:
        """
        Check that this model fits ``env``: its spaces, and, where the env tells them, its number of
        constraints (``env.unwrapped.num_constraints``) and its id.

        :param env: the env (or ``VecEnv``) the model is meant for
        :raises ValueError: saying what differs (spaces, number of constraints, env id)
        """
        problems = []
        for what, mine, theirs in (
            ("observation space", self.observation_space, env.observation_space),
            ("action space", self.action_space, env.action_space),
        ):
            if (
                not isinstance(theirs, spaces.Box)
                or mine.shape != theirs.shape
                or not np.allclose(mine.low, theirs.low)
                or (not np.allclose(mine.high, theirs.high))
            ):
                problems.append(f"{what}: model has {mine}, env has {theirs}")
        env_k = getattr(getattr(env, "unwrapped", None), "num_constraints", None)
        if env_k is not None and env_k != self.num_constraints:
            problems.append(f"number of constraints: model has {self.num_constraints}, env has {env_k}")
        spec = getattr(env, "spec", None)
        env_id = spec.id if spec is not None else None
        if self.env_id is not None and env_id is not None and env_id != self.env_id:
            problems.append(f"env id: model was trained on {self.env_id!r}, env is {env_id!r}")
        if problems:
            raise ValueError("the safety-signal model does not fit this env: " + "; ".join(problems))

    def metadata(self) -> dict[str, Any]:
        """:return: the constructor arguments and the calibrated margin, as plain types (what a saved file holds)"""
        return {
            "observation_space": space_to_dict(self.observation_space),
            "action_space": space_to_dict(self.action_space),
            "num_constraints": self.num_constraints,
            "net_arch": self.net_arch,
            "drift": self.drift,
            "horizon": self.horizon,
            "activation": self.activation,
            "env_id": self.env_id,
            "margin": self.margin.tolist(),
            "margin_level": self.margin_level,
        }

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        """
        Save weights and metadata in one file, loadable with ``torch.load(weights_only=True)``
        (see :mod:`sb3_safety_layer.save_util`).

        >>> import tempfile
        >>> from gymnasium import spaces
        >>> box = spaces.Box(-1.0, 1.0, (2,))
        >>> model = SafetySignalModel(box, box, num_constraints=3)
        >>> path = Path(tempfile.mkdtemp()) / "model.pt"
        >>> model.save(path)
        >>> SafetySignalModel.load(path).num_constraints
        3

        :param path: the file to write (parent folders are created)
        :param extra: more metadata of plain types (str, int, float, bool, lists and dicts of them)
        """
        write_model_file(path, self.metadata(), self.state_dict(), extra)

    @classmethod
    def load(cls, path: str | Path, env: gym.Env | VecEnv | None = None) -> SafetySignalModel:
        """
        Load a model saved by :meth:`save`, without unpickling arbitrary objects: rebuilt from the stored constructor
        arguments, then the weights and the margin.

        :param path: the file
        :param env: when given, check that the model fits it (see :meth:`check_compatible`)
        :return: the model, in eval mode
        :raises ValueError: the file is not a safety-signal model file, or the model does not fit ``env``
        """
        meta = (payload := read_model_file(path))["metadata"]
        model = cls(
            space_from_dict(meta["observation_space"]),
            space_from_dict(meta["action_space"]),
            meta["num_constraints"],
            net_arch=meta["net_arch"],
            drift=meta["drift"],
            horizon=meta.get("horizon", 1),
            activation=meta["activation"],
            env_id=meta["env_id"],
        )
        try:
            model.load_state_dict(payload["state_dict"])
        except RuntimeError as error:
            raise ValueError(f"{path}: the weights do not match the metadata: {error}") from None
        model.eval()
        margin = meta.get("margin")  # files written before calibration existed have none: 0
        if margin is not None:
            if len(margin) != model.num_outputs:
                raise ValueError(f"{path}: the margin has {len(margin)} values, the model has {model.num_outputs} output rows")
            model.margin, model.margin_level = np.asarray(margin, dtype=np.float64), meta.get("margin_level")
        if env is not None:
            model.check_compatible(env)
        return model
