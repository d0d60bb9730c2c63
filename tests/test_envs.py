"""Environment setup: how CPU envs are shared among worker processes, that the batched workers are seen exactly as
one process per env would be, and that the rollouts the workers run themselves are the trainer's policy on its envs."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

import ppo


@pytest.mark.parametrize("num_envs, max_workers, expected", [
    (16, 2, 2), (16, 3, 2), (16, 16, 16), (16, 64, 16), (8, 4, 4), (2, 2, 2), (7, 2, 1), (9, 4, 3), (1, 8, 1),
])
def test_env_worker_count_shares_the_envs_evenly(num_envs, max_workers, expected):
    workers = ppo.env_worker_count(num_envs, max_workers)
    assert workers == expected
    assert num_envs % workers == 0 and workers <= max_workers


def test_merge_batch_infos_of_workers_whose_episodes_did_not_all_end():
    obs = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2)  # 2 workers of 3 envs, 2-dim observations
    ended = np.array([False, True, False])
    final_obs = obs[1].copy()
    final_obs[1] = -1.0
    batches = [SimpleNamespace(ended=np.zeros(3, dtype=bool)),
               SimpleNamespace(ended=ended, final_obs=final_obs,
                               episode=dict(success_once=np.array([False, True, False]),
                                            return_=np.array([0.0, 2.5, 0.0], dtype=np.float32)))]
    info = ppo.merge_batch_infos(batches, obs)
    assert info["_final_info"].tolist() == [False, False, False, False, True, False]
    expected_final = obs.reshape(6, 2).copy()
    expected_final[4] = -1.0
    assert torch.equal(info["final_observation"], torch.from_numpy(expected_final))
    assert info["final_info"]["episode"]["success_once"].tolist() == [False] * 4 + [True, False]
    assert info["final_info"]["episode"]["return_"].tolist() == [0.0] * 4 + [2.5, 0.0]


def test_merge_batch_infos_without_an_ended_episode_is_empty():
    batches = [SimpleNamespace(ended=np.zeros(2, dtype=bool))] * 3
    assert ppo.merge_batch_infos(batches, np.zeros((3, 2, 4), dtype=np.float32)) == {}


def make_pushcube(env_workers: int, for_eval: bool = False, **kwargs):
    """4 PushCube-v1 CPU envs (training or eval) in `env_workers` processes."""
    args, backend = ppo.resolve_args(ppo.Args(env_id="PushCube-v1", sim_backend="cpu", num_envs=4, num_eval_envs=4,
                                              env_workers=env_workers, capture_video=False, **kwargs),
                                     cuda_available=False)
    envs = ppo.make_envs(args, backend, 4, for_eval=for_eval)
    assert envs.num_envs == 4 and envs.env.num_envs == env_workers == len(envs.groups)
    return args, envs


def _episode(env_workers: int, steps: int):
    """Seeded reset and `steps` fixed random actions through 4 PushCube-v1 CPU envs in `env_workers` processes."""
    _, envs = make_pushcube(env_workers)
    try:
        obs, _ = envs.reset(seed=11)
        actions = torch.rand((steps, 4) + envs.single_action_space.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
        trace = [obs]
        for t in range(steps):
            obs, reward, term, trunc, info = envs.step(actions[t])
            trace += [obs, reward, term, trunc]
        return trace, info, envs.max_episode_steps, envs.single_observation_space
    finally:
        envs.close()


def test_batched_env_workers_match_one_process_per_env():
    """The whole first episode (PushCube-v1's 50 steps, ending in truncation) is identical whether 4 envs run in 4
    processes or 2 processes of 2: observations, rewards, episode ends, final observations and episode metrics. (The
    next episodes' initial states are not: unseeded resets draw from each worker process's torch RNG.)"""
    one_each, info_one, horizon, space = _episode(env_workers=4, steps=50)
    batched, info_batched, _, space_batched = _episode(env_workers=2, steps=50)
    assert horizon == 50 and space == space_batched and space.shape == one_each[0].shape[1:]
    next_initial = -4  # the observation returned by the 50th step: the auto-reset's
    for i, (a, b) in enumerate(zip(one_each, batched, strict=True)):
        assert torch.equal(a, b) or i == len(batched) + next_initial, i
    assert info_one["_final_info"].all() and torch.equal(info_one["_final_info"], info_batched["_final_info"])
    assert torch.equal(info_one["final_observation"], info_batched["final_observation"])
    assert not torch.equal(info_batched["final_observation"], batched[next_initial]), "not the reset's"
    assert info_one["final_info"]["episode"].keys() == info_batched["final_info"]["episode"].keys()
    for k, v in info_one["final_info"]["episode"].items():
        assert torch.equal(v, info_batched["final_info"]["episode"][k]), k


@pytest.fixture(scope="module")
def worker_rollouts():
    """Two rollouts of 60 steps (PushCube-v1 truncates at 50) in 2 workers of 2 envs with one policy from the same
    seeded reset and trainer seed, a third with another trainer seed, then the first one's actions replayed through
    envs.step from the same reset."""
    args, envs = make_pushcube(2, num_steps=60, reward_scale=0.5)
    try:
        torch.manual_seed(0)
        agent = ppo.Agent(envs)
        agent.eval()
        bounds = ppo.action_bounds(envs, "cpu")

        def rollout(trainer_seed):
            buf = ppo.Rollout.empty(args.num_steps, 4, envs.single_observation_space.shape,
                                    envs.single_action_space.shape, "cpu")
            obs, _ = envs.reset(seed=11)
            torch.manual_seed(trainer_seed)
            out = ppo.collect_rollout(agent, envs, buf, obs, torch.zeros(4), args, bounds, "cpu")
            return SimpleNamespace(buf=buf, initial=obs, out=out)

        first, again, other = rollout(0), rollout(0), rollout(1)
        obs, _ = envs.reset(seed=11)
        replayed = [envs.step(torch.clamp(first.buf.actions[t], *bounds))[:2] for t in range(args.num_steps)]
        return SimpleNamespace(agent=agent, first=first, again=again, other=other, replayed=replayed)
    finally:
        envs.close()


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


def test_worker_rollouts_bootstrap_every_episode_end_and_count_it(worker_rollouts):
    buf = worker_rollouts.first.buf
    next_obs, next_done, stats, step_time = worker_rollouts.first.out
    ends = torch.cat([buf.dones[1:], next_done[None]])  # ends[t]: an episode ended at step t
    assert ends[49].all() and ends.sum() >= 4
    assert torch.equal(buf.final_values != 0, ends.bool())  # bootstrap_at_done="always"
    assert int(stats.count) == int(ends.sum()) and 0 <= stats.means()["success_once"] <= 1
    assert next_obs.shape == buf.obs.shape[1:] and step_time > 0


def test_worker_rollouts_reproduce_from_the_trainers_seed(worker_rollouts):
    first, again, other = worker_rollouts.first.buf, worker_rollouts.again.buf, worker_rollouts.other.buf
    assert torch.equal(first.actions, again.actions) and torch.equal(first.obs, again.obs)
    assert torch.equal(first.rewards, again.rewards) and torch.equal(first.final_values, again.final_values)
    assert not torch.equal(first.actions, other.actions)


def test_evaluation_in_the_workers_matches_stepping_them_from_the_trainer():
    """evaluate() over CPU workers (each evaluating its own envs with a copy of the policy) gives the metrics that
    stepping the same envs with the same deterministic policy from the trainer gives, over every env's episode."""
    args, eval_envs = make_pushcube(2, for_eval=True)
    try:
        torch.manual_seed(0)
        agent = ppo.Agent(eval_envs)
        in_workers = ppo.evaluate(agent, eval_envs, args.num_eval_steps, "cpu", seed=3)
        obs, _ = eval_envs.reset(seed=3)
        stats, bounds = ppo.EpisodeStats(), ppo.action_bounds(eval_envs, "cpu")
        for _ in range(args.num_eval_steps):
            with torch.no_grad():
                action = agent.get_action(obs, deterministic=True)
            obs, _, _, _, infos = eval_envs.step(torch.clamp(action, *bounds))
            stats.add(infos)
    finally:
        eval_envs.close()
    assert in_workers["num_episodes"] == int(stats.count) == 4
    expected = stats.means()
    assert in_workers.keys() - {"num_episodes"} == expected.keys() and "success_once" in expected
    for k, v in expected.items():
        assert in_workers[k] == pytest.approx(v, rel=1e-6), k
