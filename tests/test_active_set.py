"""Tests of the batched correction: the closed form of one active row with the box, the search, daqp for the rest."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sb3_safety_layer import projection
from sb3_safety_layer.active_set import correct_in_place, one_row, one_row_sample, solve_batch, solve_one
from sb3_safety_layer.projection import needs_correction, qp_correction

PROPERTY = settings(derandomize=True, max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
GRADIENT = st.one_of(st.just(0.0), st.floats(0.05, 2.0), st.floats(-2.0, -0.05))


@st.composite
def batches(draw: st.DrawFn) -> dict[str, np.ndarray]:
    """
    A batch of QPs with one box: rows that a box point satisfies (most with one row crossed, as a layer sees them),
    some infeasible samples, parallel rows, proposals outside the box.
    """
    size, d, k = draw(st.integers(1, 16)), draw(st.integers(1, 4)), draw(st.integers(1, 8))
    g = draw(arrays(np.float64, (size, k, d), elements=GRADIENT))
    if k > 1 and draw(st.booleans()):
        g[:, 1] = g[:, 0] * draw(st.sampled_from([1.0, 2.0, -1.0]))
    low = -draw(arrays(np.float64, (d,), elements=st.floats(0.1, 2.0)))
    high = draw(arrays(np.float64, (d,), elements=st.floats(0.1, 2.0)))
    inside = low + draw(arrays(np.float64, (size, d), elements=st.floats(0.0, 1.0))) * (high - low)
    mu = inside + draw(arrays(np.float64, (size, d), elements=st.floats(-1.5, 1.5)))  # near a feasible point
    slack = draw(arrays(np.float64, (size, k), elements=st.floats(0.0, 1.0)))
    offset = -(g @ inside[:, :, None])[:, :, 0] - slack
    infeasible = draw(arrays(np.bool_, (size,))) & draw(arrays(np.bool_, (size,)))  # about one in four
    offset[infeasible] = draw(arrays(np.float64, (size, k), elements=st.floats(-3.0, 3.0)))[infeasible]
    return {"mu": mu, "offset": offset, "g": g, "low": low, "high": high}


def assert_daqps_points(batch: dict[str, np.ndarray], solved, soft_weight: float | None = None) -> None:
    """Each sample's action and flag are daqp's (qp_correction one sample at a time), inside the box, finite."""
    for i in range(len(batch["mu"])):
        reference = qp_correction(
            batch["mu"][i], batch["offset"][i], batch["g"][i], batch["low"], batch["high"], soft_weight=soft_weight
        )
        np.testing.assert_allclose(solved.action[i], reference.action, atol=1e-7)
        assert solved.infeasible[i] == reference.infeasible
    assert np.isfinite(solved.action).all()
    assert ((solved.action >= batch["low"]) & (solved.action <= batch["high"])).all()


@PROPERTY
@given(batches(), st.booleans())
def test_every_stage_gives_daqps_point(batch: dict[str, np.ndarray], few_to_daqp: bool):
    solved = solve_batch(**batch, few_to_daqp=few_to_daqp)
    assert_daqps_points(batch, solved)
    np.testing.assert_allclose(solved.values, batch["offset"] + (batch["g"] @ solved.action[:, :, None])[:, :, 0], atol=1e-12)
    unchanged = np.setdiff1d(np.arange(len(batch["mu"])), solved.corrected)
    np.testing.assert_array_equal(solved.action[unchanged], batch["mu"][unchanged])


@PROPERTY
@given(batches())
def test_the_closed_form_is_exact_where_it_settles(batch: dict[str, np.ndarray]):
    mu, offset, g, low, high = batch["mu"], batch["offset"], batch["g"], batch["low"], batch["high"]
    values = offset + (g @ mu[:, :, None])[:, :, 0]
    action, rows, fixed, settled = one_row(mu, offset, g, values, low, high)
    assert (rows.sum(axis=1) <= 1).all()
    for i in np.flatnonzero(settled):
        reference = qp_correction(mu[i], offset[i], g[i], low, high)
        np.testing.assert_allclose(action[i], reference.action, atol=1e-7)
        assert not reference.infeasible
        assert not (fixed[i] & (low < action[i]) & (action[i] < high)).any()  # held components are at a bound


@PROPERTY
@given(batches())
def test_soft_weight_reaches_daqp(batch: dict[str, np.ndarray]):
    assert_daqps_points(batch, solve_batch(**batch, soft_weight=2.0, few_to_daqp=True), soft_weight=2.0)


def band_batch(size: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Ball-3D's band ``0.1 <= x + 0.1 a <= 0.9`` with each ball near one face and an action pushing through it."""
    rng = np.random.default_rng(seed)
    x = np.full((size, 3), 0.5)
    axis, side = rng.integers(3, size=size), rng.integers(2, size=size)
    x[np.arange(size), axis] = np.where(side == 1, 0.85, 0.15)
    mu = rng.uniform(-0.4, 0.4, (size, 3))
    mu[np.arange(size), axis] = np.where(side == 1, 0.9, -0.9)
    g = np.broadcast_to(np.concatenate([-np.eye(3), np.eye(3)]) * 0.1, (size, 6, 3)).copy()
    offset = np.concatenate([0.1 - x, x - 0.9], axis=1)
    return {"mu": mu, "offset": offset, "g": g, "low": -np.ones(3), "high": np.ones(3)}


