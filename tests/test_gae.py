"""compute_gae against independent, deliberately naive per-environment references."""

import pytest
import torch

import ppo


def boot_value(s, values, dones, final_values, next_value, next_done, env):
    """V_boot(s): the value of the state reached after step s; 0 past a done unless final_values[s] bootstraps it."""
    T = values.shape[0]
    nd = float(next_done[env]) if s == T - 1 else float(dones[s + 1, env])
    nv = float(next_value[env]) if s == T - 1 else float(values[s + 1, env])
    return (1.0 - nd) * nv + float(final_values[s, env])


def episode_end(t, dones, next_done, env):
    """Index one past the last step of t's segment: the next episode start, or the rollout's end."""
    T = dones.shape[0]
    end = t + 1
    while end < T and float(dones[end, env]) == 0.0:
        end += 1
    return end


def reference_gae(rewards, values, dones, final_values, next_value, next_done, gamma, lam):
    """Standard GAE: for each env walk backwards; a done at t+1 cuts the recursion (and the bootstrap)."""
    T, N = rewards.shape
    adv = torch.zeros(T, N, dtype=torch.float64)
    for env in range(N):
        running = 0.0
        for t in reversed(range(T)):
            if t == T - 1:
                cont = 1.0 - float(next_done[env])
            else:
                cont = 1.0 - float(dones[t + 1, env])
            delta = (
                float(rewards[t, env])
                + gamma * boot_value(t, values, dones, final_values, next_value, next_done, env)
                - float(values[t, env])
            )
            running = delta + gamma * lam * cont * running
            adv[t, env] = running
    return adv


def reference_finite_horizon_gae(rewards, values, dones, final_values, next_value, next_done, gamma, lam):
    """GAE paper eq. 16 over each episode segment, normalised: sum_k lam^(k-1) G_t^(k) / sum_k lam^(k-1) - V(t),
    G_t^(k) = sum_{i<k} gamma^i r_{t+i} + gamma^k V_boot(t+k-1), k = 1..steps left in the segment."""
    T, N = rewards.shape
    adv = torch.zeros(T, N, dtype=torch.float64)
    for env in range(N):
        for t in range(T):
            n = episode_end(t, dones, next_done, env) - t
            num = den = 0.0
            for k in range(1, n + 1):
                g = sum(gamma**i * float(rewards[t + i, env]) for i in range(k))
                g += gamma**k * boot_value(t + k - 1, values, dones, final_values, next_value, next_done, env)
                num += lam ** (k - 1) * g
                den += lam ** (k - 1)
            adv[t, env] = num / den - float(values[t, env])
    return adv


