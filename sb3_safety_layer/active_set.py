"""
The exact correction of a whole batch in array operations, with each sample's active set: what the differentiable
layer (:mod:`sb3_safety_layer.last_layer`) needs for its gradient, and what makes a batch cheap.

For ``a* = argmin ½‖a - mu‖²  s.t.  offset_i + g_iᵀa <= 0,  low <= a <= high`` the KKT conditions are necessary
and sufficient (a strictly convex QP), so a guessed active set whose point meets them gives the exact optimum. Of the
samples that need a correction, the whole batch first tries the closed form of one active row with the box
(:func:`one_row`, the common case: it settles every sample whose answer has one active row, 84 % of the corrections
of uniform random proposals on Ball-3D, 100 % on Corridor, 74 % on Arena, and >= 99.9 % of saturated ones on Corridor
and Arena: ``benchmarks/closed_form_rows.py``); when many are left, a batched active-set search
(:func:`_working_sets`) follows; the rest go to daqp one by one
(:func:`~sb3_safety_layer.projection.solve_each`), whose multipliers give their active set.
"""

from __future__ import annotations

import math
from functools import lru_cache
from operator import le, mul
from typing import NamedTuple

import numpy as np

from sb3_safety_layer.projection import (
    EPS,
    all_finite,
    dalal_flat,
    final_check,
    needs_correction,
    solve_each,
    solve_sample,
    squared_norms,
)

# Working-set changes per sample before daqp takes over (each adds or drops one row).
_MAX_CHANGES = 12
# A working set is accepted when its KKT conditions hold to this (relative) tolerance.
_KKT_TOL = 1e-9
# Rows with g_iᵀg_i at most this cannot act (qp_correction's default eps): samples that violate one go to daqp.
_EPS = EPS
# With few_to_daqp, the closed form of one active row runs for at least this many samples, the search for at least this
# many of those it leaves (below, their numpy calls cost more than daqp's solves: docs/safety_layer.md, "The runtime
# layer").
_CLOSED_MIN, _SEARCH_MIN = 3, 8
# The layer's own steps (solve_one, correct_in_place below _ONE_BY_ONE): a sample with at most this many entries in g
# takes the closed form on Python floats first (:func:`one_row_sample`, cheaper than daqp's call there).
_SMALL_ROWS = 48
# Below this many samples, the layer's VecEnv step takes that closed form one sample at a time (fewer numpy calls than
# one_row's for the batch), daqp for the samples it leaves (the search needs _SEARCH_MIN).
_ONE_BY_ONE = 6
_NOT_FINITE = (
    "the linearised constraints are not finite (NaN or inf in the offsets or gradients: check the observations, "
    "the constraint values and the safety-signal model)"
)


class ActiveSet(NamedTuple):
    """
    The solution of a batch and where it lies.

    :param action: the corrected actions (B, d)
    :param rows: the active rows (B, R), bool: the multiplier of the row is positive
    :param fixed: the components held at a bound of the box (B, d), bool
    :param infeasible: no point satisfies every row and the box (B,), bool
    :param daqp_calls: how many samples went to daqp
    :param corrected: the samples that needed a correction (the others are returned unchanged)
    :param values: ``offset + g a`` of every row at the returned actions (B, R)
    """

    action: np.ndarray
    rows: np.ndarray
    fixed: np.ndarray
    infeasible: np.ndarray
    daqp_calls: int
    corrected: list[int]
    values: np.ndarray


@lru_cache(maxsize=64)
def _false(shape: tuple[int, ...]) -> np.ndarray:
    """:return: a read-only array of False (cached: the flags of a batch that needed no correction)"""
    flags = np.zeros(shape, dtype=bool)
    flags.flags.writeable = False
    return flags


