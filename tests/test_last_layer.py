"""Tests of the safety layer as the policy's last layer: the batched solver, the torch correction, the policies."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from sb3_contrib import TQC
from stable_baselines3 import DDPG, SAC, TD3

import sb3_safety_layer  # noqa: F401  (registers the envs)
from sb3_safety_layer import SafetyLayer, SafetyLayerWrapper, SafetySignalModel
from sb3_safety_layer.active_set import solve_batch
from sb3_safety_layer.buffers import ExecutedActionNStepReplayBuffer, ExecutedActionReplayBuffer
from sb3_safety_layer.contrib import SafeTQCActor, SafeTQCPolicy
from sb3_safety_layer.last_layer import PENALTY_SCALES, ConstraintObservationWrapper, LastLayerCallback, SafetyCorrection
from sb3_safety_layer.policies import SafeActor, SafePaperDDPGPolicy, SafeSACActor, SafeSACPolicy, SafeTD3Policy
from sb3_safety_layer.projection import dalal_correction, qp_correction
from sb3_safety_layer.training import DEFAULT_N_STEPS, algo_kwargs

PROPERTY = settings(derandomize=True, max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
GRADIENT = st.one_of(st.just(0.0), st.floats(0.05, 2.0), st.floats(-2.0, -0.05))


@st.composite
def batches(draw: st.DrawFn) -> dict[str, np.ndarray]:
    """A batch of QPs with one box: some feasible (a box point satisfies every row), some not, parallel rows too."""
    size, d, k = draw(st.integers(1, 12)), draw(st.integers(1, 4)), draw(st.integers(1, 10))
    floats = st.floats(-3.0, 3.0, allow_nan=False)
    g = draw(arrays(np.float64, (size, k, d), elements=GRADIENT))
    if k > 1 and draw(st.booleans()):
        g[:, 1] = g[:, 0] * draw(st.sampled_from([1.0, 2.0, -1.0]))
    low = -draw(arrays(np.float64, (d,), elements=st.floats(0.1, 2.0)))
    high = draw(arrays(np.float64, (d,), elements=st.floats(0.1, 2.0)))
    mu = draw(arrays(np.float64, (size, d), elements=floats))
    inside = low + draw(arrays(np.float64, (size, d), elements=st.floats(0.0, 1.0))) * (high - low)
    slack = draw(arrays(np.float64, (size, k), elements=st.floats(0.0, 1.0)))
    offset = -(g @ inside[:, :, None])[:, :, 0] - slack
    infeasible = draw(arrays(np.bool_, (size,)))
    offset[infeasible] = draw(arrays(np.float64, (size, k), elements=floats))[infeasible]
    return {"mu": mu, "offset": offset, "g": g, "low": low, "high": high}


@PROPERTY
@given(batches())
def test_the_batched_solver_gives_daqps_point(batch: dict[str, np.ndarray]):
    solved = solve_batch(**batch)
    for i in range(len(batch["mu"])):
        reference = qp_correction(batch["mu"][i], batch["offset"][i], batch["g"][i], batch["low"], batch["high"])
        np.testing.assert_allclose(solved.action[i], reference.action, atol=1e-7)
        assert solved.infeasible[i] == reference.infeasible
    assert ((solved.action >= batch["low"]) & (solved.action <= batch["high"])).all()


@PROPERTY
@given(batches())
def test_the_batched_closed_form_is_the_papers_clipped(batch: dict[str, np.ndarray]):
    solved = solve_batch(**batch, mode="dalal")
    reference = dalal_correction(batch["mu"], batch["offset"], batch["g"])
    np.testing.assert_allclose(solved.action, np.clip(reference.action, batch["low"], batch["high"]))


def test_corner_cases_take_no_daqp_call():
    """Ball-3D in a corner: three faces crossed at once, answered by array operations."""
    mu = np.array([[0.9, 0.8, -0.7], [0.2, 0.1, 0.0]])
    g = np.broadcast_to(np.concatenate([np.eye(3), -np.eye(3)]) * 0.1, (2, 6, 3)).copy()
    offset = np.full((2, 6), -0.05)
    solved = solve_batch(mu, offset, g, -np.ones(3), np.ones(3))
    np.testing.assert_allclose(solved.action, [[0.5, 0.5, -0.5], [0.2, 0.1, 0.0]])
    assert solved.daqp_calls == 0
    assert solved.rows[0].sum() == 3 and not solved.rows[1].any()


def _correction(
    mode: str = "qp", penalty: float = 0.0, last_layer: bool = True, env_id: str = "Ball3D-v0"
) -> SafetyCorrection:
    env = gym.make(env_id)
    th.manual_seed(0)
    model = SafetySignalModel(env.observation_space, env.action_space, env.unwrapped.num_constraints)
    return SafetyCorrection(SafetyLayer(model, env.action_space, mode=mode), last_layer=last_layer, penalty=penalty)


def _inputs(correction: SafetyCorrection, size: int = 64) -> tuple[th.Tensor, th.Tensor]:
    """Observations with constraint values near 0 (faces crossed and not) and proposals in the box."""
    generator = th.Generator().manual_seed(1)
    obs = th.rand(size, correction.obs_dim, generator=generator, dtype=th.float64)
    values = 0.3 * th.rand(size, correction.num_constraints, generator=generator, dtype=th.float64) - 0.25
    actions = 1.8 * th.rand(size, correction.layer.model.action_dim, generator=generator, dtype=th.float64) - 0.9
    return th.cat([obs, values], dim=1), actions


@pytest.mark.parametrize("mode", ["qp", "dalal"])
def test_the_corrections_gradient_matches_finite_differences(mode: str):
    correction = _correction(mode)
    obs, actions = _inputs(correction)
    actions.requires_grad_(True)
    out = correction(obs, actions)
    jacobian = th.stack([th.autograd.grad(out[:, j].sum(), actions, retain_graph=True)[0] for j in range(out.shape[1])], 1)
    offset, g = correction.rows(obs.numpy())
    feasible = th.as_tensor(~solve_batch(actions.detach().numpy(), offset, g, -np.ones(3), np.ones(3), mode).infeasible)
    step, checked = 1e-6, 0
    for k in range(actions.shape[1]):
        shift = th.zeros_like(actions)
        shift[:, k] = step
        forward = (correction(obs, (actions + shift).detach()) - out.detach()) / step
        backward = (out.detach() - correction(obs, (actions - shift).detach())) / step
        smooth = ((forward - backward).abs() < 1e-6).all(dim=1) & feasible  # away from kinks
        th.testing.assert_close(jacobian[smooth, :, k], forward[smooth], atol=1e-5, rtol=1e-5)
        checked += int(smooth.sum())
    corrected = (out.detach() - actions.detach()).norm(dim=1) > 1e-6
    assert corrected.sum() > 10 and checked > actions.numel() // 2  # the test saw corrected samples, not only kinks


def test_the_corrections_value_is_the_env_layers():
    correction = _correction()
    obs, actions = _inputs(correction)
    layer = correction.layer
    out = correction(obs, actions).numpy()
    for i in range(len(obs)):
        executed, _ = layer.correct(obs[i, :9].numpy(), obs[i, 9:].numpy(), actions[i].numpy())
        np.testing.assert_allclose(out[i], executed, atol=1e-6)


def test_the_penalty_reaches_a_saturated_tanh_only_inwards():
    """Straight through the tanh where it pulls inwards, through its slope where it would push further out."""
    correction = _correction(penalty=1.0, last_layer=False)
    obs, _ = _inputs(correction)
    signs = th.where(th.arange(len(obs) * 3).reshape(-1, 3) % 2 == 0, 1.0, -1.0).to(th.float64)
    pre_squash = (10.0 * signs).requires_grad_(True)  # tanh' ~ 8e-9
    out = correction(obs, th.tanh(pre_squash), pre_squash)
    assert th.equal(out, th.tanh(pre_squash))  # no correction without the last layer
    out.sum().mul(0.0).backward()
    offset, g = (th.as_tensor(x) for x in correction.rows(obs.numpy()))
    mu = th.tanh(pre_squash.detach()).requires_grad_(True)
    excess = th.relu((offset + (g @ mu.unsqueeze(-1)).squeeze(-1)) / g.norm(dim=2))
    excess.norm(dim=1).mean().backward()
    assert mu.grad is not None and pre_squash.grad is not None
    outward = mu.grad * signs < 0  # a descent step would move pre_squash further from 0
    inward = (mu.grad * signs > 0).sum()
    assert outward.sum() > 10 and inward > 10
    th.testing.assert_close(pre_squash.grad[~outward], mu.grad[~outward])
    th.testing.assert_close(pre_squash.grad[outward], mu.grad[outward] * (1 - th.tanh(pre_squash.detach()[outward]) ** 2))
    assert correction.last_penalty == pytest.approx(float(excess.detach().norm(dim=1).mean()))


def test_the_critic_scaled_penalty_pulls_as_hard_as_the_critic():
    correction = _correction(penalty=0.5)
    obs, actions = _inputs(correction)
    leaf = th.atanh(actions).requires_grad_(True)
    weights = th.linspace(1.0, 9.0, len(obs), dtype=th.float64)[:, None]  # the critic's pull, varying per sample

    def gradient(with_penalty: bool) -> th.Tensor:
        pre_squash = leaf * 1.0  # a fresh tensor: each forward pass hooks its own, as in training
        executed = correction(obs, th.tanh(pre_squash), pre_squash if with_penalty else None)
        return th.autograd.grad(-(weights * executed).sum(dim=1).mean(), leaf)[0]

    critic_only = gradient(False)
    pulls = {}
    for scale in PENALTY_SCALES:
        correction.penalty_scale = scale
        pulls[scale] = (gradient(True) - critic_only, correction.last_scale, correction.last_penalty)
    critic_norm = float((weights * th.ones(1, 3, dtype=th.float64)).norm(dim=1).mean())  # mean ‖∂Q/∂a‖
    assert pulls["constant"][1] == 1.0 and pulls["critic"][1] == pytest.approx(critic_norm)
    assert pulls["constant"][0].abs().sum() > 0
    th.testing.assert_close(pulls["critic"][0], critic_norm * pulls["constant"][0])
    assert pulls["critic"][2] == pytest.approx(critic_norm * pulls["constant"][2])
    with pytest.raises(ValueError, match="penalty_scale"):
        SafetyCorrection(penalty_scale="reward")


def test_the_penalty_margin_pushes_proposals_inside_the_rows():
    # one row along the first action (unit norm), one that no action moves; samples 0.02 and 0.1 inside the first
    offset = np.array([[-0.02, -0.01], [-0.1, -0.01]])
    g = np.array([[[1.0, 0.0], [0.0, 0.0]]] * 2)
    mu = np.zeros((2, 2))
    on_the_row, inside = SafetyCorrection(penalty=2.0), SafetyCorrection(penalty=2.0, penalty_margin=0.05)
    np.testing.assert_array_equal(on_the_row._penalty_gradient(mu, offset, g), 0.0)
    assert on_the_row.last_penalty == 0.0
    # 0.03 short of the margin: pushed in along the row's normal with κ / B, the rows no action moves left out
    np.testing.assert_allclose(inside._penalty_gradient(mu, offset, g), [[1.0, 0.0], [0.0, 0.0]])
    assert inside.last_penalty == pytest.approx(2.0 * 0.03 / 2)
    with pytest.raises(ValueError, match="penalty_margin"):
        SafetyCorrection(penalty_margin=-0.1)
    kwargs = algo_kwargs("ddpg", 1, learning="last_layer", actor_penalty=1.0, actor_penalty_margin=0.05)
    agent = DDPG(env=ConstraintObservationWrapper(gym.make("Ball1D-v0")), **kwargs)
    assert agent.policy.correction.penalty_margin == 0.05  # type: ignore[attr-defined]
    assert "actor_penalty_margin" not in algo_kwargs("ddpg", 1, learning="last_layer", actor_penalty=1.0)["policy_kwargs"]
    with pytest.raises(ValueError, match="needs actor_penalty > 0"):
        algo_kwargs("ddpg", 1, learning="last_layer", actor_penalty_margin=0.05)


def test_constraint_observation_appends_the_constraint_values():
    env = ConstraintObservationWrapper(gym.make("Ball1D-v0"))
    obs, info = env.reset(seed=0)
    assert env.observation_space.shape == (5,) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[3:], info["constraint_values"], rtol=1e-6)
    obs, *_, info = env.step(np.array([1.0], dtype=np.float32))
    np.testing.assert_allclose(obs[3:], info["constraint_values"], rtol=1e-6)
    assert env.observation_space.contains(obs)
    with pytest.raises(TypeError, match="flat Box"):
        ConstraintObservationWrapper(gym.make("FrozenLake-v1"))


def _safe_env(model: SafetySignalModel) -> gym.Env:
    return ConstraintObservationWrapper(SafetyLayerWrapper(gym.make("Ball1D-v0"), model))


@pytest.fixture(scope="module")
def ball_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sb3_safety_layer.pretraining import pretrain_safety_model

    model, _ = pretrain_safety_model("Ball1D-v0", n_steps=3000, epochs=5, seed=0)
    path = tmp_path_factory.mktemp("model") / "ball1d.pt"
    model.save(path)
    return path


@pytest.mark.parametrize("algo", [DDPG, TD3, SAC, TQC])
def test_the_last_layer_agent_executes_safe_actions_and_saves(algo: type, ball_model: Path, tmp_path: Path):
    model = SafetySignalModel.load(ball_model)
    env = _safe_env(model)
    policy = {SAC: SafeSACPolicy, TQC: SafeTQCPolicy}.get(algo, SafeTD3Policy)
    actor = {SAC: SafeSACActor, TQC: SafeTQCActor}.get(algo, SafeActor)
    agent = algo(
        policy,
        env,
        policy_kwargs=dict(safety_model=str(ball_model)),
        replay_buffer_class=ExecutedActionReplayBuffer,
        learning_starts=50,
        train_freq=10,
        seed=0,
    )
    assert isinstance(agent.actor, actor)
    agent.learn(120)
    # the buffer holds the executed actions: they satisfy the layer's linearised constraints
    obs = agent.replay_buffer.observations[:120, 0]
    actions = agent.replay_buffer.actions[:120, 0]
    offset, g = agent.actor.correction.rows(obs.astype(np.float64))
    assert ((offset + (g @ actions[:, :, None].astype(np.float64))[:, :, 0]) <= 1e-5).all()
    # the policy's own action at the upper face is corrected inward
    at_face = np.array([0.9, 0.0, 0.5, -0.8, 0.0], dtype=np.float32)
    correction = agent.policy.correction
    proposals = correction.proposals
    action, _ = agent.predict(at_face, deterministic=True)
    assert correction.proposals == proposals + 1  # predict counts its proposals (the evaluation's correction rate)
    offset, g = agent.actor.correction.rows(at_face[None].astype(np.float64))
    assert (offset + g[0] @ action.astype(np.float64) <= 1e-6).all()
    agent.save(tmp_path / "agent.zip")
    loaded = algo.load(tmp_path / "agent.zip", env=env)
    assert type(loaded.actor) is type(agent.actor)
    np.testing.assert_allclose(loaded.predict(at_face, deterministic=True)[0], action)
    # a proposal of +1 at the upper face: counted as corrected, with the norm of how far it moved
    with th.no_grad():
        (agent.actor.mu if algo in (SAC, TQC) else agent.actor.mu[-2]).bias.fill_(20.0)
    corrected, norm = correction.corrected, correction.correction_norm
    action, _ = agent.predict(at_face, deterministic=True)
    assert correction.corrected == corrected + 1
    assert correction.correction_norm - norm == pytest.approx(float(np.linalg.norm(action - 1.0)), rel=1e-5)
    assert correction.correction_norm - norm > 0.1


def test_sacs_penalty_acts_on_the_squashed_sample(ball_model: Path):
    """SAC's penalty reaches the Gaussian sample through tanh's slope (on the pre-tanh sample it diverged on Hopper)."""
    agent = SAC(
        SafeSACPolicy,
        _safe_env(SafetySignalModel.load(ball_model)),
        policy_kwargs=dict(safety_model=str(ball_model), actor_penalty=1.0, last_layer=False),
        seed=0,
    )
    actor = agent.actor
    obs = th.as_tensor(np.tile([0.9, 0.0, 0.5, -0.8, 0.0], (4, 1)).astype(np.float32))  # at the upper face
    th.manual_seed(0)
    actions, _ = actor.action_log_prob(obs)
    (grad,) = th.autograd.grad(actions.sum() * 0.0, actor.action_dist.gaussian_actions)
    offset, g = actor.correction.rows(obs.double().numpy())
    extra = actor.correction._penalty_gradient(actions.detach().double().numpy(), offset, g)
    assert np.abs(extra).sum() > 0  # the proposals cross the face
    np.testing.assert_allclose(grad.double().numpy(), extra * (1.0 - actions.detach().double().numpy() ** 2), rtol=1e-4)


def test_the_last_layer_policy_needs_the_constraint_observation(ball_model: Path):
    env = SafetyLayerWrapper(gym.make("Ball1D-v0"), str(ball_model))
    with pytest.raises(ValueError, match="ConstraintObservationWrapper"):
        TD3(SafeTD3Policy, env, policy_kwargs=dict(safety_model=str(ball_model)))
    with pytest.raises(ValueError, match="ConstraintObservationWrapper"):
        TD3(SafeTD3Policy, env).learn(1, callback=LastLayerCallback())
    plain = ConstraintObservationWrapper(gym.make("Ball1D-v0"))
    with pytest.raises(ValueError, match="SafetyLayerWrapper"):
        TD3(SafeTD3Policy, plain).learn(1, callback=LastLayerCallback())


def test_the_callback_binds_the_envs_own_layer(ball_model: Path):
    env = _safe_env(SafetySignalModel.load(ball_model))
    agent = DDPG(SafeTD3Policy, env, learning_starts=10, seed=0)
    at_face = np.array([0.9, 0.0, 0.5, -0.8, 0.0], dtype=np.float32)
    assert agent.policy.correction.layer is None  # unbound: the actor's action passes unchanged
    agent.learn(20, callback=LastLayerCallback())
    assert agent.policy.correction.layer is env.get_wrapper_attr("safety_layer")
    action, _ = agent.predict(at_face, deterministic=True)
    offset, g = agent.policy.correction.rows(at_face[None].astype(np.float64))
    assert (offset + g[0] @ action.astype(np.float64) <= 1e-6).all()


def test_learning_ways_are_one_argument_apart():
    assert "replay_buffer_class" not in algo_kwargs("ddpg", 1)
    executed = algo_kwargs("ddpg", 1, learning="executed")
    assert executed["replay_buffer_class"] is ExecutedActionReplayBuffer and executed["policy"] is not SafePaperDDPGPolicy
    last = algo_kwargs("ddpg", 1, learning="last_layer")
    assert last["policy"] is SafePaperDDPGPolicy and last["policy_kwargs"]["last_layer"]
    # the default critic target under the last layer: 10-step returns of the executed actions; the paper's one step
    # is one argument away, and SAC keeps its own
    assert last["replay_buffer_class"] is ExecutedActionNStepReplayBuffer
    assert last["replay_buffer_kwargs"] == {"n_steps": DEFAULT_N_STEPS, "gamma": 0.99}
    one_step = algo_kwargs("ddpg", 1, learning="last_layer", critic_kwargs={"n_steps": 1})
    assert one_step["replay_buffer_class"] is ExecutedActionReplayBuffer and "replay_buffer_kwargs" not in one_step
    # and the DDPG paper's initialisation of the last layers; torch's is one argument away, SAC and the layer in the
    # env keep it
    assert last["policy_kwargs"]["final_layer_init"] == one_step["policy_kwargs"]["final_layer_init"] == 3e-3
    torch_init = algo_kwargs("td3", 1, learning="last_layer", critic_kwargs={"final_layer_init": None})
    assert "final_layer_init" not in torch_init["policy_kwargs"] and torch_init["policy_kwargs"]["n_critics"] == 2
    sac = algo_kwargs("sac", 1, learning="last_layer", critic_kwargs={"final_layer_init": None})
    assert sac["replay_buffer_class"] is ExecutedActionReplayBuffer and "final_layer_init" not in sac["policy_kwargs"]
    assert "final_layer_init" not in algo_kwargs("ddpg", 1, learning="executed").get("policy_kwargs", {})
    penalty = algo_kwargs("sac", 1, learning="executed", actor_penalty=1.0)
    assert penalty["policy"] is SafeSACPolicy and not penalty["policy_kwargs"]["last_layer"]
    with pytest.raises(ValueError, match="learning must be one of"):
        algo_kwargs("ddpg", 1, learning="projected")
    no_decay = algo_kwargs("ddpg", 1, learning="last_layer", critic_kwargs={"critic_weight_decay": 0.0})
    assert no_decay["policy_kwargs"]["critic_weight_decay"] == 0.0 and no_decay["policy_kwargs"]["last_layer"]
    critic_optimizer = DDPG(env=gym.make("Ball1D-v0"), **no_decay).critic.optimizer
    assert critic_optimizer.param_groups[0]["weight_decay"] == 0.0
    adamw = algo_kwargs("td3", 1, critic_kwargs={"decoupled_weight_decay": True, "critic_layer_norm": True})
    critic = TD3(env=gym.make("Ball1D-v0"), **adamw).critic
    assert isinstance(critic.optimizer, th.optim.AdamW)
    assert [sum(isinstance(m, th.nn.LayerNorm) for m in q) for q in critic.q_networks] == [2, 2]  # both critics
    with pytest.raises(ValueError, match="not SAC's"):
        algo_kwargs("sac", 1, critic_kwargs={"critic_weight_decay": 0.0})
    with pytest.raises(ValueError, match=r"unknown critic options \['weight_decay'\]"):
        algo_kwargs("ddpg", 1, critic_kwargs={"weight_decay": 0.0})


def test_an_n_step_critic_learns_from_executed_n_step_returns(ball_model: Path):
    model = SafetySignalModel.load(ball_model)
    env = ConstraintObservationWrapper(SafetyLayerWrapper(gym.make("Ball1D-v0"), model))
    kwargs = algo_kwargs("ddpg", 1, learning="last_layer", critic_kwargs={"n_steps": 3})
    agent = DDPG(env=env, learning_starts=60, seed=0, **kwargs)
    agent.learn(80, callback=LastLayerCallback())
    buffer = agent.replay_buffer
    assert isinstance(buffer, ExecutedActionNStepReplayBuffer) and isinstance(buffer, ExecutedActionReplayBuffer)
    samples = buffer._get_samples(np.array([10, 40]))
    rewards = buffer.rewards[:, 0]
    expected = [sum(0.99**k * rewards[i + k] for k in range(3)) for i in (10, 40)]
    np.testing.assert_allclose(samples.rewards.numpy()[:, 0], expected, rtol=1e-5)
    np.testing.assert_allclose(samples.discounts.numpy()[:, 0], 0.99**3, rtol=1e-6)
    assert algo_kwargs("ddpg", 1, critic_kwargs={"n_steps": 3})["n_steps"] == 3  # the proposed action: SB3's own
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="n_steps must be an int"):
            algo_kwargs("ddpg", 1, learning="executed", critic_kwargs={"n_steps": bad})


def test_the_target_networks_rate_is_one_argument_away():
    kwargs = algo_kwargs("ddpg", 1, learning="last_layer", critic_kwargs={"critic_weight_decay": 0.0, "tau": 0.005})
    agent = DDPG(env=ConstraintObservationWrapper(gym.make("Ball1D-v0")), **kwargs)
    assert agent.tau == 0.005 and agent.critic.optimizer.param_groups[0]["weight_decay"] == 0.0
    assert algo_kwargs("ddpg", 1)["tau"] == 0.001  # the paper's
    for bad in (0.0, 1.5, "0.1"):
        with pytest.raises(ValueError, match="tau must be a number in"):
            algo_kwargs("ddpg", 1, critic_kwargs={"tau": bad})


def test_the_last_layer_with_several_envs_and_a_saved_buffer(ball_model: Path, tmp_path: Path):
    from stable_baselines3.common.env_util import make_vec_env

    model = SafetySignalModel.load(ball_model)
    venv = make_vec_env(
        "Ball1D-v0", n_envs=2, seed=0, wrapper_class=lambda env: ConstraintObservationWrapper(SafetyLayerWrapper(env, model))
    )
    agent = TD3(SafeTD3Policy, venv, replay_buffer_class=ExecutedActionReplayBuffer, learning_starts=50, seed=0)
    agent.learn(100, callback=LastLayerCallback())
    assert agent.policy.correction.layer is venv.get_attr("safety_layer")[0]
    obs = agent.replay_buffer.observations[:50].reshape(-1, 5)  # both envs' transitions carry c(s)
    np.testing.assert_allclose(obs[:, 3:], np.stack([0.1 - obs[:, 0], obs[:, 0] - 0.9], axis=1), atol=1e-6)
    agent.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = TD3(SafeTD3Policy, venv, replay_buffer_class=ExecutedActionReplayBuffer, seed=0)
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    np.testing.assert_array_equal(loaded.replay_buffer.observations, agent.replay_buffer.observations)
    loaded.learn(20, callback=LastLayerCallback(), reset_num_timesteps=False)  # trains on the loaded transitions
    assert loaded.policy.correction.layer is not None
