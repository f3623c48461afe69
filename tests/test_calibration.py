import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_safety_layer import SafetyLayer, SafetySignalModel, Transitions, pretrain_safety_model
from sb3_safety_layer.calibration import MARGIN_LEVEL, MarginTrigger, calibrate_margin, conformal_quantile, exceedance_bound
from sb3_safety_layer.layer import check_margin
from sb3_safety_layer.save_util import read_model_file

NOISE = (0.1, 0.3)  # residual std of each of the two constraints
Z_99 = 2.3263  # the standard normal's 0.99 quantile


def zero_model(num_constraints=2, horizon=1):
    """A model that predicts no change at all: its residuals are the changes themselves."""
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    model = SafetySignalModel(box, box, num_constraints, horizon=horizon)
    with th.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
    model.invalidate_cache()
    return model


def noisy_transitions(n, seed, horizon=1):
    """c(s) = 0 and c(s') ~ N(0, NOISE²) per constraint (the same noise law for every step ahead)."""
    rng = np.random.default_rng(seed)
    k = len(NOISE)
    next_constraints = rng.normal(0.0, np.tile(NOISE, horizon), (n, horizon * k))
    return Transitions(
        observations=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        constraints=np.zeros((n, k)),
        next_constraints=next_constraints,
        valid=np.ones((n, horizon * k), dtype=bool),
        num_episodes=1,
    )


def test_conformal_quantile_is_the_finite_sample_order_statistic():
    scores = np.arange(1.0, 100.0)  # n = 99: the 0.99 quantile is the ceil(100 * 0.99) = 99th smallest
    assert conformal_quantile(scores[::-1], 0.99) == 99.0
    assert conformal_quantile(np.arange(1.0, 1001.0), 0.99) == 991.0  # ceil(1001 * 0.99) = 991
    assert conformal_quantile(np.arange(1.0, 11.0), 0.5) == 6.0  # ceil(11 * 0.5) = 6
    with pytest.raises(ValueError, match="at least 99 scores"):
        conformal_quantile(np.arange(98.0), 0.99)
    with pytest.raises(ValueError, match=r"in \(0, 1\)"):
        conformal_quantile(scores, 1.0)


@pytest.mark.parametrize("horizon", [1, 3])
def test_calibrated_margin_lands_on_the_stated_quantile(horizon):
    model = zero_model(horizon=horizon)
    margin = calibrate_margin(model, noisy_transitions(20_000, seed=0, horizon=horizon), MARGIN_LEVEL)
    assert margin.shape == (2 * horizon,)
    expected = Z_99 * np.tile(NOISE, horizon)
    np.testing.assert_allclose(margin, expected, rtol=0.05)  # the normal's 0.99 quantile, per output row
    # coverage on fresh data: ~1 % of new residuals exceed the margin, for each row
    fresh = noisy_transitions(50_000, seed=1, horizon=horizon)
    exceed = (fresh.next_constraints > margin).mean(axis=0)
    assert np.all(np.abs(exceed - (1 - MARGIN_LEVEL)) < 0.003)  # sampling spread of both sets: ~0.001


def test_margin_is_never_negative():
    model = zero_model()
    data = noisy_transitions(1_000, seed=0)
    data.next_constraints[:] = -1.0 - np.abs(data.next_constraints)  # the model is pessimistic everywhere
    assert np.all(calibrate_margin(model, data) == 0.0)


def test_check_margin_forms():
    model = zero_model(horizon=3)
    np.testing.assert_array_equal(check_margin(0.2, model), np.full(6, 0.2))
    np.testing.assert_array_equal(check_margin([0.1, 0.2], model), [0.1, 0.2] * 3)
    np.testing.assert_array_equal(check_margin(np.arange(6.0), model), np.arange(6.0))
    for bad, match in (([0.1, 0.2, 0.3], "got 3 values"), (-0.1, ">= 0"), (float("nan"), "finite")):
        with pytest.raises(ValueError, match=match):
            check_margin(bad, model)


@pytest.fixture(scope="module")
def ball1d():
    return pretrain_safety_model("Ball1D-v0", seed=0, n_steps=20_000, epochs=20)


def test_exact_model_has_margin_near_zero_and_it_is_reported(ball1d):
    model, report = ball1d
    assert model.margin_level == report.margin_level == MARGIN_LEVEL
    assert report.margin == model.margin.tolist() and len(report.margin) == 2
    # the ball moves by ~0.098 per unit action and the band is 0.1 wide: the residual is a tiny fraction of that
    assert np.all(model.margin < 2e-3)
    assert "margin" in str(report) and "0.99 split-conformal" in str(report)


def test_margin_round_trip_and_old_files(ball1d, tmp_path):
    model, _ = ball1d
    model.save(tmp_path / "m.pt")
    loaded = SafetySignalModel.load(tmp_path / "m.pt")
    np.testing.assert_array_equal(loaded.margin, model.margin)
    assert loaded.margin_level == MARGIN_LEVEL
    # a file written before margins existed: no margin in the metadata -> 0
    payload = read_model_file(tmp_path / "m.pt")
    del payload["metadata"]["margin"], payload["metadata"]["margin_level"]
    th.save(payload, tmp_path / "old.pt")
    old = SafetySignalModel.load(tmp_path / "old.pt")
    assert np.all(old.margin == 0.0) and old.margin_level is None


