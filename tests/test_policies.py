import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG

import sb3_safety_layer  # noqa: F401  (registers the envs)
from sb3_safety_layer.policies import PAPER_OU_DT, OrnsteinUhlenbeckNoise, PaperDDPGPolicy, ScaledLrAdam, paper_ddpg_kwargs


def test_paper_networks_learning_rates_and_weight_decay():
    model = DDPG(env=gym.make("Ball1D-v0"), learning_starts=10, seed=0, **paper_ddpg_kwargs(1))
    policy = model.policy
    assert isinstance(policy, PaperDDPGPolicy)
    assert [m.out_features for m in policy.actor.mu if isinstance(m, th.nn.Linear)] == [100, 100, 1]
    assert [m.out_features for m in policy.critic.qf0 if isinstance(m, th.nn.Linear)] == [500, 500, 1]
    assert policy.critic.optimizer.param_groups[0]["weight_decay"] == 0.01
    assert policy.actor.optimizer.param_groups[0]["weight_decay"] == 0
    actor = [p.detach().clone() for p in policy.actor.parameters()]
    critic = [p.detach().clone() for p in policy.critic.parameters()]
    model.learn(11)  # one gradient step: Adam's first step moves each weight by its learning rate
    actor_step = max((p.detach() - q).abs().max().item() for p, q in zip(policy.actor.parameters(), actor, strict=True))
    critic_step = max((p.detach() - q).abs().max().item() for p, q in zip(policy.critic.parameters(), critic, strict=True))
    assert actor_step == pytest.approx(1e-4, rel=1e-3)
    assert critic_step == pytest.approx(1e-3, rel=1e-3)
    # SB3 rewrites the groups' lr from its schedule before each update: the scale survives
    assert policy.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)


def test_policy_flushes_subnormals_on_one_thread():
    th.set_num_threads(2)
    try:
        DDPG(env=gym.make("Ball1D-v0"), seed=0, **paper_ddpg_kwargs(1))
        assert th.get_num_threads() == 1  # the flag below holds only in the calling thread
        assert th.tensor([1e-40]).item() == 0.0  # flushed: subnormal float32 values read as 0
    finally:
        th.set_flush_denormal(False)
        th.set_num_threads(1)


def _critic_step_without_gradient(**policy_kwargs: bool) -> tuple[np.ndarray, np.ndarray]:
    """:return: the critic's weights, and how far one step of its optimizer moves each when the TD error is 0"""
    kwargs = dict(paper_ddpg_kwargs(1), policy_kwargs=policy_kwargs)
    critic = DDPG(env=gym.make("Ball1D-v0"), seed=0, **kwargs).policy.critic
    weights = [p for p in critic.parameters() if p.dim() == 2]
    before = th.cat([w.detach().flatten() for w in weights])
    for parameter in critic.parameters():
        parameter.grad = th.zeros_like(parameter)
    critic.optimizer.step()
    return before.numpy(), (th.cat([w.detach().flatten() for w in weights]) - before).abs().numpy()


def test_coupled_decay_moves_each_weight_by_the_learning_rate_and_decoupled_by_its_share():
    # Adam divides the decay term by its own scale: with no TD error each weight moves by lr (1e-3) whatever its size,
    # which is how Ball-3D's critic decayed to a constant; AdamW shrinks each by lr * decay = 1e-5 of its size.
    weights, coupled = _critic_step_without_gradient()
    above_eps = np.abs(weights) > 1e-3  # the decay term 1e-2 * |w| well above Adam's eps (1e-8)
    np.testing.assert_allclose(coupled[above_eps], 1e-3, rtol=1e-3)
    weights, decoupled = _critic_step_without_gradient(decoupled_weight_decay=True)
    # float32 rounds w - 1e-5 w to ~1 % of the step
    np.testing.assert_allclose(decoupled, 1e-5 * np.abs(weights), rtol=0.05, atol=1e-12)


