"""Single-file PPO for ManiSkill3 tasks, from state or cameras, on GPU (physx_cuda) or CPU (physx_cpu) simulation.

    python ppo.py --env-id PickCube-v1            # train
    python ppo.py --evaluate --checkpoint runs/<run>/final_ckpt.pt
    python ppo.py --help                          # every flag, documented
    torchrun --standalone --nproc-per-node 4 ppo.py --env-id PickCube-v1 --num-envs 4096   # data-parallel ranks

CleanRL-style, top to bottom: the algorithm (Args, Agent, rollout, GAE, PPO update, evaluation, train, main), then
the plumbing (checks, envs in this process or in CPU env workers, checkpoints and logs, torchrun's ranks, signals).
"""

import contextlib
import datetime
import difflib
import functools
import inspect
import io
import json
import multiprocessing as mp
import os
import pickle
import pickletools
import random
import signal
import sys
import threading
import time
import zipfile
from collections import Counter
from dataclasses import asdict, dataclass, fields, replace
from multiprocessing import forkserver, resource_tracker
from pathlib import Path
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from torch.distributions.normal import Normal


@dataclass
class Args:
    exp_name: Optional[str] = None
    """name of the run: its directory is runs/{exp_name} (default: {env_id}__ppo__{seed}__{unix time})"""
    seed: int = 1
    """seed of the experiment: torch, numpy, python and the environments"""
    torch_deterministic: bool = True
    """sets `torch.backends.cudnn.deterministic`"""
    cuda: bool = True
    """use CUDA for the networks (and GPU simulation with --sim-backend auto) when it is available"""
    track: bool = False
    """log to Weights and Biases as well (needs `pip install wandb`)"""
    wandb_project_name: str = "ManiSkill"
    """the wandb project name"""
    wandb_entity: Optional[str] = None
    """the wandb entity (team)"""
    capture_video: bool = True
    """record evaluation episodes to runs/{run_name}/videos (on CPU simulation off unless given: lavapipe is slow)"""
    save_model: bool = True
    """save a checkpoint at every evaluation and at the end, in runs/{run_name}"""
    evaluate: bool = False
    """only evaluate the policy of --checkpoint, print the metrics and write them as JSON beside it"""
    save_trajectory: bool = True
    """with --evaluate, save its episodes as demonstrations: a ManiSkill trajectory in test_videos/ beside it"""
    checkpoint: Optional[str] = None
    """a checkpoint (.pt) whose weights start --evaluate or a new run (fresh step count and optimizer)"""
    resume: Optional[str] = None
    """continue the run of this checkpoint (its directory, args, step, optimizer, RNG states); flags given override"""
    env_worker_timeout: float = 300.0
    """seconds a CPU env worker may take to answer (a reset, a whole rollout, an evaluation) before it counts as hung"""
    rank_timeout: float = 1800.0
    """torchrun: seconds a rank waits for the others (while rank 0 evaluates, say) before the job ends"""

    env_id: str = "PickCube-v1"
    """the ManiSkill task id (some bring settings of their own, printed at the start: ppo.py's TASK_SETTINGS)"""
    obs_mode: Literal["state", "rgb", "rgbd", "depth", "pointcloud"] = "state"
    """what the policy sees: the task's state vector, or its cameras' images through a CNN as upstream's ppo_rgb.py
    (pointcloud: not supported)"""
    include_state: bool = True
    """from pixels: the state vector beside the images, as ppo_rgb.py does"""
    camera_size: Optional[int] = None
    """from pixels: the cameras' width and height in pixels (default: 64 on CPU; on GPU the task's own, mostly 128)"""
    render_mode: Optional[str] = None
    """the envs' render mode for videos (default: rgb_array where videos are recorded; "all" adds the sensor images)"""
    sim_backend: Literal["auto", "gpu", "cpu"] = "auto"
    """simulation backend: auto picks gpu when CUDA is available, else cpu"""
    total_timesteps: int = 10_000_000
    """total environment steps to train for"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer"""
    num_envs: Optional[int] = None
    """parallel training envs (default: 512 on GPU; on CPU 8 per core, capped by memory and at 64)"""
    num_eval_envs: int = 8
    """parallel evaluation envs"""
    env_workers: Optional[int] = None
    """CPU simulation: at most this many worker processes per set of envs, each with an equal share (default: cores)"""
    partial_reset: bool = True
    """reset each training env when its episode ends (terminates or truncates); otherwise only at truncation"""
    eval_partial_reset: bool = False
    """same for the eval envs; off, so that every eval episode runs its full horizon"""
    num_steps: Optional[int] = None
    """steps per env per rollout (default: 50 on GPU, 100 on CPU)"""
    num_eval_steps: Optional[int] = None
    """steps per env per evaluation (default: the task's max episode steps, at most 1,000: one whole episode each)"""
    reconfiguration_freq: Optional[int] = None
    """how often (in resets) the training envs rebuild their scenes; None: the task's default"""
    eval_reconfiguration_freq: Optional[int] = 1
    """how often (in resets) the eval envs rebuild their scenes; 1 gives fresh object assets every evaluation"""
    control_mode: Optional[str] = "pd_joint_delta_pos"
    """the robot's control mode; None: the task's default"""
    anneal_lr: bool = False
    """anneal the learning rate linearly to 0 over the run"""
    gamma: float = 0.8
    """the discount factor"""
    gae_lambda: float = 0.9
    """the lambda of generalised advantage estimation"""
    num_minibatches: Optional[int] = None
    """minibatches per epoch (default: 32 on GPU, 4 on CPU; from pixels 8)"""
    update_epochs: Optional[int] = None
    """passes over the batch per update (default: 4 on GPU, 8 on CPU)"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = False
    """clip the value loss as in the PPO paper's implementation"""
    ent_coef: float = 0.0
    """coefficient of the entropy bonus"""
    mean_l2_coef: Optional[float] = None
    """pull of the policy's mean toward 0 ("hold still" under a delta controller) (default: 0 on GPU, 0.01 on CPU)"""
    mean_l2_growth: float = 0.0
    """--mean-l2-coef's growth per million env steps: a pull that stills the arm at the goal would slow the approach"""
    vf_coef: float = 0.5
    """coefficient of the value loss"""
    max_grad_norm: float = 0.5
    """the maximum norm of the gradients"""
    target_kl: Optional[float] = 0.1
    """stop the update early once the approximate KL passes this; None: never (from pixels on GPU: 0.2, ppo_rgb's)"""
    reward_scale: float = 1.0
    """multiply rewards by this before learning"""
    eval_freq: int = 25
    """evaluate (and checkpoint) at iteration 1, then every eval_freq iterations, and after the last (from pixels on
    CPU: 10)"""
    save_train_video_freq: Optional[int] = None
    """record training episodes every this many iterations; None: never"""
    finite_horizon_gae: bool = False
    """use the finite-horizon GAE of the GAE paper's eq. 16, normalised by the sum of the lambda powers"""
    bootstrap_at_done: Literal["always", "truncated"] = "always"
    """bootstrap with V(final observation) at every episode end (upstream's choice), or only at truncations"""
    norm_obs: bool = False
    """feed the networks observations normalised by the running mean and variance of all rollouts (some tasks do)"""

    batch_size: int = 0
    """(computed) num_envs * num_steps"""
    minibatch_size: int = 0
    """(computed) batch_size // num_minibatches"""
    num_iterations: int = 0
    """(computed) the last iteration: the run's iterations so far plus the batches that fit in total_timesteps"""


# --------------------------------------------------------------------------------------------------------------- Agent
def layer_init(layer, std=2**0.5, bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


def mlp(in_dim: int, out_dim: int, out_std: float) -> nn.Sequential:
    """Three Tanh hidden layers of 256, then the output layer at out_std."""
    hidden = [m for width in (in_dim, 256, 256) for m in (layer_init(nn.Linear(width, 256)), nn.Tanh())]
    return nn.Sequential(*hidden, layer_init(nn.Linear(256, out_dim), std=out_std))


def torch_dtype(space: gym.spaces.Box) -> torch.dtype:
    return getattr(torch, space.dtype.name)  # float32, or uint8 and int16 from pixels


def head(in_dim: int, out_dim: int, out_std: float) -> nn.Sequential:
    """ppo_rgb.py's head over the encoder's features: a ReLU hidden layer of 512, then the output layer at out_std."""
    return nn.Sequential(
        layer_init(nn.Linear(in_dim, 512)), nn.ReLU(), layer_init(nn.Linear(512, out_dim), std=out_std)
    )


class ObsNorm(nn.Module):
    """Observations less their running mean, over their running standard deviation, clipped to +-10: positions that
    vary by centimetres come to matter as much as joint angles. Frozen between updates (see `update`)."""

    def __init__(self, obs_dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("var", torch.ones(obs_dim))
        self.register_buffer("count", torch.zeros(()))

    def forward(self, x):
        return torch.clamp((x - self.mean) / torch.sqrt(self.var + 1e-6), -10, 10)

    @torch.no_grad()
    def update(self, x):
        """Merges in a rollout's observations (every rank's); called after its update, which saw what it did."""
        batch_mean, n = x.mean(0), x.shape[0] * RANKS.world
        mean = RANKS.mean(batch_mean)
        var = RANKS.mean(x.var(0, unbiased=False) + (batch_mean - mean) ** 2)
        if self.count > 0:  # Chan et al.'s parallel variance: the statistics so far and the new batch's
            total = self.count + n
            delta = mean - self.mean
            mean = self.mean + delta * n / total
            var = (self.var * self.count + var * n + delta**2 * self.count * n / total) / total
        self.mean, self.var, self.count = mean, var, self.count + n


class PixelEncoder(nn.Module):
    """Upstream ppo_rgb.py's NatureCNN over the camera images (channels last; rgb scaled to [0, 1], depth to metres),
    then a linear layer of 256; the state through a linear layer of 256. Both heads share the concatenated features."""

    def __init__(self, parts: gym.spaces.Dict):
        super().__init__()
        self.layout, start = {}, 0  # each part's bytes in PackedObservation's row, its shape and dtype
        for k, space in parts.items():
            size = int(np.prod(space.shape)) * space.dtype.itemsize
            self.layout[k], start = (slice(start, start + size), space.shape, torch_dtype(space)), start + size
        height, width = next(space.shape[:2] for k, space in parts.items() if k != "state")
        channels = sum(space.shape[-1] for k, space in parts.items() if k != "state")
        convs, depth = [], channels
        for out, kernel, stride in ((32, 8, 4), (64, 4, 2), (64, 3, 1)):  # NatureCNN's three convolutions
            convs += [nn.Conv2d(depth, out, kernel_size=kernel, stride=stride), nn.ReLU()]
            depth = out
        self.cnn = nn.Sequential(*convs, nn.Flatten())
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, channels, height, width)).shape[1]
        self.cnn.append(nn.Linear(flat, 256)).append(nn.ReLU())
        self.state = nn.Linear(parts["state"].shape[0], 256) if "state" in parts.spaces else None
        self.out_features = 512 if self.state else 256

    def part(self, x, name: str) -> torch.Tensor:
        """One part (rgb, depth or state) of PackedObservation's rows of bytes, in its own shape and dtype."""
        where, shape, dtype = self.layout[name]
        return x[:, where].contiguous().view(dtype).view(-1, *shape)

    def forward(self, x, obs_norm):
        images = [self.part(x, "rgb").float() / 255] if "rgb" in self.layout else []
        images += [self.part(x, "depth").float() / 1000] if "depth" in self.layout else []  # ManiSkill's: millimetres
        features = [self.cnn(torch.cat(images, -1).permute(0, 3, 1, 2))]
        if self.state is not None:
            features.append(self.state(obs_norm(self.part(x, "state"))))
        return torch.cat(features, 1)


