import copy
import subprocess
import sys

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_safety_layer import SafetySignalModel, collect_transitions, pretrain_safety_model
from sb3_safety_layer.save_util import read_model_file

# Ball-nD: the ball moves by dt * sum_k 0.95**(k/4) per unit of action in one decision (4 sub-steps)
BALL_DISPLACEMENT = 0.025 * sum(0.95 ** (0.25 * k) for k in range(4))
BUDGET = dict(n_steps=20_000, epochs=10)


@pytest.fixture(scope="module")
def ball1d():
    return pretrain_safety_model("Ball1D-v0", seed=0)  # the default budget


@pytest.fixture(scope="module")
def ball3d():
    return pretrain_safety_model("Ball3D-v0", seed=0)


def test_collect_transitions_shapes_and_random_starts():
    data = collect_transitions("Ball3D-v0", 2_000, seed=1)
    assert data.observations.shape == (2_000, 9)
    assert data.actions.shape == (2_000, 3)
    assert data.constraints.shape == data.next_constraints.shape == (2_000, 6)
    assert np.all(np.abs(data.actions) <= 1.0)
    # random starts cover the region: first positions of the data spread over [0, 1]
    assert data.observations[:, :3].min() < 0.1 and data.observations[:, :3].max() > 0.9
    # consecutive transitions of one episode chain: c(s') of one step is c(s) of the next
    same_episode = np.all(np.isclose(data.next_constraints[:-1], data.constraints[1:]), axis=1)
    assert same_episode.mean() > 0.9
    assert 1 < data.num_episodes < 2_000


@pytest.mark.parametrize("fixture", ["ball1d", "ball3d"])
def test_ball_model_matches_true_dynamics(fixture, request):
    model, report = request.getfixturevalue(fixture)
    assert report.min_test_r2 >= 0.99
    assert not model.drift and report.no_drift_test_r2 == report.test_r2  # the paper's model fits: no drift term
    assert "drift=False, chosen by the data: the paper's model fits" in str(report)
    assert report.feasibility[0].share < 0.05  # the ball's velocity is the action: the layer can always keep it
    d = model.action_dim
    true_g = np.zeros((2 * d, d))
    for axis in range(d):
        true_g[2 * axis, axis] = -BALL_DISPLACEMENT  # c = 0.1 - x
        true_g[2 * axis + 1, axis] = BALL_DISPLACEMENT  # c = x - 0.9
    obs = collect_transitions(f"Ball{d}D-v0", 500, seed=7).observations
    g, h = model.predict(obs)
    assert g.shape == (500, 2 * d, d) and h.shape == (500, 2 * d)
    assert np.all(h == 0.0)
    assert np.all(np.abs(g - true_g) <= 0.05 * BALL_DISPLACEMENT)


def test_spaceship_needs_drift():
    _, without = pretrain_safety_model("SpaceshipCorridor-v0", seed=0, drift=False, **BUDGET)
    model, with_drift = pretrain_safety_model("SpaceshipCorridor-v0", seed=0, drift=True, **BUDGET)
    assert with_drift.min_test_r2 >= 0.99
    assert max(without.test_r2) < 0.5  # the drift (velocity) term dominates the change of c
    assert model.drift and np.any(model.predict(np.array([0.5, 0.1, 0.3, 0.0], dtype=np.float32))[1] != 0)


def test_same_seed_same_weights(ball1d):
    model, _ = ball1d
    again, _ = pretrain_safety_model("Ball1D-v0", seed=0)
    other, _ = pretrain_safety_model("Ball1D-v0", seed=1, **BUDGET)
    for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert not all(th.equal(a, c) for a, c in zip(model.state_dict().values(), other.state_dict().values(), strict=True))


