"""Safe exploration with a learned safety layer (Dalal et al. 2018) for Stable-Baselines3."""

from sb3_safety_layer import envs  # noqa: F401  (registers Ball1D-v0, Ball3D-v0, SpaceshipCorridor-v0, SpaceshipArena-v0)
from sb3_safety_layer.buffers import ExecutedActionCallback, ExecutedActionReplayBuffer
from sb3_safety_layer.calibration import SafetyModelRefitCallback
from sb3_safety_layer.callbacks import (
    EvaluationEpisodeCallback,
    SafeEvalCallback,
    SafetyMetricsCallback,
    TrajectoryRecorder,
)
from sb3_safety_layer.constraints import ConstraintWrapper
from sb3_safety_layer.data import Transitions, collect_transitions
from sb3_safety_layer.info_keys import MONITOR_INFO_KEYWORDS
from sb3_safety_layer.last_layer import ConstraintObservationWrapper, LastLayerCallback, SafetyCorrection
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
from sb3_safety_layer.version import __version__
from sb3_safety_layer.wrapper import SafetyLayer, SafetyLayerVecEnvWrapper, SafetyLayerWrapper

__all__ = [
    "MONITOR_INFO_KEYWORDS",
    "ConstraintObservationWrapper",
    "ConstraintWrapper",
    "Correction",
    "CorrectionPenaltyWrapper",
    "EvaluationEpisodeCallback",
    "ExecutedActionCallback",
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
    "pretrain_safety_model",
    "qp_correction",
]
