"""ppo_loss on tiny cases whose expected numbers are worked out by hand in the comments."""

import math
from types import SimpleNamespace

import pytest
import torch

import ppo


def make_args(clip_vloss=False, ent_coef=0.0, vf_coef=0.5, clip_coef=0.2, mean_l2_coef=0.0):
    args = ppo.Args()
    args.clip_coef, args.clip_vloss, args.ent_coef, args.vf_coef = clip_coef, clip_vloss, ent_coef, vf_coef
    args.mean_l2_coef = mean_l2_coef
    return args


def call(ratios, advantages, newvalue, oldvalue, returns, entropy, args, oldlogprob=None, mean=None):
    """ppo_loss on float64 lists; the policy's mean defaults to 0 (2-dim actions in [-1, 1])."""
    ratios = torch.tensor(ratios, dtype=torch.float64)
    old = torch.tensor(oldlogprob, dtype=torch.float64) if oldlogprob is not None else torch.zeros_like(ratios)
    new = old + torch.log(ratios)
    mean = torch.tensor(mean if mean is not None else [[0.0, 0.0]] * len(ratios), dtype=torch.float64)
    return ppo.ppo_loss(
        new,
        old,
        torch.tensor(advantages, dtype=torch.float64),
        torch.tensor(newvalue, dtype=torch.float64).view(-1, 1),
        torch.tensor(oldvalue, dtype=torch.float64),
        torch.tensor(returns, dtype=torch.float64),
        torch.tensor(entropy, dtype=torch.float64),
        mean,
        args,
    )


def close(a, b):
    assert float(a) == pytest.approx(b, abs=1e-9), (float(a), b)


def test_ratio_inside_clip_range_is_unclipped():
    args = make_args()
    # ratios 1.1 and 0.9 lie inside [0.8, 1.2]: pg = mean(-A * r) = mean(-2*1.1, -(-1)*0.9) = (-2.2 + 0.9) / 2
    loss, s = call(
        [1.1, 0.9],
        [2.0, -1.0],
        newvalue=[1.0, 1.0],
        oldvalue=[1.0, 1.0],
        returns=[1.0, 1.0],
        entropy=[0.3, 0.5],
        args=args,
        oldlogprob=[-1.3, 0.4],
    )
    close(s["policy_loss"], (-2.2 + 0.9) / 2)
    close(s["clipfrac"], 0.0)
    close(s["value_loss"], 0.0)
    close(s["entropy"], 0.4)
    close(loss, (-2.2 + 0.9) / 2)  # ent_coef 0, value loss 0
    # approx_kl = mean((r - 1) - log r); old_approx_kl = mean(-log r)
    close(s["approx_kl"], ((0.1 - math.log(1.1)) + (-0.1 - math.log(0.9))) / 2)
    close(s["old_approx_kl"], (-math.log(1.1) - math.log(0.9)) / 2)


def test_clipping_active_for_positive_and_negative_advantages():
    args = make_args()
    ratios = [1.5, 0.5, 1.5, 0.5]
    advs = [1.0, -1.0, -1.0, 1.0]
    # r=1.5, A=+1: max(-1.5, -1.2) = -1.2   clipped: no extra credit for moving further up
    # r=0.5, A=-1: max( 0.5,  0.8) =  0.8   clipped: no extra credit for moving further down
    # r=1.5, A=-1: max( 1.5,  1.2) =  1.5   pessimistic side: unclipped
    # r=0.5, A=+1: max(-0.5, -0.8) = -0.5   pessimistic side: unclipped
    loss, s = call(
        ratios, advs, newvalue=[0.0] * 4, oldvalue=[0.0] * 4, returns=[0.0] * 4, entropy=[1.0] * 4, args=args
    )
    close(s["policy_loss"], (-1.2 + 0.8 + 1.5 - 0.5) / 4)
    close(s["clipfrac"], 1.0)  # all four |r - 1| = 0.5 > 0.2
    expected_kl = 2 * (0.5 - math.log(1.5)) + 2 * (-0.5 - math.log(0.5))
    close(s["approx_kl"], expected_kl / 4)


