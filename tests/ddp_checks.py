"""Run by test_distributed.py under torchrun (gloo): `ddp_checks.py CHECK OUT_DIR [TARGET_KL]` does one thing on every
rank and writes what this rank ended with to OUT_DIR/rank{RANK}.pt:
  update      ppo_update on this rank's share of the envs of one fixed batch (test_distributed.py's fixed_batch):
              this rank's parameters and optimizer step count
  same_start  an Agent from a seed of this rank's own, then RANKS.start_alike: its parameters
  obs_norm    ObsNorm.update with this rank's own batches (test_distributed.py's obs_batches): its statistics
  run_dir     run_directory of a run with no --exp-name, with this rank's clock set 1,000 s after rank 0's: its name
"""

import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from test_distributed import fixed_batch, obs_batches, update  # noqa: E402

import ppo  # noqa: E402


def main():
    check, out_dir = sys.argv[1], Path(sys.argv[2])
    ppo.RANKS.start(torch.device("cpu"), timeout=60)
    rank, world = ppo.RANKS.rank, ppo.RANKS.world
    if check == "update":
        target_kl = float(sys.argv[3]) if sys.argv[3] != "none" else None
        agent, buf, advantages, returns = fixed_batch()
        share = slice(rank * buf.obs.shape[1] // world, (rank + 1) * buf.obs.shape[1] // world)
        part = ppo.Rollout(**{name: getattr(buf, name)[:, share] for name in ppo.Rollout.__dataclass_fields__})
        steps = update(agent, part, advantages[:, share], returns[:, share], target_kl)
        result = dict(params=torch.nn.utils.parameters_to_vector(agent.parameters()).detach(), steps=steps)
    elif check == "same_start":
        torch.manual_seed(100 + rank)
        agent = ppo.Agent(agent_spaces())
        ppo.RANKS.start_alike(agent)
        result = dict(params=torch.nn.utils.parameters_to_vector(agent.parameters()).detach())
    elif check == "obs_norm":
        norm = ppo.ObsNorm(3)
        for batch in obs_batches()[rank]:
            norm.update(batch)
        result = dict(norm.state_dict())
    elif check == "run_dir":
        now = time.time() + 1000 * rank
        time.time = lambda: now
        os.chdir(out_dir)
        result = dict(name=str(ppo.run_directory(ppo.Args(env_id="PushCube-v1", seed=3))))
    else:
        sys.exit(f"unknown check {check!r}")
    torch.save(result, out_dir / f"rank{os.environ['RANK']}.pt")
    ppo.RANKS.stop()


def agent_spaces():
    from types import SimpleNamespace

    return SimpleNamespace(
        single_observation_space=SimpleNamespace(shape=(6,)), single_action_space=SimpleNamespace(shape=(2,))
    )


if __name__ == "__main__":
    main()