def test_saved_model_keeps_policy_settings(tmp_path):
    kwargs = dict(paper_ddpg_kwargs(1), policy_kwargs={"decoupled_weight_decay": True})
    model = DDPG(env=gym.make("Ball1D-v0"), seed=0, **kwargs)
    model.save(tmp_path / "ddpg.zip")
    loaded = DDPG.load(tmp_path / "ddpg.zip")
    assert isinstance(loaded.policy.actor.optimizer, ScaledLrAdam) and loaded.policy.actor.optimizer.lr_scale == 0.1
    assert isinstance(loaded.policy.critic.optimizer, th.optim.AdamW)
    obs = np.zeros((1, 3), dtype=np.float32)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_the_final_layers_start_near_zero_when_asked():
    def last_layers(policy: PaperDDPGPolicy) -> list[th.nn.Linear]:
        nets = (policy.actor.mu, policy.actor_target.mu, *policy.critic.q_networks, *policy.critic_target.q_networks)
        return [[m for m in net if isinstance(m, th.nn.Linear)][-1] for net in nets]

    torch_default = DDPG(env=gym.make("Ball3D-v0"), seed=0, **paper_ddpg_kwargs(3)).policy
    kwargs = dict(paper_ddpg_kwargs(3), policy_kwargs={"final_layer_init": 3e-3, "n_critics": 2})
    lillicrap = DDPG(env=gym.make("Ball3D-v0"), seed=0, **kwargs).policy
    assert max(layer.weight.abs().max().item() for layer in last_layers(torch_default)) > 0.05  # U[±1/sqrt(fan_in)]
    for layer in last_layers(lillicrap):
        assert max(layer.weight.abs().max().item(), layer.bias.abs().max().item()) <= 3e-3
        assert layer.weight.abs().max().item() > 1e-3  # drawn over the range, not zeroed
    actor, target = last_layers(lillicrap)[:2]
    assert th.equal(actor.weight, target.weight)  # the target networks start as the networks
    obs = th.as_tensor(gym.make("Ball3D-v0").observation_space.sample()[None])
    assert lillicrap.actor(obs).abs().max().item() < 0.05  # the initial policy: near zero
    hidden = next(m for m in lillicrap.actor.mu if isinstance(m, th.nn.Linear))
    assert hidden.weight.abs().max().item() > 0.05  # the hidden layers keep torch's default
    with pytest.raises(ValueError, match="final_layer_init"):
        DDPG(PaperDDPGPolicy, gym.make("Ball1D-v0"), policy_kwargs={"final_layer_init": 0.0})


def test_bad_values_raise():
    with pytest.raises(ValueError, match="lr_scale"):
        ScaledLrAdam([th.nn.Parameter(th.zeros(1))], lr_scale=0.0)
    with pytest.raises(ValueError, match="critic_weight_decay"):
        DDPG(PaperDDPGPolicy, gym.make("Ball1D-v0"), policy_kwargs={"critic_weight_decay": -1.0})


def _spread(dt: float, steps: int, n: int = 4000) -> float:
    np.random.seed(0)
    noise = OrnsteinUhlenbeckNoise(n_actions=n, dt=dt)
    for _ in range(steps):
        value = noise()
    return float(value.std())


def test_ou_noise_spread_follows_its_time_step():
    # dt = 1 (rlkit, kollerlukas/safe-explorer): stationary spread sigma / sqrt(1 - (1 - theta)^2) = 0.38 within ~10 steps
    assert _spread(1.0, 10) == pytest.approx(0.2 / np.sqrt(1 - 0.85**2), rel=0.1)
    # SB3's dt = 0.01: sigma * sqrt(dt * steps) after a few steps, still small after 10
    assert _spread(0.01, 10) == pytest.approx(0.2 * np.sqrt(0.1), rel=0.1)


def test_ou_noise_resets_to_zero_and_is_the_paper_default():
    noise = paper_ddpg_kwargs(2)["action_noise"]
    assert isinstance(noise, OrnsteinUhlenbeckNoise) and noise._dt == PAPER_OU_DT == 1.0
    assert noise._theta == 0.15 and noise._sigma.tolist() == [0.2, 0.2] and noise().shape == (2,)
    noise.reset()
    np.testing.assert_array_equal(noise.noise_prev, 0.0)
    assert paper_ddpg_kwargs(1, noise_dt=0.01)["action_noise"]._dt == 0.01
    assert "dt=1.0" in repr(noise)


@pytest.mark.parametrize(
    "kwargs", [{"n_actions": 0}, {"n_actions": 1.5}, {"n_actions": 1, "dt": 0}, {"n_actions": 1, "sigma": -1}]
)
def test_ou_noise_bad_values_raise(kwargs):
    with pytest.raises(ValueError, match="must be"):
        OrnsteinUhlenbeckNoise(**kwargs)