def test_clipped_objective_has_no_gradient_where_it_is_clipped():
    args = make_args()
    old = torch.zeros(2, dtype=torch.float64)
    new = torch.log(torch.tensor([1.5, 1.1], dtype=torch.float64)).requires_grad_()
    loss, _ = ppo.ppo_loss(
        new,
        old,
        torch.tensor([1.0, 1.0], dtype=torch.float64),
        torch.zeros(2, 1, dtype=torch.float64),
        torch.zeros(2, dtype=torch.float64),
        torch.zeros(2, dtype=torch.float64),
        torch.zeros(2, dtype=torch.float64),
        torch.zeros(2, 2, dtype=torch.float64),
        args,
    )
    loss.backward()
    # d/dlogp of mean(-A r) = -A r / 2 for the unclipped sample; 0 for the clipped one
    close(new.grad[0], 0.0)
    close(new.grad[1], -1.1 / 2)


def test_clipfrac_counts_only_samples_outside_the_range():
    args = make_args(clip_coef=0.1)
    # |r - 1| = 0.05, 0.15, 0.3, 0.0 against 0.1: two of four outside
    _, s = call([1.05, 0.85, 1.3, 1.0], [1.0, 1.0, 1.0, 1.0], [0.0] * 4, [0.0] * 4, [0.0] * 4, [0.0] * 4, args)
    close(s["clipfrac"], 0.5)
    # r=1.05: -1.05; r=0.85: max(-0.85, -0.9) = -0.85; r=1.3: max(-1.3, -1.1) = -1.1; r=1.0: -1.0
    close(s["policy_loss"], (-1.05 - 0.85 - 1.1 - 1.0) / 4)


def test_value_loss_unclipped():
    args = make_args(clip_vloss=False, vf_coef=0.5)
    # new values 2.0 and -1.0, returns 1.0 and 1.0: 0.5 * mean(1^2, 2^2) = 1.25 (oldvalue is ignored)
    loss, s = call(
        [1.0, 1.0],
        [0.0, 0.0],
        newvalue=[2.0, -1.0],
        oldvalue=[5.0, -5.0],
        returns=[1.0, 1.0],
        entropy=[0.0, 0.0],
        args=args,
    )
    close(s["value_loss"], 1.25)
    close(loss, 0.5 * 1.25)


def test_value_loss_clipped_takes_the_larger_error():
    args = make_args(clip_vloss=True, vf_coef=0.5, clip_coef=0.2)
    # sample 1: old 0.0, new 1.0 -> clipped 0.2; return 1.0: max((1-1)^2, (0.2-1)^2) = 0.64
    # sample 2: old 0.0, new 0.1 -> inside the range, clipped = 0.1; return 2.0: max(1.9^2, 1.9^2) = 3.61
    # sample 3: old 1.0, new 0.0 -> clipped 0.8; return -1.0: max(1^2, 1.8^2) = 3.24
    # sample 4: old 0.0, new 2.0 -> clipped 0.2; return 3.0: max(1^2, 2.8^2) = 7.84
    # sample 5: old 0.0, new -1.0 -> clipped -0.2; return 1.0: max(2^2, 1.2^2) = 4.0 (unclipped is larger)
    values = dict(
        newvalue=[1.0, 0.1, 0.0, 2.0, -1.0], oldvalue=[0.0, 0.0, 1.0, 0.0, 0.0], returns=[1.0, 2.0, -1.0, 3.0, 1.0]
    )
    loss, s = call([1.0] * 5, [0.0] * 5, **values, entropy=[0.0] * 5, args=args)
    expected = 0.5 * (0.64 + 3.61 + 3.24 + 7.84 + 4.0) / 5
    close(s["value_loss"], expected)
    close(loss, 0.5 * expected)
    # with clip_vloss off the same inputs give 0.5 * mean(0, 1.9^2, 1, 1, 4)
    _, s_off = call([1.0] * 5, [0.0] * 5, **values, entropy=[0.0] * 5, args=make_args(clip_vloss=False))
    close(s_off["value_loss"], 0.5 * (0.0 + 3.61 + 1.0 + 1.0 + 4.0) / 5)


def test_total_loss_combines_terms_with_their_coefficients():
    args = make_args(ent_coef=0.01, vf_coef=0.25)
    # pg: r=1.1, A=1 -> -1.1 ; r=1.0, A=3 -> -3.0 ; mean -2.05
    # v : 0.5 * mean((0.5-0)^2, (1-3)^2) = 0.5 * (0.25 + 4) / 2 = 1.0625
    # entropy mean (2 + 4) / 2 = 3
    loss, s = call(
        [1.1, 1.0],
        [1.0, 3.0],
        newvalue=[0.5, 1.0],
        oldvalue=[0.0, 0.0],
        returns=[0.0, 3.0],
        entropy=[2.0, 4.0],
        args=args,
    )
    close(s["policy_loss"], -2.05)
    close(s["value_loss"], 1.0625)
    close(s["entropy"], 3.0)
    close(loss, -2.05 - 0.01 * 3.0 + 0.25 * 1.0625)


