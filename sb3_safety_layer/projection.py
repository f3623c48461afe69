"""
The action correction of the safety layer: Eq. (8)-(9) of Dalal et al. 2018 and the exact QP behind them.

The safety layer replaces the policy's action ``mu`` by the solution of

    a* = argmin_a ½‖a - mu‖²  s.t.  c_i + g_iᵀa <= 0  for i = 1..K  (and, here, low <= a <= high),

the action-correction problem of the paper. :func:`dalal_correction` is the paper's closed form, Eq. (8)-(9),
exact when at most one constraint is active; :func:`qp_correction` solves the QP exactly for any number of
active constraints and with the action box.

Both functions are batched over leading dimensions (``action`` (..., d), ``c`` (..., K), ``g`` (..., K, d);
leading dimensions broadcast), take numpy arrays or torch tensors and return the kind of ``action`` (torch:
same dtype and device). They compute in numpy float64 and are **not differentiable**: tensors are detached.

Each public function checks its inputs once, where they enter; the solve behind it (:func:`solve_each`, which the
batched layer of :mod:`sb3_safety_layer.active_set` calls too) trusts checked float64 arrays, and one final check
(:func:`final_check`) guards every result: no NaN, nothing outside the box.
"""

import math
import threading
from collections.abc import Callable
from functools import lru_cache
from operator import le
from typing import NamedTuple

import daqp
import numpy as np
import torch as th

__all__ = ["Correction", "dalal_correction", "qp_correction"]

ArrayLike = np.ndarray | th.Tensor


def _einsum_dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """:return: the dot products of the last axes (numpy 1.x's stand-in for ``np.vecdot``)"""
    return np.einsum("...i,...i->...", x, y)


# Each row's g_iᵀg_i in one call: numpy >= 2's gufunc, einsum before.
_vecdot: Callable[[np.ndarray, np.ndarray], np.ndarray] = getattr(np, "vecdot", _einsum_dot)

# daqp's exit flags (https://darnstrom.github.io/daqp/parameters): 1 optimal, -1 primal infeasible.
_OPTIMAL = 1
# Iteration cap of each daqp call (an active-set iteration adds or drops one row; a few dozen suffice here).
_ITER_LIMIT = 1000
# Up to this many values, checks run on Python floats (cheaper than numpy's reductions on tiny arrays).
_SMALL = 16
# Up to this many rows, the extremes of one sample's row norms are taken on Python floats.
_LIST_ROWS = 40
_FLOAT64 = np.dtype(np.float64)
#: The defaults of :func:`qp_correction`: the degeneracy threshold on ``g_iᵀg_i`` and the relative feasibility tolerance.
EPS, TOL = 1e-8, 1e-9


class Correction(NamedTuple):
    """
    Result of an action correction, of the same kind (numpy / torch) as the input action.

    :param action: the corrected action, shape (..., d)
    :param multipliers: the Lagrange multipliers λ of the K linear constraints, shape (..., K), λ >= 0;
        ``action = mu - Σ_i λ_i g_i`` (plus the box terms for :func:`qp_correction`)
    :param infeasible: shape (...,), bool; see each function for its exact meaning
    """

    action: ArrayLike
    multipliers: ArrayLike
    infeasible: ArrayLike


class _Batch(NamedTuple):
    """The checked inputs as float64 numpy arrays, flattened to one batch dimension B."""

    mu: np.ndarray  # (B, d)
    c: np.ndarray  # (B, K)
    g: np.ndarray  # (B, K, d)
    values: np.ndarray  # (B, K), c + g mu
    low: np.ndarray | None  # (d,) or (B, d)
    high: np.ndarray | None  # (d,) or (B, d)
    lead: tuple[int, ...]


# ---------------------------------------------------------------------------------------------------------
# Inputs: checked once, where they enter
# ---------------------------------------------------------------------------------------------------------


def _check_settings(eps: float, tol: float, soft_weight: float | None = None) -> None:
    """
    :param eps: the degeneracy threshold, >= 0
    :param tol: the relative feasibility tolerance, >= 0
    :param soft_weight: None or > 0
    """
    if not (eps >= 0 and tol >= 0):
        raise ValueError(f"expected eps >= 0 and tol >= 0, got eps={eps}, tol={tol}")
    if soft_weight is not None and not soft_weight > 0:
        raise ValueError(f"soft_weight must be None or > 0, got {soft_weight}")


def _as_float64(x: ArrayLike | float, name: str) -> np.ndarray:
    """
    Convert an array-like to a float64 numpy array (tensors are detached and copied to the CPU).

    :param x: the input
    :param name: its name, for error messages
    :return: the float64 array
    """
    if isinstance(x, th.Tensor):
        return x.detach().to(device="cpu", dtype=th.float64).numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric array, got {type(x).__name__}") from error


def _shape_error(arrays: dict[str, np.ndarray]) -> ValueError:
    """
    :param arrays: the inputs by name
    :return: the error that names their shapes
    """
    shapes = ", ".join(f"{name} {x.shape}" for name, x in arrays.items())
    expected = "action (..., d) with d >= 1, c (..., K), g (..., K, d), bounds broadcastable to (..., d)"
    return ValueError(f"expected {expected}; got {shapes}")


