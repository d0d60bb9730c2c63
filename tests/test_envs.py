"""Environment setup: how CPU envs are shared among worker processes, and that the batched workers are seen exactly
as one process per env would be."""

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


def _episode(env_workers: int, steps: int, each_worker_on_its_own: bool = False):
    """Seeded reset and `steps` fixed random actions through 4 PushCube-v1 CPU envs in `env_workers` processes, with
    envs.step or, as the rollout does, each worker sent its next actions as soon as its own step is back."""
    args, backend = ppo.resolve_args(ppo.Args(env_id="PushCube-v1", sim_backend="cpu", num_envs=4, env_workers=env_workers,
                                              capture_video=False), cuda_available=False)
    envs = ppo.make_envs(args, backend, args.num_envs, for_eval=False)
    try:
        assert envs.num_envs == 4 and envs.env.num_envs == env_workers == len(envs.groups)
        obs, _ = envs.reset(seed=11)
        actions = torch.rand((steps, 4) + envs.single_action_space.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
        trace = [obs]
        if each_worker_on_its_own:
            for i, group in enumerate(envs.groups):
                envs.send(i, actions[0, group])
        for t in range(steps):
            if each_worker_on_its_own:
                parts = []
                for i, group in enumerate(envs.groups):
                    parts.append(envs.recv(i))
                    if t + 1 < steps:
                        envs.send(i, actions[t + 1, group])
                obs, reward, term, trunc = (torch.cat(x) for x in list(zip(*parts))[:4])
                infos = [info for *_, info in parts]
                info = {k: torch.cat([x[k] for x in infos]) for k in ("final_observation", "_final_info")} if infos[0] else {}
                if infos[0]:
                    info["final_info"] = {"episode": {k: torch.cat([x["final_info"]["episode"][k] for x in infos])
                                                      for k in infos[0]["final_info"]["episode"]}}
            else:
                obs, reward, term, trunc, info = envs.step(actions[t])
            trace += [obs, reward, term, trunc]
        return trace, info, envs.max_episode_steps, envs.single_observation_space
    finally:
        envs.close()


def test_stepping_each_worker_on_its_own_matches_stepping_them_together():
    """send(i)/recv(i), staggered as the rollout staggers them, give exactly what envs.step gives: the same
    observations, rewards, episode ends and, at the episode's end, final observations and metrics."""
    together, info_together, _, _ = _episode(env_workers=2, steps=50)
    staggered, info_staggered, _, _ = _episode(env_workers=2, steps=50, each_worker_on_its_own=True)
    for i, (a, b) in enumerate(zip(together, staggered, strict=True)):
        assert torch.equal(a, b), i
    assert info_together["_final_info"].all() and torch.equal(info_together["_final_info"], info_staggered["_final_info"])
    assert torch.equal(info_together["final_observation"], info_staggered["final_observation"])
    for k, v in info_together["final_info"]["episode"].items():
        assert torch.equal(v, info_staggered["final_info"]["episode"][k]), k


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