class Agent(nn.Module):
    """Separate actor and critic MLPs over the state; from pixels, upstream ppo_rgb.py's encoder and heads. A Gaussian
    policy with a state-independent log-std."""

    def __init__(self, envs, norm_obs: bool = False):
        super().__init__()
        parts, act_dim = getattr(envs, "obs_parts", None), int(np.prod(envs.single_action_space.shape))
        self.encoder = PixelEncoder(parts) if parts else None
        if parts is None:
            obs_dim = int(np.prod(envs.single_observation_space.shape))
            self.critic = mlp(obs_dim, 1, out_std=1.0)  # upstream leaves sqrt(2) here; the architecture says 1.0
            self.actor_mean = mlp(obs_dim, act_dim, out_std=0.01 * np.sqrt(2))
        else:
            self.critic = head(self.encoder.out_features, 1, out_std=2**0.5)
            self.actor_mean = head(self.encoder.out_features, act_dim, out_std=0.01 * np.sqrt(2))
        self.actor_logstd = nn.Parameter(torch.ones(1, act_dim) * -0.5)
        state = envs.single_observation_space if parts is None else parts.spaces.get("state")
        self.obs_norm = ObsNorm(int(np.prod(state.shape))) if norm_obs else nn.Identity()  # Identity: upstream's keys

    def features(self, x) -> torch.Tensor:
        """What the heads read: the (normalised) state, or the encoder's features of the images and state."""
        return self.obs_norm(x) if self.encoder is None else self.encoder(x, self.obs_norm)

    def state_of(self, x) -> torch.Tensor:
        return x if self.encoder is None else self.encoder.part(x, "state")

    def distribution(self, features) -> Normal:
        action_mean = self.actor_mean(features)
        return Normal(action_mean, torch.exp(self.actor_logstd.expand_as(action_mean)))

    def get_value(self, x) -> torch.Tensor:
        return self.critic(self.features(x))

    def get_action(self, x, deterministic=False) -> torch.Tensor:
        if deterministic:
            return self.actor_mean(self.features(x))
        return self.distribution(self.features(x)).sample()

    def get_action_and_value(self, x, action=None):
        features = self.features(x)
        probs = self.distribution(features)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(features)


# ------------------------------------------------------------------------------------------------------------- Rollout
@dataclass
class Rollout:
    """One iteration's experience, (num_steps, num_envs, ...) tensors on the training device; pixel observations stay
    uint8 (PackedObservation's bytes) until the network reads them."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor  # dones[t] = 1: obs[t] begins a new episode
    values: torch.Tensor
    final_values: torch.Tensor  # V(final observation) of the episode that ended at step t, else 0

    @classmethod
    def empty(cls, num_steps, num_envs, obs_shape, act_shape, device, obs_dtype=torch.float32):
        shapes = [act_shape] + [()] * (len(fields(cls)) - 2)  # actions, then one number a step
        obs = torch.zeros((num_steps, num_envs, *obs_shape), dtype=obs_dtype, device=device)
        return cls(obs, *(torch.zeros((num_steps, num_envs, *shape), device=device) for shape in shapes))


class EpisodeStats:
    """Sums the episode metrics of finished episodes on the device (no sync per step); `means()` reads them once."""

    def __init__(self):
        self.sums, self.count = Counter(), 0  # update() adds another's sums: the workers', the ranks'

    def add(self, infos: dict):
        done = infos["_final_info"]
        for k, v in infos["final_info"]["episode"].items():
            self.sums[k] = self.sums[k] + (v.float() * done).sum()
        self.count = self.count + done.sum()

    def means(self) -> dict[str, float]:
        n = int(self.count)
        return {k: float(v) / n for k, v in self.sums.items()} if n else {}


def collect_rollout(agent, envs, buf: Rollout, next_obs, next_done, args: Args, device):
    """Steps the envs (in this process, with ManiSkillVectorEnv's outputs) num_steps times; returns the state to go on
    from and the episode stats. Values and log-probabilities come after, in one batch."""
    stats, bounds = EpisodeStats(), action_bounds(envs, device)
    buf.final_values.zero_()
    for step in range(args.num_steps):
        buf.obs[step], buf.dones[step] = next_obs, next_done
        with torch.no_grad():
            buf.actions[step] = agent.get_action(next_obs)
        obs, reward, terminations, truncations, infos = envs.step(torch.clamp(buf.actions[step], *bounds))
        terminations = terminations.to(device)
        next_obs, next_done = obs.to(device), (terminations | truncations.to(device)).float()
        buf.rewards[step] = reward.to(device).view(-1) * args.reward_scale
        if "final_info" in infos:
            stats.add(infos)
            bootstrap = infos["_final_info"].to(device)
            if args.bootstrap_at_done == "truncated":
                bootstrap = bootstrap & ~terminations
            with torch.no_grad():
                final_value = agent.get_value(infos["final_observation"].to(device)).view(-1)
            buf.final_values[step] = torch.where(bootstrap, final_value, 0.0)
    with torch.no_grad():
        _, logprobs, _, values = agent.get_action_and_value(buf.obs.flatten(0, 1), buf.actions.flatten(0, 1))
    buf.logprobs.copy_(logprobs.view_as(buf.logprobs))
    buf.values.copy_(values.view_as(buf.values))
    return next_obs, next_done, stats


# ----------------------------------------------------------------------------------------------------------------- GAE
def compute_gae(
    rewards, values, dones, final_values, next_value, next_done, gamma, gae_lambda, finite_horizon_gae=False
):
    """Advantages and returns, (num_steps, num_envs). dones[t] = 1: obs[t] begins a new episode; final_values[t]: the
    bootstrap value of an episode that ended at step t, else 0; next_value/next_done: the step after."""
    num_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    lastgaelam = torch.zeros_like(next_value)
    lam_coef_sum, reward_term_sum, value_term_sum = (torch.zeros_like(next_value) for _ in range(3))
    for t in reversed(range(num_steps)):
        next_not_done = 1.0 - (next_done if t == num_steps - 1 else dones[t + 1])
        next_values = next_value if t == num_steps - 1 else values[t + 1]
        real_next_values = next_not_done * next_values + final_values[t]
        if finite_horizon_gae:
            # eq. 16's first line: sum_k lambda^k * (k+1-step return) - V(s_t), divided by sum_k lambda^k
            lam_coef_sum = 1.0 + gae_lambda * lam_coef_sum * next_not_done
            reward_term_sum = gae_lambda * gamma * reward_term_sum * next_not_done + lam_coef_sum * rewards[t]
            value_term_sum = gae_lambda * gamma * value_term_sum * next_not_done + gamma * real_next_values
            advantages[t] = (reward_term_sum + value_term_sum) / lam_coef_sum - values[t]
        else:
            delta = rewards[t] + gamma * real_next_values - values[t]
            advantages[t] = lastgaelam = delta + gamma * gae_lambda * next_not_done * lastgaelam
    return advantages, advantages + values


# ---------------------------------------------------------------------------------------------------------- PPO update
def ppo_loss(newlogprob, oldlogprob, advantages, newvalue, oldvalue, returns, entropy, mean, args: Args):
    """The clipped surrogate, (optionally clipped) value loss, the entropy bonus, the mean's penalty: (loss, stats)."""
    logratio = newlogprob - oldlogprob
    ratio = logratio.exp()
    clipped_ratio = torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
    pg_loss = torch.max(-advantages * ratio, -advantages * clipped_ratio).mean()
    newvalue = newvalue.view(-1)
    v_loss_unclipped = (newvalue - returns) ** 2
    if args.clip_vloss:
        v_clipped = oldvalue + torch.clamp(newvalue - oldvalue, -args.clip_coef, args.clip_coef)
        v_loss = 0.5 * torch.max(v_loss_unclipped, (v_clipped - returns) ** 2).mean()
    else:
        v_loss = 0.5 * v_loss_unclipped.mean()
    entropy_loss = entropy.mean()
    mean_l2_loss = (mean**2).sum(1).mean()
    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss + args.mean_l2_coef * mean_l2_loss
    with torch.no_grad():
        stats = dict(
            policy_loss=pg_loss.detach(),
            value_loss=v_loss.detach(),
            entropy=entropy_loss.detach(),
            mean_l2_loss=mean_l2_loss.detach(),
            old_approx_kl=(-logratio).mean(),
            approx_kl=((ratio - 1) - logratio).mean(),
            clipfrac=((ratio - 1).abs() > args.clip_coef).float().mean(),
        )
    return loss, stats


def ppo_update(agent, optimizer, buf: Rollout, advantages, returns, args: Args) -> tuple[dict, Optional[str]]:
    """update_epochs passes of shuffled minibatches, stopping before the step once approx_kl passes target_kl (under
    torchrun, over every rank's minibatch); returns the last stats and what became NaN/inf first, if anything."""
    b_obs, b_actions = buf.obs.flatten(0, 1), buf.actions.flatten(0, 1)
    b_logprobs, b_values = buf.logprobs.reshape(-1), buf.values.reshape(-1)
    b_advantages, b_returns = advantages.reshape(-1), returns.reshape(-1)
    clipfracs, stats = [], {}
    no = functools.partial(torch.zeros, (), dtype=torch.bool, device=b_obs.device)
    nonfinite = dict(loss=no(), gradients=no())  # flags kept on the device: no sync per minibatch
    batch_size = len(b_obs)  # this rank's share of the batch under torchrun: each minibatch takes a share from each
    minibatch_size = batch_size // args.num_minibatches
    kl_stop = False
    for _epoch in range(args.update_epochs):
        perm = torch.randperm(batch_size, device=b_obs.device)
        for start in range(0, batch_size, minibatch_size):
            mb = perm[start : start + minibatch_size]
            features = agent.features(b_obs[mb])
            probs, newvalue = agent.distribution(features), agent.critic(features)
            newlogprob, entropy = probs.log_prob(b_actions[mb]).sum(1), probs.entropy().sum(1)
            mb_adv = b_advantages[mb]
            if args.norm_adv:
                mean, std = RANKS.mean_std(mb_adv)
                mb_adv = (mb_adv - mean) / (std + 1e-8)
            loss, stats = ppo_loss(
                newlogprob, b_logprobs[mb], mb_adv, newvalue, b_values[mb], b_returns[mb], entropy, probs.mean, args
            )
            clipfracs.append(stats["clipfrac"])
            kl_stop = args.target_kl is not None and bool(RANKS.mean(stats["approx_kl"]) > args.target_kl)
            if kl_stop:
                break
            optimizer.zero_grad()
            loss.backward()
            RANKS.average_gradients(agent.parameters())
            grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
            nonfinite["loss"] |= ~torch.isfinite(loss)
            nonfinite["gradients"] |= ~torch.isfinite(grad_norm)
            optimizer.step()
        if kl_stop:
            break
    var_y = b_returns.var()
    out = {k: float(v) for k, v in stats.items()}
    out["clipfrac"] = float(torch.stack(clipfracs).mean())
    out["explained_variance"] = float("nan") if var_y == 0 else float(1 - (b_returns - b_values).var() / var_y)
    nonfinite["parameters"] = ~torch.stack([torch.isfinite(p).all() for p in agent.parameters()]).all()
    diverged = next((k for k, bad in nonfinite.items() if bad), None)
    return out, diverged


# ---------------------------------------------------------------------------------------------------------- Evaluation
def evaluate(agent, eval_envs, num_eval_steps: int, device, seed: int) -> dict[str, float]:
    """The deterministic policy (the Gaussian's mean), num_eval_steps from a seeded reset: finished episodes' means."""
    stats, bounds = EpisodeStats(), action_bounds(eval_envs, device)
    obs, _ = eval_envs.reset(seed=seed)
    for _ in range(num_eval_steps):
        with torch.no_grad():
            action = agent.get_action(obs.to(device), deterministic=True)
        obs, _, _, _, infos = eval_envs.step(torch.clamp(action, *bounds))
        if "final_info" in infos:
            stats.add(infos)
    return dict(stats.means(), num_episodes=int(stats.count))


# ------------------------------------------------------------------------------------------------------------ Training
@dataclass
class Learner:
    """The policy, its optimizer, the rollout buffer and where training stands: what an iteration moves on."""

    agent: Agent
    optimizer: torch.optim.Optimizer
    buf: Rollout
    next_obs: torch.Tensor
    next_done: torch.Tensor
    iteration: int = 0  # completed iterations
    global_step: int = 0  # their env steps


@dataclass
class IterationResult:
    episode_stats: EpisodeStats
    losses: dict
    diverged: Optional[str]  # what became NaN or inf first, if anything
    mean_l2_coef: float
    rollout_time: float  # the rollout and GAE
    update_time: float


def make_learner(args: Args, envs, ckpt: Optional[dict], device) -> Learner:
    """A new agent and optimizer, with --checkpoint's weights or all of --resume's state; then the envs' first reset."""
    agent = Agent(envs, args.norm_obs).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)  # one kernel a step
    iteration = global_step = 0
    if ckpt is not None:
        load_agent(agent, ckpt, args.resume or args.checkpoint, envs)
    if args.resume:
        iteration, global_step = ckpt["iteration"], ckpt["global_step"]
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
            optimizer.param_groups[0]["lr"] = args.learning_rate  # the saved one would override a new --learning-rate
        if "rng" in ckpt:
            set_rng_state(ckpt["rng"])
    RANKS.start_alike(agent)
    shapes = envs.single_observation_space.shape, envs.single_action_space.shape
    buf = Rollout.empty(args.num_steps, envs.num_envs, *shapes, device, torch_dtype(envs.single_observation_space))

    # a resumed run starts fresh episodes; env i of all the ranks' envs is seeded with seed + step + i
    next_obs = envs.reset(seed=args.seed + global_step + RANKS.rank * envs.num_envs).to(device)
    next_done = torch.zeros(envs.num_envs, device=device)
    return Learner(agent, optimizer, buf, next_obs, next_done, iteration, global_step)