def _lead_shape(
    mu: np.ndarray, c: np.ndarray, g: np.ndarray, low: np.ndarray | None, high: np.ndarray | None
) -> tuple[int, ...]:
    """
    Check that ``action`` (..., d), ``c`` (..., K), ``g`` (..., K, d) and the bounds fit; broadcast the leading dims.

    :param mu: the action
    :param c: the constraint values
    :param g: the constraint gradients
    :param low: the lower bound or None, broadcastable to (..., d)
    :param high: the upper bound or None, broadcastable to (..., d)
    :return: the common leading shape
    """
    bounds = {name: x for name, x in (("low", low), ("high", high)) if x is not None}
    if not (mu.ndim >= 1 and c.ndim >= 1 and g.ndim >= 2 and g.shape[-2:] == (c.shape[-1], mu.shape[-1]) and mu.shape[-1]):
        raise _shape_error({"action": mu, "c": c, "g": g, **bounds})
    d, plain = mu.shape[-1], ((), (1,), mu.shape[-1:])
    lead = mu.shape[:-1]
    if lead == c.shape[:-1] == g.shape[:-2] and (low is None or low.shape in plain) and (high is None or high.shape in plain):
        return lead
    try:
        lead = np.broadcast_shapes(lead, c.shape[:-1], g.shape[:-2])
        for x in bounds.values():
            lead = np.broadcast_shapes(x.shape, (*lead, d))[:-1]
    except ValueError as error:
        raise _shape_error({"action": mu, "c": c, "g": g, **bounds}) from error
    return lead


def _check_finite(arrays: dict[str, np.ndarray]) -> None:
    """
    Raise ``ValueError`` naming the first input that holds NaN or inf.

    :param arrays: the inputs by name
    """
    for name, x in arrays.items():
        if not np.isfinite(x).all():
            raise ValueError(f"{name} must be finite, got NaN or inf values")


def _check_bounds(low: np.ndarray | None, high: np.ndarray | None) -> None:
    """
    Check the box: no NaN, ``low`` < +inf and ``high`` > -inf (infinite values mean unbounded), ``low <= high``.

    :param low: the lower bound or None
    :param high: the upper bound or None
    """
    if _small_box_lists(low, high) is not None:
        return
    if low is not None and not (low < np.inf).all():
        raise ValueError("low must be finite or -inf, got NaN or +inf values")
    if high is not None and not (high > -np.inf).all():
        raise ValueError("high must be finite or +inf, got NaN or -inf values")
    if low is not None and high is not None and not (low <= high).all():
        raise ValueError("expected low <= high, got low > high for some entries")


def _small_box_lists(low: np.ndarray | None, high: np.ndarray | None) -> tuple[list[float], list[float]] | None:
    """
    :return: the bounds as Python floats if they are small, of one shape, and valid (checked on Python floats, cheaper
        than numpy's reductions on tiny arrays); None if they are not, or not checked here
    """
    if low is None or high is None or low.shape != high.shape or low.size > _SMALL:
        return None
    lows, highs = low.ravel().tolist(), high.ravel().tolist()
    valid = all(map(le, lows, highs)) and max(lows) < math.inf and min(highs) > -math.inf  # NaN fails lo <= hi
    return (lows, highs) if valid else None


def all_finite(x: np.ndarray) -> bool:
    """
    :param x: an array
    :return: whether every entry is finite (for small arrays from a sum of Python floats: cheaper than numpy's reductions)
    """
    total = sum(x.ravel().tolist()) if x.size <= _SMALL else x.sum()
    return math.isfinite(total) or bool(np.isfinite(x).all())  # a sum of finite values may overflow


def _check_values(mu: np.ndarray, c: np.ndarray, g: np.ndarray, values: np.ndarray) -> None:
    """
    Raise ``ValueError`` for NaN or inf in action, c or g, and for values that overflow float64. Any NaN or inf
    input makes some ``c_i + g_iᵀmu`` non-finite, so the values alone are tested unless they fail (or K = 0).

    :param mu: the action(s)
    :param c: the constraint values
    :param g: the constraint gradients
    :param values: ``c + g mu``
    """
    if c.shape[-1] == 0 or not all_finite(values):
        _check_finite({"action": mu, "c": c, "g": g})
        if not all_finite(values):
            raise ValueError("inputs too large: c + g action overflows float64")


def _flatten(action: ArrayLike, c: ArrayLike, g: ArrayLike, low: ArrayLike | None, high: ArrayLike | None) -> _Batch:
    """
    Convert and check the inputs (shapes, finite values, the box) and flatten them to one batch dimension.

    :param action: the action mu (..., d)
    :param c: the constraint values (..., K)
    :param g: the constraint gradients (..., K, d)
    :param low: the lower bound, broadcastable to (..., d), or None
    :param high: the upper bound, broadcastable to (..., d), or None
    :return: the float64 batch; bounds of shape (d,) or (B, d)
    """
    mu, c_, g_ = _as_float64(action, "action"), _as_float64(c, "c"), _as_float64(g, "g")
    low_ = None if low is None else _as_float64(low, "low")
    high_ = None if high is None else _as_float64(high, "high")
    lead = _lead_shape(mu, c_, g_, low_, high_)
    k, d = g_.shape[-2:]
    size = math.prod(lead)
    if mu.shape[:-1] != lead or c_.shape[:-1] != lead or g_.shape[:-2] != lead:
        mu, c_, g_ = np.broadcast_to(mu, (*lead, d)), np.broadcast_to(c_, (*lead, k)), np.broadcast_to(g_, (*lead, k, d))
    mu, c_, g_ = mu.reshape(size, d), c_.reshape(size, k), g_.reshape(size, k, d)
    low_, high_ = _flat_bound(low_, lead, d), _flat_bound(high_, lead, d)
    values = c_ + (g_ @ mu[:, :, None])[:, :, 0]
    _check_values(mu, c_, g_, values)
    _check_bounds(low_, high_)
    return _Batch(mu, c_, g_, values, low_, high_, lead)