def test_one_crossed_face_takes_no_daqp_call():
    batch = band_batch(64)
    solved = solve_batch(**batch, few_to_daqp=True)
    assert solved.daqp_calls == 0 and len(solved.corrected) == 64
    assert (solved.rows.sum(axis=1) == 1).all()
    assert_daqps_points(batch, solved)


def test_one_row_with_the_box_takes_no_daqp_call():
    # a_1 + 2 a_2 <= 0 from (0.9, 0.9) in [-0.1, 1]^2: the projection (0.36, -0.18) leaves the box; the answer is on
    # the face a_2 = -0.1, the row met by a_1 = 0.2 alone
    batch = {
        "mu": np.full((4, 2), 0.9),
        "offset": np.zeros((4, 1)),
        "g": np.tile([[[1.0, 2.0]]], (4, 1, 1)),
        "low": np.full(2, -0.1),
        "high": np.ones(2),
    }
    solved = solve_batch(**batch, few_to_daqp=True)
    np.testing.assert_allclose(solved.action, np.tile([0.2, -0.1], (4, 1)), atol=1e-12)
    assert solved.daqp_calls == 0 and solved.fixed[:, 1].all() and not solved.fixed[:, 0].any()
    assert_daqps_points(batch, solved)


def test_the_closed_form_takes_the_farthest_row():
    # a_0 <= -0.1 (as 0.1 a_0 + 0.01 <= 0: λ = 1, distance 0.1) and a_0 <= -0.5 (λ = 0.5, distance 0.5), both crossed
    # at 0: the largest λ's point (-0.1, 0) still crosses the second; the farthest row's (-0.5, 0) meets both
    batch = {
        "mu": np.zeros((4, 2)),
        "offset": np.tile([0.01, 0.5], (4, 1)),
        "g": np.tile([[[0.1, 0.0], [1.0, 0.0]]], (4, 1, 1)),
        "low": -np.ones(2),
        "high": np.ones(2),
    }
    solved = solve_batch(**batch, few_to_daqp=True)
    np.testing.assert_allclose(solved.action, np.tile([-0.5, 0.0], (4, 1)), atol=1e-12)
    assert solved.daqp_calls == 0 and solved.rows[:, 1].all() and not solved.rows[:, 0].any()
    found = one_row_sample([0.0, 0.0], [0.01, 0.5], [[0.1, 0.0], [1.0, 0.0]], [0.01, 0.5], [-1.0, -1.0], [1.0, 1.0])
    assert found is not None and found[1] == 1
    np.testing.assert_allclose(found[0], [-0.5, 0.0], atol=1e-12)
    assert_daqps_points(batch, solved)