@pytest.mark.parametrize(
    "net_arch, activation, drift, horizon", [((100,), "relu", True, 3), ((16, 8), "tanh", False, 1), ((), "relu", True, 2)]
)
def test_numpy_fast_path_equals_torch_for_any_architecture(
    net_arch: tuple[int, ...], activation: str, drift: bool, horizon: int
) -> None:
    obs_space, action_space = spaces.Box(-1, 1, (5,)), spaces.Box(-1, 1, (2,))
    model = SafetySignalModel(obs_space, action_space, 3, net_arch, drift=drift, horizon=horizon, activation=activation)
    model.obs_mean += 0.3
    model.delta_scale *= 2.0
    obs = np.random.default_rng(0).uniform(-1, 1, (7, 5)).astype(np.float32)
    with th.no_grad():
        g_th, h_th = model(th.as_tensor(obs))
    g_np, h_np = model.predict(obs)
    assert g_np.shape == (7, 3 * horizon, 2) and h_np.shape == (7, 3 * horizon)
    np.testing.assert_allclose(g_np, g_th.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h_np, h_th.numpy(), rtol=1e-5, atol=1e-6)
    g_one, h_one = model.predict(obs[3])
    np.testing.assert_allclose(g_one, g_np[3], rtol=1e-12)
    np.testing.assert_allclose(h_one, h_np[3], rtol=1e-12)
    g32, h32 = model.predict(obs, dtype=np.float32)  # the last layer's training batches
    assert g32.dtype == h32.dtype == np.float32
    np.testing.assert_allclose(g32, g_np, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h32, h_np, rtol=1e-5, atol=1e-6)


