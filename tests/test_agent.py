"""The Agent section: architecture, orthogonal initialisation, the Gaussian policy's outputs; and a side-effect-free
import."""

import math
import os
import subprocess
import sys
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import REPO

import ppo

OBS_DIM, ACT_DIM = 11, 3


def fake_envs(obs_shape=(OBS_DIM,), act_dim=ACT_DIM):
    return SimpleNamespace(
        single_observation_space=gym.spaces.Box(-np.inf, np.inf, shape=obs_shape, dtype=np.float32),
        single_action_space=gym.spaces.Box(-1.0, 1.0, shape=(act_dim,), dtype=np.float32),
    )


@pytest.fixture
def agent():
    torch.manual_seed(0)
    return ppo.Agent(fake_envs())


def linears(seq: nn.Sequential) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


def test_critic_and_actor_layer_shapes(agent):
    for net, out_dim in ((agent.critic, 1), (agent.actor_mean, ACT_DIM)):
        dims = [(lin.in_features, lin.out_features) for lin in linears(net)]
        assert dims == [(OBS_DIM, 256), (256, 256), (256, 256), (256, out_dim)]
        assert [type(m) for m in net] == [nn.Linear, nn.Tanh] * 3 + [nn.Linear]


def test_multidimensional_observation_is_flattened_in_the_input_size():
    agent = ppo.Agent(fake_envs(obs_shape=(2, 5)))
    assert linears(agent.critic)[0].in_features == 10
    assert linears(agent.actor_mean)[0].in_features == 10


def test_actor_logstd_starts_at_minus_half(agent):
    assert isinstance(agent.actor_logstd, nn.Parameter)
    assert tuple(agent.actor_logstd.shape) == (1, ACT_DIM)
    assert torch.equal(agent.actor_logstd.detach(), torch.full((1, ACT_DIM), -0.5))


def assert_orthogonal_with_gain(weight: torch.Tensor, gain: float):
    w = weight.detach().double()
    gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w  # the smaller dimension's Gram matrix
    eye = torch.eye(gram.shape[0], dtype=torch.float64)
    torch.testing.assert_close(gram, gain**2 * eye, atol=1e-5 * max(1.0, gain**2), rtol=0)


@pytest.mark.parametrize("net, out_gain", [("critic", 1.0), ("actor_mean", 0.01 * math.sqrt(2))])
def test_orthogonal_init_gains_and_zero_biases(agent, net, out_gain):
    layers = linears(getattr(agent, net))
    gains = [math.sqrt(2)] * 3 + [out_gain]
    for lin, gain in zip(layers, gains, strict=True):
        assert_orthogonal_with_gain(lin.weight, gain)
        assert torch.count_nonzero(lin.bias) == 0


def test_orthogonality_check_would_catch_a_wrong_gain(agent):
    # guards the helper itself: the default PyTorch init or a wrong gain must not pass
    with pytest.raises(AssertionError):
        assert_orthogonal_with_gain(linears(agent.critic)[-1].weight, math.sqrt(2))
    with pytest.raises(AssertionError):
        assert_orthogonal_with_gain(nn.Linear(256, 256).weight, math.sqrt(2))


def test_deterministic_action_is_the_actor_mean(agent):
    x = torch.randn(5, OBS_DIM)
    with torch.no_grad():
        torch.testing.assert_close(agent.get_action(x, deterministic=True), agent.actor_mean(x), rtol=0, atol=0)


def test_stochastic_action_has_the_policy_spread():
    torch.manual_seed(1)
    agent = ppo.Agent(fake_envs())
    x = torch.randn(1, OBS_DIM).expand(4000, OBS_DIM)
    with torch.no_grad():
        a = agent.get_action(x)
        mean = agent.actor_mean(x[:1])
    assert a.shape == (4000, ACT_DIM)
    torch.testing.assert_close(a.mean(0), mean[0], atol=0.05, rtol=0)
    torch.testing.assert_close(a.std(0), torch.full((ACT_DIM,), math.exp(-0.5)), atol=0.03, rtol=0)


def test_get_value_is_the_critic(agent):
    x = torch.randn(6, OBS_DIM)
    with torch.no_grad():
        assert agent.get_value(x).shape == (6, 1)
        torch.testing.assert_close(agent.get_value(x), agent.critic(x), rtol=0, atol=0)


def normal_logprob_and_entropy(action, mean, logstd):
    """Diagonal Gaussian, written out: log N(a; mu, sigma) and its entropy, summed over action dims."""
    logstd = logstd.expand_as(mean)
    var = torch.exp(2 * logstd)
    logprob = -((action - mean) ** 2) / (2 * var) - logstd - 0.5 * math.log(2 * math.pi)
    entropy = 0.5 + 0.5 * math.log(2 * math.pi) + logstd
    return logprob.sum(1), entropy.sum(1)