def test_mean_l2_loss_is_the_squared_mean_summed_over_dimensions():
    # means (0.5, 0) and (0.1, -0.2): mean(0.25, 0.01 + 0.04) = 0.15
    loss, s = call([1.0, 1.0], *[[0.0, 0.0]] * 5, make_args(mean_l2_coef=0.1), mean=[[0.5, 0.0], [0.1, -0.2]])
    close(s["mean_l2_loss"], 0.15)
    close(loss, 0.1 * 0.15)  # the other terms are 0
    # past the action bounds too: means (2, 0) and (0, 0): mean(4, 0) = 2
    loss, s = call([1.0, 1.0], *[[0.0, 0.0]] * 5, make_args(mean_l2_coef=0.1), mean=[[2.0, 0.0], [0.0, 0.0]])
    close(loss, 0.1 * 2.0)


def agent_update(start=(3.0, 0.0), mean_l2_coef=0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's mean for a 2-dim action in [-1, 1] starts at `start` for every observation; one update (4 epochs
    of 2 minibatches) on a batch whose advantages are all 0. Returns the mean before and after."""
    torch.manual_seed(0)
    space = SimpleNamespace(shape=(3,))
    agent = ppo.Agent(SimpleNamespace(single_observation_space=space, single_action_space=SimpleNamespace(shape=(2,))))
    with torch.no_grad():
        agent.actor_mean[-1].weight.zero_()
        agent.actor_mean[-1].bias.copy_(torch.tensor(start))
    buf = ppo.Rollout.empty(8, 4, (3,), (2,), "cpu")
    buf.obs.copy_(torch.randn(3))  # one observation throughout: every sample's mean moves alike
    buf.actions.copy_(agent.get_action(buf.obs.flatten(0, 1)).detach().view_as(buf.actions).clamp(-1, 1))
    with torch.no_grad():
        _, logprob, _, value = agent.get_action_and_value(buf.obs.flatten(0, 1), buf.actions.flatten(0, 1))
    buf.logprobs.copy_(logprob.view(8, 4))
    buf.values.copy_(value.view(8, 4))
    args = ppo.Args(num_minibatches=2, update_epochs=4, target_kl=None, mean_l2_coef=mean_l2_coef)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3, eps=1e-5)
    before = agent.actor_mean(buf.obs[0]).detach()
    ppo.ppo_update(agent, optimizer, buf, torch.zeros(8, 4), buf.values.clone(), args)
    return before, agent.actor_mean(buf.obs[0]).detach()


def test_without_the_penalty_zero_advantages_move_no_mean():
    # a mean past a bound: every sampled action clipped to 1 looked alike, so only the penalty could pull it back
    before, after = agent_update()
    assert (before[:, 0] == 3.0).all() and torch.equal(before, after)
    before, after = agent_update(mean_l2_coef=0.1)
    assert (after[:, 0] < 3.0 - 0.1).all()  # 8 Adam steps of 1e-3 on each of the last layer's 257 parameters


def test_mean_l2_loss_pulls_a_mean_inside_the_bounds_toward_0():
    before, after = agent_update(start=(0.0, 0.5), mean_l2_coef=0.1)
    assert (before[:, 1] == 0.5).all()
    assert (after[:, 1] < 0.5 - 0.1).all()
    assert (after[:, 0] == 0).all()  # at 0 already: no gradient


def test_stats_are_detached_scalars():
    args = make_args()
    new = torch.zeros(3, requires_grad=True)
    _, s = ppo.ppo_loss(
        new,
        torch.zeros(3),
        torch.ones(3),
        torch.zeros(3, 1, requires_grad=True),
        torch.zeros(3),
        torch.ones(3),
        torch.ones(3),
        torch.zeros(3, 2),
        args,
    )
    assert set(s) >= {"policy_loss", "value_loss", "entropy", "mean_l2_loss", "old_approx_kl", "approx_kl", "clipfrac"}
    for k, v in s.items():
        assert v.dim() == 0 and not v.requires_grad, k
