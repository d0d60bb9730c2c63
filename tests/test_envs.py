"""The envs seam: how CPU envs are shared among worker processes, that a worker's batch of envs is seen exactly as
one env per process would be, that the rollouts and evaluations the workers run themselves are the trainer's policy on
its envs, and the pool's protocol: a worker that dies, hangs or raises becomes one EnvWorkerError naming it."""

import functools
import math
import os
import re
import signal
import time
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import ppo


@pytest.mark.parametrize(
    "num_envs, max_workers, expected",
    [
        (16, 2, 2),
        (16, 3, 2),
        (16, 16, 16),
        (16, 64, 16),
        (8, 4, 4),
        (2, 2, 2),
        (7, 2, 1),
        (9, 4, 3),
        (1, 8, 1),
    ],
)
def test_env_worker_count_shares_the_envs_evenly(num_envs, max_workers, expected):
    workers = ppo.env_worker_count(num_envs, max_workers)
    assert workers == expected
    assert num_envs % workers == 0 and workers <= max_workers


def make_pushcube(env_workers: int, for_eval: bool = False, **kwargs):
    """4 PushCube-v1 CPU envs (training or eval) in `env_workers` processes."""
    args, backend = ppo.resolve_args(
        ppo.Args(
            env_id="PushCube-v1",
            sim_backend="cpu",
            num_envs=4,
            num_eval_envs=4,
            num_eval_steps=50,
            env_workers=env_workers,
            capture_video=False,
            **kwargs,
        ),
        cuda_available=False,
    )
    envs = ppo.make_envs(args, backend, 4, torch.device("cpu"), for_eval=for_eval)
    assert envs.num_envs == 4 and len(envs.processes) == env_workers == len(envs.groups)
    return args, envs


def first_episode(env_workers: int):
    """A 50-step rollout from a seeded reset of 4 PushCube-v1 CPU envs in `env_workers` processes, by a policy whose
    every action is one fixed vector: log std -inf (no noise) and a mean of its output layer's bias alone, since a
    matmul's last bits depend on how many rows it has, and one process per env has 1 row where 2 of 2 have 2."""
    args, envs = make_pushcube(env_workers, num_steps=50)
    try:
        agent = ppo.Agent(envs)
        with torch.no_grad():
            agent.actor_logstd.fill_(-math.inf)
            agent.actor_mean[-1].weight.zero_()
            agent.actor_mean[-1].bias.copy_(torch.linspace(-0.8, 0.8, envs.single_action_space.shape[0]))
        buf = ppo.Rollout.empty(50, 4, envs.single_observation_space.shape, envs.single_action_space.shape, "cpu")
        _, next_done, _ = envs.rollout(agent, buf, envs.reset(seed=11), torch.zeros(4), args)
        return buf, next_done, envs.single_observation_space
    finally:
        envs.close()


@pytest.mark.slow
def test_batched_env_workers_match_one_process_per_env():
    """The whole first episode (PushCube-v1's 50 steps, ending in truncation) is identical whether 4 envs run in 4
    processes or 2 processes of 2: observations, rewards and episode ends. (The next episodes' initial states are not:
    unseeded resets draw from each worker process's torch RNG.)"""
    one_each, done_one_each, space = first_episode(env_workers=4)
    batched, done_batched, space_batched = first_episode(env_workers=2)
    assert space == space_batched and space.shape == one_each.obs.shape[2:]
    assert torch.equal(one_each.actions, batched.actions) and one_each.actions.std() > 0.3  # the fixed vector
    for name in ("obs", "rewards", "dones"):
        assert torch.equal(getattr(one_each, name), getattr(batched, name)), name
    assert torch.equal(one_each.final_values != 0, batched.final_values != 0)  # bootstrapped at the same steps
    assert (batched.final_values[-1] != 0).all()
    assert not torch.equal(batched.obs[-1, 0], batched.obs[-1, 1]) and batched.rewards.std() > 0  # 4 envs, moving
    assert not batched.dones.any() and done_batched.all() and done_one_each.all()  # every episode truncated at 50
    assert batched.rewards.std() > 0