def _flat_bound(bound: np.ndarray | None, lead: tuple[int, ...], d: int) -> np.ndarray | None:
    """
    :param bound: a bound broadcastable to (*lead, d), or None
    :param lead: the leading shape
    :param d: the action dimension
    :return: the bound as (d,) if it is shared by the batch, else as (B, d)
    """
    if bound is None or bound.shape == (d,):
        return bound
    if bound.size == 1:
        return np.full(d, bound.item())
    return np.broadcast_to(bound, (*lead, d)).reshape(-1, d)


def _is_single(action: object, c: object, g: object, low: object, high: object) -> bool:
    """
    :return: whether the inputs are one sample of float64 numpy arrays, ``action`` (d,), ``c`` (K,), ``g`` (K, d)
        with d, K >= 1 and each bound None or (d,): served without flattening
    """
    if not (type(action) is np.ndarray and type(c) is np.ndarray and type(g) is np.ndarray):
        return False
    if not (action.dtype is c.dtype is g.dtype is _FLOAT64 and g.shape == (*c.shape, *action.shape) and g.size):
        return False
    for bound in (low, high):
        if bound is not None and not (type(bound) is np.ndarray and bound.dtype is _FLOAT64 and bound.shape == action.shape):
            return False
    return True


@lru_cache(maxsize=64)
def _unbounded(d: int, sign: float) -> np.ndarray:
    """:return: the bound of d unbounded variables, ``sign · inf`` (cached, read-only)"""
    bound = np.full(d, sign * np.inf)
    bound.flags.writeable = False
    return bound


def _box(low: np.ndarray | None, high: np.ndarray | None, d: int) -> tuple[np.ndarray, np.ndarray]:
    """:return: the bounds, -inf / +inf where None"""
    return (_unbounded(d, -1.0) if low is None else low), (_unbounded(d, 1.0) if high is None else high)


# ---------------------------------------------------------------------------------------------------------
# Which samples need a correction; the final check
# ---------------------------------------------------------------------------------------------------------


def needs_correction(values: np.ndarray, action: np.ndarray, low: np.ndarray, high: np.ndarray) -> list[int]:
    """
    The feasibility test of a batch: the samples whose action some constraint value ``c_i + g_iᵀa`` above 0 (or
    NaN, or -inf) or the box rejects. The others can be executed unchanged.

    :param values: the constraint values at the actions, shape (B, K)
    :param action: the actions, shape (B, d)
    :param low: the lower bound, (d,) or (B, d), -inf where unbounded
    :param high: the upper bound, (d,) or (B, d), +inf where unbounded
    :return: the indices of the samples that need a correction, ascending
    """
    if low.ndim == high.ndim == 1 and len(values) == 1:  # one env's step
        return [] if feasible_sample(values[0], action[0].tolist(), low.tolist(), high.tolist()) else [0]
    if low.ndim == high.ndim == 1 and len(values) <= _SMALL:  # a few envs: on Python floats, cheaper than numpy
        return _needs_correction_few(values.tolist(), action, low.tolist(), high.tolist())
    safe = ((values <= 0.0) & (values > -np.inf)).all(axis=1) & (action >= low).all(axis=1) & (action <= high).all(axis=1)
    return np.flatnonzero(~safe).tolist()


def _needs_correction_few(rows: list[list[float]], action: np.ndarray, low: list[float], high: list[float]) -> list[int]:
    """
    :func:`needs_correction` of a few samples on Python floats: the usual case (every value and component finite, as
    their sum is, and every component inside the box's innermost bounds) by the values' maxima alone, else sample by
    sample.

    :param rows: the constraint values at the actions (B, K)
    :param action: the actions (B, d)
    :param low: the lower bound (d,)
    :param high: the upper bound (d,)
    :return: the indices of the samples that need a correction, ascending
    """
    flat = action.ravel().tolist()
    if math.isfinite(sum(map(sum, rows)) + sum(flat)):
        ordered = sorted(flat)  # both extremes: cheaper than min() and max() on Python floats
        if max(low) <= ordered[0] and ordered[-1] <= min(high):
            return [i for i, vs in enumerate(rows) if max(vs) > 0.0] if rows and rows[0] else []
    return [
        i
        for i, (vs, a) in enumerate(zip(rows, action.tolist(), strict=True))
        if not (max(vs, default=0.0) <= 0.0 and math.isfinite(sum(vs)) and all(map(le, low, a)) and all(map(le, a, high)))
    ]


def feasible_sample(values: np.ndarray, action: list[float], low: list[float], high: list[float]) -> bool:
    """
    :param values: one sample's constraint values (K,)
    :param action: its action, as Python floats (short lists compare cheaper than numpy's reductions)
    :param low: the lower bound
    :param high: the upper bound
    :return: every value ``<= 0`` (NaN and -inf fail), the action inside the box
    """
    if values.size <= _SMALL:
        vs = values.tolist()
        top, finite = (max(vs) if vs else 0.0), math.isfinite(sum(vs))  # the sum catches NaN and -inf
    else:
        top, finite = float(values.max()), bool(values.min() > -np.inf)  # numpy's max propagates NaN
    return top <= 0.0 and finite and all(map(le, low, action)) and all(map(le, action, high))


def final_check(
    action: np.ndarray, low: np.ndarray | None, high: np.ndarray | None, multipliers: np.ndarray | None = None
) -> np.ndarray:
    """
    The one guarantee of every correction: nothing NaN or infinite, nothing outside the box (daqp meets the bounds
    to its tolerance: the action is clipped to them, in place).

    :param action: the corrected actions (..., d), owned by the caller
    :param low: the lower bound, broadcastable to the actions, or None
    :param high: the upper bound, or None
    :param multipliers: the multipliers returned with the actions, or None
    :return: the actions, inside the box
    :raises ValueError: a NaN or inf, which only float64 overflow of extreme (finite) inputs can produce
    """
    if not (all_finite(action) and (multipliers is None or all_finite(multipliers))):
        raise ValueError("inputs too large: the correction overflows float64")
    if action.ndim == 1 and action.size <= _SMALL and _inside(action.tolist(), low, high):
        return action  # one sample, tested on Python floats (cheaper than clipping it)
    if low is not None:
        np.maximum(action, low, out=action)
    if high is not None:
        np.minimum(action, high, out=action)
    return action


