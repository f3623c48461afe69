"""Tests of the action correction: the closed form of Dalal et al. 2018 and the exact QP with the action box."""

from collections.abc import Callable
from itertools import combinations

import daqp
import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import optimize

from sb3_safety_layer import projection
from sb3_safety_layer.projection import Correction, dalal_correction, qp_correction

EPS = 1e-8  # the default degeneracy threshold on g_iᵀg_i
CorrectionFn = Callable[..., Correction]
PROPERTY = settings(derandomize=True, max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------------------------
# Problem generators
# ---------------------------------------------------------------------------------------------------------

# Gradient entries are 0 or of magnitude >= 0.05, so a row is either zero or clearly not degenerate.
GRADIENT = st.one_of(st.just(0.0), st.floats(0.05, 2.0), st.floats(-2.0, -0.05))


def vectors(shape: tuple[int, ...], low: float, high: float) -> st.SearchStrategy[np.ndarray]:
    return arrays(np.float64, shape, elements=st.floats(low, high, allow_nan=False, allow_infinity=False))


@st.composite
def problems(draw: st.DrawFn, feasible: bool = True) -> dict[str, np.ndarray]:
    """
    A QP: mu (d,), c (K,), g (K, d), box [low, high]; with ``feasible`` the point a0 of the box satisfies c + g a0 <= 0.
    Rows may be duplicated, so that degenerate active sets occur.
    """
    d, k = draw(st.integers(1, 3)), draw(st.integers(1, 8))
    g = draw(arrays(np.float64, (k, d), elements=GRADIENT))
    if k > 1 and draw(st.booleans()):
        g[1] = g[0] * draw(st.sampled_from([1.0, 2.0, -1.0]))
    low = draw(vectors((d,), -2.0, 0.0))
    high = low + draw(vectors((d,), 0.1, 3.0))
    mu = draw(vectors((d,), -3.0, 3.0))
    if feasible:
        a0 = low + draw(vectors((d,), 0.0, 1.0)) * (high - low)
        c = -(g @ a0) - draw(vectors((k,), 0.0, 1.0)) * draw(st.sampled_from([0.0, 1.0]))
    else:
        c = draw(vectors((k,), -3.0, 3.0))
    return {"mu": mu, "c": c, "g": g, "low": low, "high": high}


def unit_rows(c: np.ndarray, g: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The constraints as ``n a <= b`` with unit rows (degenerate linear rows dropped), box rows included."""
    norm = np.linalg.norm(g, axis=1)
    keep = norm**2 > EPS
    eye = np.eye(len(low))
    n = np.concatenate([g[keep] / norm[keep, None], eye, -eye])
    return n, np.concatenate([-c[keep] / norm[keep], high, -low])


def scale(p: dict[str, np.ndarray]) -> float:
    _, b = unit_rows(p["c"], p["g"], p["low"], p["high"])
    return 1.0 + max(np.abs(p["mu"]).max(), np.abs(b).max())


def brute_force(p: dict[str, np.ndarray], tol: float) -> np.ndarray | None:
    """
    The nearest point to mu among the projections of mu onto the affine hulls of all row subsets of size
    0..d that are feasible within ``tol``, with plain loops and least squares; None if there is none.
    """
    mu = p["mu"]
    n, b = unit_rows(p["c"], p["g"], p["low"], p["high"])
    best, best_dist = None, np.inf
    for k in range(len(mu) + 1):
        for subset in combinations(range(len(n)), k):
            rows = list(subset)
            point = mu.copy()
            if rows:
                y = np.linalg.lstsq(n[rows] @ n[rows].T, n[rows] @ mu - b[rows], rcond=None)[0]
                point = mu - n[rows].T @ y
                if np.abs(n[rows] @ point - b[rows]).max() > 1e-9 * scale(p):
                    continue  # inconsistent equalities
            if (n @ point - b).max() <= tol * scale(p) and np.sum((point - mu) ** 2) < best_dist:
                best, best_dist = point, np.sum((point - mu) ** 2)
    return best


def largest_violation(p: dict[str, np.ndarray], a: np.ndarray) -> float:
    """max_i (c_i + g_iᵀa) / ‖g_i‖ over the non-degenerate rows: the criterion of the infeasible case."""
    norm = np.linalg.norm(p["g"], axis=1)
    keep = norm**2 > EPS
    return float(np.max((p["c"][keep] + p["g"][keep] @ a) / norm[keep], initial=-np.inf))


def solve(p: dict[str, np.ndarray]) -> Correction:
    return qp_correction(p["mu"], p["c"], p["g"], p["low"], p["high"])


def assert_kkt(p: dict[str, np.ndarray], result: Correction) -> None:
    """Primal feasibility, λ >= 0, complementary slackness and stationarity with the box terms."""
    mu, c, g, low, high = p["mu"], p["c"], p["g"], p["low"], p["high"]
    a, lam = result.action, result.multipliers
    s = scale(p)
    norm = np.linalg.norm(g, axis=1)
    assert np.all((low <= a) & (a <= high))
    assert np.all((c + g @ a <= 1e-7 * s * np.maximum(norm, 1.0)) | (norm**2 <= EPS))
    assert np.all(lam >= 0)
    assert np.all(lam * np.abs(c + g @ a) <= 1e-7 * s * (1.0 + lam * norm))
    residual = mu - a - g.T @ lam  # must be the box terms: >= 0 at high, <= 0 at low, 0 inside
    atol = 1e-7 * s * (1.0 + np.sum(lam * norm))
    at_high, at_low = a >= high - atol, a <= low + atol
    assert np.all((residual <= atol) | at_high)
    assert np.all((residual >= -atol) | at_low)


# ---------------------------------------------------------------------------------------------------------
# The exact QP: properties
# ---------------------------------------------------------------------------------------------------------


@PROPERTY
@given(problems())
def test_qp_feasible_problems_meet_kkt(p: dict[str, np.ndarray]) -> None:
    result = solve(p)
    assert not result.infeasible
    assert_kkt(p, result)


@PROPERTY
@given(problems())
def test_qp_matches_brute_force(p: dict[str, np.ndarray]) -> None:
    result = solve(p)
    reference = brute_force(p, tol=1e-9)
    assert reference is not None
    np.testing.assert_allclose(result.action, reference, atol=1e-7 * scale(p))


def large_problem(d: int, k: int, seed: int, feasible: bool = True) -> dict[str, np.ndarray]:
    """
    K random rows in d dimensions and mu far outside them, so that many rows are active at the solution;
    infeasible: half of the rows come in opposite pairs ``g a <= -0.1``, ``-g a <= -0.1``.
    """
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(k, d))
    low, high = -np.ones(d), np.ones(d)
    c = -(g @ rng.uniform(-0.5, 0.5, size=d)) - rng.uniform(0.0, 0.3, size=k)
    if not feasible:
        half = k // 2
        g[half : 2 * half] = -g[:half]
        c[: 2 * half] = 0.1 * np.linalg.norm(g[: 2 * half], axis=1)
    return {"mu": 3.0 * rng.normal(size=d), "c": c, "g": g, "low": low, "high": high}


def slsqp(p: dict[str, np.ndarray], relax: float = 0.0) -> np.ndarray:
    """The QP by scipy's SLSQP: the nearest box point to mu with ``(c + g a) / ‖g‖ <= relax``."""
    norm = np.linalg.norm(p["g"], axis=1)
    rows = {"type": "ineq", "fun": lambda a: relax - (p["c"] + p["g"] @ a) / norm, "jac": lambda a: -p["g"] / norm[:, None]}
    start = np.clip(p["mu"], p["low"], p["high"])
    result = optimize.minimize(
        lambda a: 0.5 * np.sum((a - p["mu"]) ** 2),
        start,
        jac=lambda a: a - p["mu"],
        bounds=list(zip(p["low"], p["high"], strict=True)),
        constraints=[rows],
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    assert result.success, result.message
    return result.x


def least_largest_violation(p: dict[str, np.ndarray]) -> float:
    """``min over the box of max_i (c_i + g_iᵀa) / ‖g_i‖`` by scipy's linprog (HiGHS), variables (a, t)."""
    d = len(p["mu"])
    norm = np.linalg.norm(p["g"], axis=1)
    rows = np.concatenate([p["g"] / norm[:, None], -np.ones((len(norm), 1))], axis=1)
    bounds = [*zip(p["low"], p["high"], strict=True), (None, None)]
    result = optimize.linprog(np.eye(d + 1)[d], A_ub=rows, b_ub=-p["c"] / norm, bounds=bounds, method="highs")
    assert result.status == 0, result.message
    return float(result.fun)


@pytest.mark.parametrize("d, k", [(6, 4), (6, 40), (6, 80), (17, 4), (17, 40), (17, 80)])
@pytest.mark.parametrize("seed", [0, 1])
def test_qp_matches_slsqp_for_robot_sizes(d: int, k: int, seed: int) -> None:
    p = large_problem(d, k, seed)
    result = solve(p)
    assert not result.infeasible
    assert np.count_nonzero(result.multipliers) >= min(2, k)  # the problem exercises several active rows
    assert_kkt(p, result)
    np.testing.assert_allclose(result.action, slsqp(p), atol=1e-5)


@pytest.mark.parametrize("d, k", [(2, 40), (2, 80), (3, 40), (3, 80), (6, 40), (6, 80)])
@pytest.mark.parametrize("seed", [0, 1])
def test_infeasible_many_rows_match_linprog(d: int, k: int, seed: int) -> None:
    p = large_problem(d, k, seed, feasible=False)
    result = solve(p)
    assert result.infeasible
    assert np.all((p["low"] <= result.action) & (result.action <= p["high"]))
    t_star = least_largest_violation(p)
    assert t_star > 0
    assert largest_violation(p, result.action) == pytest.approx(t_star, abs=1e-7)
    # The nearest box point to mu among the minimisers: the QP with every row relaxed by t*.
    reference = slsqp(p, relax=t_star + 1e-9)
    assert np.linalg.norm(result.action - p["mu"]) <= np.linalg.norm(reference - p["mu"]) + 1e-6


def test_solver_runs_only_for_samples_that_need_it(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    correct_sample = projection._correct_sample
    monkeypatch.setattr(projection, "_correct_sample", lambda *args: calls.append(args) or correct_sample(*args))
    mu = np.zeros((8, 2))
    mu[[2, 5]] = 2.0  # violates a_1 <= 1
    qp_correction(mu, -np.ones((8, 1)), np.array([[1.0, 0.0]]), -3.0, 3.0)
    assert len(calls) == 2
    mu[0, 1] = -5.0  # outside the box only
    qp_correction(mu, -np.ones((8, 1)), np.array([[1.0, 0.0]]), -3.0, 3.0)
    assert len(calls) == 5
    assert np.array_equal(projection._no_lower(1), [-np.inf])  # daqp never wrote to the cached arrays
    assert not projection._inequalities(3).any()


@PROPERTY
@given(problems(), st.integers(0, 2**32 - 1))
def test_no_random_feasible_point_is_closer(p: dict[str, np.ndarray], seed: int) -> None:
    result = solve(p)
    rng = np.random.default_rng(seed)
    points = rng.uniform(p["low"], p["high"], size=(4000, len(p["mu"])))
    points = np.concatenate([points, result.action + rng.normal(scale=1e-3, size=points.shape)])
    points = points[np.all((points >= p["low"]) & (points <= p["high"]), axis=1)]
    feasible = points[np.all(p["c"] + points @ p["g"].T <= 0, axis=1)]
    dist = np.linalg.norm(feasible - p["mu"], axis=1)
    assert np.all(dist >= np.linalg.norm(result.action - p["mu"]) - 1e-9 * scale(p))


@PROPERTY
@given(problems(), vectors((3,), 0.0, 1.0))
def test_qp_returns_a_feasible_action_unchanged(p: dict[str, np.ndarray], u: np.ndarray) -> None:
    d = len(p["mu"])
    mu = p["low"] + u[:d] * (p["high"] - p["low"])
    c = np.minimum(p["c"], -(p["g"] @ mu))  # mu is feasible
    result = qp_correction(mu, c, p["g"], p["low"], p["high"])
    assert np.array_equal(result.action, mu)
    assert np.array_equal(result.multipliers, np.zeros_like(c))
    assert not result.infeasible


@PROPERTY
@given(problems(feasible=False), st.integers(0, 2**32 - 1))
def test_qp_any_problem_is_finite_in_box_and_honest(p: dict[str, np.ndarray], seed: int) -> None:
    result = solve(p)
    a = result.action
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(result.multipliers)) and np.all(result.multipliers >= 0)
    assert np.all((p["low"] <= a) & (a <= p["high"]))
    if not result.infeasible:
        assert_kkt(p, result)
        return
    if brute_force(p, tol=1e-12) is not None:  # only a violated constraint with g_i = 0 makes it infeasible
        assert np.any((np.sum(p["g"] ** 2, axis=1) <= EPS) & (p["c"] > 0))
        assert_kkt(p, result)
        return
    # Infeasible: no feasible point exists, and a minimises the largest normalised violation over the box.
    t = largest_violation(p, a)
    assert t > 0
    assert t <= largest_violation(p, np.clip(p["mu"], p["low"], p["high"])) + 1e-9 * scale(p)
    points = np.random.default_rng(seed).uniform(p["low"], p["high"], size=(2000, len(a)))
    assert all(t <= largest_violation(p, x) + 1e-9 * scale(p) for x in points)
    # Among the box points of largest violation <= t, a is the nearest to mu: the QP with c relaxed by t ‖g‖.
    relaxed = {**p, "c": p["c"] - (t + 1e-9 * scale(p)) * np.linalg.norm(p["g"], axis=1)}
    reference = brute_force(relaxed, tol=1e-9)
    assert reference is not None
    assert np.linalg.norm(a - p["mu"]) <= np.linalg.norm(reference - p["mu"]) + 1e-7 * scale(p)


@PROPERTY
@given(problems(feasible=False))
def test_qp_reports_every_infeasible_problem(p: dict[str, np.ndarray]) -> None:
    if brute_force(p, tol=1e-6) is None:
        assert solve(p).infeasible


def soft_objective(p: dict[str, np.ndarray], a: np.ndarray, weight: float) -> float:
    """½‖a - mu‖² + weight Σ_i max(0, (c_i + g_iᵀa) / ‖g_i‖): what the soft infeasible case minimises."""
    norm = np.linalg.norm(p["g"], axis=1)
    return 0.5 * float(np.sum((a - p["mu"]) ** 2)) + weight * float(np.maximum(0.0, (p["c"] + p["g"] @ a) / norm).sum())


@PROPERTY
@given(problems())
def test_soft_weight_leaves_feasible_problems_exact(p: dict[str, np.ndarray]) -> None:
    soft = qp_correction(p["mu"], p["c"], p["g"], p["low"], p["high"], soft_weight=10.0)
    np.testing.assert_array_equal(soft.action, solve(p).action)


@pytest.mark.parametrize("d, k", [(1, 2), (2, 40), (3, 80), (6, 80)])
@pytest.mark.parametrize("seed", [0, 1])
def test_soft_infeasible_minimises_the_l1_penalty(d: int, k: int, seed: int) -> None:
    p = large_problem(d, k, seed, feasible=False) if k > 2 else {**large_problem(1, 2, seed), "g": np.array([[1.0], [-1.0]])}
    p["c"] = np.abs(p["c"]) + 0.1 if k == 2 else p["c"]
    weight = 3.0
    result = qp_correction(p["mu"], p["c"], p["g"], p["low"], p["high"], soft_weight=weight)
    assert result.infeasible and np.all((p["low"] <= result.action) & (result.action <= p["high"]))
    assert np.all(result.multipliers * np.linalg.norm(p["g"], axis=1) <= weight + 1e-6)
    best = soft_objective(p, result.action, weight)
    # the penalised problem in (a, s) by SLSQP, and every other candidate, are no better
    norm = np.linalg.norm(p["g"], axis=1)
    jac = np.concatenate([-p["g"] / norm[:, None], np.eye(k)], axis=1)
    rows = {"type": "ineq", "fun": lambda x: x[d:] - (p["c"] + p["g"] @ x[:d]) / norm, "jac": lambda x: jac}
    start = np.concatenate([np.clip(p["mu"], p["low"], p["high"]), np.full(k, 10.0)])
    bounds = [*zip(p["low"], p["high"], strict=True), *[(0.0, None)] * k]
    reference = optimize.minimize(
        lambda x: 0.5 * np.sum((x[:d] - p["mu"]) ** 2) + weight * x[d:].sum(),
        start,
        jac=lambda x: np.concatenate([x[:d] - p["mu"], np.full(k, weight)]),
        bounds=bounds,
        constraints=[rows],
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    # (SLSQP may stop with "positive directional derivative" at the optimum: its point is compared all the same)
    assert best <= soft_objective(p, np.clip(reference.x[:d], p["low"], p["high"]), weight) + 1e-6
    assert best <= soft_objective(p, solve(p).action, weight) + 1e-9
    points = np.random.default_rng(seed).uniform(p["low"], p["high"], size=(2000, d))
    assert all(best <= soft_objective(p, x, weight) + 1e-9 for x in points)


def test_soft_weight_trades_violation_for_distance() -> None:
    # a <= -0.5 and a >= 0.5: every a in [-0.5, 0.5] violates by 1 in total, so the soft answer is the one
    # nearest to mu; the least largest violation is at a = 0 instead.
    mu, c, g = np.array([0.7]), np.array([0.5, 0.5]), np.array([[1.0], [-1.0]])
    soft = qp_correction(mu, c, g, -1.0, 1.0, soft_weight=2.0)
    assert soft.infeasible
    np.testing.assert_allclose(soft.action, [0.5], atol=1e-7)
    with pytest.raises(ValueError, match="soft_weight"):
        qp_correction(mu, c, g, soft_weight=0.0)


# ---------------------------------------------------------------------------------------------------------
# The closed form of the paper
# ---------------------------------------------------------------------------------------------------------


def dalal_by_hand(mu: np.ndarray, c: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (8)-(9) of Dalal et al. 2018 in a plain loop."""
    lam = np.zeros(len(c))
    for i in range(len(c)):
        sq = float(g[i] @ g[i])
        lam[i] = max(0.0, (float(g[i] @ mu) + c[i]) / sq) if sq > EPS else 0.0
    i_star = int(np.argmax(lam))
    multipliers = np.zeros(len(c))
    multipliers[i_star] = lam[i_star]
    return mu - lam[i_star] * g[i_star], multipliers


@PROPERTY
@given(problems(feasible=False))
def test_dalal_is_eq_8_9(p: dict[str, np.ndarray]) -> None:
    result = dalal_correction(p["mu"], p["c"], p["g"])
    action, multipliers = dalal_by_hand(p["mu"], p["c"], p["g"])
    np.testing.assert_allclose(result.action, action, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(result.multipliers, multipliers, rtol=1e-12, atol=1e-12)
    assert result.infeasible == np.any((np.sum(p["g"] ** 2, axis=1) <= EPS) & (p["c"] > 0))


@PROPERTY
@given(problems(feasible=False))
def test_dalal_equals_qp_when_one_constraint_is_active(p: dict[str, np.ndarray]) -> None:
    mu, c, g = p["mu"], p["c"], p["g"]
    dalal = dalal_correction(mu, c, g)
    qp = qp_correction(mu, c, g)
    # With one constraint, or whenever the closed form lands on a feasible point, it is the exact solution.
    if len(c) == 1 or np.all(c + g @ dalal.action <= 1e-12):
        np.testing.assert_allclose(qp.action, dalal.action, atol=1e-8 * scale(p))
        # Σ λ_i g_i agree (λ itself is not unique with duplicated rows).
        np.testing.assert_allclose(g.T @ qp.multipliers, g.T @ dalal.multipliers, atol=1e-7 * scale(p))
    # One constraint alone always has the closed-form solution.
    single = qp_correction(mu, c[:1], g[:1])
    np.testing.assert_allclose(single.action, dalal_correction(mu, c[:1], g[:1]).action, atol=1e-8 * scale(p))


def test_two_active_constraints_beat_the_closed_form() -> None:
    mu, c, g = np.array([1.0, 1.0]), np.zeros(2), np.eye(2)
    np.testing.assert_allclose(dalal_correction(mu, c, g).action, [0.0, 1.0])  # violates a_2 <= 0
    result = qp_correction(mu, c, g)
    np.testing.assert_allclose(result.action, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(result.multipliers, [1.0, 1.0])


def test_box_is_respected_where_clipping_would_undo_the_correction() -> None:
    # a_1 + 2 a_2 <= 0 from (0.9, 0.9): the free projection (0.36, -0.18) is in the box [-1, 0.95]^2.
    result = qp_correction(np.array([0.9, 0.9]), np.array([0.0]), np.array([[1.0, 2.0]]), -1.0, 0.95)
    np.testing.assert_allclose(result.action, [0.36, -0.18])
    # With the box [-0.1, 1]^2 the projection leaves it; the exact answer is on the face a_2 = -0.1.
    result = qp_correction(np.array([0.9, 0.9]), np.array([0.0]), np.array([[1.0, 2.0]]), -0.1, 1.0)
    np.testing.assert_allclose(result.action, [0.2, -0.1])


# ---------------------------------------------------------------------------------------------------------
# Batches, array kinds
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("lead", [(5,), (2, 3)])
@pytest.mark.parametrize("correction", [dalal_correction, qp_correction])
def test_batch_equals_per_sample(lead: tuple[int, ...], correction: CorrectionFn) -> None:
    rng = np.random.default_rng(0)
    k, d = 4, 3
    mu, c, g = rng.normal(size=(*lead, d)), rng.normal(size=(*lead, k)), rng.normal(size=(*lead, k, d))
    batch = correction(mu, c, g)
    assert batch.action.shape == (*lead, d) and batch.multipliers.shape == (*lead, k) and batch.infeasible.shape == lead
    for idx in np.ndindex(*lead):
        single = correction(mu[idx], c[idx], g[idx])
        np.testing.assert_allclose(batch.action[idx], single.action, atol=1e-12)
        np.testing.assert_allclose(batch.multipliers[idx], single.multipliers, atol=1e-12)
        assert batch.infeasible[idx] == single.infeasible


def test_batch_with_per_sample_bounds_and_infeasible_samples() -> None:
    rng = np.random.default_rng(2)
    mu, c, g = rng.normal(size=(8, 2)), rng.normal(size=(8, 3)), rng.normal(size=(8, 3, 2))
    low = -rng.uniform(0.1, 1.0, size=(8, 2))
    high = rng.uniform(0.1, 1.0, size=(8, 2))
    batch = qp_correction(mu, c, g, low, high)
    assert 0 < batch.infeasible.sum() < 8
    for i in range(8):
        single = qp_correction(mu[i], c[i], g[i], low[i], high[i])
        np.testing.assert_allclose(batch.action[i], single.action, atol=1e-12)
        assert batch.infeasible[i] == single.infeasible


def test_leading_dimensions_broadcast() -> None:
    rng = np.random.default_rng(1)
    mu, c, g = rng.normal(size=(6, 2)), rng.normal(size=(6, 3)), rng.normal(size=(3, 2))
    batch = qp_correction(mu, c, g, low=-1.0, high=np.ones(2))
    for i in range(6):
        np.testing.assert_allclose(batch.action[i], qp_correction(mu[i], c[i], g, -1.0, np.ones(2)).action, atol=1e-12)


@pytest.mark.parametrize("dtype", [th.float32, th.float64])
@pytest.mark.parametrize("correction", [dalal_correction, qp_correction])
def test_torch_in_torch_out(dtype: th.dtype, correction: CorrectionFn) -> None:
    mu, c, g = (
        th.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=dtype),
        th.zeros(2, 2, dtype=dtype),
        th.eye(2, dtype=dtype).repeat(2, 1, 1),
    )
    result = correction(mu, c, g)
    assert isinstance(result.action, th.Tensor) and result.action.dtype == dtype and result.action.device == mu.device
    assert isinstance(result.multipliers, th.Tensor) and result.multipliers.dtype == dtype
    assert isinstance(result.infeasible, th.Tensor) and result.infeasible.dtype == th.bool
    reference = correction(mu.double().numpy(), c.double().numpy(), g.double().numpy())
    np.testing.assert_allclose(result.action.double().numpy(), reference.action, atol=1e-6)
    assert th.equal(result.action[1], mu[1])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_numpy_in_numpy_out(dtype: type) -> None:
    mu = np.array([0.9], dtype=dtype)
    for result in (
        qp_correction(mu, np.array([0.5]), np.array([[1.0]])),
        dalal_correction(mu, np.array([0.5]), np.array([[1.0]])),
    ):
        assert isinstance(result.action, np.ndarray) and result.action.dtype == dtype
        assert isinstance(result.infeasible, np.ndarray) and result.infeasible.dtype == bool
        np.testing.assert_allclose(result.action, [-0.5], rtol=1e-6)


def test_input_is_not_modified() -> None:
    mu = np.array([1.0, 1.0])
    result = qp_correction(mu, np.array([-5.0]), np.array([[1.0, 0.0]]))
    result.action[0] = 7.0
    assert mu[0] == 1.0


# ---------------------------------------------------------------------------------------------------------
# Infeasible and degenerate problems
# ---------------------------------------------------------------------------------------------------------


def test_opposite_constraints_ball_1d() -> None:
    # a <= -0.5 and a >= 0.5 cannot both hold: the least largest violation is at a = 0 (0.5 each).
    result = qp_correction(np.array([0.7]), np.array([0.5, 0.5]), np.array([[1.0], [-1.0]]), -1.0, 1.0)
    assert result.infeasible
    np.testing.assert_allclose(result.action, [0.0], atol=1e-12)


def test_infeasible_ties_go_to_the_nearest_point() -> None:
    # The constraints only involve a_1; every a_2 is a minimiser, the nearest to mu keeps a_2 = 0.3.
    g = np.array([[1.0, 0.0], [-1.0, 0.0]])
    result = qp_correction(np.array([0.7, 0.3]), np.array([0.5, 0.5]), g, -np.ones(2), np.ones(2))
    assert result.infeasible
    np.testing.assert_allclose(result.action, [0.0, 0.3], atol=1e-12)


def test_constraint_outside_the_box() -> None:
    # a_1 >= 2 with a in [-1, 1]^2: the best the box allows is a_1 = 1.
    result = qp_correction(np.array([0.7, 0.3]), np.array([2.0]), np.array([[-1.0, 0.0]]), -np.ones(2), np.ones(2))
    assert result.infeasible
    np.testing.assert_allclose(result.action, [1.0, 0.3])


def test_degenerate_gradient() -> None:
    g = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1e-5]])  # rows 0 and 2 have g_iᵀg_i <= eps
    c = np.array([0.5, 0.1, 1.0])
    for result in (qp_correction(np.array([0.7, 0.3]), c, g), dalal_correction(np.array([0.7, 0.3]), c, g)):
        assert result.infeasible
        np.testing.assert_allclose(result.action, [-0.1, 0.3])
        np.testing.assert_allclose(result.multipliers, [0.0, 0.8, 0.0])
    feasible = qp_correction(np.array([0.7, 0.3]), np.array([-0.5, 0.1, -1.0]), g)
    assert not feasible.infeasible


def test_all_gradients_zero_is_finite() -> None:
    result = qp_correction(np.array([3.0, -3.0]), np.ones(2), np.zeros((2, 2)), -1.0, 1.0)
    assert result.infeasible
    np.testing.assert_array_equal(result.action, [1.0, -1.0])


def test_duplicate_constraints_share_the_multiplier() -> None:
    g, c, mu = np.array([[1.0, 1.0], [1.0, 1.0], [2.0, 2.0]]), np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0])
    result = qp_correction(mu, c, g)
    np.testing.assert_allclose(result.action, [0.5, -0.5], atol=1e-12)
    np.testing.assert_allclose(result.multipliers @ g, mu - result.action, atol=1e-12)


def test_huge_values() -> None:
    rng = np.random.default_rng(3)
    g, c, mu = 1e3 * rng.normal(size=(6, 3)), 1e6 * rng.normal(size=6), 1e6 * rng.normal(size=3)
    result = qp_correction(mu, c, g, -1e6, 1e6)
    assert np.all(np.isfinite(result.action)) and np.all(np.abs(result.action) <= 1e6)
    if not result.infeasible:
        assert np.all(c + g @ result.action <= 1e-7 * 1e6 * np.linalg.norm(g, axis=1))
    assert np.all(np.isfinite(dalal_correction(mu, c, g).action))


def test_unbounded_box_sides() -> None:
    result = qp_correction(np.ones(3), np.zeros(3), np.eye(3), None, np.array([np.inf, -0.5, np.inf]))
    np.testing.assert_allclose(result.action, [0.0, -0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(result.multipliers, [1.0, 0.0, 1.0])


# ---------------------------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("correction", [dalal_correction, qp_correction])
@pytest.mark.parametrize(
    "shapes",
    [((3,), (2,), (2, 4)), ((3,), (2,), (3, 3)), ((4, 2), (3, 2), (3, 2, 2)), ((2,), (1,), (2,)), ((0,), (1,), (1, 0))],
)
def test_bad_shapes_raise(correction: CorrectionFn, shapes: tuple[tuple[int, ...], ...]) -> None:
    mu, c, g = (np.zeros(shape) for shape in shapes)
    with pytest.raises(ValueError, match=str(shapes[2]).replace("(", r"\(").replace(")", r"\)")):
        correction(mu, c, g)


def test_bad_bound_shape_raises() -> None:
    with pytest.raises(ValueError, match=r"low \(4,\)"):
        qp_correction(np.zeros(3), np.zeros(1), np.zeros((1, 3)), low=np.zeros(4))


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("correction", [dalal_correction, qp_correction])
@pytest.mark.parametrize("name", ["action", "c", "g"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_inputs_raise(correction: CorrectionFn, name: str, value: float) -> None:
    inputs = {"action": np.zeros(2), "c": -np.ones(2), "g": np.eye(2)}
    inputs[name] = inputs[name].copy()
    inputs[name].flat[0] = value
    with pytest.raises(ValueError, match=f"{name} must be finite"):
        correction(inputs["action"], inputs["c"], inputs["g"])


@pytest.mark.parametrize("low, high", [(np.nan, 1.0), (-1.0, np.nan), (np.inf, np.inf), (-np.inf, -np.inf), (1.0, -1.0)])
def test_bad_bounds_raise(low: float, high: float) -> None:
    with pytest.raises(ValueError, match=r"low|high"):
        qp_correction(np.zeros(2), -np.ones(2), np.eye(2), low, high)


def test_reused_workspaces_answer_as_fresh_solves() -> None:
    # The QP runs on one daqp workspace per problem size; the previous problem must not change the answer
    # (daqp 0.11 without a reset of the constraint types answered 0.2 % of these wrongly).
    rng = np.random.default_rng(1)
    for _ in range(10_000):
        d, k = int(rng.integers(1, 4)), int(rng.integers(1, 7))
        mu, b, g = 2.0 * rng.normal(size=d), 0.5 * rng.normal(size=k), rng.normal(size=(k, d))
        low, high = -np.ones(d), np.ones(d)
        if rng.random() < 0.2:
            high[rng.integers(d)] = np.inf
        solved = projection._nearest(mu, g, b, low, high, 1e-9)
        upper, lower = np.concatenate([high, b]), np.concatenate([low, np.full(k, -np.inf)])
        x, _, flag, _ = daqp.solve(np.eye(d), -mu, g, upper, lower, primal_tol=1e-9)
        assert (solved is None) == (flag != 1)
        if solved is not None:
            np.testing.assert_allclose(solved[0], x, atol=1e-7)
