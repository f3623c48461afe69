"""
Safety-Gymnasium's velocity tasks on gymnasium's own ``*-v5`` MuJoCo envs (Safety-Gymnasium pins gymnasium 0.28.1
and cannot be installed beside SB3 2.9): the locomotion env plus :class:`~sb3_safety_layer.constraints.ConstraintWrapper`
with one constraint, ``c = velocity - threshold`` (cost 1 on each step above the threshold; the episode goes on).

As in Safety-Gymnasium's ``Safety*Velocity-v1`` (``safety_gymnasium/tasks/safe_velocity/``), the velocity of a step
is the displacement of the root over the step divided by ``dt``, which gymnasium's v5 envs report as
``info["x_velocity"]`` (and ``info["y_velocity"]``): the forward velocity for HalfCheetah, Hopper, Walker2d and Swimmer,
the speed in the plane ``sqrt(x_velocity² + y_velocity²)`` for Ant (torso) and Humanoid (centre of mass). A reset has
no step to measure: its value comes from the root joint's velocity ``qvel``. The ids start with ``SB3Safe`` so that
they cannot be mistaken for Safety-Gymnasium's own. They need the ``mujoco`` extra.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator

from sb3_safety_layer.constraints import ConstraintWrapper

#: The ``x_velocity`` / ``y_velocity`` keys of gymnasium's MuJoCo infos.
X_VELOCITY, Y_VELOCITY = "x_velocity", "y_velocity"
#: Safety-Gymnasium's ``_velocity_threshold`` of each ``Safety*Velocity-v1`` task.
VELOCITY_THRESHOLDS: dict[str, float] = {
    "HalfCheetah": 3.2096,
    "Hopper": 0.7402,
    "Walker2d": 2.3415,
    "Ant": 2.6222,
    "Swimmer": 0.2282,
    "Humanoid": 1.4149,
}
#: The robots whose cost is on the speed in the plane rather than on the forward velocity.
PLANAR = frozenset({"Ant", "Humanoid"})
MUJOCO_EXTRA = "pip install 'sb3-safety-layer[mujoco]'"


@dataclass(frozen=True)
class VelocityLimit:
    """
    ``constraint_fn`` of a velocity task: ``c = v - threshold``, with ``v`` the forward velocity or the planar speed.

    :param threshold: the velocity limit (m/s)
    :param planar: limit the speed in the plane instead of the forward velocity
    """

    threshold: float
    planar: bool = False

    def __post_init__(self) -> None:
        if not math.isfinite(self.threshold) or self.threshold <= 0:
            raise ValueError(f"expected threshold to be a finite value > 0, got {self.threshold!r}")

    def __call__(self, obs: Any, info: dict[str, Any]) -> float:
        velocity = float(info[X_VELOCITY])
        if self.planar:
            velocity = math.hypot(velocity, float(info[Y_VELOCITY]))
        return velocity - self.threshold


class ResetVelocity(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Add ``x_velocity`` and ``y_velocity`` to the reset info of a MuJoCo env: the root joint's velocity ``qvel[:2]``."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        qvel = np.asarray(self.env.unwrapped.data.qvel)  # type: ignore[attr-defined]
        info.setdefault(X_VELOCITY, float(qvel[0]))
        info.setdefault(Y_VELOCITY, float(qvel[1]))
        return obs, info


def make_velocity_env(robot: str, threshold: float | None = None, **kwargs: Any) -> gym.Env:
    """
    The entry point of the ``SB3Safe<robot>Velocity-v0`` envs: gymnasium's ``<robot>-v5`` with the velocity constraint.

    :param robot: one of :data:`VELOCITY_THRESHOLDS`
    :param threshold: the velocity limit; None for Safety-Gymnasium's
    :param kwargs: keyword arguments of gymnasium's ``<robot>-v5`` env (``render_mode``, ``reset_noise_scale``, ...)
    :return: the env (the time limit of 1000 steps is added by ``gymnasium.make``)
    :raises gymnasium.error.DependencyNotInstalled: ``mujoco`` is not installed
    """
    if robot not in VELOCITY_THRESHOLDS:
        raise ValueError(f"expected robot in {sorted(VELOCITY_THRESHOLDS)}, got {robot!r}")
    try:
        import mujoco  # noqa: F401
    except ImportError as error:
        raise gym.error.DependencyNotInstalled(
            f"the velocity tasks need MuJoCo: {MUJOCO_EXTRA} (or pip install 'gymnasium[mujoco]'); {error}"
        ) from None
    entry_point = gym.spec(f"{robot}-v5").entry_point
    assert isinstance(entry_point, str)  # gymnasium registers its MuJoCo envs by "module:Class"
    base = load_env_creator(entry_point)(**kwargs)
    assert isinstance(base, gym.Env)
    limit = VelocityLimit(VELOCITY_THRESHOLDS[robot] if threshold is None else float(threshold), robot in PLANAR)
    return ConstraintWrapper(ResetVelocity(base), limit, num_constraints=1)