def _inside(action: list[float], low: np.ndarray | None, high: np.ndarray | None) -> bool:
    """:return: whether one sample's action lies inside the box (d,)"""
    return (low is None or all(map(le, low.tolist(), action))) and (high is None or all(map(le, action, high.tolist())))


def _wrap(like: ArrayLike, batch: _Batch, action: np.ndarray, multipliers: np.ndarray, infeasible: np.ndarray) -> Correction:
    """
    Restore the leading dimensions and return the result in the kind of the input action.

    :param like: the input action: torch tensor (same dtype and device) or else numpy (its float dtype or float64)
    :param batch: the inputs
    :param action: the corrected action (B, d), not shared with the caller's arrays
    :param multipliers: the multipliers (B, K)
    :param infeasible: the infeasibility flags (B,)
    :return: the correction
    """
    action = action.reshape(*batch.lead, action.shape[-1])
    multipliers = multipliers.reshape(*batch.lead, multipliers.shape[-1])
    infeasible = infeasible.reshape(batch.lead)
    if isinstance(like, th.Tensor):
        return Correction(
            th.as_tensor(action).to(dtype=like.dtype, device=like.device),
            th.as_tensor(multipliers).to(dtype=like.dtype, device=like.device),
            th.as_tensor(infeasible).to(device=like.device),
        )
    dtype = like.dtype if isinstance(like, np.ndarray) and like.dtype.kind == "f" else np.float64
    if dtype == np.float64:
        return Correction(action, multipliers, infeasible)
    return Correction(action.astype(dtype), multipliers.astype(dtype), infeasible)


# ---------------------------------------------------------------------------------------------------------
# The closed form of the paper
# ---------------------------------------------------------------------------------------------------------


def squared_norms(g: np.ndarray) -> np.ndarray:
    """
    :param g: rows' gradients (..., d)
    :return: ``g_iᵀg_i`` of each row (...): a product with ones, ~10x faster than a sum over a short last axis
    """
    return np.square(g) @ np.ones(g.shape[-1])


