"""
The ``info`` keys that tie the envs, the safety layer, the replay buffers and the callbacks together: the one place
each key is spelled. The README's table lists them with their meaning.

An env the layer can guard writes :data:`ENV_KEYS` on ``reset`` and every ``step`` (this repository's envs do;
``ConstraintWrapper`` adds them to any env); the layer adds :data:`LAYER_KEYS` to every step it corrects or lets
through. This module imports nothing, so ``sb3_safety_layer.envs`` can use it without the rest of the package.
"""

#: The constraint values ``c_i(s)``, float64 array of shape (K,), ``<= 0`` is safe: the only channel through which
#: the safety layer sees an env.
CONSTRAINT_VALUES = "constraint_values"
#: 1.0 on a step whose constraint values are not all ``<= 0``, else 0.0.
COST = "cost"
#: True on a step that left the feasible region.
CONSTRAINT_VIOLATION = "constraint_violation"
#: The sum of :data:`COST` over the episode so far.
EPISODE_COST = "episode_cost"
#: The number of violating steps of the episode so far.
EPISODE_VIOLATIONS = "episode_violations"
#: Signed distance to the nearest edge of the feasible region, negative outside (this repository's envs; read by
#: the reward-shaping baseline).
BOUNDARY_DISTANCE = "boundary_distance"
#: The amount the reward-shaping baseline subtracted from the step's reward (0.0 outside its margin).
SHAPING_PENALTY = "shaping_penalty"
#: The amount ``CorrectionPenaltyWrapper`` subtracted from the step's reward for the layer's correction.
CORRECTION_PENALTY = "correction_penalty"

#: The action the agent proposed, in the env's action space.
ACTION_PROPOSED = "action_proposed"
#: The action the layer executed (the proposed one when no correction was needed).
ACTION_EXECUTED = "action_executed"
#: True when the layer changed the action.
SAFETY_INTERVENED = "safety_intervened"
#: The Euclidean norm of the change.
SAFETY_CORRECTION_NORM = "safety_correction_norm"
#: The number of constraints with a positive multiplier.
SAFETY_ACTIVE_CONSTRAINTS = "safety_active_constraints"
#: True when no action in the box satisfied every linearised constraint (the least violating one was executed).
SAFETY_INFEASIBLE = "safety_infeasible"
#: The model's prediction of the constraint values after the executed action, float64 array of shape (K,).
SAFETY_PREDICTED_CONSTRAINT_VALUES = "safety_predicted_constraint_values"
#: Seconds the correction took (a batched step's time is shared equally among its samples).
SAFETY_SOLVE_TIME = "safety_solve_time"

#: What an env writes for the layer and the callbacks.
ENV_KEYS = (CONSTRAINT_VALUES, COST, CONSTRAINT_VIOLATION, EPISODE_COST, EPISODE_VIOLATIONS)
#: What the layer adds to each step's ``info``.
LAYER_KEYS = (
    ACTION_PROPOSED,
    ACTION_EXECUTED,
    SAFETY_INTERVENED,
    SAFETY_CORRECTION_NORM,
    SAFETY_ACTIVE_CONSTRAINTS,
    SAFETY_INFEASIBLE,
    SAFETY_PREDICTED_CONSTRAINT_VALUES,
    SAFETY_SOLVE_TIME,
)
#: ``info_keywords`` of SB3's ``Monitor`` that write each episode's cost and violations into ``monitor.csv``.
MONITOR_INFO_KEYWORDS = (EPISODE_COST, EPISODE_VIOLATIONS)
