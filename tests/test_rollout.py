"""collect_rollout against a scripted two-group vector env: each group is stepped on its own (send, then recv), and
the buffer must still line up step by step -- observation, action, reward, episode start, bootstrap value -- with the
values and log-probabilities computed afterwards matching the policy on the stored observations."""

from types import SimpleNamespace

import gymnasium as gym
import pytest
import torch

import ppo

OBS_DIM, ACT_DIM = 3, 2


class ScriptedGroups:
    """4 envs in 2 groups of 2. An env's observation is (env index, steps into its episode, last action's sum); its
    reward is that sum; episodes are truncated after 3 steps in group 0 and 5 steps in group 1. recv(i) fails unless
    send(i) came first and nothing else is outstanding for group i, as a worker's pipe would."""

    def __init__(self):
        self.num_envs = 4
        self.groups = [slice(0, 2), slice(2, 4)]
        self.horizon = [3, 3, 5, 5]
        self.single_observation_space = gym.spaces.Box(-10, 10, (OBS_DIM,))
        self.single_action_space = gym.spaces.Box(-1, 1, (ACT_DIM,))
        self.t = torch.zeros(4)
        self.sent = {}
        self.order = []

    def obs(self, envs, action_sum):
        return torch.stack([torch.tensor(envs, dtype=torch.float32), self.t[envs], action_sum], dim=1)

    def reset(self):
        return self.obs(list(range(4)), torch.zeros(4))

    def send(self, i, actions):
        assert i not in self.sent, f"group {i} sent twice without a recv"
        self.sent[i] = actions.clone()
        self.order.append(("send", i))

    def recv(self, i):
        actions = self.sent.pop(i)  # KeyError: recv without send
        self.order.append(("recv", i))
        envs = list(range(self.groups[i].start, self.groups[i].stop))
        action_sum = actions.sum(1)
        self.t[envs] += 1
        final_obs = self.obs(envs, action_sum)
        ended = self.t[envs] >= torch.tensor([self.horizon[e] for e in envs], dtype=torch.float32)
        self.t[envs] = torch.where(ended, 0.0, self.t[envs])
        obs = self.obs(envs, torch.where(ended, 0.0, action_sum))
        info = {}
        if ended.any():
            info = dict(final_observation=final_obs, _final_info=ended,
                        final_info=dict(episode=dict(success_once=torch.zeros(2, dtype=torch.bool))))
        return obs, action_sum, torch.zeros(2, dtype=torch.bool), ended, info


@pytest.fixture
def rollout():
    torch.manual_seed(0)
    envs = ScriptedGroups()
    agent = ppo.Agent(envs)
    agent.eval()
    args = SimpleNamespace(num_steps=7, reward_scale=0.5, bootstrap_at_done="always")
    buf = ppo.Rollout.empty(args.num_steps, envs.num_envs, (OBS_DIM,), (ACT_DIM,), "cpu")
    bounds = ppo.action_bounds(envs, "cpu")
    next_obs, next_done = envs.reset(), torch.zeros(envs.num_envs)
    out = ppo.collect_rollout(agent, envs, buf, next_obs, next_done, args, bounds, "cpu")
    return SimpleNamespace(envs=envs, agent=agent, args=args, buf=buf, out=out)


def test_each_group_is_sent_its_next_actions_right_after_its_own_step(rollout):
    order = rollout.envs.order
    assert order[:2] == [("send", 0), ("send", 1)]
    assert order[2:6] == [("recv", 0), ("send", 0), ("recv", 1), ("send", 1)]  # not recv 0, recv 1, send 0, send 1
    assert order.count(("recv", 0)) == order.count(("recv", 1)) == rollout.args.num_steps
    assert not rollout.envs.sent, "a step left outstanding at the rollout's end"


def test_rewards_observations_and_episode_starts_line_up_per_step(rollout):
    buf, scale = rollout.buf, rollout.args.reward_scale
    clamped = buf.actions.clamp(-1, 1)
    torch.testing.assert_close(buf.rewards, clamped.sum(-1) * scale)
    assert torch.equal(buf.obs[:, :, 0], torch.arange(4.0).expand(7, 4))  # each env's row holds its own observations
    for t in range(1, 7):
        for env in range(4):
            steps_in, horizon = float(buf.obs[t, env, 1]), rollout.envs.horizon[env]
            assert steps_in == t % horizon
            assert float(buf.dones[t, env]) == (steps_in == 0)
            # the observation that goes on shows the previous action of the same env, unless an episode began
            expected = 0.0 if steps_in == 0 else float(clamped[t - 1, env].sum())
            assert float(buf.obs[t, env, 2]) == pytest.approx(expected)
    next_obs, next_done, stats, wait = rollout.out
    assert torch.equal(next_obs[:, 1], torch.tensor([7 % 3, 7 % 3, 7 % 5, 7 % 5], dtype=torch.float32))
    assert wait >= 0 and int(stats.count) == 2 * (7 // 3) + 2 * (7 // 5)


def test_values_and_log_probabilities_are_the_policys_on_the_stored_steps(rollout):
    buf, agent = rollout.buf, rollout.agent
    with torch.no_grad():
        _, logprob, _, value = agent.get_action_and_value(buf.obs.flatten(0, 1), buf.actions.flatten(0, 1))
    torch.testing.assert_close(buf.values, value.view(7, 4))
    torch.testing.assert_close(buf.logprobs, logprob.view(7, 4))
    assert buf.logprobs.std() > 0, "all log-probabilities equal: the actions were not sampled per step"


def test_final_values_bootstrap_exactly_the_steps_that_ended_an_episode(rollout):
    buf, agent = rollout.buf, rollout.agent
    for t in range(7):
        for env in range(4):
            horizon = rollout.envs.horizon[env]
            if (t + 1) % horizon == 0:
                final_obs = torch.tensor([env, horizon, float(buf.actions[t, env].clamp(-1, 1).sum())])
                with torch.no_grad():
                    expected = float(agent.get_value(final_obs[None]))
                assert float(buf.final_values[t, env]) == pytest.approx(expected, abs=1e-5)
            else:
                assert float(buf.final_values[t, env]) == 0.0