def train_iteration(learner: Learner, envs, args: Args, update_threads: int) -> IterationResult:
    """One iteration: this step's learning rate and mean pull, a rollout, GAE, the PPO update on update_threads torch
    threads, then the observation statistics. benchmarks/throughput.py times this very function."""
    agent, optimizer, buf = learner.agent, learner.optimizer, learner.buf
    if args.anneal_lr:  # what a fresh run of this --total-timesteps has at this step
        optimizer.param_groups[0]["lr"] = (1.0 - learner.global_step / args.total_timesteps) * args.learning_rate
    mean_l2_coef = args.mean_l2_coef + args.mean_l2_growth * learner.global_step / 1e6

    rollout_start = time.time()
    next_obs, next_done, episode_stats = envs.rollout(agent, buf, learner.next_obs, learner.next_done, args)
    gae_args = (args.gamma, args.gae_lambda, args.finite_horizon_gae)
    with torch.no_grad():
        next_value = agent.get_value(next_obs).view(-1)
        advantages, returns = compute_gae(
            buf.rewards, buf.values, buf.dones, buf.final_values, next_value, next_done, *gae_args
        )
    learner.next_obs, learner.next_done = next_obs, next_done
    rollout_time = time.time() - rollout_start

    update_start, rollout_threads = time.time(), torch.get_num_threads()
    torch.set_num_threads(update_threads)  # CPU env workers sleep during the update: it may take every core
    losses, diverged = ppo_update(agent, optimizer, buf, advantages, returns, replace(args, mean_l2_coef=mean_l2_coef))
    torch.set_num_threads(rollout_threads)
    if args.norm_obs:
        agent.obs_norm.update(agent.state_of(buf.obs.flatten(0, 1)))
    update_time = time.time() - update_start
    return IterationResult(episode_stats, losses, diverged, mean_l2_coef, rollout_time, update_time)


def train(args: Args, run_dir: Path, envs, eval_envs, ckpt: Optional[dict], device, backend: str):
    learner = make_learner(args, envs, ckpt, device)
    RANKS.print(
        f"{'resumed' if args.resume else 'run'} {run_dir}: {args.env_id}, {backend.upper()} simulation, "
        f"{args.num_envs} envs{RANKS.split}, device {device}, iterations "
        f"{learner.iteration + 1}..{args.num_iterations} of {args.batch_size} steps"
    )
    if args.resume and ckpt.get("ranks", 1) != RANKS.world:
        RANKS.print(
            f"note: the run went on {ckpt.get('ranks', 1)} rank(s) and now on {RANKS.world}: "
            f"{envs.num_envs} of its {args.num_envs} envs each"
        )
    update_threads = RANKS.cores() if backend == "cpu" else torch.get_num_threads()
    first_iteration = learner.iteration + 1
    evaluated_already = bool(args.resume and ckpt.get("evaluated"))  # resuming a checkpoint written at an evaluation
    # on resume, drop whatever the interrupted run logged after its checkpoint, so the curves continue from it
    purge_step = learner.global_step + 1 if args.resume else None
    with RunRecord(args, run_dir, learner, envs, eval_envs, purge_step) as record, StopSignals() as stop:
        try:
            for iteration in range(first_iteration, args.num_iterations + 1):
                if (iteration - 1) % args.eval_freq == 0 and not (iteration == first_iteration and evaluated_already):
                    record.evaluate_and_checkpoint(f"ckpt_{iteration}.pt")
                result = train_iteration(learner, envs, args, update_threads)
                if eval_envs is not None:  # an idle eval worker's death would show only at the next evaluation
                    eval_envs.check_workers()
                episode_stats, signum, diverged = RANKS.agree(result.episode_stats, stop.signum, result.diverged)
                if diverged:
                    fail(
                        f"training diverged in iteration {iteration}: the {diverged} became NaN or inf; nothing of it "
                        f"was saved (last good checkpoint: {latest_checkpoint(run_dir) or 'none'}); try a lower "
                        "--learning-rate or --reward-scale"
                    )
                learner.iteration, learner.global_step = iteration, learner.global_step + args.batch_size
                record.log_iteration(result, episode_stats)
                if signum is not None:
                    record.stop_with_checkpoint(f"stopped by {signal.Signals(signum).name}", 128 + signum)
        except EnvWorkerError as e:
            record.stop_with_checkpoint(str(e), 1)
        record.evaluate_and_checkpoint("final_ckpt.pt")
    took = datetime.timedelta(seconds=int(time.time() - record.start_time))
    saved = f"; checkpoint {run_dir / 'final_ckpt.pt'}" if args.save_model else ""
    RANKS.print(f"done: {learner.global_step} steps in {took}, {record.eval_summary}{saved}")


# ---------------------------------------------------------------------------------------------------------------- main
def main(argv: Optional[list[str]] = None):
    args, backend, ckpt = parse_command_line(sys.argv[1:] if argv is None else argv)
    run_dir = None
    with contextlib.ExitStack() as opened:  # the envs close, then the torchrun job ends, however main ends
        opened.callback(RANKS.stop)
        try:
            # a Ctrl-C inside a library's import or a worker's start leaves a traceback: it waits for the envs
            with StopSignals(until="once the envs are built") as stop:
                check_task(args)
                if args.checkpoint and ckpt is None:  # --evaluate's is read already
                    ckpt = load_checkpoint(args.checkpoint)
                device = torch.device(f"cuda:{RANKS.local_rank}" if torch.cuda.is_available() and args.cuda else "cpu")
                RANKS.start(device, args.rank_timeout)
                run_dir = check_outputs(args)
                check_vulkan()
                check_assets(args.env_id)
                seed_everything(args, backend)
                envs, eval_envs = open_envs(args, backend, run_dir, device, opened)
            if stop.signum is not None:
                print(
                    f"error: interrupted by {signal.Signals(stop.signum).name} before training began; "
                    f"{nothing_lost(run_dir)}",
                    file=sys.stderr,
                )
                sys.exit(128 + stop.signum)
            if args.evaluate:
                return run_evaluation_only(args, eval_envs, ckpt, device)
            train(args, run_dir, envs, eval_envs, ckpt, device, backend)
        except KeyboardInterrupt:  # before training began, or a second Ctrl-C during it
            print(f"error: interrupted: stopped at once; {nothing_lost(run_dir)}", file=sys.stderr)
            sys.exit(128 + signal.SIGINT)
        except (EnvWorkerError, RankError) as e:  # another rank's own error, or torchrun's report, names that rank
            fail(str(e), every_rank=True)
        except WriteError as e:
            fail(f"{e}; the last good checkpoint is {latest_checkpoint(run_dir) or 'none'}" if run_dir else str(e))


def run_evaluation_only(args: Args, eval_envs, ckpt: dict, device):
    """--evaluate: the checkpoint's policy on the eval envs; metrics to stdout and JSON, trajectories to test_videos/"""
    from mani_skill.trajectory.merge_trajectory import merge_trajectories

    agent = Agent(eval_envs, args.norm_obs).to(device)
    load_agent(agent, ckpt, args.checkpoint, eval_envs)
    metrics = eval_envs.evaluate(agent, args.num_eval_steps, seed=args.seed)
    print(json.dumps(metrics, indent=2))
    if args.save_trajectory:
        eval_envs.close()  # RecordEpisode writes the trajectories as it closes
        test_videos = eval_output_dir(args)
        # on CPU each eval env recorded into test_videos/env{i}; where they ran in this process, into test_videos/
        parts = sorted(test_videos.glob("env*/trajectory.h5"), key=lambda p: int(p.parent.name[3:]))
        if parts:
            merge_trajectories(str(test_videos / "trajectory.h5"), parts)
        for part in parts:
            part.unlink()
            part.with_suffix(".json").unlink()
            if not any(part.parent.iterdir()):
                part.parent.rmdir()
        print(f"wrote the evaluation trajectories to {test_videos / 'trajectory.h5'}")
    out = Path(args.checkpoint).with_suffix(".eval.json")
    report = json.dumps(dict(checkpoint=args.checkpoint, env_id=args.env_id, **metrics), indent=2)
    write_atomically(out, report.encode())
    print(f"wrote {out}")


# ======================================================================== Supporting code: arguments and checks
# Upstream's defaults on GPU. CPU simulation's few envs need larger batches and a pull of the mean toward 0
# (docs/design.md, "The CPU preset"); lavapipe's ~0.1 s a frame would make eval videos most of a CPU run.
GPU_DEFAULTS = dict(num_envs=512, num_steps=50, num_minibatches=32, update_epochs=4, mean_l2_coef=0.0)
CPU_DEFAULTS = dict(num_steps=100, num_minibatches=4, update_epochs=8, mean_l2_coef=0.01, capture_video=False)
# From pixels, over the task's entry and the preset: on GPU ppo_rgb.py's examples.sh (not run here); on CPU, where
# lavapipe renders, 64 px cameras train 1.6x as fast as 128, 8 minibatches learned sooner than 4 on seeds 1-2, and
# an evaluation every 10 iterations comes every ~6 minutes (docs/design.md, "Pixels").
PIXEL_DEFAULTS = dict(
    gpu=dict(num_envs=256, num_steps=20, num_minibatches=8, update_epochs=8, target_kl=0.2),
    cpu=dict(camera_size=64, num_minibatches=8, eval_freq=10),
)
# Per-task values over the backend's preset; a flag given wins. CPU: measured here (docs/design.md, "Results across
# tasks on CPU"). GPU: upstream's examples.sh (PushCube-v1, PushT-v1's reward scale: its baselines.sh), not run here.
UPSTREAM_GPU = dict(num_envs=1024, update_epochs=8)
CARTPOLE = dict(num_steps=250, gamma=0.99, gae_lambda=0.95)  # upstream's, for a 1,000-step balance
ROLL_BALL = dict(num_steps=80, gamma=0.95)  # upstream's; its episodes are 80 steps
TASK_SETTINGS = {
    "PushCube-v1": dict(gpu=dict(num_envs=2048, update_epochs=8, num_steps=20)),
    "PickCube-v1": dict(gpu=UPSTREAM_GPU),
    "PokeCube-v1": dict(
        cpu=dict(norm_obs=True, mean_l2_coef=0.0, mean_l2_growth=0.055),
        gpu=dict(UPSTREAM_GPU, num_steps=20, total_timesteps=3_000_000, eval_freq=10),
    ),
    "LiftPegUpright-v1": dict(cpu=dict(norm_obs=True, gamma=0.85)),
    "MS-CartpoleBalance-v1": dict(
        cpu=CARTPOLE, gpu=dict(UPSTREAM_GPU, **CARTPOLE, total_timesteps=4_000_000, eval_freq=5)
    ),
    "StackCube-v1": dict(gpu=dict(UPSTREAM_GPU, total_timesteps=25_000_000)),
    "PushT-v1": dict(gpu=dict(UPSTREAM_GPU, num_steps=100, gamma=0.99, reward_scale=0.1, total_timesteps=25_000_000)),
    "PegInsertionSide-v1": dict(gpu=dict(UPSTREAM_GPU, num_steps=100, total_timesteps=250_000_000)),
    "RollBall-v1": dict(cpu=ROLL_BALL, gpu=dict(UPSTREAM_GPU, **ROLL_BALL, total_timesteps=20_000_000)),
    "TwoRobotPickCube-v1": dict(gpu=dict(UPSTREAM_GPU, num_steps=100, total_timesteps=20_000_000)),
}
COMPUTED_ARGS = ("batch_size", "minibatch_size", "num_iterations")  # derived by resolve_args
OBSERVATION_ARGS = ("obs_mode", "include_state", "camera_size")  # a policy's inputs: its checkpoint's on --evaluate
MIN_CAMERA_SIZE = 36  # NatureCNN's 8x8/4, 4x4/2, 3x3/1 convolutions need 36 pixels
MAX_EVAL_STEPS = 1000  # the default evaluation's cap: Empty-v1's episodes are 200,000 steps
CPU_ENV_MEMORY_GB = 0.15  # per CPU env, generously: 16 envs in 2 workers measured 0.035 GB PSS each + 0.3 GB a worker