def random_rollout(seed, T=12, N=4):
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(T, N, generator=g)
    values = torch.randn(T, N, generator=g)
    dones = (torch.rand(T, N, generator=g) < 0.25).float()
    dones[0] = torch.tensor([1.0, 0.0, 0.0, 0.0])[:N]  # the first obs may itself begin an episode
    dones[3, 0] = dones[4, 0] = 1.0  # back-to-back episode ends (a 1-step episode)
    dones[:, N - 1] = 0.0  # one env never finishes inside the rollout
    # final_values[t] bootstraps the episode that ended at step t (dones[t+1] or next_done); some end unbootstrapped
    ended = torch.cat([dones[1:], torch.zeros(1, N)])
    next_done = torch.tensor([1.0, 0.0, 1.0, 0.0])[:N]
    ended[T - 1] = next_done
    bootstrapped = ended * (torch.rand(T, N, generator=g) < 0.7).float()
    final_values = torch.randn(T, N, generator=g) * bootstrapped
    next_value = torch.randn(N, generator=g)
    assert 0 < float(ended[:-1].sum()), "the rollout must hold episode ends"
    return rewards, values, dones, final_values, next_value, next_done


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("gamma, lam", [(0.8, 0.9), (0.99, 0.95), (0.5, 0.0), (0.7, 1.0)])
def test_standard_gae_matches_naive_reference(seed, gamma, lam):
    r, v, d, fv, nv, nd = random_rollout(seed)
    adv, ret = ppo.compute_gae(r, v, d, fv, nv, nd, gamma, lam)
    expected = reference_gae(r, v, d, fv, nv, nd, gamma, lam)
    torch.testing.assert_close(adv.double(), expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ret, adv + v, atol=0, rtol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("gamma, lam", [(0.8, 0.9), (0.99, 0.95), (0.5, 0.3), (0.7, 1.0)])
def test_finite_horizon_gae_matches_eq16_reference(seed, gamma, lam):
    r, v, d, fv, nv, nd = random_rollout(seed)
    adv, ret = ppo.compute_gae(r, v, d, fv, nv, nd, gamma, lam, finite_horizon_gae=True)
    expected = reference_finite_horizon_gae(r, v, d, fv, nv, nd, gamma, lam)
    torch.testing.assert_close(adv.double(), expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ret, adv + v, atol=0, rtol=0)


def test_finite_horizon_differs_from_standard_when_segments_are_long():
    r, v, d, fv, nv, nd = random_rollout(5)
    std, _ = ppo.compute_gae(r, v, d, fv, nv, nd, 0.9, 0.9)
    fin, _ = ppo.compute_gae(r, v, d, fv, nv, nd, 0.9, 0.9, finite_horizon_gae=True)
    assert not torch.allclose(std, fin, atol=1e-3)


def test_finite_horizon_with_lambda_zero_is_the_one_step_td_error():
    r, v, d, fv, nv, nd = random_rollout(7)
    adv, _ = ppo.compute_gae(r, v, d, fv, nv, nd, 0.9, 0.0, finite_horizon_gae=True)
    td, _ = ppo.compute_gae(r, v, d, fv, nv, nd, 0.9, 0.0)
    torch.testing.assert_close(adv, td, atol=1e-6, rtol=1e-6)


def test_standard_gae_tiny_hand_computed_case():
    # 1 env, 3 steps. The episode ends after step 1 (obs[2] starts a new one) and is bootstrapped with V(final) = 0.7;
    # the rollout continues into an unfinished episode with V(next obs) = 2.0.
    gamma, lam = 0.5, 0.5
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[0.0], [0.0], [1.0]])
    final_values = torch.tensor([[0.0], [0.7], [0.0]])
    next_value, next_done = torch.tensor([2.0]), torch.tensor([0.0])
    # by hand:
    # t=2: delta = 3 + 0.5*2.0 - 1.5 = 2.5                 A2 = 2.5
    # t=1: delta = 2 + 0.5*0.7 - 1.0 = 1.35 (no V(obs[2])) A1 = 1.35 (the episode boundary stops A2 flowing back)
    # t=0: delta = 1 + 0.5*1.0 - 0.5 = 1.0                 A0 = 1.0 + 0.25*1.35 = 1.3375
    adv, ret = ppo.compute_gae(rewards, values, dones, final_values, next_value, next_done, gamma, lam)
    torch.testing.assert_close(adv, torch.tensor([[1.3375], [1.35], [2.5]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(ret, torch.tensor([[1.8375], [2.35], [4.0]]), atol=1e-6, rtol=0)


def test_done_after_last_step_drops_next_value():
    # next_done = 1 means obs after the rollout begins a new episode: next_value must not be used, final_values is
    rewards, values = torch.tensor([[1.0]]), torch.tensor([[0.25]])
    dones, final_values = torch.tensor([[0.0]]), torch.tensor([[0.5]])
    adv, _ = ppo.compute_gae(rewards, values, dones, final_values, torch.tensor([100.0]), torch.tensor([1.0]), 0.9, 0.9)
    torch.testing.assert_close(adv, torch.tensor([[1.0 + 0.9 * 0.5 - 0.25]]), atol=1e-6, rtol=0)
