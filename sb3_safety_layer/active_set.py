"""
The exact correction of a whole batch in array operations, with each sample's active set: what the differentiable
layer (:mod:`sb3_safety_layer.last_layer`) needs for its gradient, and what makes a batch cheap.

For ``a* = argmin ½‖a - mu‖²  s.t.  offset_i + g_iᵀa <= 0,  low <= a <= high`` the KKT conditions are necessary
and sufficient (a strictly convex QP). Each sample's active set is *guessed* (no row, the row of largest normalised
violation, every violated row; each with the box components pushed past a bound held at it), the equality-
constrained problem of the guess is solved for the whole batch at once, and the KKT conditions are checked: where
they hold, the point is the exact optimum. The samples no guess solves go to daqp one by one
(:func:`~sb3_safety_layer.projection.qp_correction`), whose multipliers give their active set.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sb3_safety_layer.projection import dalal_correction, qp_correction

# Working-set changes per sample before daqp takes over (each adds or drops one row).
_MAX_CHANGES = 12
# A working set is accepted when its KKT conditions hold to this (relative) tolerance.
_KKT_TOL = 1e-9
# Rows with g_iᵀg_i at most this cannot act (qp_correction's default eps): samples that violate one go to daqp.
_EPS = 1e-8


class ActiveSet(NamedTuple):
    """
    The solution of a batch and where it lies.

    :param action: the corrected actions (B, d)
    :param rows: the active rows (B, R), bool: the multiplier of the row is positive
    :param fixed: the components held at a bound of the box (B, d), bool
    :param infeasible: no point satisfies every row and the box (B,), bool
    :param daqp_calls: how many samples went to daqp
    """

    action: np.ndarray
    rows: np.ndarray
    fixed: np.ndarray
    infeasible: np.ndarray
    daqp_calls: int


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
    sq_norm = (g * g).sum(axis=2)
    usable = sq_norm > _EPS
    return np.where(usable, 1.0 / np.sqrt(np.where(usable, sq_norm, 1.0)), 0.0)


def _working_sets(mu: np.ndarray, offset: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    A batched active-set search on the rows (box included): from no row, each step drops the row of most negative
    multiplier or else adds the row of largest normalised violation, until the KKT conditions hold.

    :return: the points (B, d), the multipliers (B, R), and which samples reached the KKT conditions (B,)
    """
    size = len(mu)
    inv_norm = inverse_norms(g)
    tol = _KKT_TOL * (1.0 + np.abs(mu).max(axis=1) + np.abs(offset * inv_norm).max(axis=1))[:, None]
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


def solve_batch(
    mu: np.ndarray,
    offset: np.ndarray,
    g: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    mode: str = "qp",
) -> ActiveSet:
    """
    The safety layer's correction of a batch, with each sample's active set.

    ``"qp"``: the exact ``argmin ½‖a - mu‖²  s.t.  offset + g a <= 0,  low <= a <= high`` (the same point as
    :func:`~sb3_safety_layer.projection.qp_correction`, including its answer on infeasible samples); ``"dalal"``: the
    paper's closed form, Eq. (8)-(9) of Dalal et al. 2018, then clipped to the box.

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
    :return: the actions, the active rows, the fixed components, the infeasibility flags and the daqp calls
    """
    if mode == "dalal":
        closed = dalal_correction(mu, offset, g)
        action = np.clip(np.asarray(closed.action), low, high)
        fixed = action != closed.action
        return ActiveSet(action, np.asarray(closed.multipliers) > 0, fixed, np.asarray(closed.infeasible), 0)
    r, d = offset.shape[1], mu.shape[1]
    action, rows = mu.copy(), np.zeros(offset.shape, dtype=bool)
    fixed, infeasible = np.zeros(mu.shape, dtype=bool), np.zeros(len(mu), dtype=bool)
    values = offset + (g @ mu[:, :, None])[:, :, 0]
    todo = np.flatnonzero((values > 0).any(axis=1) | (mu < low).any(axis=1) | (mu > high).any(axis=1))
    if todo.size:
        point, multipliers, done = _working_sets(mu[todo], *with_box(offset[todo], g[todo], low, high))
        done &= ~((inverse_norms(g[todo]) == 0) & (values[todo] > 0)).any(axis=1)  # a row that cannot act: daqp's answer
        solved = todo[done]
        action[solved] = np.clip(point[done], low, high)
        rows[solved] = multipliers[done, :r] > 0
        fixed[solved] = (multipliers[done, r : r + d] > 0) | (multipliers[done, r + d :] > 0)
        todo = todo[~done]
    for i in todo.tolist():
        correction = qp_correction(mu[i], offset[i], g[i], low, high)
        action[i] = correction.action
        rows[i] = np.asarray(correction.multipliers) > 0
        fixed[i] = (action[i] <= low) | (action[i] >= high)
        infeasible[i] = bool(correction.infeasible)
    return ActiveSet(action, rows, fixed, infeasible, len(todo))