def fail(message: str, every_rank: bool = False):
    """Stop with a one-line error, no traceback; under torchrun the main rank alone says a mistake every rank finds."""
    if RANKS.main or every_rank:  # printed now: under torchrun a SIGTERM may end the process while it closes
        print(f"error: {RANKS.tag if every_rank else ''}{message}", file=sys.stderr, flush=True)
    else:  # torchrun stops every rank once one exits: leaving first could stop the main rank before it says why
        time.sleep(10)
    sys.exit(1)


def cpu_default_num_envs(num_eval_envs: int) -> int:
    """8 envs per core (a worker per core steps its 8 in turn), leaving memory for the eval envs and the trainer."""
    cores = len(os.sched_getaffinity(0))
    memory_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    by_memory = int(0.6 * memory_gb / CPU_ENV_MEMORY_GB) - num_eval_envs
    return max(1, min(8 * cores, by_memory, 64))


def parse_command_line(argv: list[str]) -> tuple[Args, str, Optional[dict]]:
    """The run's Args and backend, from the command line and, with --resume, its checkpoint (returned too)."""
    import tyro

    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `ppo.py --help | head` ends quietly, as a Unix tool does
    cli = tyro.cli(Args, args=argv)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)  # Python's own: a dead env worker's pipe raises, not kills
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")  # GitPython, which ManiSkill imports, wants a git executable
    trained = cli.resume or (cli.checkpoint if cli.evaluate else None)  # the checkpoint whose args count
    ckpt = load_checkpoint(trained) if trained else None
    args, backend = resolve_args(cli, torch.cuda.is_available(), frozenset(flags_given(argv)), ckpt)
    return args, backend, ckpt


def resolve_args(cli: Args, cuda_available: bool, given=frozenset(), ckpt: Optional[dict] = None) -> tuple[Args, str]:
    """Each field takes the first value of: the command line (a flag in `given`, or a value other than the default;
    None only where it is not the default, as --target-kl None), the checkpoint's args on --resume, from pixels
    PIXEL_DEFAULTS, the task's entry in TASK_SETTINGS, the backend's preset, the dataclass default. Then the sizes are
    derived and bad values refused, before any env exists."""
    defaults = {f.name: f.default for f in fields(Args) if f.name not in COMPUTED_ARGS}
    flags = {k: getattr(cli, k) for k, default in defaults.items() if k in given or getattr(cli, k) != default}
    flags = {k: v for k, v in flags.items() if v is not None or defaults[k] is not None}
    saved = {}
    if cli.resume:  # every field of the checkpoint's args (one it predates: the default that run trained with)
        if cli.checkpoint or cli.evaluate:
            fail("--resume continues a training run; it does not combine with --checkpoint or --evaluate")
        if "args" not in ckpt or "iteration" not in ckpt:
            fail(
                f"checkpoint {cli.resume} holds no training state to resume (a bare state_dict?); start a new run from "
                f"it with --checkpoint {cli.resume}"
            )
        # runs checkpointed before the pull trained without it; a None in the checkpoint (--target-kl None) stands
        saved = {k: v for k, v in defaults.items() if v is not None} | {"mean_l2_coef": 0.0} | ckpt["args"]
        saved = {k: v for k, v in saved.items() if k in defaults}
    elif cli.evaluate and ckpt is not None:  # the policy sees what it was trained on
        saved = {k: ckpt.get("args", {}).get(k, defaults[k]) for k in OBSERVATION_ARGS}
    for k in OBSERVATION_ARGS if saved else []:
        if k in flags and flags[k] != saved[k]:
            fail(
                f"--{k.replace('_', '-')} {flags[k]} contradicts {cli.resume or cli.checkpoint}, whose policy was "
                f"trained with {saved[k]}; drop the flag"
            )
    first = defaults | saved | flags  # what picks the backend and the task
    if first["sim_backend"] == "gpu" and not cuda_available:
        fail("--sim-backend gpu needs CUDA, and torch sees no CUDA device; use --sim-backend cpu")
    gpus = torch.cuda.device_count() if cuda_available and first["cuda"] else 0
    if RANKS.world > 1 and 0 < gpus < RANKS.local_world:  # local rank r trains on GPU r
        fail(
            f"this node has {gpus} GPU(s) for the {RANKS.local_world} ranks torchrun started on it; pass "
            f"--nproc-per-node at most {gpus}, or --no-cuda to train on CPU",
            every_rank=True,
        )
    auto = "gpu" if cuda_available and first["cuda"] else "cpu"  # GPU simulation where CUDA is and --cuda allows it
    backend = auto if first["sim_backend"] == "auto" else first["sim_backend"]
    cpu_envs = cpu_default_num_envs(first["num_eval_envs"]) * RANKS.nodes  # --num-envs counts every rank's envs
    preset = dict(GPU_DEFAULTS) if backend == "gpu" else dict(CPU_DEFAULTS, num_envs=cpu_envs)
    task = TASK_SETTINGS.get(first["env_id"], {}).get(backend, {})
    pixels = PIXEL_DEFAULTS[backend] if first["obs_mode"] != "state" else {}  # over the task's state-tuned entry
    layers = dict(flag=flags, checkpoint=saved, pixels=pixels, task=task, preset=preset, default=defaults)
    source = {k: next(name for name, got in layers.items() if k in got) for k in defaults}
    args = Args(**{k: layers[source[k]][k] for k in defaults})
    if args.obs_mode != "state" and not args.include_state and source["norm_obs"] != "flag":
        args.norm_obs = False  # a task entry's normalisation is the state's, and there is none
    if cli.resume:
        args.checkpoint = None  # the resumed run's --checkpoint only started it
    check_args(args, backend)
    derive_sizes(args, ckpt)
    applied = {
        name: ", ".join(f"{k}={v}" for k, v in layer.items() if source[k] == name) for name, layer in layers.items()
    }
    if applied["preset"] or applied["task"] or applied["pixels"]:
        own = f"; {args.env_id}'s own: {applied['task']}" if applied["task"] else ""
        own += f"; from pixels: {applied['pixels']}" if applied["pixels"] else ""
        print(f"{backend.upper()} simulation preset: {applied['preset'] or 'none'}{own}")
    if cli.resume:
        changed = ", ".join(f"{k}={v}" for k, v in flags.items() if k != "resume")
        print(f"resumed with the args of {cli.resume}" + (f", and from the command line {changed}" if changed else ""))
    return args, backend


def check_args(args: Args, backend: str):
    """Refuses values no run can use, in one line naming the flag."""
    counts = "num_envs num_eval_envs env_workers num_steps num_eval_steps num_minibatches update_epochs eval_freq"
    checks = [
        (counts, lambda v: v is None or v >= 1, "at least 1"),  # env_workers may stay None: one per core
        ("env_worker_timeout rank_timeout", lambda v: v > 0, "a positive number of seconds"),
        ("mean_l2_coef mean_l2_growth", lambda v: v >= 0, "0 (off) or positive"),  # < 0 would reward drift
    ]
    for names, ok, what in checks:
        for name in names.split():
            if not ok(getattr(args, name)):
                fail(f"--{name.replace('_', '-')} must be {what}, got {getattr(args, name)}")
    if args.obs_mode == "pointcloud":
        fail("--obs-mode pointcloud is not supported; ppo.py trains from state, rgb, rgbd or depth")
    if args.camera_size is not None and args.obs_mode == "state":
        fail("--camera-size sizes the cameras of --obs-mode rgb, rgbd or depth; add one, or drop --camera-size")
    if args.camera_size is not None and args.camera_size < MIN_CAMERA_SIZE:
        fail(f"--camera-size must be at least {MIN_CAMERA_SIZE} (NatureCNN's convolutions), got {args.camera_size}")
    if args.norm_obs and args.obs_mode != "state" and not args.include_state:
        fail("--norm-obs normalises the state beside the images, and --no-include-state leaves none; drop one")
    if not (0 < args.learning_rate < torch.finfo(torch.float32).max * (1 - 0.9)):  # Adam's first step: lr / 0.1
        fail(f"--learning-rate must be a positive number that float32 can hold, got {args.learning_rate}")
    if args.evaluate and args.checkpoint is None:
        fail("--evaluate needs a policy to evaluate: add --checkpoint runs/<run>/final_ckpt.pt")
    if args.evaluate and RANKS.world > 1:
        fail("--evaluate runs in one process: run it without torchrun")
    # ManiSkillVectorEnv refuses partial resets over GPU envs that rebuild their scenes (one scene holds them all)
    sets = [("eval-", args.eval_partial_reset, args.eval_reconfiguration_freq, args.num_eval_envs)]
    if not args.evaluate:
        sets.insert(0, ("", args.partial_reset, args.reconfiguration_freq, args.num_envs))
    for prefix, partial_reset, freq, num_envs in sets if backend == "gpu" else []:
        if partial_reset and freq and num_envs > 1:
            fail(
                f"--{prefix}reconfiguration-freq {freq} with --{prefix}partial-reset over {num_envs} envs is not "
                f"supported by ManiSkill's GPU simulation; pass --{prefix}reconfiguration-freq 0, "
                f"--no-{prefix}partial-reset or --sim-backend cpu"
            )