def dalal_flat(
    mu: np.ndarray, g: np.ndarray, values: np.ndarray, eps: float = EPS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Eq. (8)-(9) of Dalal et al. 2018 on a checked flat batch.

    :param mu: the actions (B, d), float64, finite
    :param g: the gradients (B, K, d)
    :param values: ``c + g mu`` (B, K)
    :param eps: constraints with ``g_iᵀg_i <= eps`` are not corrected
    :return: the corrected action (B, d), the multipliers (B, K), the infeasibility flags (B,)
    """
    sq_norm = squared_norms(g)
    degenerate = sq_norm <= eps
    lam = np.where(degenerate, 0.0, np.maximum(0.0, values / np.where(degenerate, 1.0, sq_norm)))
    multipliers = np.zeros_like(lam)
    infeasible = np.asarray((degenerate & (values > 0)).any(axis=1))
    if lam.shape[1] == 0:
        return mu.copy(), multipliers, infeasible
    rows = np.arange(len(mu))
    i_star = lam.argmax(axis=1)
    multipliers[rows, i_star] = lam[rows, i_star]
    return mu - multipliers[rows, i_star, None] * g[rows, i_star], multipliers, infeasible


def dalal_correction(action: ArrayLike, c: ArrayLike, g: ArrayLike, eps: float = EPS) -> Correction:
    """
    The safety layer's closed-form correction, Eq. (8)-(9) of Dalal et al. 2018.

    ``λ_i = max(0, (g_iᵀmu + c_i) / (g_iᵀg_i))``, ``i* = argmax_i λ_i``, ``a* = mu - λ_{i*} g_{i*}``.
    This is the exact solution of the QP when at most one constraint is active at its optimum; otherwise the
    result may still violate the other constraints. It ignores the action box. Not differentiable.

    >>> import numpy as np
    >>> dalal_correction(np.array([1.0, 1.0]), np.array([-0.5]), np.array([[1.0, 0.0]])).action  # a_0 <= 0.5
    array([0.5, 1. ])

    :param action: the policy's action mu, shape (..., d), numpy array or torch tensor
    :param c: the constraint values c_i(s), shape (..., K), ``<= 0`` is safe
    :param g: the constraint gradients g_i(s), shape (..., K, d)
    :param eps: a constraint with ``g_iᵀg_i <= eps`` cannot be corrected: its λ_i is 0
    :return: the correction: ``multipliers`` holds λ_{i*} at i* and 0 elsewhere; ``infeasible`` is True
        exactly when some constraint with ``g_iᵀg_i <= eps`` is violated (``c_i + g_iᵀmu > 0``); it does not
        check the other constraints at the corrected action
    """
    if not eps >= 0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    batch = _flatten(action, c, g, None, None)
    out, multipliers, infeasible = dalal_flat(batch.mu, batch.g, batch.values, eps)
    return _wrap(action, batch, final_check(out, None, None, multipliers), multipliers, infeasible)


# ---------------------------------------------------------------------------------------------------------
# The exact QP on daqp
# ---------------------------------------------------------------------------------------------------------


class _Workspace:
    """
    One problem size's daqp model (``min ½‖a‖² + fᵀa`` with d variables and K rows) and the bound arrays handed to
    it, reused by every solve of that size on this thread (daqp copies what it reads), so a solve allocates little.
    """

    __slots__ = ("d", "lower", "model", "sense", "upper")

    def __init__(self, k: int, d: int) -> None:
        self.d = d
        self.upper, self.lower = np.full(d + k, np.inf), np.full(d + k, -np.inf)
        self.sense = _inequalities(d + k)
        self.model = daqp.Model()
        self.model.setup(np.eye(d), np.zeros(d), np.zeros((k, d)), self.upper, self.lower)
        self.model.settings = {"iter_limit": _ITER_LIMIT}


class _Workspaces(threading.local):
    """The daqp workspaces by problem size (K, d), one set per thread."""

    def __init__(self) -> None:
        self.by_size: dict[tuple[int, ...], _Workspace] = {}


_WORKSPACES = _Workspaces()
# Problem sizes kept per thread (a workspace of d = 17, K = 80 holds ~0.1 MB).
_MAX_WORKSPACES = 16


def _workspace(shape: tuple[int, ...]) -> _Workspace:
    """
    :param shape: the shape of the rows (K, d): K linear rows on d variables
    :return: this thread's daqp workspace for QPs of this size
    """
    by_size = _WORKSPACES.by_size
    workspace = by_size.get(shape)
    if workspace is None:
        if len(by_size) >= _MAX_WORKSPACES:
            del by_size[next(iter(by_size))]
        workspace = by_size[shape] = _Workspace(*shape)
    return workspace


@lru_cache(maxsize=64)
def _inequalities(m: int) -> np.ndarray:
    """:return: daqp's constraint types of m plain inequalities, zeros (cached; daqp copies it)"""
    return np.zeros(m, dtype=np.intc)


@lru_cache(maxsize=64)
def _no_lower(k: int) -> np.ndarray:
    """:return: the lower bounds of k linear rows, -inf (cached; daqp does not write to it)"""
    return np.full(k, -np.inf)


def _nearest(
    mu: np.ndarray, g: np.ndarray, b: np.ndarray, low: np.ndarray, high: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """
    The QP ``min ½‖a - mu‖²  s.t.  g a <= b,  low <= a <= high`` on this thread's workspace (daqp scales each row
    to unit norm, and its feasibility tolerance applies to the scaled rows).

    :param mu: the point to project (d,)
    :param g: the rows (K, d)
    :param b: their right-hand sides (K,)
    :param low: the lower bound (d,), -inf where unbounded
    :param high: the upper bound (d,), +inf where unbounded
    :param tol: the absolute feasibility tolerance of the unit rows
    :return: the minimiser and the duals of the rows (K,), or None when daqp reports no optimum (infeasible,
        or its iteration cap)
    """
    workspace = _workspace(g.shape)
    d, model, upper, lower = workspace.d, workspace.model, workspace.upper, workspace.lower
    model.settings = {"primal_tol": tol}
    if not g.flags.writeable:  # daqp takes writable buffers only (it does not write to them)
        g = g.copy()
    upper[:d], upper[d:], lower[:d] = high, b, low
    # sense: every row a plain inequality. Without it, daqp 0.11 keeps the previous solve's active-set flags,
    # and 83 of 30 000 random problems in a row (d <= 3, K <= 6) came back wrong (docs/safety_layer.md).
    if model.update(f=-mu, A=g, bupper=upper, blower=lower, sense=workspace.sense) < 0:
        return None
    x, _, flag, info = model.solve()
    return (x, info["lam"][d:]) if flag == _OPTIMAL else None


class _Rows(NamedTuple):
    """
    One sample's problem on unit rows ``n a <= b`` and the box ``low <= a <= high`` (the infeasible case measures
    violations on them). A constraint with ``g_iᵀg_i <= eps`` cannot be corrected: its row is zero with
    ``b = +inf``, so it never acts.
    """

    mu: np.ndarray  # (d,)
    n: np.ndarray  # (K, d)
    b: np.ndarray  # (K,)
    low: np.ndarray  # (d,)
    high: np.ndarray  # (d,)
    inv_norm: np.ndarray  # (K,), 1 / ‖g_i‖, 0 for the rows that cannot act
    tol: float  # absolute feasibility tolerance on the unit rows
    lost: bool  # some row that cannot act is violated at mu

    def nearest(self, relax: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """
        :param relax: added to every row's right-hand side
        :return: the box point nearest to mu on the relaxed rows and their duals, or None if there is none
        """
        return _nearest(self.mu, self.n, self.b + relax, self.low, self.high, self.tol)


def _unit_rows(
    mu: np.ndarray, c: np.ndarray, g: np.ndarray, values: np.ndarray, low: np.ndarray, high: np.ndarray, eps: float, tol: float
) -> _Rows:
    """
    :param mu: the sample's action (d,)
    :param c: its constraint values (K,)
    :param g: its gradients (K, d)
    :param values: ``c + g mu`` (K,)
    :param low: its lower bound, -inf where unbounded
    :param high: its upper bound, +inf where unbounded
    :param eps: the degeneracy threshold on ``g_iᵀg_i``
    :param tol: the relative feasibility tolerance
    :return: the sample's unit rows and its absolute tolerance ``tol · s`` (see :func:`qp_correction`)
    """
    sq_norm = squared_norms(g)
    usable = sq_norm > eps
    inv_norm = np.zeros(sq_norm.shape)
    np.divide(1.0, np.sqrt(sq_norm), out=inv_norm, where=usable)
    b = np.where(usable, -c * inv_norm, np.inf)
    scale = 1.0 + max(np.abs(b[usable]).max(initial=0.0), np.abs(mu).max())
    return _Rows(mu, g * inv_norm[:, None], b, low, high, inv_norm, tol * scale, bool((values[~usable] > 0).any()))


def _least_violation(rows: _Rows) -> tuple[float, np.ndarray]:
    """
    The LP ``t* = min_{a in box} max_i (n_i a - b_i)``, the least largest normalised violation, in the
    variables (a, t): ``min t  s.t.  n a - t <= b,  low <= a <= high``.

    :param rows: the problem (infeasible: t* > 0)
    :return: t* and a box point attaining it; if daqp fails, the box-clipped mu and its largest violation
    """
    (k, d), f = rows.n.shape, np.zeros(len(rows.mu) + 1)
    f[d] = 1.0
    n = np.concatenate([rows.n, -np.ones((k, 1))], axis=1)
    upper = np.concatenate([rows.high, [np.inf], rows.b])
    lower = np.concatenate([rows.low, [-np.inf], _no_lower(k)])
    result = _daqp(np.zeros((d + 1, d + 1)), f, n, upper, lower, rows.tol)
    point = np.clip(rows.mu if result is None else result[0][:d], rows.low, rows.high)
    return float((rows.n @ point - rows.b).max()), point


def _daqp(
    hessian: np.ndarray, f: np.ndarray, n: np.ndarray, upper: np.ndarray, lower: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """
    One call of ``daqp.solve``: ``min ½ xᵀHx + fᵀx  s.t.  lower <= (x, n x) <= upper`` (the first entries of the
    bounds are simple bounds on x); a zero curvature is treated by daqp's proximal-point iterations.

    :return: the solution and the duals of all bounds (simple bounds first; > 0 at an upper bound), or None
        when daqp reports no optimum (primal infeasible, or its iteration cap)
    """
    x, _, flag, info = daqp.solve(hessian, f, n, upper, lower, primal_tol=tol, iter_limit=_ITER_LIMIT)
    return (x, info["lam"]) if flag == _OPTIMAL else None


def _soft_point(rows: _Rows, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """
    The L1-penalised QP ``min ½‖a - mu‖² + weight Σ_i s_i  s.t.  n a - s <= b,  s >= 0,  low <= a <= high``,
    always feasible.

    :param rows: the problem
    :param weight: the price of one unit of normalised violation
    :return: the minimiser and the duals of the rows (K,), at most ``weight``
    """
    (k, d), no_slack = rows.n.shape, np.zeros(len(rows.b))
    hessian = np.zeros((d + k, d + k))
    hessian[:d, :d] = np.eye(d)
    f = np.concatenate([-rows.mu, np.full(k, weight)])
    n = np.concatenate([rows.n, -np.eye(k)], axis=1)
    upper = np.concatenate([rows.high, np.full(k, np.inf), rows.b])
    lower = np.concatenate([rows.low, no_slack, _no_lower(k)])
    result = _daqp(hessian, f, n, upper, lower, rows.tol)
    if result is None:  # not expected: the problem is feasible by construction
        return np.clip(rows.mu, rows.low, rows.high), no_slack
    return result[0][:d], result[1][d + k :]


def _relaxed_point(rows: _Rows, soft_weight: float | None) -> tuple[np.ndarray, np.ndarray, bool]:
    """
    The answer when the rows and the box have no common point: with ``soft_weight``, the L1-penalised QP of
    :func:`_soft_point`; else the box point nearest to mu among the minimisers of the largest normalised
    violation: two daqp calls, the LP of :func:`_least_violation` and the QP with every row relaxed by its
    optimum t*.

    :param rows: the problem
    :param soft_weight: the weight of the L1 penalty, or None
    :return: the action (d,), the duals of the unit rows (K,), whether no point satisfies every row
    """
    if soft_weight is not None:
        return (*_soft_point(rows, soft_weight), True)
    t_star, point = _least_violation(rows)
    relaxed = rows.nearest(relax=max(t_star, 0.0))
    if relaxed is None:  # rounding: t* meets daqp's tolerance in the LP, not in the QP
        relaxed = rows.nearest(relax=max(t_star, 0.0) + rows.tol)
    if relaxed is None:
        return point, np.zeros(len(rows.n)), True
    return relaxed[0], relaxed[1], t_star > rows.tol


def _row_extremes(c: np.ndarray, g: np.ndarray) -> tuple[float, float, float]:
    """
    :param c: one sample's constraint values (K,), finite
    :param g: its gradients (K, d)
    :return: the least and the largest ``g_iᵀg_i``, and ``max_i |c_i|`` (on Python floats up to ``_LIST_ROWS`` rows,
        cheaper than numpy's reductions there)
    """
    sq_norm = _vecdot(g, g)
    if len(c) <= _LIST_ROWS:
        sq_norms, cs = sorted(sq_norm.tolist()), sorted(c.tolist())  # both extremes: cheaper than min() and max()
        return sq_norms[0], sq_norms[-1], max(cs[-1], -cs[0])
    return float(sq_norm.min()), float(sq_norm.max()), float(np.abs(c).max())


def _nonnegative(duals: np.ndarray) -> np.ndarray:
    """:return: the duals, the negative ones (rounding) set to 0, in place (tested on Python floats when few)"""
    if len(duals) > _SMALL or min(duals.tolist(), default=0.0) < 0.0:
        np.maximum(duals, 0.0, out=duals)
    return duals


def _correct_sample(
    mu: np.ndarray,
    c: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    eps: float,
    tol: float,
    soft_weight: float | None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """
    The exact QP of one sample: one daqp call on the rows as they are (daqp scales them to unit norm itself);
    when it has no solution, or some row cannot act, the unit rows of :func:`_unit_rows` and
    :func:`_relaxed_point`.

    :param mu: the action (d,)
    :param c: the constraint values (K,)
    :param g: the gradients (K, d)
    :param values: ``c + g mu`` (K,)
    :param low: the lower bound (d,), -inf where unbounded
    :param high: the upper bound (d,), +inf where unbounded
    :param eps: the degeneracy threshold on ``g_iᵀg_i``
    :param tol: the relative feasibility tolerance
    :param soft_weight: the weight of the L1 penalty of the infeasible case, or None
    :return: the action (d,), the multipliers (K,), whether the problem is infeasible
    """
    least, most, c_max = _row_extremes(c, g)
    if least > eps:
        # tol · s with a lower bound of s (see qp_correction): max_i |c_i| / ‖g_i‖ >= ‖c‖_∞ / max_i ‖g_i‖
        mus = sorted(mu.tolist())
        scale = 1.0 + max(mus[-1], -mus[0], c_max / math.sqrt(most))
        solved = _nearest(mu, g, -c, low, high, tol * scale)
        if solved is not None:
            return solved[0], _nonnegative(solved[1]), False
        rows = _unit_rows(mu, c, g, values, low, high, eps, tol)
        x, duals, infeasible = _relaxed_point(rows, soft_weight)
    else:
        rows = _unit_rows(mu, c, g, values, low, high, eps, tol)
        solved = rows.nearest()
        x, duals, infeasible = (*solved, False) if solved is not None else _relaxed_point(rows, soft_weight)
    return x, np.maximum(duals, 0.0) * rows.inv_norm, infeasible or rows.lost


def solve_each(
    mu: np.ndarray,
    c: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    index: list[int],
    eps: float = EPS,
    tol: float = TOL,
    soft_weight: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The exact QP of :func:`qp_correction` for the samples ``index`` of a checked batch, one after the other on
    daqp: the one loop over the samples that need a solver.

    :param mu: the actions (B, d), float64, finite
    :param c: the constraint values (B, K), K >= 1
    :param g: the gradients (B, K, d)
    :param values: ``c + g mu`` (B, K), finite
    :param low: the lower bound (d,) or (B, d), -inf where unbounded
    :param high: the upper bound (d,) or (B, d), +inf where unbounded
    :param index: the samples to solve
    :param eps: the degeneracy threshold on ``g_iᵀg_i``
    :param tol: the relative feasibility tolerance
    :param soft_weight: the L1 weight of the infeasible case, or None for the least largest violation
    :return: their actions (n, d), not yet clipped (see :func:`final_check`), multipliers (n, K) and infeasibility
        flags (n,)
    """
    (_, d), k, n = mu.shape, c.shape[1], len(index)
    action, multipliers, infeasible = np.empty((n, d)), np.empty((n, k)), np.empty(n, dtype=bool)
    for j, i in enumerate(index):
        lo, hi = (low if low.ndim == 1 else low[i]), (high if high.ndim == 1 else high[i])
        action[j], multipliers[j], infeasible[j] = _correct_sample(mu[i], c[i], g[i], values[i], lo, hi, eps, tol, soft_weight)
    return action, multipliers, infeasible


def _qp_single(
    mu: np.ndarray,
    c: np.ndarray,
    g: np.ndarray,
    low: np.ndarray | None,
    high: np.ndarray | None,
    eps: float,
    tol: float,
    soft_weight: float | None,
) -> Correction:
    """
    :func:`qp_correction` of one sample checked by :func:`_is_single`: the same steps, without the batch, the tests of
    the values and the box on Python floats (cheaper than numpy's reductions on tiny arrays).
    """
    values = np.dot(g, mu)
    values += c
    vs = values.tolist()
    finite = math.isfinite(sum(vs))
    if not finite:
        _check_values(mu, c, g, values)  # raises, unless only the sum overflowed
    lows, highs = _bound_lists(low, high, len(mu))
    mus = mu.tolist()
    if finite and max(vs) <= 0.0 and all(map(le, lows, mus)) and all(map(le, mus, highs)):
        return Correction(mu.copy(), np.zeros(len(c)), np.array(False))
    low_, high_ = _box(low, high, len(mu))
    action, multipliers, infeasible = _correct_sample(mu, c, g, values, low_, high_, eps, tol, soft_weight)
    return Correction(_final_check_one(action, multipliers, low_, high_, lows, highs), multipliers, np.array(infeasible))


def solve_sample(
    mu: np.ndarray,
    c: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    eps: float = EPS,
    tol: float = TOL,
    soft_weight: float | None = None,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """
    The exact QP of one checked sample that needs a correction, on daqp, with the final check: :func:`solve_each`
    for one sample, without the batch (the layer's few corrections of a step).

    :param mu: the action (d,), float64, finite
    :param c: the constraint values (K,)
    :param g: the gradients (K, d)
    :param values: ``c + g mu`` (K,), finite
    :param low: the lower bound (d,), -inf where unbounded
    :param high: the upper bound (d,), +inf where unbounded
    :param eps: the degeneracy threshold on ``g_iᵀg_i``
    :param tol: the relative feasibility tolerance
    :param soft_weight: the L1 weight of the infeasible case, or None for the least largest violation
    :return: the action (d,), finite and inside the box, the multipliers (K,) and whether the problem is infeasible
    :raises ValueError: a NaN or inf in the answer (float64 overflow of extreme inputs)
    """
    action, multipliers, infeasible = _correct_sample(mu, c, g, values, low, high, eps, tol, soft_weight)
    return _final_check_one(action, multipliers, low, high, low.tolist(), high.tolist()), multipliers, infeasible


def _final_check_one(
    action: np.ndarray, multipliers: np.ndarray, low: np.ndarray, high: np.ndarray, lows: list[float], highs: list[float]
) -> np.ndarray:
    """:func:`final_check` of one sample (d,), tested on Python floats, clipped only where daqp left the box"""
    executed = action.tolist()
    if not (math.isfinite(sum(executed)) and math.isfinite(sum(multipliers.tolist()))):
        final_check(action, low, high, multipliers)  # raises, unless only a sum overflowed
    elif not (all(map(le, lows, executed)) and all(map(le, executed, highs))):
        np.maximum(action, low, out=action)  # daqp meets the bounds to its tolerance only
        np.minimum(action, high, out=action)
    return action


def _bound_lists(low: np.ndarray | None, high: np.ndarray | None, d: int) -> tuple[list[float], list[float]]:
    """
    :return: the checked bounds of one sample as Python floats, -inf / +inf where None (see :func:`_check_bounds`)
    """
    lists = _small_box_lists(low, high)
    if lists is not None:
        return lists
    _check_bounds(low, high)
    return ([-math.inf] * d if low is None else low.tolist()), ([math.inf] * d if high is None else high.tolist())


def qp_correction(
    action: ArrayLike,
    c: ArrayLike,
    g: ArrayLike,
    low: ArrayLike | None = None,
    high: ArrayLike | None = None,
    eps: float = EPS,
    tol: float = TOL,
    soft_weight: float | None = None,
) -> Correction:
    """
    The exact safety-layer correction: the QP that Eq. (8)-(9) of Dalal et al. 2018 solve for one active
    constraint, solved for any number of active constraints and with the action box.

    ``a* = argmin_a ½‖a - mu‖²  s.t.  c_i + g_iᵀa <= 0 ∀i  and  low <= a <= high``, solved by daqp (a dual
    active-set solver) on the unit rows ``g_i / ‖g_i‖``; the multipliers are its duals. A sample whose mu
    satisfies every constraint and lies in the box is returned unchanged without a solver call. A constraint
    with ``g_iᵀg_i <= eps`` cannot be corrected and is left out (λ_i = 0). Feasible means
    ``c_i + g_iᵀa <= tol · s · ‖g_i‖`` with ``s = 1 + max(‖mu‖_∞, max_i |c_i| / ‖g_i‖)``.
    The result always lies inside the box; ``low`` / ``high`` may hold -inf / +inf (unbounded). Time and
    memory per sample are polynomial in K and d (each daqp call is capped at ``_ITER_LIMIT`` iterations).

    When the constraints and the box have no common point, ``infeasible`` is True and the result is the box
    point nearest to mu among the minimisers of the largest normalised violation
    ``max_i (c_i + g_iᵀa) / ‖g_i‖`` (an LP, then the QP with every constraint relaxed by its optimum t*);
    ``multipliers`` are then those of the relaxed QP. With ``soft_weight`` the infeasible case is instead the
    L1-penalised QP ``min ½‖a - mu‖² + soft_weight Σ_i max(0, (c_i + g_iᵀa) / ‖g_i‖)`` over the box (a trade of
    distance against total violation; its multipliers are at most ``soft_weight / ‖g_i‖``); feasible problems are
    solved exactly either way. ``infeasible`` is also True when a constraint with
    ``g_iᵀg_i <= eps`` is violated (``c_i + g_iᵀmu > 0``); the other constraints are then still solved for.
    Not differentiable.

    >>> import numpy as np
    >>> mu, g = np.array([1.0, 1.0]), np.eye(2)  # a_0 <= 0.5 and a_1 <= 0.25, both crossed
    >>> qp_correction(mu, np.array([-0.5, -0.25]), g, low=-np.ones(2), high=np.ones(2)).action
    array([0.5 , 0.25])

    :param action: the policy's action mu, shape (..., d), numpy array or torch tensor
    :param c: the constraint values c_i(s), shape (..., K), ``<= 0`` is safe
    :param g: the constraint gradients g_i(s), shape (..., K, d)
    :param low: the lower action bound, broadcastable to (..., d), or None
    :param high: the upper action bound, broadcastable to (..., d), or None
    :param eps: the degeneracy threshold on ``g_iᵀg_i``
    :param tol: the relative feasibility tolerance
    :param soft_weight: None (the least largest violation) or the weight (> 0) of the L1 penalty of the
        infeasible case
    :return: the correction; ``action = mu - Σ_i λ_i g_i`` up to the box terms, λ >= 0, λ_i = 0 if inactive
    """
    _check_settings(eps, tol, soft_weight)
    if _is_single(action, c, g, low, high):
        return _qp_single(action, c, g, low, high, eps, tol, soft_weight)  # type: ignore[arg-type]  # checked
    batch = _flatten(action, c, g, low, high)
    (size, d), k = batch.mu.shape, batch.c.shape[1]
    low_, high_ = _box(batch.low, batch.high, d)
    out, multipliers, infeasible = batch.mu.copy(), np.zeros((size, k)), np.zeros(size, dtype=bool)
    if k == 0:
        return _wrap(action, batch, final_check(out, batch.low, batch.high), multipliers, infeasible)
    todo = needs_correction(batch.values, batch.mu, low_, high_)
    if todo:
        solved, multipliers[todo], infeasible[todo] = solve_each(
            batch.mu, batch.c, batch.g, batch.values, low_, high_, todo, eps, tol, soft_weight
        )
        out[todo] = final_check(solved, _rows_of(batch.low, todo), _rows_of(batch.high, todo), multipliers[todo])
    return _wrap(action, batch, out, multipliers, infeasible)


def _rows_of(bound: np.ndarray | None, index: list[int]) -> np.ndarray | None:
    """:return: the bound of the samples ``index``: itself when the batch shares it (d,), else its rows"""
    return bound if bound is None or bound.ndim == 1 else bound[index]
