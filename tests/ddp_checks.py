"""Run by test_distributed.py under torchrun (gloo): ppo_update on this rank's share of the envs of one fixed batch
(tests/test_distributed.py's fixed_batch), then writes this rank's parameters and optimizer step count to
OUT_DIR/rank{RANK}.pt."""

import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import ppo  # noqa: E402
from test_distributed import fixed_batch, update  # noqa: E402


def main():
    out_dir, target_kl = Path(sys.argv[1]), float(sys.argv[2]) if sys.argv[2] != "none" else None
    ppo.RANKS.start(torch.device("cpu"))
    rank, world = ppo.RANKS.rank, ppo.RANKS.world
    agent, buf, advantages, returns = fixed_batch()
    share = slice(rank * buf.obs.shape[1] // world, (rank + 1) * buf.obs.shape[1] // world)
    part = ppo.Rollout(**{name: getattr(buf, name)[:, share] for name in ppo.Rollout.__dataclass_fields__})
    steps = update(agent, part, advantages[:, share], returns[:, share], target_kl)
    torch.save(dict(params=torch.nn.utils.parameters_to_vector(agent.parameters()).detach(), steps=steps),
               out_dir / f"rank{os.environ['RANK']}.pt")
    ppo.RANKS.stop()


if __name__ == "__main__":
    main()