def test_layer_uses_the_calibrated_margin_unless_overridden():
    model = zero_model()
    model.margin = np.array([0.05, 0.2])
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    default = SafetyLayer(model, box)
    np.testing.assert_array_equal(default.margin, [0.05, 0.2])
    model.margin = np.array([0.3, 0.4])  # a refit replaces the model's margin: the layer follows
    np.testing.assert_array_equal(default.margin, [0.3, 0.4])
    np.testing.assert_array_equal(SafetyLayer(model, box, margin=0.0).margin, [0.0, 0.0])
    np.testing.assert_array_equal(SafetyLayer(model, box, margin=[0.1, 0.0]).margin, [0.1, 0.0])
    with pytest.raises(ValueError, match="margin"):
        SafetyLayer(model, box, margin=[0.1, 0.2, 0.3])


def test_margin_moves_the_correction():
    """With g = (1, 0) on constraint 0 and c = -0.5, the layer keeps a_0 <= 0.5 - margin."""
    box = spaces.Box(-1.0, 1.0, (2,), np.float32)
    model = SafetySignalModel(box, box, 1)
    with th.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
        model.biases[-1][0, 0, 0] = 1.0  # g_0 = (1, 0) everywhere
    model.invalidate_cache()
    model.margin = np.array([0.2])
    obs, c, mu = np.zeros(2, np.float32), np.array([-0.5]), np.array([1.0, 0.0])
    for layer, bound in ((SafetyLayer(model, box), 0.3), (SafetyLayer(model, box, margin=0.0), 0.5)):
        action, info = layer.correct(obs, c, mu)
        info = info[0] if isinstance(info, list) else info  # one dict per sample once the leaner path is merged
        assert math.isclose(float(action[0]), bound, abs_tol=1e-5)
        # the predicted next value does not include the margin
        assert math.isclose(float(info["safety_predicted_constraint_values"][0]), -0.5 + bound, abs_tol=1e-5)


def test_pretrain_margin_level_is_checked():
    with pytest.raises(ValueError, match="margin level"):
        pretrain_safety_model(gym.make("Ball1D-v0"), n_steps=200, epochs=1, margin_level=1.5)


def near_limit_transitions(n, seed):
    """c(s) uniform in [-1, 0] and c(s') = c(s) + N(0, σ²) with σ from 0.02 far from the limit to 0.2 at it."""
    rng = np.random.default_rng(seed)
    constraints = rng.uniform(-1.0, 0.0, (n, 1))
    next_constraints = constraints + rng.normal(0.0, 1.0, (n, 1)) * (0.02 + 0.18 * (1.0 + constraints) ** 8)
    return Transitions(
        observations=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        constraints=constraints,
        next_constraints=next_constraints,
        valid=np.ones((n, 1), dtype=bool),
        num_episodes=1,
    )


def test_the_near_limit_margin_covers_its_level_near_the_limit():
    model = zero_model(num_constraints=1)
    overall = calibrate_margin(model, near_limit_transitions(20_000, seed=0))[0]
    near = calibrate_margin(model, near_limit_transitions(20_000, seed=0), near=0.1)[0]
    held_out = near_limit_transitions(200_000, seed=1)
    close = held_out.constraints[:, 0] > np.quantile(held_out.constraints[:, 0], 0.9)  # the share nearest the limit
    residual = (held_out.next_constraints - held_out.constraints)[close, 0]
    assert np.mean(residual <= near) >= MARGIN_LEVEL - 0.002  # covered where it decides a violation
    assert np.mean(residual <= overall) < MARGIN_LEVEL - 0.02  # the margin over all transitions is not
    with pytest.raises(ValueError, match="near"):
        calibrate_margin(model, held_out, near=0.0)


def test_the_exceedance_bound_is_chernoffs():
    assert exceedance_bound(1, 100, 0.01) == 1.0  # at the rate: no evidence
    share = 0.05
    kl = share * math.log(share / 0.01) + (1 - share) * math.log((1 - share) / 0.99)
    assert exceedance_bound(5, 100, 0.01) == pytest.approx(math.exp(-100 * kl))
    assert exceedance_bound(50, 50, 0.01) == pytest.approx(0.01**50)


@pytest.mark.parametrize(("rate", "fires"), [(0.01, False), (0.005, False), (0.03, True), (0.2, True)])
def test_the_margin_trigger_fires_on_a_shift_and_not_on_a_stationary_stream(rate, fires):
    rng = np.random.default_rng(0)
    trigger = MarginTrigger(3, MARGIN_LEVEL)
    stationary = rng.random((30_000, 3)) < 1 - MARGIN_LEVEL  # as often as the margin allows
    assert not any(trigger.update(flags) for flags in stationary)
    shifted = rng.random((3_000, 3)) < np.array([1 - MARGIN_LEVEL, rate, 1 - MARGIN_LEVEL])  # one constraint shifts
    fired = [i for i, flags in enumerate(shifted) if trigger.update(flags)]
    assert bool(fired) == fires
    if rate == 0.2:
        assert fired[0] < 200  # within 200 transitions of the shift, the window full of older ones
    trigger.reset(MARGIN_LEVEL)
    assert trigger.exceedance == 0.0 and not trigger.update(np.ones(3, dtype=bool))  # too few since the reset
