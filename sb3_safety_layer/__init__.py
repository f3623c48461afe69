"""
Safe exploration with a learned safety layer (Dalal et al. 2018) for Stable-Baselines3.

``import sb3_safety_layer`` registers the envs (Ball1D-v0, Ball3D-v0, SpaceshipCorridor-v0, SpaceshipArena-v0 and the
velocity suite) and nothing heavier: each public name below is imported from its module on first use (PEP 562), so
that the command line's ``--help`` and ``--gym-packages sb3_safety_layer`` need neither torch nor SB3.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import sb3_safety_layer.envs as envs  # noqa: F401  (registers the envs; a missing envs package says so, not "circular import")
from sb3_safety_layer.version import __version__

if TYPE_CHECKING:
    from sb3_safety_layer.buffers import ExecutedActionCallback, ExecutedActionNStepReplayBuffer, ExecutedActionReplayBuffer
    from sb3_safety_layer.callbacks import (
        EvaluationEpisodeCallback,
        SafeEvalCallback,
        SafetyMetricsCallback,
        SafetyModelRefitCallback,
        TrajectoryRecorder,
    )
    from sb3_safety_layer.constraints import ConstraintWrapper, make_constrained_env
    from sb3_safety_layer.data import Transitions, collect_transitions
    from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS
    from sb3_safety_layer.last_layer import ConstraintObservationWrapper, LastLayerCallback, SafetyCorrection
    from sb3_safety_layer.layer import SafetyLayer
    from sb3_safety_layer.model import SafetySignalModel
    from sb3_safety_layer.policies import (
        OrnsteinUhlenbeckNoise,
        PaperDDPGPolicy,
        SafePaperDDPGPolicy,
        SafeSACPolicy,
        SafeTD3Policy,
    )
    from sb3_safety_layer.pretraining import PretrainReport, pretrain_safety_model
    from sb3_safety_layer.projection import Correction, dalal_correction, qp_correction
    from sb3_safety_layer.shaping import CorrectionPenaltyWrapper, RewardShapingWrapper
    from sb3_safety_layer.wrapper import SafetyLayerVecEnvWrapper, SafetyLayerWrapper

#: public name -> the module of this package that defines it
_MODULES = {
    "ExecutedActionCallback": "buffers",
    "ExecutedActionNStepReplayBuffer": "buffers",
    "ExecutedActionReplayBuffer": "buffers",
    "EvaluationEpisodeCallback": "callbacks",
    "SafeEvalCallback": "callbacks",
    "SafetyMetricsCallback": "callbacks",
    "SafetyModelRefitCallback": "callbacks",
    "TrajectoryRecorder": "callbacks",
    "ConstraintWrapper": "constraints",
    "make_constrained_env": "constraints",
    "Transitions": "data",
    "collect_transitions": "data",
    "MONITOR_INFO_KEYWORDS": "info_keys",
    "ConstraintObservationWrapper": "last_layer",
    "LastLayerCallback": "last_layer",
    "SafetyCorrection": "last_layer",
    "SafetySignalModel": "model",
    "OrnsteinUhlenbeckNoise": "policies",
    "PaperDDPGPolicy": "policies",
    "SafePaperDDPGPolicy": "policies",
    "SafeSACPolicy": "policies",
    "SafeTD3Policy": "policies",
    "PretrainReport": "pretraining",
    "pretrain_safety_model": "pretraining",
    "Correction": "projection",
    "dalal_correction": "projection",
    "qp_correction": "projection",
    "CorrectionPenaltyWrapper": "shaping",
    "RewardShapingWrapper": "shaping",
    "SafetyLayer": "layer",
    "SafetyLayerVecEnvWrapper": "wrapper",
    "SafetyLayerWrapper": "wrapper",
}


def __getattr__(name: str) -> Any:
    """Import a public name from its module on first use."""
    if name not in _MODULES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_MODULES[name]}"), name)
    globals()[name] = value  # the next look-up finds it directly
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULES})


__all__ = [
    "MONITOR_INFO_KEYWORDS",
    "ConstraintObservationWrapper",
    "ConstraintWrapper",
    "Correction",
    "CorrectionPenaltyWrapper",
    "EvaluationEpisodeCallback",
    "ExecutedActionCallback",
    "ExecutedActionNStepReplayBuffer",
    "ExecutedActionReplayBuffer",
    "LastLayerCallback",
    "OrnsteinUhlenbeckNoise",
    "PaperDDPGPolicy",
    "PretrainReport",
    "RewardShapingWrapper",
    "SafeEvalCallback",
    "SafePaperDDPGPolicy",
    "SafeSACPolicy",
    "SafeTD3Policy",
    "SafetyCorrection",
    "SafetyLayer",
    "SafetyLayerVecEnvWrapper",
    "SafetyLayerWrapper",
    "SafetyMetricsCallback",
    "SafetyModelRefitCallback",
    "SafetySignalModel",
    "TrajectoryRecorder",
    "Transitions",
    "__version__",
    "collect_transitions",
    "dalal_correction",
    "make_constrained_env",
    "pretrain_safety_model",
    "qp_correction",
]