def test_get_action_and_value_shapes_and_gaussian_formulas():
    torch.manual_seed(2)
    agent = ppo.Agent(fake_envs())
    with torch.no_grad():
        agent.actor_logstd.copy_(torch.tensor([[-0.5, 0.3, -1.2]]))  # distinct per-dim stds
    x = torch.randn(7, OBS_DIM)
    with torch.no_grad():
        action, logprob, entropy, value = agent.get_action_and_value(x)
        mean = agent.actor_mean(x)
    assert action.shape == (7, ACT_DIM)
    assert logprob.shape == (7,)
    assert entropy.shape == (7,)
    assert value.shape == (7, 1)
    exp_logprob, exp_entropy = normal_logprob_and_entropy(action, mean, agent.actor_logstd.detach())
    torch.testing.assert_close(logprob, exp_logprob, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(entropy, exp_entropy, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(value, agent.critic(x).detach(), rtol=0, atol=0)


def test_given_action_is_evaluated_not_resampled():
    torch.manual_seed(3)
    agent = ppo.Agent(fake_envs())
    x = torch.randn(4, OBS_DIM)
    given = torch.randn(4, ACT_DIM) * 2
    with torch.no_grad():
        action, logprob, entropy, _ = agent.get_action_and_value(x, given)
        exp_logprob, exp_entropy = normal_logprob_and_entropy(given, agent.actor_mean(x), agent.actor_logstd)
    assert torch.equal(action, given)
    torch.testing.assert_close(logprob, exp_logprob, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(entropy, exp_entropy, atol=1e-5, rtol=1e-5)


def test_logprob_gradients_reach_actor_and_logstd_only():
    agent = ppo.Agent(fake_envs())
    x, a = torch.randn(3, OBS_DIM), torch.randn(3, ACT_DIM)
    _, logprob, _, _ = agent.get_action_and_value(x, a)
    logprob.sum().backward()
    assert agent.actor_logstd.grad is not None and torch.count_nonzero(agent.actor_logstd.grad) > 0
    assert all(p.grad is not None for p in agent.actor_mean.parameters())
    assert all(p.grad is None for p in agent.critic.parameters())


def test_default_agent_holds_upstreams_weights_only():
    """Upstream's checkpoints (bare state_dicts) load as they are: normalisation adds its buffers only when asked."""
    upstream = {"actor_logstd"} | {
        f"{net}.{i}.{p}" for net in ("critic", "actor_mean") for i in (0, 2, 4, 6) for p in ("weight", "bias")
    }
    assert set(ppo.Agent(fake_envs()).state_dict()) == upstream
    assert set(ppo.Agent(fake_envs(), norm_obs=True).state_dict()) == upstream | {
        "obs_norm.mean",
        "obs_norm.var",
        "obs_norm.count",
    }


def test_obs_norm_holds_the_mean_and_variance_of_every_batch_so_far():
    torch.manual_seed(4)
    norm = ppo.ObsNorm(OBS_DIM)
    batches = [
        torch.randn(n, OBS_DIM) * torch.linspace(0.01, 3, OBS_DIM) + shift
        for n, shift in ((50, 0.0), (200, 2.0), (30, -5.0))
    ]  # batches of other sizes, scales and means
    for batch in batches:
        norm.update(batch)
    seen = torch.cat(batches).double()
    assert int(norm.count) == len(seen)
    torch.testing.assert_close(norm.mean.double(), seen.mean(0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(norm.var.double(), seen.var(0, unbiased=False), rtol=1e-4, atol=1e-6)


def test_both_networks_see_the_normalised_observations_clipped():
    torch.manual_seed(5)
    agent = ppo.Agent(fake_envs(), norm_obs=True)
    agent.obs_norm.update(torch.randn(100, OBS_DIM) * 0.05 + 1.0)  # centimetre-scale spread around 1
    x = torch.randn(6, OBS_DIM) * 0.05 + 1.0
    x[0, 0] = 100.0  # an outlier: 2,000 standard deviations out
    seen = (x - agent.obs_norm.mean) / torch.sqrt(agent.obs_norm.var + 1e-6)
    assert seen.abs()[1:].max() > 1 and seen[0, 0] > 10
    seen = seen.clamp(-10, 10)
    with torch.no_grad():
        _, _, _, value = agent.get_action_and_value(x)
        torch.testing.assert_close(value, agent.critic(seen), rtol=0, atol=1e-6)
        torch.testing.assert_close(agent.get_action(x, deterministic=True), agent.actor_mean(seen), rtol=0, atol=1e-6)


def test_import_has_no_side_effects(tmp_path):
    """`import ppo` must not parse sys.argv, import ManiSkill or build envs, nor write runs/."""
    code = (
        "import sys; import ppo; "
        "assert 'mani_skill.envs' not in sys.modules and 'sapien' not in sys.modules, 'import pulled in ManiSkill'; "
        "print('imported', ppo.Args().env_id)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "--bogus-flag", "--num-envs", "0", "--env-id", "Nope-v0"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "imported PickCube-v1" in proc.stdout
    assert "error:" not in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "runs").exists()
