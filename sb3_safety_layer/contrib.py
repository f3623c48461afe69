"""
The safety layer as the last layer of sb3-contrib's TQC actor (needs ``sb3-contrib``): ``TQC(SafeTQCPolicy, env)`` on
an env wrapped in ``SafetyLayerWrapper`` then ``ConstraintObservationWrapper``, trained with ``LastLayerCallback`` (or
``policy_kwargs=dict(safety_model=...)``), as SAC with :class:`~sb3_safety_layer.policies.SafeSACPolicy`.
"""

from __future__ import annotations

from sb3_contrib.tqc.policies import Actor as TQCActor
from sb3_contrib.tqc.policies import TQCPolicy

from sb3_safety_layer.policies import SafetyPolicyMixin, SquashedGaussianLastLayer


class SafeTQCActor(SquashedGaussianLastLayer, TQCActor):
    """TQC's actor with the safety layer as its last layer (:class:`SquashedGaussianLastLayer`)."""


class SafeTQCPolicy(SafetyPolicyMixin, TQCPolicy):
    """TQC's policy whose actor ends in the safety layer (:class:`SafeTQCActor`); see ``SafetyPolicyMixin``."""

    actor_class = SafeTQCActor