def derive_sizes(args: Args, ckpt: Optional[dict]):
    """The batch, minibatch and last iteration; a resumed run goes on from its step with the batches that fit."""
    args.batch_size = args.num_envs * args.num_steps
    if not args.evaluate and args.total_timesteps < args.batch_size:
        fail(
            f"--total-timesteps {args.total_timesteps} is less than one batch (num_envs * num_steps = "
            f"{args.batch_size}); raise it or lower --num-envs/--num-steps"
        )
    if args.num_envs % RANKS.world:
        fail(
            f"--num-envs {args.num_envs} does not split evenly over the {RANKS.world} ranks of this torchrun job; "
            f"pick a multiple of {RANKS.world}"
        )
    if (args.batch_size // RANKS.world) % args.num_minibatches:
        fail(
            f"batch size {args.batch_size // RANKS.world} (num_envs * num_steps{RANKS.split}) is not divisible by "
            f"--num-minibatches {args.num_minibatches}; pick a divisor of {args.batch_size // RANKS.world}"
        )
    args.minibatch_size = args.batch_size // args.num_minibatches
    args.num_iterations = args.total_timesteps // args.batch_size
    if args.resume:
        args.num_iterations = ckpt["iteration"] + (args.total_timesteps - ckpt["global_step"]) // args.batch_size
        if args.num_iterations <= ckpt["iteration"]:
            fail(
                f"{args.resume} has already trained {ckpt['global_step']} of --total-timesteps {args.total_timesteps} "
                f"steps, with no room for a batch of {args.batch_size}; pass a larger --total-timesteps to go on"
            )


def flags_given(argv: list[str]) -> set[str]:
    """The Args fields that the command line sets (--name, --name=value, --no-name), whatever the values."""
    names = {f.name for f in fields(Args)}
    flags = {token[2:].split("=")[0].replace("-", "_") for token in argv if token.startswith("--")}
    return {flag[3:] if flag.startswith("no_") and flag[3:] in names else flag for flag in flags} & names


def check_assets(env_id: str):
    """The task's missing assets: asked for at a terminal and downloaded by one process a node, or named with the
    command that fetches them. ManiSkill would ask midway through making an env, in a worker with no terminal."""
    from mani_skill.utils import assets, download_asset

    missing = missing_assets(env_id)
    needs = f"{env_id} needs assets that are not downloaded ({', '.join(missing)})"
    fetch = " && ".join(f"python -m mani_skill.utils.download_asset {asset_id}" for asset_id in missing)
    problem = f"{needs}; fetch them with `{fetch}`" if missing and RANKS.local_rank == 0 else None  # a node asks once
    asks = os.getenv("MS_SKIP_ASSET_DOWNLOAD_PROMPT") == "1" or (sys.stdin is not None and sys.stdin.isatty())
    if problem and asks and download_asset.prompt_yes_no(f"{needs}. Download them now?"):
        try:
            for source in sum(missing.values(), []):
                download_asset.download(assets.DATA_SOURCES[source])
            problem = None
        except Exception as e:  # offline: URLError; a bad download: OSError; from Hugging Face: its own errors
            problem = f"{needs}, and downloading them failed ({type(e).__name__}: {e}); fetch them with `{fetch}`"
    if problems := [p for p in RANKS.gather(problem) if p]:  # the other ranks wait for their node's download
        fail(problems[0])


# The robot of the tasks whose __init__ picks it in code rather than as a robot_uids default, by task class
TASK_ROBOTS = {
    "PickCubeSO100Env": "so100",
    "PickCubeWidowXAIEnv": "widowxai",
    "RotateSingleObjectInHand": "allegro_hand_right_touch",
    "RotateValveEnv": "dclaw",
    "TransportBoxEnv": "unitree_g1_simplified_upper_body_with_head_camera",
    "UnitreeG1PlaceAppleInBowlEnv": "unitree_g1_simplified_upper_body_with_head_camera",
}


def missing_assets(env_id: str) -> dict[str, list[str]]:
    """ManiSkill's asset ids for the task and the robots it loads by default, each with its data sources not
    downloaded."""
    from mani_skill.agents import REGISTERED_AGENTS
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec, robots = REGISTERED_ENVS[env_id], []
    for cls in spec.cls.__mro__:  # TASK_ROBOTS, or the robot_uids default of the first __init__ that has one
        param = inspect.signature(cls.__init__).parameters.get("robot_uids") if "__init__" in vars(cls) else None
        if uids := TASK_ROBOTS.get(cls.__name__) or (param.default if param is not None else None):
            robots = list(uids) if isinstance(uids, (list, tuple)) else [uids]  # uids, or agent classes (no assets)
            break
    robots = [r for r in robots if r in REGISTERED_AGENTS]
    ids = list(spec.asset_download_ids or []) + [i for r in robots for i in REGISTERED_AGENTS[r].asset_download_ids]

    def downloaded(source):  # ManiSkill's own check passes the empty folder that a failed download leaves
        path = Path(assets.DATA_SOURCES[source].output_dir) / assets.DATA_SOURCES[source].target_path
        return path.is_file() or path.is_dir() and any(path.iterdir())

    groups = {
        i: assets.expand_data_group_into_individual_data_source_ids(i) if i in assets.DATA_GROUPS else [i]
        for i in dict.fromkeys(ids)
    }
    missing = {i: [s for s in sources if not downloaded(s)] for i, sources in groups.items()}
    return {i: sources for i, sources in missing.items() if sources}


def check_vulkan():
    """ManiSkill builds render materials even for state observations, so it needs a Vulkan device SAPIEN accepts."""
    import sapien

    try:
        sapien.render.RenderSystem()
    except RuntimeError as e:
        fail(
            f"no Vulkan device that SAPIEN accepts ({e}); install an NVIDIA driver, or on CPU-only machines Mesa >= "
            "23's lavapipe (Debian 12: `apt-get install -t bookworm-backports mesa-vulkan-drivers`, see README)"
        )


def run_directory(args: Args) -> Path:
    """The resumed run's directory, or a new one (runs/{exp_name} or a generated name) that holds no earlier run."""
    if args.resume:
        return Path(args.resume).parent
    started = RANKS.gather(int(time.time()))[0]  # under torchrun, rank 0's clock names the run for every rank
    run_dir = Path("runs") / (args.exp_name or f"{args.env_id}__{Path(__file__).stem}__{args.seed}__{started}")
    if earlier := latest_checkpoint(run_dir):
        fail(f"{run_dir} already holds a run; continue it with --resume {earlier}, or pick another --exp-name")
    if any(run_dir.glob("events.out.tfevents.*")):
        fail(f"{run_dir} already holds a run's TensorBoard logs (no checkpoint); pick another --exp-name")
    return run_dir


def check_task(args: Args):
    """--env-id names a ManiSkill task; --num-eval-steps defaults to its whole episode, the official protocol."""
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS  # ManiSkill's tasks, not gymnasium's others

    if args.env_id not in REGISTERED_ENVS:
        close = difflib.get_close_matches(args.env_id, list(REGISTERED_ENVS), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else "; see mani_skill.envs for the registered tasks"
        fail(f"unknown --env-id {args.env_id!r}{hint}")
    horizon = REGISTERED_ENVS[args.env_id].max_episode_steps
    if args.num_eval_steps is None:
        args.num_eval_steps = min(horizon or 50, MAX_EVAL_STEPS)
        if args.num_eval_steps < (horizon or 0):
            RANKS.print(
                f"note: evaluations stop at {MAX_EVAL_STEPS} steps, not {args.env_id}'s {horizon}: the "
                "episodes that end by then count (--num-eval-steps sets it)"
            )
    elif horizon is not None and args.num_eval_steps < horizon:
        RANKS.print(
            f"WARNING: --num-eval-steps {args.num_eval_steps} is below {args.env_id}'s max episode steps "
            f"({horizon}): no eval episode can end, so eval metrics stay empty; use --num-eval-steps {horizon}"
        )


def check_outputs(args: Args) -> Optional[Path]:
    """The run directory (None for --evaluate, which writes test_videos/ beside its checkpoint), its parent proved
    writable: the directory itself comes with the first file, after the checks."""
    run_dir = None if args.evaluate else run_directory(args)
    out = run_dir or eval_output_dir(args)
    if args.evaluate and args.save_trajectory and (out / "trajectory.h5").exists():
        fail(
            f"{out / 'trajectory.h5'} holds the trajectories of an earlier evaluation; move it away, or pass "
            "--no-save-trajectory"
        )
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.parent / f".write_test_{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        fail(f"cannot write the run directory {out} ({e.strerror}); run from a writable directory")
    return run_dir


def seed_everything(args: Args, backend: str):
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    # NaNs are caught after each update by the divergence check; validating every distribution only costs time
    torch.distributions.Distribution.set_default_validate_args(False)
    if backend == "cpu":
        torch.set_num_threads(1)  # more intra-op threads only fight the env worker processes for the cores


# -------------------------------------------------------------------------------------------------------- Environments
def open_envs(args: Args, backend: str, run_dir: Optional[Path], device, opened: contextlib.ExitStack) -> tuple:
    """The training envs (none for --evaluate) and, on the main rank, the eval envs, each with RecordEpisode's
    arguments if it records; `opened` closes them."""
    envs = eval_envs = None
    if not args.evaluate:  # training envs first, in upstream's order (one GPU PhysX system each)
        record, every = None, args.save_train_video_freq
        if every:
            videos = run_dir / "train_videos" / (f"rank{RANKS.rank}" if RANKS.world > 1 else "")
            trigger = functools.partial(video_trigger, num_steps=args.num_steps, every=every)
            record = dict(output_dir=videos, save_trajectory=False, save_video_trigger=trigger)
            record.update(max_steps_per_video=args.num_steps)
        envs = make_envs(args, backend, args.num_envs // RANKS.world, device, for_eval=False, record=record)
        opened.callback(envs.close)
    if RANKS.main:  # the other ranks of a torchrun job train only
        trajectories, record = args.evaluate and args.save_trajectory, None
        if args.capture_video or trajectories:
            out = eval_output_dir(args) if args.evaluate else run_dir / "videos"
            record = dict(output_dir=out, save_video=args.capture_video, save_trajectory=trajectories)
            record.update(max_steps_per_video=args.num_eval_steps)
        if trajectories:
            record.update(source_type="rl", source_desc=f"ppo.py, deterministic policy of {args.checkpoint}")
        eval_envs = make_envs(args, backend, args.num_eval_envs, device, True, record)
        opened.callback(eval_envs.close)
    return envs, eval_envs


def make_envs(args: Args, backend: str, num_envs: int, device, for_eval: bool, record: Optional[dict] = None):
    """Training or eval envs behind one interface: in this process (LocalEnvs) or in CPU env workers (EnvWorkerPool)."""
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv

    try:
        if backend == "gpu" or num_envs == 1:
            env_kwargs, ignore_terminations = env_settings(args, for_eval, record)
            gpu = "physx_cuda" + (f":{RANKS.local_rank}" if RANKS.world > 1 else "")  # under torchrun, this rank's
            sim_backend = gpu if backend == "gpu" else "physx_cpu"
            env = make_maniskill_env(args.env_id, num_envs, sim_backend, env_kwargs, args.include_state, record)
            envs = ManiSkillVectorEnv(env, num_envs, ignore_terminations=ignore_terminations, record_metrics=True)
            return LocalEnvs(envs, device, packed_parts(env))
        # the other ranks of a torchrun job wait while rank 0 evaluates
        max_workers = args.env_workers or (len(os.sched_getaffinity(0)) if for_eval else RANKS.cores())
        workers = env_worker_count(num_envs, max_workers)
        if workers < min(num_envs, max_workers):
            print(
                f"note: the {num_envs} {'eval' if for_eval else 'training'} envs run in {workers} worker "
                f"process{'es' if workers > 1 else ''}, not {min(num_envs, max_workers)}, as each must hold as many "
                f"envs; an env count divisible by {max_workers} uses every core"
            )
        first = RANKS.rank * workers  # worker w of rank r is worker r * workers + w of the job
        torch_seeds = [
            int(np.random.SeedSequence([args.seed, for_eval, first + w]).generate_state(1)[0]) for w in range(workers)
        ]
        name = "CPU eval env worker" if for_eval else "CPU env worker"
        env_fns = cpu_env_fns(args, num_envs, for_eval, record)
        return EnvWorkerPool(env_fns, torch_seeds, args.env_worker_timeout, name, args.norm_obs)
    except (AssertionError, ValueError, EnvWorkerError) as e:  # a worker reports the env's error in its words
        if "not in supported modes" in str(e):
            fail(f"--control-mode {args.control_mode} is not supported by {args.env_id} ({e})")
        if NO_CAMERA in str(e):
            fail(f"{args.env_id} {NO_CAMERA}: --obs-mode {args.obs_mode} needs one; train it with --obs-mode state")
        raise


def env_settings(args: Args, for_eval: bool, record: Optional[dict]) -> tuple[dict, bool]:
    """gym.make's keyword arguments, and whether terminations are ignored (no partial resets)."""
    ignore_terminations = not (args.eval_partial_reset if for_eval else args.partial_reset)
    env_kwargs = dict(
        obs_mode=args.obs_mode,
        render_mode=args.render_mode or ("rgb_array" if record and record.get("save_video", True) else None),
        reconfiguration_freq=args.eval_reconfiguration_freq if for_eval else args.reconfiguration_freq,
    )
    if args.control_mode is not None:
        env_kwargs["control_mode"] = args.control_mode
    if args.camera_size is not None:
        env_kwargs["sensor_configs"] = dict(width=args.camera_size, height=args.camera_size)
    if not torch.cuda.is_available():
        env_kwargs["render_backend"] = "sapien_cpu"  # what ManiSkill falls back to anyway, minus a warning per env
    elif RANKS.world > 1:
        env_kwargs["render_backend"] = f"sapien_cuda:{RANKS.local_rank}"  # SAPIEN's "cuda" is the first GPU
    return env_kwargs, ignore_terminations


def cpu_env_fns(args: Args, num_envs: int, for_eval: bool, record: Optional[dict] = None) -> list:
    """A maker for each CPU env (one ManiSkill instance each); env i records into record's output_dir/env{i}."""
    env_kwargs, ignore_terminations = env_settings(args, for_eval, record)
    records = [record and dict(record, output_dir=Path(record["output_dir"]) / f"env{i}") for i in range(num_envs)]
    env_args = dict(env_id=args.env_id, include_state=args.include_state)
    make = functools.partial(make_cpu_env, env_kwargs, ignore_terminations, **env_args)
    return [functools.partial(make, record=env_record) for env_record in records]


def make_maniskill_env(env_id, num_envs, sim_backend, env_kwargs, include_state=True, record: Optional[dict] = None):
    """A ManiSkill env; `record`: RecordEpisode's arguments (output_dir, save_video, save_trajectory, ...), or None.
    From pixels, its observations are the cameras' images (and the state) packed by PackedObservation."""
    import mani_skill.envs  # noqa: F401  (env worker processes register the tasks too)
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper, FlattenRGBDObservationWrapper, RecordEpisode

    env = gym.make(env_id, num_envs=num_envs, sim_backend=sim_backend, **env_kwargs)
    mode = env_kwargs["obs_mode"]
    if mode != "state":  # the images of every camera and the state, as ppo_rgb.py has them
        if not env.observation_space["sensor_data"]:
            env.close()
            raise ValueError(f"{env_id} {NO_CAMERA}")
        env = FlattenRGBDObservationWrapper(env, rgb=mode != "depth", depth=mode != "rgb", state=include_state)
    if isinstance(env.action_space, gym.spaces.Dict):  # two-robot tasks; RecordEpisode samples actions as one array
        env = FlattenActionSpaceWrapper(env)
    if record is not None:
        # a resumed run's videos go on beside the interrupted run's
        env = RecordEpisode(env, video_fps=30, avoid_overwriting_video=True, trajectory_name="trajectory", **record)
    return env if mode == "state" else PackedObservation(env)


NO_CAMERA = "has no camera"


class PackedObservation(gym.ObservationWrapper):
    """FlattenRGBDObservationWrapper's parts (rgb, depth, state) as one row of bytes per env, each part's raw bytes in
    turn: buffers, worker pipes and checkpoints hold pixel observations as they hold states, the images as uint8.
    `packed_parts` tells the Agent how to unpack them (PixelEncoder.part)."""

    def __init__(self, env):
        super().__init__(env)
        self.packed_parts = env.unwrapped.single_observation_space
        size = sum(int(np.prod(space.shape)) * space.dtype.itemsize for space in self.packed_parts.values())
        self.single_observation_space = gym.spaces.Box(0, 255, (size,), np.uint8)
        self.observation_space = gym.spaces.Box(0, 255, (env.unwrapped.num_envs, size), np.uint8)

    def observation(self, observation: dict) -> torch.Tensor:
        return torch.cat([observation[k].flatten(1).contiguous().view(torch.uint8) for k in self.packed_parts], 1)


def packed_parts(env) -> Optional[gym.spaces.Dict]:
    """What PackedObservation packs, or None where the observation is the state."""
    return env.get_wrapper_attr("packed_parts") if env.has_wrapper_attr("packed_parts") else None


def make_cpu_env(env_kwargs, ignore_terminations, **kwargs):
    """One ManiSkill CPU env (CPU simulation runs one env per ManiSkill instance), with numpy in and out."""
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    env = make_maniskill_env(num_envs=1, sim_backend="physx_cpu", env_kwargs=env_kwargs, **kwargs)
    cpu_env = CPUGymWrapper(env, ignore_terminations=ignore_terminations, record_metrics=True)
    cpu_env.action_space = env.action_space  # it shows the unwrapped env's, unflattened, though it steps through env
    cpu_env.observation_space = env.get_wrapper_attr("single_observation_space")  # the packed one, from pixels
    return cpu_env


def video_trigger(step: int, num_steps: int, every: int) -> bool:
    """RecordEpisode trigger: record the training rollouts of every `every`-th iteration (picklable for workers)."""
    return (step // num_steps) % every == 0


def env_worker_count(num_envs: int, max_workers: int) -> int:
    """The most worker processes, up to max_workers, that share num_envs evenly."""
    return max(d for d in range(1, min(num_envs, max_workers) + 1) if num_envs % d == 0)


def action_bounds(envs, device) -> tuple[torch.Tensor, torch.Tensor]:
    space = envs.single_action_space
    return tuple(torch.as_tensor(bound, dtype=torch.float32, device=device) for bound in (space.low, space.high))


class LocalEnvs:
    """Envs stepped in this process as ManiSkillVectorEnv has them (torch in and out; `final_observation`, `final_info`
    and `_final_info` at an episode's end): GPU envs, one CPU env, or a CPU env worker's share (CPUEnvs)."""

    def __init__(self, envs, device, obs_parts: Optional[gym.spaces.Dict] = None):
        self.envs, self.device, self.num_envs, self.obs_parts = envs, device, envs.num_envs, obs_parts
        self.single_observation_space = envs.single_observation_space
        self.single_action_space = envs.single_action_space

    def reset(self, seed: int) -> torch.Tensor:
        return self.envs.reset(seed=seed)[0].to(self.device)  # env i: seed + i

    def rollout(self, agent, buf, next_obs, next_done, args: Args):
        return collect_rollout(agent, self.envs, buf, next_obs, next_done, args, self.device)

    def evaluate(self, agent, num_eval_steps: int, seed: int) -> dict[str, float]:
        return evaluate(agent, self.envs, num_eval_steps, self.device, seed)

    def check_workers(self):
        """Nothing to check: these envs live in this process."""

    def close(self):
        self.envs.close()


class CPUEnvs:
    """A CPU env worker's envs (a ManiSkill instance each, numpy in and out), stepped one after another and seen as
    ManiSkillVectorEnv is: an env whose episode ends is reset in that step. Only ended episodes' infos are merged."""

    def __init__(self, env_fns):
        self.envs = [make() for make in env_fns]
        self.num_envs, self.obs_parts = len(self.envs), packed_parts(self.envs[0])
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space

    def reset(self, seed: int):
        obs = [env.reset(seed=seed + j)[0] for j, env in enumerate(self.envs)]  # env j: seed + j
        return torch.from_numpy(np.asarray(obs, self.single_observation_space.dtype)), {}

    def step(self, actions: torch.Tensor):
        steps, ended = [], {}
        for j, (env, action) in enumerate(zip(self.envs, actions.numpy(), strict=True)):
            step = list(env.step(action))  # obs, reward, terminated, truncated, info
            if step[2] or step[3]:  # the new episode starts at once; the step's observation was the old one's last
                ended[j] = step[0], step[4]["episode"]
                step[0] = env.reset()[0]
            steps.append(step)
        obs, reward, terminated, truncated, _ = zip(*steps, strict=True)
        obs = np.asarray(obs, self.single_observation_space.dtype)
        ends = {}
        if ended:
            final_obs, episode = obs.copy(), {}
            for j, (last_obs, metrics) in ended.items():
                final_obs[j] = last_obs
                for k, v in metrics.items():
                    episode.setdefault(k, np.zeros(self.num_envs, np.asarray(v).dtype))[j] = v
            ends = dict(
                final_observation=torch.from_numpy(final_obs), _final_info=torch.zeros(self.num_envs, dtype=torch.bool)
            )
            ends["_final_info"][list(ended)] = True
            ends["final_info"] = dict(episode={k: torch.from_numpy(v) for k, v in episode.items()})
        columns = np.asarray(reward, np.float32), np.asarray(terminated, bool), np.asarray(truncated, bool)
        return (torch.from_numpy(obs), *map(torch.from_numpy, columns), ends)

    def close(self):
        for env in self.envs:
            env.close()


# --------------------------------------------------------------------------------------------- The CPU env worker pool
class EnvWorkerError(RuntimeError):
    """A CPU env worker process died, hung or raised."""


class EnvWorkerPool:
    """CPU envs in worker processes, one per core, each running the rollouts and evaluations of its share with the
    policy sent each time (nothing crosses the pipes per step); a worker that dies, hangs or raises: EnvWorkerError."""

    def __init__(self, env_fns: list, torch_seeds: list[int], timeout: float, name: str, norm_obs: bool):
        # Each worker forks from multiprocessing's fork server, which imports ManiSkill once; it and the resource
        # tracker start with SIGINT and SIGTERM ignored: the trainer stops them and the workers.
        mp.set_forkserver_preload(["__main__", "mani_skill.envs"])
        previous = {signum: signal.signal(signum, signal.SIG_IGN) for signum in STOP_SIGNALS}
        try:
            resource_tracker.ensure_running()
            forkserver.ensure_running()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        context = mp.get_context("forkserver")
        per_worker = len(env_fns) // len(torch_seeds)
        self.groups = [slice(w * per_worker, (w + 1) * per_worker) for w in range(len(torch_seeds))]
        self.num_envs, self.timeout, self.name, self.failed = len(env_fns), timeout, name, False
        self.pipes, self.processes, self.senders = [], [], []
        for group, seed in zip(self.groups, torch_seeds, strict=True):
            pipe, child_pipe = context.Pipe()
            process = context.Process(target=env_worker, args=(child_pipe, env_fns[group], seed, norm_obs), daemon=True)
            process.start()
            child_pipe.close()
            self.pipes.append(pipe)
            self.processes.append(process)
        self.pending = set(range(len(self.groups)))  # workers whose answer is still to be read
        try:
            spaces = self._answers()[0]
        except BaseException:
            self.close()
            raise
        self.single_observation_space, self.single_action_space = spaces.observation, spaces.action
        self.obs_parts = spaces.obs_parts

    def reset(self, seed: int) -> torch.Tensor:
        self._send([Reset(seed + group.start) for group in self.groups])  # env i: seed + i
        return torch.from_numpy(np.concatenate(self._answers()))

    def rollout(self, agent, buf, next_obs, next_done, args: Args):
        """collect_rollout in every worker at once, each over its own envs, into `buf`. The workers' seeds come from
        the trainer's RNG, so a run, and a resumed run, reproduces its action noise."""
        policy, seeds = policy_state(agent), torch.randint(2**31 - 1, (len(self.groups),)).tolist()
        obs, done = next_obs.cpu().numpy(), next_done.cpu().numpy()
        messages = [RunRollout(policy, obs[g], done[g], args, seed) for g, seed in zip(self.groups, seeds, strict=True)]
        self._send(messages)

        next_obs, next_done, stats = next_obs.clone(), next_done.clone(), EpisodeStats()
        for group, share in zip(self.groups, self._answers(), strict=True):
            for name, value in share.buf.items():
                getattr(buf, name)[:, group] = torch.from_numpy(value)
            next_obs[group], next_done[group] = torch.from_numpy(share.next_obs), torch.from_numpy(share.next_done)
            stats.sums.update(share.stat_sums)
            stats.count += share.stat_count
        return next_obs, next_done, stats

    def evaluate(self, agent, num_eval_steps: int, seed: int) -> dict[str, float]:
        """evaluate() in every worker at once on its own envs (env i reset with seed + i): all their episodes' means."""
        self._send([Evaluate(policy_state(agent), num_eval_steps, seed + group.start) for group in self.groups])
        results = self._answers(self.timeout * max(1.0, num_eval_steps / 100))  # a rollout's time per 100 steps
        total = sum(r["num_episodes"] for r in results)
        keys = {k for r in results for k in r if k != "num_episodes"}
        means = {k: sum(r[k] * r["num_episodes"] for r in results if k in r) / total for k in keys}
        return dict(means, num_episodes=total)

    def check_workers(self):
        """Raises the EnvWorkerError of a worker that died while it had nothing to do."""
        for worker, process in enumerate(self.processes):
            if not process.is_alive():
                raise self._failure(worker, None)

    def _send(self, messages: list):
        """Each message from a thread of its own: a stopped worker, whose pipe fills, fails after the timeout."""
        lost = []  # workers whose end of the pipe is gone: they died

        def deliver(worker, message):
            try:
                self.pipes[worker].send(message)
            except OSError:
                lost.append(worker)

        threads = [threading.Thread(target=deliver, args=sent, daemon=True) for sent in enumerate(messages)]
        self.senders = threads
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + self.timeout
        for worker, thread in enumerate(threads):
            thread.join(max(0.0, deadline - time.monotonic()))
            self.pending.add(worker)
            if thread.is_alive() or worker in lost:
                raise self._failure(worker, None)

    def _answers(self, timeout: Optional[float] = None) -> list:
        timeout, answers = timeout or self.timeout, []
        for worker, pipe in enumerate(self.pipes):
            try:
                reply = pipe.recv() if pipe.poll(timeout) else None  # None: it hung or died, as _failure finds
            except (EOFError, OSError):
                reply = None
            if reply is None or isinstance(reply, EnvWorkerError):  # a worker's exception crosses as its last answer
                raise self._failure(worker, reply and str(reply), timeout)
            self.pending.discard(worker)
            answers.append(reply)
        return answers

    def _failure(self, worker: int, error: Optional[str], timeout: Optional[float] = None) -> EnvWorkerError:
        self.failed = True
        process = self.processes[worker]
        name = f"{self.name} {worker} (pid {process.pid})"
        if error is not None:
            return EnvWorkerError(f"{name} failed: {error}")
        process.join(1.0)  # a dying worker's exit code comes shortly
        if process.exitcode is not None:
            return EnvWorkerError(f"{name} died with exit code {process.exitcode}")
        return EnvWorkerError(f"{name} did not answer within {timeout or self.timeout:g}s (--env-worker-timeout)")

    def close(self):
        """Idle workers close their envs (RecordEpisode saves its files then) and exit; failed or busy ones: killed."""
        if not (self.failed or self.pending):
            for pipe in self.pipes:
                with contextlib.suppress(OSError):
                    pipe.send(Close())
            for process in self.processes:
                process.join(self.timeout)
        for process in self.processes:
            if process.is_alive():
                process.kill()  # SIGKILL: a stopped or hung worker ignores SIGTERM
                process.join()
        for thread in self.senders:  # a send cut short by the kill ends now; closing its pipe first would break it
            thread.join(self.timeout)
        for pipe in self.pipes:
            pipe.close()
        self.pipes, self.processes = [], []


# What the trainer and a worker send each other: numpy arrays, not tensors, which would cross as lasting shared memory.
# Each command carries what it needs; the worker answers it with its envs and its copy of the policy: the command's
# result (a Spaces first, once its envs are built), or the EnvWorkerError that ends it.
@dataclass
class Reset:
    seed: int  # env j of the worker: seed + j

    def answer(self, envs: LocalEnvs, agent) -> np.ndarray:
        return envs.reset(self.seed).numpy()


@dataclass
class RunRollout:
    policy: dict[str, np.ndarray]
    next_obs: np.ndarray
    next_done: np.ndarray
    args: Args
    seed: int  # the action noise and ManiSkill's auto-resets, from the trainer's RNG

    def answer(self, envs: LocalEnvs, agent) -> "RolloutShare":
        load_policy(agent, self.policy)
        torch.manual_seed(self.seed)
        obs_space, act_shape = envs.single_observation_space, envs.single_action_space.shape
        buf = Rollout.empty(
            self.args.num_steps, envs.num_envs, obs_space.shape, act_shape, envs.device, torch_dtype(obs_space)
        )
        next_obs, next_done = torch.from_numpy(self.next_obs), torch.from_numpy(self.next_done)
        next_obs, next_done, stats = envs.rollout(agent, buf, next_obs, next_done, self.args)
        columns = {f.name: getattr(buf, f.name).numpy() for f in fields(buf)}
        sums = {k: float(v) for k, v in stats.sums.items()}
        return RolloutShare(columns, next_obs.numpy(), next_done.numpy(), sums, int(stats.count))


@dataclass
class Evaluate:
    policy: dict[str, np.ndarray]
    num_eval_steps: int
    seed: int

    def answer(self, envs: LocalEnvs, agent) -> dict[str, float]:
        load_policy(agent, self.policy)
        return envs.evaluate(agent, self.num_eval_steps, self.seed)


@dataclass
class Close:
    """The worker closes its envs (RecordEpisode saves its files then) and exits."""


@dataclass
class RolloutShare:
    """A worker's rollout: its envs' columns of each Rollout field, where they stand after it, their episode stats."""

    buf: dict[str, np.ndarray]
    next_obs: np.ndarray
    next_done: np.ndarray
    stat_sums: dict[str, float]
    stat_count: int


@dataclass
class Spaces:
    observation: gym.Space
    action: gym.Space
    obs_parts: Optional[gym.spaces.Dict]  # see PackedObservation


@torch.inference_mode()  # ManiSkill steps with many small tensor ops: no autograd bookkeeping for them
def env_worker(pipe, env_fns: list, torch_seed: int, norm_obs: bool):
    """A CPU env worker: builds its envs, replies with their Spaces, then answers each command until Close; an
    exception is its last reply."""
    for signum in STOP_SIGNALS:  # a Ctrl-C, or Slurm's SIGTERM, reaches every process: the trainer stops the workers
        signal.signal(signum, signal.SIG_IGN)
    torch.set_num_threads(1)  # the other workers have the other cores
    os.environ.setdefault("LP_NUM_THREADS", "1")  # lavapipe's rasterizer too (CPU rendering), before any env is made
    torch.manual_seed(torch_seed)  # ManiSkill's unseeded auto-resets draw their initial states from torch's RNG
    torch.distributions.Distribution.set_default_validate_args(False)  # as in the trainer
    envs = None
    try:
        cpu_envs = CPUEnvs(env_fns)
        envs = LocalEnvs(cpu_envs, torch.device("cpu"), cpu_envs.obs_parts)
        agent = Agent(envs, norm_obs)  # the copy of the policy, made once: making it draws from the RNG
        pipe.send(Spaces(envs.single_observation_space, envs.single_action_space, envs.obs_parts))
        while not isinstance(message := pipe.recv(), Close):
            pipe.send(message.answer(envs, agent))
    except Exception as e:  # EOFError included: the trainer is gone
        with contextlib.suppress(OSError):
            pipe.send(EnvWorkerError(f"{type(e).__name__}: {e}"))
    finally:
        if envs is not None:
            envs.close()


def policy_state(agent) -> dict[str, np.ndarray]:
    """The agent's weights as numpy arrays, to send to the CPU env workers (see their messages)."""
    return {k: v.detach().cpu().numpy() for k, v in agent.state_dict().items()}


def load_policy(agent, policy: dict[str, np.ndarray]):
    agent.load_state_dict({k: torch.from_numpy(v) for k, v in policy.items()})


# ---------------------------------------------------------------------------- Checkpoints, evaluation outputs and logs
def rng_state() -> dict:
    np_state = np.random.get_state()
    return dict(
        torch=torch.get_rng_state(),
        python=random.getstate(),
        cuda=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        numpy=[np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), *np_state[2:]],
    )


def set_rng_state(state: dict):
    torch.set_rng_state(state["torch"].cpu())
    for device, cuda_state in enumerate(state["cuda"][: torch.cuda.device_count()]):  # the GPUs still visible
        torch.cuda.set_rng_state(cuda_state.cpu(), device)
    name, keys, *rest = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), *rest))
    random.setstate((state["python"][0], tuple(state["python"][1]), state["python"][2]))