class CountingEnv(gym.Env):
    """Observation [env id, step in episode]; the episode ends at step `length` (terminated or truncated) with
    ManiSkill's episode metrics in info["episode"], as CPUGymWrapper reports them."""

    observation_space = gym.spaces.Box(-100, 100, shape=(2,))
    action_space = gym.spaces.Box(-1, 1, shape=(1,))

    def __init__(self, env_id: int, length: int, truncates: bool):
        self.env_id, self.length, self.truncates, self.t = env_id, length, truncates, 0

    def obs(self):
        return np.array([self.env_id, self.t], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return self.obs(), {}

    def step(self, action):
        self.t += 1
        end = self.t == self.length
        info = (
            dict(episode=dict(success_once=self.env_id == 1, return_=np.float32(10 * self.env_id + self.t)))
            if end
            else {}
        )
        return self.obs(), float(self.env_id), end and not self.truncates, end and self.truncates, info


def test_cpu_envs_report_episode_ends_as_maniskill_does():
    """CPUEnvs (a worker's envs, stepped in turn, reset in the step that ends an episode) in ManiSkillVectorEnv's
    layout: torch tensors, and at an episode's end its final observation (not the new episode's first), its metrics
    and the _final_info mask; nothing when no episode ended."""
    envs = ppo.CPUEnvs([functools.partial(CountingEnv, 0, 2, False), functools.partial(CountingEnv, 1, 3, True)])
    obs, _ = envs.reset(seed=0)
    assert torch.equal(obs, torch.tensor([[0.0, 0.0], [1.0, 0.0]]))
    steps = [envs.step(torch.zeros(2, 1)) for _ in range(3)]
    obs, reward, terminated, truncated, info = steps[0]
    assert info == {} and torch.equal(obs, torch.tensor([[0.0, 1.0], [1.0, 1.0]]))
    assert reward.dtype == torch.float32 and reward.tolist() == [0.0, 1.0]
    obs, _, terminated, truncated, info = steps[1]  # env 0 terminates: reset in the same step
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, False]
    assert info["_final_info"].tolist() == [True, False]
    assert torch.equal(obs, torch.tensor([[0.0, 0.0], [1.0, 2.0]]))  # env 0 already in its next episode
    assert torch.equal(info["final_observation"], torch.tensor([[0.0, 2.0], [1.0, 2.0]]))
    assert info["final_info"]["episode"]["success_once"][0].item() is False
    assert info["final_info"]["episode"]["return_"][0].item() == 2.0
    obs, _, terminated, truncated, info = steps[2]  # env 1 truncates
    assert terminated.tolist() == [False, False] and truncated.tolist() == [False, True]
    assert info["_final_info"].tolist() == [False, True]
    assert torch.equal(info["final_observation"], torch.tensor([[0.0, 1.0], [1.0, 3.0]]))
    assert info["final_info"]["episode"]["success_once"][1].item() is True
    assert info["final_info"]["episode"]["return_"][1].item() == 13.0


class AutogradModeEnv(CountingEnv):
    """Observation [inference mode on, grad mode on], as they are where the env is reset and stepped."""

    def obs(self):
        return np.array([torch.is_inference_mode_enabled(), torch.is_grad_enabled()], dtype=np.float32)


def test_env_workers_step_their_envs_in_inference_mode():
    """ManiSkill's CPU step is many small tensor ops: the workers reset and step their envs under
    torch.inference_mode, which skips autograd's bookkeeping of them."""
    env_fns = [functools.partial(AutogradModeEnv, i, 3, True) for i in range(2)]
    pool = ppo.EnvWorkerPool(env_fns, [1, 2], 60.0, name="worker", norm_obs=False)
    try:
        args = ppo.Args(num_steps=4)
        buf = ppo.Rollout.empty(args.num_steps, 2, (2,), (1,), "cpu")
        next_obs, *_ = pool.rollout(ppo.Agent(pool), buf, pool.reset(seed=0), torch.zeros(2), args)
        seen = torch.cat([buf.obs.flatten(0, 1), next_obs])  # buf.obs[0]: the reset's
    finally:
        pool.close()
    assert seen.tolist() == [[1.0, 0.0]] * len(seen)
    in_process = ppo.CPUEnvs(env_fns)
    assert in_process.reset(seed=0)[0].tolist() == [[0.0, 1.0]] * 2  # what the test would see without it


@pytest.fixture(scope="module")
def worker_rollouts():
    """Two rollouts of 60 steps (PushCube-v1 truncates at 50) in 2 workers of 2 envs with one policy from the same
    seeded reset and trainer seed, a third with another trainer seed, then the first one's actions replayed through
    the same 4 envs in this process from the same reset."""
    args, envs = make_pushcube(2, num_steps=60, reward_scale=0.5)
    try:
        torch.manual_seed(0)
        agent = ppo.Agent(envs)
        agent.eval()
        bounds = ppo.action_bounds(envs, "cpu")

        def rollout(trainer_seed):
            buf = ppo.Rollout.empty(
                args.num_steps, 4, envs.single_observation_space.shape, envs.single_action_space.shape, "cpu"
            )
            obs = envs.reset(seed=11)
            torch.manual_seed(trainer_seed)
            out = envs.rollout(agent, buf, obs, torch.zeros(4), args)
            return SimpleNamespace(buf=buf, initial=obs, out=out)

        first, again, other = rollout(0), rollout(0), rollout(1)
    finally:
        envs.close()
    in_process = ppo.CPUEnvs(ppo.cpu_env_fns(args, 4, for_eval=False))  # the same 4 envs, reset as the workers' were
    try:
        in_process.reset(seed=11)
        replayed = [in_process.step(torch.clamp(first.buf.actions[t], *bounds))[:2] for t in range(args.num_steps)]
    finally:
        in_process.close()
    return SimpleNamespace(agent=agent, first=first, again=again, other=other, replayed=replayed)