def with_box(offset: np.ndarray, g: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    :return: the rows followed by the box as 2d more rows, ``a_j - high_j <= 0`` then ``low_j - a_j <= 0``:
        offsets (B, R + 2d) and gradients (B, R + 2d, d)
    """
    size, d = len(g), g.shape[2]
    eye = np.broadcast_to(np.eye(d), (size, d, d))
    box_offset = np.broadcast_to(np.concatenate([-high, low]), (size, 2 * d))
    return np.concatenate([offset, box_offset], axis=1), np.concatenate([g, eye, -eye], axis=1)


def packed_rows(g: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Each sample's chosen rows, packed to the front of a batch of small matrices.

    :param g: the gradients of all rows (B, R, d)
    :param rows: the chosen rows (B, R), bool
    :return: their indices (B, m), which of the m are chosen (B, m), their gradients, zero where not chosen (B, m, d),
        and their Gram matrices with 1 on the diagonal where not chosen, so that each is invertible (B, m, m)
    """
    width = max(int(rows.sum(axis=1).max(initial=0)), 1)
    index = np.argsort(~rows, axis=1, kind="stable")[:, :width]
    chosen = np.take_along_axis(rows, index, axis=1)
    gp = np.take_along_axis(g, index[:, :, None], axis=1) * chosen[:, :, None]
    gram = gp @ gp.transpose(0, 2, 1)
    gram[:, np.arange(width), np.arange(width)] += np.where(chosen, 0.0, 1.0)
    return index, chosen, gp, gram


def equality_point(mu: np.ndarray, offset: np.ndarray, g: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    The minimiser of ``½‖a - mu‖²`` on ``offset_i + g_iᵀa = 0`` for the chosen rows, for every sample at once.

    :param mu: the proposed actions (B, d)
    :param offset: the offsets (B, R)
    :param g: the gradients (B, R, d)
    :param rows: the chosen rows (B, R), bool, linearly independent
    :return: the points (B, d) and the multipliers of all rows (B, R), zero off the chosen rows
    """
    index, chosen, gp, gram = packed_rows(g, rows)
    rhs = chosen * ((gp @ mu[:, :, None])[:, :, 0] + np.take_along_axis(offset, index, axis=1))
    try:
        lam = np.linalg.solve(gram, rhs[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:  # dependent rows in some sample: least squares for all
        lam = (np.linalg.pinv(gram) @ rhs[:, :, None])[:, :, 0]
    point = mu - (gp.transpose(0, 2, 1) @ lam[:, :, None])[:, :, 0]
    multipliers = np.zeros(rows.shape)
    np.put_along_axis(multipliers, index, lam * chosen, axis=1)
    return point, multipliers


def inverse_norms(g: np.ndarray) -> np.ndarray:
    """:return: ``1 / ‖g_i‖`` of every row (B, R), 0 for the rows that cannot act (``g_iᵀg_i <= eps``)"""
    sq_norm = squared_norms(g)
    inv_norm = 1.0 / np.sqrt(np.maximum(sq_norm, _EPS))
    inv_norm[sq_norm <= _EPS] = 0.0
    return inv_norm


def _tolerance(mu: np.ndarray, offset: np.ndarray, inv_norm: np.ndarray) -> np.ndarray:
    """:return: each sample's absolute KKT tolerance (B, 1): ``_KKT_TOL`` relative to its actions and unit offsets"""
    return _KKT_TOL * (1.0 + np.abs(mu).max(axis=1) + np.abs(offset * inv_norm).max(axis=1))[:, None]


def one_row(
    mu: np.ndarray, offset: np.ndarray, g: np.ndarray, values: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    The corrections a closed form answers exactly, for a whole batch at once: one active row, with the box. The row
    is the one the proposal crosses by the largest distance ``v_i / ‖g_i‖``, its multiplier ``λ = v_i / g_iᵀg_i`` as in
    Eq. (8)-(9) of Dalal et al. 2018 (whose row, the largest λ, is the same where the norms are equal; where they differ,
    as along a horizon, only the farthest can be an answer's one active row: the answer lies at least as far as every
    crossed half-space); the components it pushes past the box are held at their bounds and λ is recomputed on the
    others (no row crossed: λ = 0, the box alone). An answer is kept where the KKT conditions hold, where it is the
    exact QP's optimum; the others are left to a solver.

    >>> import numpy as np
    >>> mu, g = np.array([[2.0, 0.5], [1.0, 1.0]]), np.array([[[1.0, 1.0]], [[1.0, 1.0]]])  # a_0 + a_1 <= 1
    >>> action, rows, fixed, settled = one_row(mu, -np.ones((2, 1)), g, np.array([[1.5], [1.0]]), -np.ones(2), np.ones(2))
    >>> action  # the first pushed past a_0 = 1: held there, the row met by a_1 alone
    array([[1. , 0. ],
           [0.5, 0.5]])
    >>> fixed.tolist(), settled.tolist()
    ([[True, False], [False, False]], [True, True])

    :param mu: the proposed actions (n, d), finite, float64
    :param offset: ``c + h + margin`` of every row (n, R)
    :param g: the rows' gradients (n, R, d)
    :param values: ``offset + g mu`` (n, R)
    :param low: the lower bound of the box (d,)
    :param high: the upper bound (d,)
    :return: the actions (n, d), the active row (n, R), the components held at a bound (n, d), all bool, and which
        samples the closed form settled (n,)
    """
    inv_norm = inverse_norms(g)
    distance = np.maximum(values, 0.0) * inv_norm
    picked = np.arange(len(mu)), distance.argmax(axis=1)
    row, lam = g[picked], distance[picked] * inv_norm[picked]
    action, tol = mu - lam[:, None] * row, _tolerance(mu, offset, inv_norm)
    held = (action < low) | (action > high)  # none held: inside the box, the KKT conditions are the rows'
    box_ok: np.ndarray | bool = True
    if held.any():
        action, lam, held, box_ok = _held_at_bounds(mu, values[picked], row, action, held, low, high, tol)
    settled = ((offset + (g @ action[:, :, None])[:, :, 0]) * inv_norm <= tol).all(axis=1) & box_ok
    if not inv_norm.all():
        settled &= ~((inv_norm == 0) & (values > 0)).any(axis=1)  # a row that cannot act is crossed: the solver's answer
    rows = np.zeros(values.shape, dtype=bool)
    rows[picked] = lam > 0
    return action, rows, held, settled


def one_row_sample(
    mu: list[float], offset: list[float], g: list[list[float]], values: list[float], low: list[float], high: list[float]
) -> tuple[list[float], int, list[float]] | None:
    """
    :func:`one_row` for one small sample on Python floats: the row crossed by the largest distance ``v_i / ‖g_i‖``,
    the point ``mu - λ g_i`` (``λ = v_i / g_iᵀg_i``; the components it pushes past the box held at their bounds,
    :func:`_held_at_bounds_sample`), kept if it meets the KKT conditions (the same tolerance), where it is the exact
    QP's optimum.

    >>> one_row_sample([1.0, 1.0], [-1.0], [[1.0, 1.0]], [1.0], [-1.0, -1.0], [1.0, 1.0])  # a_0 + a_1 <= 1
    ([0.5, 0.5], 0, [0.0])

    :param mu: the proposed action (d,)
    :param offset: ``c + h + margin`` of every row (R,)
    :param g: the rows' gradients (R, d)
    :param values: ``offset + g mu`` (R,)
    :param low: the lower bound of the box (d,)
    :param high: the upper bound (d,)
    :return: the action, its active row and the rows' values ``offset + g a`` there, or None where the closed form does
        not settle the sample (another row crossed, a crossed row that cannot act, the box's conditions not met): a
        solver's case
    """
    best, lam, farthest = -1, 0.0, 0.0
    for i, value in enumerate(values):
        if value > 0.0:  # a crossed row: its squared distance (the others' norms matter only to the tolerance, below)
            sq_norm = sum(map(mul, g[i], g[i]))
            if sq_norm <= _EPS:
                return None
            if value * value / sq_norm > farthest:
                best, lam, farthest = i, value / sq_norm, value * value / sq_norm
    if best < 0:
        return None
    action = [m - lam * x for m, x in zip(mu, g[best], strict=True)]
    if not (all(map(le, low, action)) and all(map(le, action, high))):
        held = _held_at_bounds_sample(mu, values[best], g[best], action, low, high)
        if held is None:
            return None
        action = held
    after = [o + sum(map(mul, row, action)) for o, row in zip(offset, g, strict=True)]
    if max(after) > 0.0 and not _meets_kkt(mu, offset, g, after):  # at or below 0 everywhere: met at any tolerance
        return None
    return action, best, after


def _held_at_bounds_sample(
    mu: list[float], value: float, row: list[float], action: list[float], low: list[float], high: list[float]
) -> list[float] | None:
    """
    :func:`_held_at_bounds` for one sample on Python floats: the components that ``mu - λ g`` pushed past the box held
    at their bounds, λ recomputed on the others, kept if the free ones stay inside the box and the held ones'
    multipliers are >= 0 (to ``_KKT_TOL · (1 + ‖mu‖_∞)``, the least of :func:`one_row`'s tolerances) and the row still
    acts (λ > 0).

    :param mu: the proposed action (d,)
    :param value: the row's value at mu
    :param row: its gradient (d,)
    :param action: ``mu - λ g`` (d,), outside the box
    :param low: the lower bound of the box (d,)
    :param high: the upper bound (d,)
    :return: the action, or None where this does not settle the sample
    """
    bound = [min(max(a, lo), hi) for a, lo, hi in zip(action, low, high, strict=True)]
    held = [b != a for a, b in zip(action, bound, strict=True)]
    excess = value + sum(x * (b - m) for x, b, m, h in zip(row, bound, mu, held, strict=True) if h)
    free_norm = sum(x * x for x, h in zip(row, held, strict=True) if not h)
    if excess <= 0.0 or free_norm <= _EPS:
        return None  # the box alone, or no component left to act: the solver's case
    lam = excess / free_norm
    ordered = sorted(mu)  # both extremes: cheaper than min() and max() on Python floats
    tol = _KKT_TOL * (1.0 + max(ordered[-1], -ordered[0]))
    out = []
    for m, x, b, h, lo, hi in zip(mu, row, bound, held, low, high, strict=True):
        if h:  # its multiplier, (m - b - λ x) towards the bound it is held at, must be >= 0
            if (m - b - lam * x) * (1.0 if b >= hi else -1.0) < -tol:
                return None
            out.append(b)
        else:
            a = m - lam * x
            if a < lo - tol or a > hi + tol:
                return None
            out.append(min(max(a, lo), hi))
    return out


def _meets_kkt(mu: list[float], offset: list[float], g: list[list[float]], after: list[float]) -> bool:
    """
    :func:`one_row_sample`'s test of the rows at its point, on Python floats: every ``(offset_i + g_iᵀa) / ‖g_i‖`` within
    :func:`one_row`'s tolerance ``_KKT_TOL · (1 + ‖mu‖_∞ + max_i |offset_i| / ‖g_i‖)`` (rows that cannot act: 0). Its
    lower bound without the offsets comes first: it settles the usual case, the active row's rounding, from the norms
    of the rows above 0 alone.

    :param mu: the proposed action (d,)
    :param offset: the rows' offsets (R,)
    :param g: their gradients (R, d)
    :param after: their values at the point (R,)
    :return: whether the point meets the rows to the tolerance
    """
    ordered = sorted(mu)  # both extremes: cheaper than min() and max() on Python floats
    size = max(ordered[-1], -ordered[0])
    least = _KKT_TOL * (1.0 + size)
    if all(value * _inv_norm(row) <= least for value, row in zip(after, g, strict=True) if value > 0.0):
        return True
    inv_norms = [_inv_norm(row) for row in g]
    tol = _KKT_TOL * (1.0 + size + max(abs(o) * inv_norm for o, inv_norm in zip(offset, inv_norms, strict=True)))
    return all(value * inv_norm <= tol for value, inv_norm in zip(after, inv_norms, strict=True))


def _inv_norm(row: list[float]) -> float:
    """:return: ``1 / ‖g_i‖``, 0 for a row that cannot act (``g_iᵀg_i <= eps``)"""
    sq_norm = sum(map(mul, row, row))
    return 0.0 if sq_norm <= _EPS else 1.0 / math.sqrt(sq_norm)


def _held_at_bounds(
    mu: np.ndarray,
    value: np.ndarray,
    row: np.ndarray,
    action: np.ndarray,
    held: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    tol: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    One active row with the box: the components that ``mu - λ g`` pushes past the box held at their bounds, λ
    recomputed so that the row holds with the others, ``λ = (v + g_heldᵀ(bound - mu)) / ‖g_free‖²``.

    :param mu: the proposed actions (n, d)
    :param value: the row's value at mu (n,)
    :param row: its gradient (n, d)
    :param action: ``mu - λ g`` (n, d)
    :param held: the components outside the box (n, d)
    :param low: the lower bound (d,)
    :param high: the upper bound (d,)
    :param tol: the KKT tolerance (n, 1)
    :return: the actions, λ, the components held with a positive multiplier, and whether the box's KKT conditions
        hold (the free components inside the box, the held ones' multipliers >= 0)
    """
    bound = np.clip(action, low, high)
    excess = value + (row * np.where(held, bound - mu, 0.0)).sum(axis=1)  # the row's value with the held part fixed
    free_norm = (row * row * ~held).sum(axis=1)
    lam = np.where((excess > 0) & (free_norm > _EPS), excess / np.where(free_norm > _EPS, free_norm, 1.0), 0.0)
    action = np.where(held, bound, mu - lam[:, None] * row)
    multiplier = (mu - action - lam[:, None] * row) * np.where(action >= high, 1.0, -1.0)  # the box's, where held
    box_ok = ((action >= low - tol) & (action <= high + tol) & ((multiplier >= -tol) | ~held)).all(axis=1)
    return action, lam, held & (multiplier > 0), box_ok


def _working_sets(mu: np.ndarray, offset: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    A batched active-set search on the rows (box included): from no row, each step drops the row of most negative
    multiplier or else adds the row of largest normalised violation, until the KKT conditions hold.

    :return: the points (B, d), the multipliers (B, R), and which samples reached the KKT conditions (B,)
    """
    size = len(mu)
    inv_norm = inverse_norms(g)
    tol = _tolerance(mu, offset, inv_norm)
    rows = np.zeros(offset.shape, dtype=bool)
    point, multipliers = mu.copy(), np.zeros(offset.shape)
    done = np.zeros(size, dtype=bool)
    active = np.arange(size)
    for _ in range(_MAX_CHANGES + 1):
        violation = (offset[active] + (g[active] @ point[active][:, :, None])[:, :, 0]) * inv_norm[active]
        negative = multipliers[active] < -tol[active]
        ok = ~(violation > tol[active]).any(axis=1) & ~negative.any(axis=1)
        done[active[ok]] = True
        active, violation, negative = active[~ok], violation[~ok], negative[~ok]
        if not active.size:
            break
        drop = negative.any(axis=1)
        which = np.where(drop, np.where(negative, multipliers[active], 0.0).argmin(axis=1), violation.argmax(axis=1))
        rows[active, which] = ~drop
        point[active], multipliers[active] = equality_point(mu[active], offset[active], g[active], rows[active])
    return point, multipliers, done


def _search(
    mu: np.ndarray, offset: np.ndarray, g: np.ndarray, values: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    :func:`_working_sets` on the rows and the box, for a batch of samples that all need a correction.

    :return: the actions (n, d), the active rows (n, R), the components held at a bound (n, d), and which samples
        reached the KKT conditions (n,)
    """
    r, d = offset.shape[1], mu.shape[1]
    point, multipliers, done = _working_sets(mu, *with_box(offset, g, low, high))
    done &= ~((inverse_norms(g) == 0) & (values > 0)).any(axis=1)  # a row that cannot act: the solver's answer
    fixed = (multipliers[:, r : r + d] > 0) | (multipliers[:, r + d :] > 0)
    return point, multipliers[:, :r] > 0, fixed, done


def _by_daqp(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    index: list[int],
    soft_weight: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:return: the actions of the samples ``index`` by daqp, their active rows, bounds reached and infeasibility flags"""
    action, multipliers, infeasible = solve_each(mu, offset, g, values, low, high, index, soft_weight=soft_weight)
    return action, multipliers > 0, (action <= low) | (action >= high), infeasible


def _correct(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    soft_weight: float | None,
    few_to_daqp: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """
    The exact QP for samples that all need a correction: the closed form of :func:`one_row` for the whole batch, the
    search of :func:`_working_sets` for what it leaves, and daqp for the rest, one by one.

    :param few_to_daqp: skip the closed form for fewer than ``_CLOSED_MIN`` samples and the search for fewer than
        ``_SEARCH_MIN`` (their numpy calls on a tiny batch cost more than daqp's solves; the points are the same)
    :return: their actions (not yet clipped), active rows, held components, infeasibility flags and daqp calls
    """
    n = len(mu)
    if few_to_daqp and n < _CLOSED_MIN:
        return (*_by_daqp(mu, offset, g, values, low, high, list(range(n)), soft_weight), n)
    action, rows = np.empty(mu.shape), np.zeros(values.shape, dtype=bool)
    fixed, infeasible = np.zeros(mu.shape, dtype=bool), np.zeros(n, dtype=bool)
    todo = np.arange(n)
    for stage, least in ((one_row, _CLOSED_MIN), (_search, _SEARCH_MIN)):
        if not len(todo) or (few_to_daqp and len(todo) < least):
            continue
        point, active, held, done = stage(mu[todo], offset[todo], g[todo], values[todo], low, high)
        solved = todo[done]
        action[solved], rows[solved], fixed[solved] = point[done], active[done], held[done]
        todo = todo[~done]
    if len(todo):
        action[todo], rows[todo], fixed[todo], infeasible[todo] = _by_daqp(
            mu, offset, g, values, low, high, todo.tolist(), soft_weight
        )
    return action, rows, fixed, infeasible, len(todo)


def solve_one(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    mode: str = "qp",
    soft_weight: float | None = None,
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """
    :func:`solve_needed` for one sample that needs a correction (the single-env layer's step): the closed form of
    :func:`one_row_sample` first where it applies, else the batch of one.

    >>> mu, g = np.array([1.0, 1.0]), np.array([[1.0, 1.0]])  # a_0 + a_1 <= 1
    >>> solve_one(mu, np.array([-1.0]), g, np.array([1.0]), -np.ones(2), np.ones(2))
    (array([0.5, 0.5]), array([0.]), 1, False)

    :param mu: the proposed action (d,), finite, float64
    :param offset: ``c + h + margin`` of every row (R,)
    :param g: the rows' gradients (R, d)
    :param values: ``offset + g mu`` (R,)
    :param low: the lower bound of the box (d,)
    :param high: the upper bound (d,)
    :param mode: ``"qp"`` or ``"dalal"``
    :param soft_weight: ``"qp"``: None, or the L1 weight of an infeasible sample
    :return: the action (d,), finite and inside the box, the rows' values there (R,), its number of active rows, and
        whether it is infeasible
    :raises ValueError: the rows are not finite
    """
    if mode == "qp":
        closed = _closed_form_one(mu, offset, g, values, low.tolist(), high.tolist()) if g.size <= _SMALL_ROWS else None
        if closed is not None:
            return np.array(closed[0]), np.array(closed[1]), 1, False
        return _by_daqp_one(mu, offset, g, values, low, high, soft_weight)
    action, rows, _, infeasible, _ = solve_needed(
        mu[None], offset[None], g[None], values[None], low, high, mode, soft_weight, True
    )
    after = g @ action[0]
    after += offset
    return action[0], after, rows[0].tolist().count(True), bool(infeasible[0])


def _closed_form_one(
    mu: np.ndarray, offset: np.ndarray, g: np.ndarray, values: np.ndarray, low: list[float], high: list[float]
) -> tuple[list[float], list[float], int, bool] | None:
    """
    :return: :func:`one_row_sample`'s answer in :func:`solve_one`'s form (the action and the rows' values as Python
        floats), or None (not settled, or rows not finite)
    """
    vs = values.tolist()
    if not math.isfinite(sum(vs)):
        return None
    found = one_row_sample(mu.tolist(), offset.tolist(), g.tolist(), vs, low, high)
    return None if found is None else (found[0], found[2], 1, False)


def _by_daqp_one(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    soft_weight: float | None,
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """
    :return: one sample's action by daqp (finite, inside the box), the rows' values there, its number of rows with a
        positive multiplier and its infeasibility flag
    :raises ValueError: the rows are not finite
    """
    if not all_finite(values):
        raise ValueError(_NOT_FINITE)
    action, multipliers, infeasible = solve_sample(mu, offset, g, values, low, high, soft_weight=soft_weight)
    after = g @ action
    after += offset
    return action, after, sum(m > 0.0 for m in multipliers.tolist()), bool(infeasible)


def correct_in_place(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    todo: list[int],
    low: np.ndarray,
    high: np.ndarray,
    executed: np.ndarray,
    mode: str = "qp",
    soft_weight: float | None = None,
) -> tuple[list[int], list[bool]]:
    """
    The correction of the samples ``todo`` of a batch, those that need one (the layer's VecEnv step, which has found
    them), written into the batch's arrays: fewer than ``_ONE_BY_ONE`` one by one as :func:`solve_one` (the closed
    form of one active row on Python floats, daqp for what it leaves; each row written as it comes), more by
    :func:`solve_needed`. The points are those of :func:`solve_batch`.

    :param mu: the proposed actions (B, d), finite, float64
    :param offset: ``c + h + margin`` of every row (B, R)
    :param g: the rows' gradients (B, R, d)
    :param values: ``offset + g mu`` (B, R); the rows of ``todo`` become the values at their corrected actions
    :param todo: the samples to correct (from :func:`~sb3_safety_layer.projection.needs_correction`)
    :param low: the lower bound of the box (d,)
    :param high: the upper bound (d,)
    :param executed: where the actions go (B, d): the rows of ``todo`` become their corrected actions, finite and
        inside the box; the other rows are left as they are
    :param mode: ``"qp"`` or ``"dalal"``
    :param soft_weight: ``"qp"``: None, or the L1 weight of infeasible samples
    :return: their numbers of active rows and their infeasibility flags
    :raises ValueError: the rows of a sample are not finite
    """
    if mode == "qp" and len(todo) < _ONE_BY_ONE and g[0].size <= _SMALL_ROWS:  # one by one, as solve_one
        lows, highs = low.tolist(), high.tolist()
        solved = [
            _closed_form_one(mu[i], offset[i], g[i], values[i], lows, highs)
            or _by_daqp_one(mu[i], offset[i], g[i], values[i], low, high, soft_weight)
            for i in todo
        ]
    elif mode == "qp" and len(todo) < _CLOSED_MIN:  # a handful of large samples: daqp, one by one
        solved = [_by_daqp_one(mu[i], offset[i], g[i], values[i], low, high, soft_weight) for i in todo]
    else:
        index = np.array(todo)
        sub = offset[index], g[index]
        action, rows, _, infeasible, _ = solve_needed(mu[index], *sub, values[index], low, high, mode, soft_weight, True)
        executed[index], values[index] = action, sub[0] + (sub[1] @ action[:, :, None])[:, :, 0]
        return rows.sum(axis=1).tolist(), infeasible.tolist()
    counts, flags = [], []
    for i, (action_i, after_i, count, flag) in zip(todo, solved, strict=True):
        executed[i], values[i] = action_i, after_i  # a row from a list: cheaper than an index array for a few
        counts.append(count)
        flags.append(flag)
    return counts, flags


def solve_batch(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    mode: str = "qp",
    soft_weight: float | None = None,
    few_to_daqp: bool = False,
) -> ActiveSet:
    """
    The safety layer's correction of a batch, with each sample's active set: one feasibility test for the batch, and
    a solve for the samples that need it.

    ``"qp"``: the exact ``argmin ½‖a - mu‖²  s.t.  offset + g a <= 0,  low <= a <= high`` (the same point as
    :func:`~sb3_safety_layer.projection.qp_correction`, including its answer on infeasible samples, with its
    ``soft_weight``); ``"dalal"``: the paper's closed form, Eq. (8)-(9) of Dalal et al. 2018, then clipped to the box.
    The inputs are trusted (checked where they entered); the result passes
    :func:`~sb3_safety_layer.projection.final_check`: finite and inside the box.

    >>> import numpy as np
    >>> mu, g = np.array([[1.0, 1.0]]), np.array([[[1.0, 0.0], [0.0, 1.0]]])  # two faces, both crossed
    >>> solve_batch(mu, np.array([[-0.5, -0.25]]), g, -np.ones(2), np.ones(2)).action
    array([[0.5 , 0.25]])

    :param mu: the proposed actions (B, d), finite, float64
    :param offset: ``c + h + margin`` of every row (B, R)
    :param g: the rows' gradients (B, R, d)
    :param low: the lower bound of the box (d,)
    :param high: the upper bound (d,)
    :param mode: ``"qp"`` or ``"dalal"``
    :param soft_weight: ``"qp"``: None, or the L1 weight of infeasible samples (see
        :func:`~sb3_safety_layer.projection.qp_correction`)
    :param few_to_daqp: ``"qp"``: send a handful of samples to daqp directly (fewer than ``_CLOSED_MIN`` needing a
        correction, fewer than ``_SEARCH_MIN`` left for the search), cheaper than numpy calls on a tiny batch; the
        runtime layer's choice. The points are the same either way
    :return: the actions (a new array), the active rows, the fixed components, the infeasibility flags (read-only
        when no sample needed a correction), the daqp calls, the corrected samples and the rows' values at the actions
    :raises ValueError: the rows of a sample that needs a correction are not finite
    """
    values = offset + (g @ mu[:, :, None])[:, :, 0]
    todo = needs_correction(values, mu, low, high)
    if not todo:
        return ActiveSet(mu.copy(), _false(values.shape), _false(mu.shape), _false((len(mu),)), 0, [], values)
    if len(todo) == len(mu):  # a single env's correcting step: no subset to take
        action, rows, fixed, infeasible, calls = solve_needed(mu, offset, g, values, low, high, mode, soft_weight, few_to_daqp)
        return ActiveSet(action, rows, fixed, infeasible, calls, todo, offset + (g @ action[:, :, None])[:, :, 0])
    index = np.array(todo)
    sub = mu[index], offset[index], g[index], values[index]
    part_action, *part, calls = solve_needed(*sub, low, high, mode, soft_weight, few_to_daqp)
    action, values = mu.copy(), values.copy()
    rows, fixed, infeasible = np.zeros(values.shape, dtype=bool), np.zeros(mu.shape, dtype=bool), np.zeros(len(mu), dtype=bool)
    action[index], rows[index], fixed[index], infeasible[index] = part_action, *part
    values[index] = sub[1] + (sub[2] @ part_action[:, :, None])[:, :, 0]
    return ActiveSet(action, rows, fixed, infeasible, calls, todo, values)


def solve_needed(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    values: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    mode: str,
    soft_weight: float | None,
    few_to_daqp: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """
    The correction of samples that all need one (see :func:`solve_batch`, which finds them; the layer's one-env step
    calls it directly): the one finiteness check of their rows first, the one final check of their actions last.

    :return: their actions (finite, inside the box), active rows, held components, infeasibility flags and daqp calls
    :raises ValueError: the rows are not finite
    """
    if not all_finite(values):
        raise ValueError(_NOT_FINITE)
    if mode == "dalal":
        action, multipliers, infeasible = dalal_flat(mu, g, values)
        rows, fixed, calls = multipliers > 0, (action < low) | (action > high), 0
    else:
        action, rows, fixed, infeasible, calls = _correct(mu, offset, g, values, low, high, soft_weight, few_to_daqp)
    return final_check(action, low, high), rows, fixed, infeasible, calls