class WriteError(RuntimeError):
    """A file of the run could not be written: a full disk, a quota, a read-only directory."""


def write_atomically(path: Path, data: bytes):
    """A synced temporary file renamed to `path`, so that a crash never leaves it truncated; a failure: WriteError."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise WriteError(f"cannot write {path} ({e.strerror or e})") from None


def save_checkpoint(path: Path, learner: "Learner", args: Args, envs, evaluated: bool):
    """The learner's state after its completed iterations; `evaluated`: this state's evaluation is logged already."""
    state = dict(
        agent=learner.agent.state_dict(),
        optimizer=learner.optimizer.state_dict(),
        args=asdict(args),
        global_step=learner.global_step,
        iteration=learner.iteration,
        evaluated=evaluated,
        obs_shape=list(envs.single_observation_space.shape),
        act_shape=list(envs.single_action_space.shape),
        rng=rng_state(),
        ranks=RANKS.world,
    )
    buffer = io.BytesIO()  # serialised here, written by write_atomically: torch's own file writer hides the OS error
    torch.save(state, buffer)
    write_atomically(path, buffer.getvalue())


def load_checkpoint(path: str) -> dict:
    """A ppo.py checkpoint, or upstream ManiSkill's bare agent state_dict; one-line errors for a missing or bad file."""
    if not os.path.isfile(path):
        fail(
            f"checkpoint {path} does not exist; pass the path of a .pt file written by ppo.py, e.g. "
            "runs/<run>/final_ckpt.pt"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)  # load_state_dict moves it
    except Exception as e:  # truncated, corrupt or not a torch file: many exception types, one message
        refused, objects = isinstance(e, pickle.UnpicklingError), []  # by weights_only, in words that advise unpickling
        if refused:  # name the objects the file's pickle imports, other than torch's own
            with contextlib.suppress(Exception), zipfile.ZipFile(path) as archive:
                pickled = archive.read(next(n for n in archive.namelist() if n.endswith("data.pkl")))
                names = [arg.replace(" ", ".") for op, arg, _ in pickletools.genops(pickled) if op.name == "GLOBAL"]
                objects = [n for n in dict.fromkeys(names) if n.split(".")[0] != "torch"]
                objects = [n for n in objects if n != "collections.OrderedDict"]
        if objects:
            fail(
                f"checkpoint {path} holds pickled Python objects ({', '.join(objects[:3])}), not only tensors; "
                "ppo.py loads weights only, as unpickling such a file can run any code: use a ppo.py checkpoint"
            )
        detail = "" if refused else ": " + (str(e).splitlines() or [""])[0].split(". ")[0]
        fail(
            f"checkpoint {path} cannot be read ({type(e).__name__}{detail}); it is truncated, corrupted or not a "
            "ppo.py checkpoint"
        )
    if not isinstance(ckpt, dict):
        fail(f"checkpoint {path} holds a {type(ckpt).__name__}, not a ppo.py checkpoint")
    return ckpt if "agent" in ckpt else dict(agent=ckpt)