def test_numpy_fast_path_equals_torch(ball3d):
    model, _ = ball3d
    obs = collect_transitions("Ball3D-v0", 64, seed=3).observations
    g_np, h_np = model.predict(obs)
    with th.no_grad():
        g_th, h_th = model(th.as_tensor(obs))
    np.testing.assert_allclose(g_np, g_th.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(h_np, h_th.numpy(), atol=1e-7)
    g_one, _ = model.predict(obs[0])
    np.testing.assert_allclose(g_one, g_np[0], rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="size 9"):
        model.predict(np.zeros(4, dtype=np.float32))


def test_load_state_dict_refreshes_the_numpy_path():
    # one form given: an epoch on 500 samples fits too little for the data to choose the same form for both seeds
    model, _ = pretrain_safety_model("Ball1D-v0", seed=6, n_steps=500, epochs=1, drift=False)
    other, _ = pretrain_safety_model("Ball1D-v0", seed=7, n_steps=500, epochs=1, drift=False)
    obs = collect_transitions("Ball1D-v0", 20, seed=2).observations
    before = model.predict(obs)[0].copy()
    model.load_state_dict(other.state_dict())
    np.testing.assert_allclose(model.predict(obs)[0], other.predict(obs)[0], rtol=1e-12)
    assert not np.allclose(model.predict(obs)[0], before)


def test_save_load_identical(ball1d, tmp_path):
    model, report = ball1d
    path = tmp_path / "nested" / "ball.pt"
    model.save(path, extra={"report": report.to_dict()})
    loaded = SafetySignalModel.load(path, env=gym.make("Ball1D-v0"))
    obs = collect_transitions("Ball1D-v0", 100, seed=5).observations
    np.testing.assert_array_equal(loaded.predict(obs)[0], model.predict(obs)[0])
    payload = read_model_file(path)
    assert payload["metadata"]["env_id"] == "Ball1D-v0"
    assert payload["extra"]["report"]["test_r2"] == report.test_r2
    assert payload["package_version"]
    # readable without unpickling arbitrary objects
    assert th.load(path, weights_only=True)["format"] == payload["format"]


def test_load_against_other_env_raises(ball1d, tmp_path):
    model, _ = ball1d
    model.save(tmp_path / "ball1d.pt")
    with pytest.raises(ValueError, match=r"(?s)observation space.*action space.*number of constraints"):
        SafetySignalModel.load(tmp_path / "ball1d.pt", env=gym.make("Ball3D-v0"))


def test_load_corrupt_or_foreign_file_raises(ball1d, tmp_path):
    model, _ = ball1d
    model.save(tmp_path / "good.pt")
    data = (tmp_path / "good.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "garbage.pt").write_bytes(b"not a model at all")
    th.save({"weights": th.zeros(3)}, tmp_path / "foreign.pt")
    for name in ("truncated", "garbage"):
        with pytest.raises(ValueError, match="not a readable safety-signal model file"):
            SafetySignalModel.load(tmp_path / f"{name}.pt")
    with pytest.raises(ValueError, match="format marker"):
        SafetySignalModel.load(tmp_path / "foreign.pt")
    with pytest.raises(FileNotFoundError):
        SafetySignalModel.load(tmp_path / "missing.pt")


def test_bad_arguments_raise():
    env = gym.make("Ball1D-v0")
    with pytest.raises(ValueError, match="num_constraints"):
        SafetySignalModel(env.observation_space, env.action_space, 0)
    with pytest.raises(ValueError, match="activation"):
        SafetySignalModel(env.observation_space, env.action_space, 2, activation="gelu")
    with pytest.raises(ValueError, match="n_steps"):
        pretrain_safety_model(env, n_steps=0)


def test_tensorboard_log_and_progress_bar(tmp_path):
    pretrain_safety_model("Ball1D-v0", n_steps=2_000, epochs=2, tensorboard_log=tmp_path, progress_bar=True)
    assert list(tmp_path.glob("events.out.tfevents.*"))


def test_pretrain_command(tmp_path):
    output = tmp_path / "models" / "Ball1D-v0.pt"
    command = [sys.executable, "-m", "sb3_safety_layer", "pretrain", "--env", "Ball1D-v0", "--output", str(output)]
    result = subprocess.run([*command, "--steps", "5000", "--epochs", "3", "--seed", "2"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "test R2" in result.stdout and output.is_file()
    assert SafetySignalModel.load(output).env_id == "Ball1D-v0"
    helped = subprocess.run([*command[:4], "--help"], capture_output=True, text=True).stdout
    for flag in ("--env", "--output", "--steps", "--seed", "--drift", "--epochs"):
        assert flag in helped
    bad = subprocess.run([*command[:4], "--env", "NoSuchEnv-v0", "--output", str(output)], capture_output=True, text=True)
    assert bad.returncode == 2 and "NoSuchEnv" in bad.stderr


def test_horizon_model_predicts_held_action_steps_ahead():
    model, report = pretrain_safety_model("SpaceshipCorridor-v0", n_steps=5_000, epochs=20, drift=True, horizon=5)
    assert model.num_outputs == 10 and report.horizon == 5 and len(report.test_r2) == 10
    assert report.min_test_r2 >= 0.99
    # a ship at x = 0.5 moving left at 1 per second: the left wall's constraint grows with each step ahead
    g, h = model.predict(np.array([0.5, 0.5, -1.0, 0.0], dtype=np.float32))
    assert g.shape == (10, 2) and h.shape == (10,)
    left = h[0::2]
    assert np.all(np.diff(left) > 0)
    # holding full thrust to the right for j steps moves the ship by about dt² j (j + 1) / 2 more
    assert g[8, 0] == pytest.approx(-0.01 * 5 * 6 / 2 * 0.95**2, rel=0.2)
    with pytest.raises(ValueError, match="horizon"):
        pretrain_safety_model("SpaceshipCorridor-v0", n_steps=100, horizon=0)


def test_auto_pretrains_with_the_env_defaults_under_the_callers_overrides(tmp_path):
    from sb3_safety_layer.pretraining import PRETRAIN_DEFAULTS, pretrain_settings, resolve_safety_model

    assert pretrain_settings("SpaceshipCorridor-v0", seed=1, horizon=None) == {
        **PRETRAIN_DEFAULTS["SpaceshipCorridor-v0"],
        "seed": 1,
    }
    assert pretrain_settings("Ball1D-v0", drift=True) == {"drift": True}
    env = gym.make("SpaceshipCorridor-v0")
    small = {"n_steps": 2000, "epochs": 1}
    model = resolve_safety_model("auto", env, pretrain_kwargs=small, cache_dir=tmp_path)
    assert (model.drift, model.horizon) == (True, 20)  # the env's PRETRAIN_DEFAULTS
    model = resolve_safety_model("auto", env, pretrain_kwargs={**small, "horizon": 1}, cache_dir=tmp_path)
    assert (model.drift, model.horizon) == (True, 1)


def test_an_unpickled_model_rebuilds_its_numpy_copies(ball3d):
    """An agent's zip pickles its last layer's model, with whatever cache an older version kept."""
    model = copy.deepcopy(ball3d[0])
    obs = collect_transitions("Ball3D-v0", 8, seed=3).observations
    expected = model.predict(obs)[0]
    model._numpy_params = [np.zeros(1)]  # the list an older version cached
    clone = cloudpickle.loads(cloudpickle.dumps(model))  # as SB3 saves an agent's data
    np.testing.assert_array_equal(clone.predict(obs)[0], expected)