def test_a_corner_is_left_to_daqp_in_a_small_batch(monkeypatch: pytest.MonkeyPatch):
    calls = []
    solve = projection._correct_sample
    monkeypatch.setattr(projection, "_correct_sample", lambda mu, *args: calls.append(mu) or solve(mu, *args))
    batch = band_batch(4)
    x = np.array([0.85, 0.85, 0.5])  # near an edge: two faces crossed at once
    batch["mu"][:2], batch["offset"][:2] = [0.9, 0.9, 0.0], np.concatenate([0.1 - x, x - 0.9])
    solved = solve_batch(**batch, few_to_daqp=True)
    assert solved.daqp_calls == len(calls) == 2  # the closed form answered the others
    np.testing.assert_allclose(calls, batch["mu"][:2])
    assert (solved.rows[:2].sum(axis=1) == 2).all()
    assert_daqps_points(batch, solved)


def test_few_to_daqp_sends_a_handful_to_daqp():
    batch = band_batch(8)
    batch["mu"][2:] = 0.0  # six feasible proposals
    assert solve_batch(**batch, few_to_daqp=True).daqp_calls == 2
    assert solve_batch(**batch).daqp_calls == 0


@pytest.mark.parametrize("mode", ["qp", "dalal"])
def test_non_finite_rows_raise_where_a_correction_needs_them(mode: str):
    batch = band_batch(3)
    batch["offset"][1, 0] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        solve_batch(**batch, mode=mode)


@PROPERTY
@given(batches())
def test_the_closed_form_of_one_sample_is_exact(batch: dict[str, np.ndarray]):
    """one_row_sample (Python floats): where it settles a sample, daqp's point, inside the box, the values at it; where
    one_row settles it too, the same point, and the same row unless the box alone settles it there."""
    mu, offset, g, low, high = batch["mu"], batch["offset"], batch["g"], batch["low"], batch["high"]
    values = offset + (g @ mu[:, :, None])[:, :, 0]
    action, rows, _, settled = one_row(mu, offset, g, values, low, high)
    for i in needs_correction(values, mu, low, high):
        found = one_row_sample(
            mu[i].tolist(), offset[i].tolist(), g[i].tolist(), values[i].tolist(), low.tolist(), high.tolist()
        )
        if found is None:
            continue
        point = np.array(found[0])
        reference = qp_correction(mu[i], offset[i], g[i], low, high)
        np.testing.assert_allclose(point, reference.action, atol=1e-7)
        assert not reference.infeasible and np.all(point >= low) and np.all(point <= high)
        np.testing.assert_allclose(found[2], offset[i] + g[i] @ point, atol=1e-12)
        if settled[i]:
            np.testing.assert_allclose(point, action[i], atol=1e-12)
            # the same row, unless one_row settled it by the box alone (a tie: the row reaches 0 at the bound)
            assert rows[i, found[1]] or not rows[i].any()


@PROPERTY
@given(batches(), st.sampled_from([None, 1.0]))
def test_one_sample_and_the_needed_samples_give_daqps_points(batch: dict[str, np.ndarray], soft_weight: float | None):
    """solve_one (the single-env step) and correct_in_place (the VecEnv step) return qp_correction's points."""
    mu, offset, g, low, high = batch["mu"], batch["offset"], batch["g"], batch["low"], batch["high"]
    values = offset + (g @ mu[:, :, None])[:, :, 0]
    todo = needs_correction(values, mu, low, high)
    if not todo:
        return
    actions, after = mu.copy(), values.copy()
    counts, flags = correct_in_place(mu, offset, g, after, todo, low, high, actions, soft_weight=soft_weight)
    others = [i for i in range(len(mu)) if i not in todo]  # the samples that needed nothing are left as they were
    np.testing.assert_array_equal(actions[others], mu[others])
    np.testing.assert_array_equal(after[others], values[others])
    for j, i in enumerate(todo):
        reference = qp_correction(mu[i], offset[i], g[i], low, high, soft_weight=soft_weight)
        one, one_after, count, flag = solve_one(mu[i], offset[i], g[i], values[i], low, high, soft_weight=soft_weight)
        for action, values_after in ((actions[i], after[i]), (one, one_after)):
            np.testing.assert_allclose(action, reference.action, atol=1e-7)
            np.testing.assert_allclose(values_after, offset[i] + g[i] @ action, atol=1e-12)
            assert np.all(action >= low) and np.all(action <= high)
        assert flag == flags[j] == bool(reference.infeasible) and count >= 0 and counts[j] >= 0