def load_agent(agent, ckpt: dict, path: str, envs):
    obs_shape, act_shape = list(envs.single_observation_space.shape), list(envs.single_action_space.shape)
    saved = (ckpt.get("obs_shape"), ckpt.get("act_shape"))
    if saved[0] is not None and list(saved) != [obs_shape, act_shape]:
        fail(
            f"checkpoint {path} was made for observations {saved[0]} and actions {saved[1]}, but this task gives "
            f"{obs_shape} and {act_shape}; use the --env-id/--control-mode it was trained with"
        )
    try:
        agent.load_state_dict(ckpt["agent"])
    except (RuntimeError, KeyError) as e:
        detail = "; ".join(line.strip() for line in str(e).splitlines()[1:3]) or str(e)
        fail(
            f"checkpoint {path} does not fit this agent ({detail}); use the --env-id/--control-mode/--norm-obs it "
            "was trained with"
        )


def latest_checkpoint(run_dir: Path) -> Optional[Path]:
    """The newest checkpoint in run_dir: each is complete (written atomically), so this is the last good one."""
    return max(run_dir.glob("*.pt"), key=lambda p: p.stat().st_mtime, default=None)


def eval_output_dir(args: Args) -> Path:
    """Where --evaluate writes its trajectories and videos: test_videos/ beside the checkpoint, as upstream."""
    return Path(args.checkpoint).parent / "test_videos"


