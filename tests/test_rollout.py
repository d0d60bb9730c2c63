"""collect_rollout against a scripted vector env: the buffer must line up step by step -- observation, action,
reward, episode start, bootstrap value -- with the values and log-probabilities computed after the rollout matching the
policy on the stored observations. (The CPU workers' rollouts, which run this same function, are in test_envs.py.)"""

from types import SimpleNamespace

import gymnasium as gym
import pytest
import torch

import ppo

OBS_DIM, ACT_DIM = 3, 2


class ScriptedEnvs:
    """4 envs. An env's observation is (env index, steps into its episode, last action's sum); its reward is that sum;
    episodes are truncated after 3 steps in envs 0 and 1 and after 5 steps in envs 2 and 3."""

    def __init__(self):
        self.num_envs = 4
        self.horizon = torch.tensor([3.0, 3.0, 5.0, 5.0])
        self.single_observation_space = gym.spaces.Box(-10, 10, (OBS_DIM,))
        self.single_action_space = gym.spaces.Box(-1, 1, (ACT_DIM,))
        self.t = torch.zeros(4)

    def obs(self, action_sum):
        return torch.stack([torch.arange(4.0), self.t, action_sum], dim=1)

    def reset(self):
        return self.obs(torch.zeros(4))

    def step(self, actions):
        action_sum = actions.sum(1)
        self.t += 1
        final_obs = self.obs(action_sum)
        ended = self.t >= self.horizon
        self.t = torch.where(ended, 0.0, self.t)
        obs = self.obs(torch.where(ended, 0.0, action_sum))
        info = {}
        if ended.any():
            info = dict(
                final_observation=final_obs,
                _final_info=ended,
                final_info=dict(episode=dict(success_once=torch.zeros(4, dtype=torch.bool))),
            )
        return obs, action_sum, torch.zeros(4, dtype=torch.bool), ended, info


@pytest.fixture
def rollout():
    torch.manual_seed(0)
    envs = ScriptedEnvs()
    agent = ppo.Agent(envs)
    agent.eval()
    args = SimpleNamespace(num_steps=7, reward_scale=0.5, bootstrap_at_done="always")
    buf = ppo.Rollout.empty(args.num_steps, envs.num_envs, (OBS_DIM,), (ACT_DIM,), "cpu")
    next_obs, next_done = envs.reset(), torch.zeros(envs.num_envs)
    out = ppo.collect_rollout(agent, envs, buf, next_obs, next_done, args, "cpu")
    return SimpleNamespace(envs=envs, agent=agent, args=args, buf=buf, out=out)


def test_rewards_observations_and_episode_starts_line_up_per_step(rollout):
    buf, scale = rollout.buf, rollout.args.reward_scale
    clamped = buf.actions.clamp(-1, 1)
    torch.testing.assert_close(buf.rewards, clamped.sum(-1) * scale)
    assert torch.equal(buf.obs[:, :, 0], torch.arange(4.0).expand(7, 4))  # each env's row holds its own observations
    for t in range(1, 7):
        for env in range(4):
            steps_in, horizon = float(buf.obs[t, env, 1]), int(rollout.envs.horizon[env])
            assert steps_in == t % horizon
            assert float(buf.dones[t, env]) == (steps_in == 0)
            # the observation that goes on shows the previous action of the same env, unless an episode began
            expected = 0.0 if steps_in == 0 else float(clamped[t - 1, env].sum())
            assert float(buf.obs[t, env, 2]) == pytest.approx(expected)
    next_obs, next_done, stats = rollout.out
    assert torch.equal(next_obs[:, 1], torch.tensor([7 % 3, 7 % 3, 7 % 5, 7 % 5], dtype=torch.float32))
    assert int(stats.count) == 2 * (7 // 3) + 2 * (7 // 5)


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
            horizon = int(rollout.envs.horizon[env])
            if (t + 1) % horizon == 0:
                final_obs = torch.tensor([env, horizon, float(buf.actions[t, env].clamp(-1, 1).sum())])
                with torch.no_grad():
                    expected = float(agent.get_value(final_obs[None]))
                assert float(buf.final_values[t, env]) == pytest.approx(expected, abs=1e-5)
            else:
                assert float(buf.final_values[t, env]) == 0.0