@pytest.mark.slow
def test_worker_rollouts_hold_the_trainers_policy_and_their_envs_in_place(worker_rollouts):
    first, agent = worker_rollouts.first, worker_rollouts.agent
    buf = first.buf
    assert torch.equal(buf.obs[0], first.initial) and not buf.dones[0].any()
    with torch.no_grad():  # the workers' copies of the policy computed these: the trainer's weights reached them
        _, logprob, _, value = agent.get_action_and_value(buf.obs.flatten(0, 1), buf.actions.flatten(0, 1))
    torch.testing.assert_close(buf.values, value.view(60, 4))
    torch.testing.assert_close(buf.logprobs, logprob.view(60, 4))
    assert buf.actions.std() > 0.3, "actions not sampled from the policy's noise (std 0.61)"
    # replayed from the same reset, each env's steps until its first episode ends are those the workers recorded
    for env in range(4):
        first_end = next(t for t in range(1, 61) if t == 60 or buf.dones[t, env])
        assert first_end <= 50
        for t in range(first_end):
            obs, reward = worker_rollouts.replayed[t]
            torch.testing.assert_close(buf.rewards[t, env], reward[env] * 0.5)
            if t + 1 < first_end:
                assert torch.equal(buf.obs[t + 1, env], obs[env]), (t, env)


@pytest.mark.slow
def test_worker_rollouts_bootstrap_every_episode_end_and_count_it(worker_rollouts):
    buf = worker_rollouts.first.buf
    next_obs, next_done, stats = worker_rollouts.first.out
    ends = torch.cat([buf.dones[1:], next_done[None]])  # ends[t]: an episode ended at step t
    assert ends[49].all() and ends.sum() >= 4
    assert torch.equal(buf.final_values != 0, ends.bool())  # bootstrap_at_done="always"
    assert int(stats.count) == int(ends.sum()) and 0 <= stats.means()["success_once"] <= 1
    assert next_obs.shape == buf.obs.shape[1:]


@pytest.mark.slow
def test_worker_rollouts_reproduce_from_the_trainers_seed(worker_rollouts):
    first, again, other = worker_rollouts.first.buf, worker_rollouts.again.buf, worker_rollouts.other.buf
    assert torch.equal(first.actions, again.actions) and torch.equal(first.obs, again.obs)
    assert torch.equal(first.rewards, again.rewards) and torch.equal(first.final_values, again.final_values)
    assert not torch.equal(first.actions, other.actions)


@pytest.mark.slow
def test_evaluation_in_the_workers_matches_the_same_envs_in_process():
    """evaluate() in 2 CPU workers (each evaluating its own envs with a copy of the policy) gives the metrics that
    evaluating the same 4 envs in this process gives, over every env's episode."""
    args, eval_envs = make_pushcube(2, for_eval=True)
    torch.manual_seed(0)
    agent = ppo.Agent(eval_envs)
    try:
        in_workers = eval_envs.evaluate(agent, args.num_eval_steps, seed=3)
    finally:
        eval_envs.close()
    local = ppo.LocalEnvs(ppo.CPUEnvs(ppo.cpu_env_fns(args, 4, for_eval=True)), torch.device("cpu"))
    try:
        expected = local.evaluate(agent, args.num_eval_steps, seed=3)
    finally:
        local.close()
    assert in_workers["num_episodes"] == expected["num_episodes"] == 4
    assert in_workers.keys() == expected.keys() and "success_once" in expected
    for k, v in expected.items():
        assert in_workers[k] == pytest.approx(v, rel=1e-6), k


# ---------------------------------------------------------------------------------------- the pool's failures
def test_a_worker_that_raises_is_named_and_the_pool_closes():
    args, envs = make_pushcube(2, num_steps=5)
    processes = list(envs.processes)
    try:
        buf = ppo.Rollout.empty(5, 4, envs.single_observation_space.shape, envs.single_action_space.shape, "cpu")
        wrong_obs = torch.zeros(4, 3)  # not PushCube-v1's observation size: collect_rollout raises in the workers
        with pytest.raises(
            ppo.EnvWorkerError, match=rf"^CPU env worker 0 \(pid {processes[0].pid}\) failed: RuntimeError"
        ):
            envs.rollout(ppo.Agent(envs), buf, wrong_obs, torch.zeros(4), args)
    finally:
        envs.close()
    assert not any(p.is_alive() for p in processes)


@pytest.mark.parametrize(
    "sig, message",
    [(signal.SIGKILL, "died with exit code -9"), (signal.SIGSTOP, "did not answer within 2s (--env-worker-timeout)")],
)
def test_a_worker_that_dies_or_hangs_is_named_and_the_pool_closes(sig, message):
    _, envs = make_pushcube(2)  # the default timeout while the workers build their envs: slow on a loaded machine
    processes = list(envs.processes)
    try:
        envs.reset(seed=0)  # every worker has answered once: a reset takes milliseconds now
        envs.timeout = 2.0
        os.kill(processes[1].pid, sig)
        start = time.time()
        with pytest.raises(
            ppo.EnvWorkerError, match=rf"^CPU env worker 1 \(pid {processes[1].pid}\) {re.escape(message)}"
        ):
            envs.reset(seed=0)
        assert time.time() - start < 10
    finally:
        envs.close()
    assert not any(p.is_alive() for p in processes)