class RunRecord(contextlib.AbstractContextManager):
    """What a run leaves on its main rank: TensorBoard scalars (wandb syncs them with --track), progress lines,
    checkpoints, and on an early stop the last checkpoint with the command that resumes it. A failed write, which
    TensorBoard's thread raises at the next call or keeps for close, becomes a WriteError naming the event file."""

    def __init__(self, args: Args, run_dir: Path, learner: Learner, envs, eval_envs, purge_step: Optional[int]):
        from torch.utils.tensorboard import SummaryWriter

        self.args, self.run_dir, self.learner, self.envs, self.eval_envs = args, run_dir, learner, envs, eval_envs
        self.eval_summary, self.totals = "eval success_once nan", Counter()  # totals: upstream's time/total_* tags
        self.start_time, self.start_step, self.start_iteration = time.time(), learner.global_step, learner.iteration
        self.writer, self.thread_error = None, None
        threading.excepthook = self.keep_thread_error
        if args.track and RANKS.main:  # before the SummaryWriter, whose scalars wandb then syncs
            try:
                import wandb
            except ImportError:
                fail("--track logs to Weights and Biases, which is not installed: pip install wandb")
            project, entity, run_name = args.wandb_project_name, args.wandb_entity, run_dir.name
            config = dict(config=vars(args), sync_tensorboard=True, save_code=True)
            wandb.init(project=project, entity=entity, name=run_name, **config)
        if RANKS.main:
            with self.errors():
                self.writer = SummaryWriter(str(run_dir), purge_step=purge_step)
        table = "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        self.write("add_text", "hyperparameters", "|param|value|\n|-|-|\n" + table)

    def checkpoint(self, name: str, evaluated: bool = False) -> Path:
        save_checkpoint(self.run_dir / name, self.learner, self.args, self.envs, evaluated)
        return self.run_dir / name

    def evaluate_and_checkpoint(self, name: str):
        if not RANKS.main:  # the main rank alone has eval envs
            return
        step, start = self.learner.global_step, time.time()
        metrics = self.eval_envs.evaluate(self.learner.agent, self.args.num_eval_steps, seed=self.args.seed + step)
        eval_time = time.time() - start
        self.totals["eval_time"] += eval_time
        self.scalars("eval", {k: v for k, v in metrics.items() if k != "num_episodes"}, step)
        self.scalars("time", dict(eval_time=eval_time), step)
        key = "success_once" if "success_once" in metrics or "return" not in metrics else "return"  # no success test
        self.eval_summary = f"eval {key} {metrics.get(key, float('nan')):.2f}"
        if self.args.save_model:
            self.checkpoint(name, evaluated=True)

    def log_iteration(self, result: "IterationResult", episode_stats: EpisodeStats):
        args, step, iteration = self.args, self.learner.global_step, self.learner.iteration
        elapsed = time.time() - self.start_time
        sps = int((step - self.start_step) / elapsed)
        self.totals.update(rollout_time=result.rollout_time, update_time=result.update_time)
        lr = self.learner.optimizer.param_groups[0]["lr"]
        self.scalars("train", episode_stats.means(), step)
        self.scalars("losses", result.losses, step)
        self.scalars("charts", dict(learning_rate=lr, SPS=sps, mean_l2_coef=result.mean_l2_coef), step)
        times = dict(rollout_time=result.rollout_time, update_time=result.update_time, step=step)
        times["rollout_fps"] = args.batch_size / result.rollout_time
        times |= {f"total_{k}": v for k, v in self.totals.items()}
        times["total_rollout+update_time"] = self.totals["rollout_time"] + self.totals["update_time"]
        self.scalars("time", times, step)
        eta = elapsed / (iteration - self.start_iteration) * (args.num_iterations - iteration)
        RANKS.print(
            f"iter {iteration}/{args.num_iterations} | step {step} | SPS {sps} | {self.eval_summary} | "
            f"ETA {datetime.timedelta(seconds=int(eta))}"
        )

    def stop_with_checkpoint(self, reason: str, code: int):
        if RANKS.main:
            path = self.checkpoint("last_ckpt.pt")
            self.write("close")
            print(f"{reason}; saved the last completed iteration ({self.learner.iteration}) to {path}", file=sys.stderr)
            print(f"resume with: {RANKS.launcher} {Path(sys.argv[0]).name} --resume {path}", file=sys.stderr)
        elif code == 1:  # this rank's own failure; a signal is reported by the main rank
            print(f"error: {RANKS.tag}{reason}", file=sys.stderr)
        sys.exit(code)

    def keep_thread_error(self, hook_args):
        """threading.excepthook: the writer thread's failed write is kept for the main thread to report in one line at
        its next write, close included (SummaryWriter.close would drop it); any other thread's: Python's report."""
        if issubclass(hook_args.exc_type, OSError):
            self.thread_error = hook_args.exc_value
        else:
            threading.__excepthook__(hook_args)

    @contextlib.contextmanager
    def errors(self):
        try:
            yield
            if self.thread_error is not None:
                raise self.thread_error
        except OSError as e:
            self.thread_error = None
            files = sorted(self.run_dir.glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime)
            raise WriteError(f"cannot write {files[-1] if files else self.run_dir} ({e.strerror or e})") from None

    def write(self, method: str, *args):  # SummaryWriter's add_scalar, add_text or close, on the main rank
        with self.errors():
            if self.writer:
                getattr(self.writer, method)(*args)

    def scalars(self, prefix: str, values: dict, step: int):
        for k, v in values.items():
            self.write("add_scalar", f"{prefix}/{k}", v, step)

    def __exit__(self, exc_type, *_):
        # on the way out of a failure, the first error is the one to report
        with contextlib.suppress(WriteError) if exc_type else contextlib.nullcontext():
            self.write("close")


# ---------------------------------------------------------------------------------------------- Several ranks: torchrun
class Ranks:
    """This process's place in a torchrun job (RANK, WORLD_SIZE, ...) or a job of one; rank 0 alone logs, evaluates."""

    def __init__(self, environ=os.environ):
        self.rank, self.world = int(environ.get("RANK", 0)), int(environ.get("WORLD_SIZE", 1))
        self.local_rank, self.local_world = int(environ.get("LOCAL_RANK", 0)), int(environ.get("LOCAL_WORLD_SIZE", 1))
        self.main, self.nodes = self.rank == 0, self.world // self.local_world
        self.tag = f"rank {self.rank}: " if self.world > 1 else ""
        self.split = f", {self.world} ranks" if self.world > 1 else ""
        self.launcher = f"torchrun --nproc-per-node {self.local_world}" if self.world > 1 else "python"
        if self.nodes > 1:
            self.launcher = f"torchrun --nnodes {self.nodes} --nproc-per-node {self.local_world} <rendezvous flags>"

    def start(self, device: torch.device, timeout: float):
        """Joins the job: NCCL between GPUs, gloo between CPUs; an exchange that waits `timeout` seconds fails."""
        if self.world > 1:
            if device.type == "cuda":
                torch.cuda.set_device(device)
            backend = "nccl" if device.type == "cuda" else "gloo"
            with self.reaching_the_others():
                torch.distributed.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout))

    @contextlib.contextmanager
    def reaching_the_others(self):
        """A collective that fails (a rank died: gloo and NCCL raise RuntimeError) becomes one RankError."""
        try:
            yield
        except RuntimeError as e:
            reason = str(e).split("] ", 1)[-1].split(". ")[0]
            raise RankError(
                f"lost the other ranks of this torchrun job ({reason}): one died, or kept the others "
                "waiting past --rank-timeout"
            ) from None

    def stop(self):
        if self.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()

    def cores(self) -> int:
        """This rank's share of the node's cores."""
        return max(1, len(os.sched_getaffinity(0)) // self.local_world)

    def print(self, line: str):
        if self.main:
            print(line, flush=True)

    def gather(self, value) -> list:
        """Every rank's `value` (any picklable object), in rank order, on every rank."""
        everyone = [value] * self.world
        if self.world > 1:
            with self.reaching_the_others():
                torch.distributed.all_gather_object(everyone, value)
        return everyone

    def start_alike(self, agent):
        """Every rank takes the main rank's parameters (averaged gradients keep them alike), then its own noise seed."""
        if self.world > 1:
            params = list(agent.parameters())
            flat = torch.nn.utils.parameters_to_vector(params).detach()
            with self.reaching_the_others():
                torch.distributed.broadcast(flat, 0)
            torch.nn.utils.vector_to_parameters(flat, params)
            torch.manual_seed(int(torch.randint(2**62, ())) + self.rank)

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            x = x.clone()
            with self.reaching_the_others():
                torch.distributed.all_reduce(x)
            x /= self.world
        return x

    def mean_std(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and (unbiased) standard deviation of every rank's x, all of one size."""
        if self.world == 1:
            return x.mean(), x.std()
        mean, mean_of_squares = self.mean(torch.stack([x.mean(), (x * x).mean()]))
        n = x.numel() * self.world
        return mean, ((mean_of_squares - mean * mean) * n / (n - 1)).clamp_min(0).sqrt()

    def average_gradients(self, params):
        """One all-reduce of all the gradients: those of the mean loss over every rank's minibatch."""
        if self.world > 1:
            grads = [p.grad for p in params]
            torch.nn.utils.vector_to_parameters(self.mean(torch.nn.utils.parameters_to_vector(grads)), grads)

    def agree(self, stats: "EpisodeStats", signum: Optional[int], diverged: Optional[str]):
        """Once per iteration: every rank's episode statistics, the first stop signal and divergence of any rank."""
        everyone = self.gather(({k: float(v) for k, v in stats.sums.items()}, int(stats.count), signum, diverged))
        merged = EpisodeStats()
        for sums, count, _, _ in everyone:
            merged.sums.update(sums)
            merged.count += count
        signals = [s for _, _, s, _ in everyone if s is not None]
        return merged, (signals[0] if signals else None), next((d for *_, d in everyone if d), None)


class RankError(RuntimeError):
    """Another rank of the torchrun job died or stopped answering."""


RANKS = Ranks()


# ------------------------------------------------------------------------------------------------------------- Signals
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)  # stop after the iteration: Ctrl-C, kill, Slurm's preemption notice
REPEAT_AFTER_S = 1.0  # sooner, a second signal is the first one twice: `timeout` signals the process, then its group


@dataclass
class StopSignals:
    """The first SIGINT/SIGTERM asks to stop at the next safe point (`until`: the end of an iteration, or once the envs
    are built); a second one, REPEAT_AFTER_S or more later, raises KeyboardInterrupt at once."""

    until: str = "after this iteration"

    def __enter__(self):
        self.signum = None
        self.previous = {sig: signal.signal(sig, self._handle) for sig in STOP_SIGNALS}
        return self

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum, self.since = signum, time.monotonic()
            print(f"\n{signal.Signals(signum).name}: stopping {self.until} (send it again to stop at once)", flush=True)
        elif time.monotonic() - self.since >= REPEAT_AFTER_S:
            raise KeyboardInterrupt

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


def nothing_lost(run_dir: Optional[Path]) -> str:
    return f"the checkpoints already in {run_dir} are intact" if run_dir and run_dir.exists() else "nothing was written"


if __name__ == "__main__":
    main()
