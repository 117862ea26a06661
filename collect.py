"""Offline datasets for GENTLE: one SAC expert per task, then rollouts (paper Sec. 5.1).

"For offline dataset generation, we train a SAC agent to expert level on each task and then
collect trajectories as the offline datasets." The paper's main text says no more; the rest
follows the official pipeline (LAMDA-RL/GENTLE @ ba064e9):
  * `policy_train.py` + `rlkit/torch/sac/pytorch_sac/` (Yarats & Kostrikov's SAC): one expert per
    task for all 20 (cheetah_dir: 2) tasks, 2x1024 MLPs, batch 1024, lr 1e-4, 1M steps.
  * `policy_eval.py`: the final checkpoint rolls out **stochastic** actions, 100 trajectories per
    task (point_robot, cheetah_dir) or 50 (others). Table 4's `medium` / `mixed` data come from
    earlier checkpoints (see `make_datasets`).

What is different here (docs/paper_code.md): all tasks train in ONE process. Per-task experts
(`--preset paper`, point_robot's CPU preset) are one batched SAC: every weight is [tasks, in,
out] (`BatchedMLP`, batched matmuls), the envs step in lock-step (`envs.TaskVecEnv`) and one
optimiser step updates every task; each task's loss is averaged over its own batch and the task
losses are summed, so every task follows exactly its own SAC gradient. The MuJoCo CPU preset
trains ONE task-conditioned expert (`SACConfig.conditioned`): the task's code
(`envs.task_codes`) appended to the observation, one batch across all tasks per update.

Meta-World ML1 (beyond the paper) has no SAC CPU preset: its datasets come from Meta-World's
scripted policies with Gaussian action noise (`scripted_datasets`, docs/metaworld.md).

Experts survive a new machine: `--export-experts` copies the snapshots behind the datasets to
`experts/<family>/`, and a later `python collect.py --env F` rolls those out instead of training
(`build_datasets`). `--export-minari` writes the datasets as Minari datasets; `load_dataset(...,
source="minari")` reads them back.

Dataset format (one owner: `save_dataset` / `load_dataset`). `<data_dir>/<family>/<kind>.npz`,
kind in {expert, medium, mixed}, all tasks (train and test) in one file, rows grouped by task then
episode, in time order:
    obs        float32 [N, obs_dim]   raw observations (not normalised)
    act        float32 [N, act_dim]   policy-space actions in [-1, 1]
    rew        float32 [N]            raw env rewards
    next_obs   float32 [N, obs_dim]
    terminated bool    [N]            a real terminal state (fall); never a time limit
    truncated  bool    [N]            the episode hit the family's time limit here
    task       int64   [N]            task id (envs.py numbering)
    episode    int64   [N]            episode index within its task
and a JSON sidecar `<kind>.json`: family, kind, dims, task parameters, split, seeds, the SAC
config, which checkpoint(s) produced each task's data and every checkpoint's evaluation returns.

Run: `python collect.py --env point_robot` (CPU preset, ~10 min here) or
     `python collect.py --env cheetah_vel --preset paper --device cuda` (official settings).
     `python collect.py --bench` prints batched-vs-sequential SAC update rates.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import subprocess
import sys
import warnings
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from tqdm import tqdm

import bookkeeping as bk
import envs
from bookkeeping import atomic_write, save_json, set_seed, torch_save

DATA_KINDS = ("expert", "medium", "mixed")
DATA_SOURCES = ("npz", "minari")  # where load_dataset reads from
MIXED_SNAPSHOTS = 5  # a mixed dataset's snapshots, evenly along training (20 %, ..., 100 %)
FORMAT_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------
@dataclass
class SACConfig:
    """Defaults = the official expert settings (pytorch_sac config/agent/sac.yaml, train.yaml)."""
    hidden: int = 1024              # MLP width (actor and each critic)
    layers: int = 2                 # hidden layers
    batch: int = 1024               # transitions per task per update
    lr: float = 1e-4                # Adam lr for actor, critics and temperature
    steps: int = 1_000_000          # env steps per task (one update per step after seed steps)
    seed_steps: int = 5000          # uniform-random actions before learning starts
    capacity: int = 1_000_000       # replay capacity per task
    discount: float = 0.99
    tau: float = 0.005              # critic target soft update
    target_every: int = 2           # critic target update period (updates)
    actor_every: int = 1            # actor / temperature update period (updates)
    init_alpha: float = 0.1         # initial temperature
    target_entropy: float = 1.0     # target entropy = -target_entropy * act_dim (official: 1)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    eval_every: int = 10_000        # env steps between evaluations (and actor snapshots)
    eval_episodes: int = 1          # deterministic episodes per task per evaluation
    # task-conditioned expert: ONE actor and critic pair for all tasks, the task's code
    # (envs.task_codes) appended to the observation; `batch` then counts transitions across
    # all tasks per update, and `steps` lock-step rounds (env steps per task)
    conditioned: bool = False
    task_code: str = "params"       # 'params' (the task's parameters) or 'onehot' (its id)
    updates_per_round: int = 1      # conditioned: updates per round of one step in every task


# CPU presets: smaller nets and budgets that fit this 2-core machine. Every field not listed
# keeps the official value. Measured outcomes are in docs/datasets.md.
# point_robot keeps one small expert per task (its own SAC is minutes); the MuJoCo families
# train one task-conditioned expert (one update per round shared by all tasks).
CPU_PRESETS: dict[str, dict] = {
    "point_robot": dict(hidden=64, batch=256, lr=1e-3, steps=24_000, seed_steps=1000,
                        capacity=24_000, eval_every=1000, eval_episodes=10),
    # (rounds, replay capacity): hopper trained 100k rounds, then 100k more from those networks
    # with a fresh 100k replay (--continue-experts --steps 200000); cheetah_dir one run of 500k
    # rounds (200k, then resumed with --steps 400000 and --steps 500000: the same run);
    # walker_params one run of 900k rounds (300k, then resumed in parts of 150k up to 900k)
    **{name: dict(hidden=256, batch=512, lr=3e-4, steps=steps, seed_steps=2000,
                  capacity=capacity, eval_every=10_000, eval_episodes=1, conditioned=True,
                  task_code="params", updates_per_round=1)
       for name, steps, capacity in (("cheetah_vel", 60_000, 60_000),
                                     ("cheetah_dir", 500_000, 200_000),
                                     ("ant_dir", 300_000, 300_000),
                                     ("hopper_params", 200_000, 100_000),
                                     ("walker_params", 900_000, 300_000))},
}


QUICK_SAC_STEPS = 4000          # --quick: SAC steps per task
QUICK_SCRIPTED_EPISODES = 5     # --quick: scripted episodes per task
EXPERTS = ("sac", "scripted")


def sac_preset(family: str, preset: str) -> SACConfig:
    if preset == "paper":
        return SACConfig()
    if preset == "cpu":
        if family not in CPU_PRESETS:
            raise ValueError(f"--preset cpu: {family} has no CPU SAC preset (its datasets come "
                             f"from scripted experts); use --expert scripted or --preset paper")
        return SACConfig(**CPU_PRESETS[family])
    raise ValueError(f"unknown preset {preset!r}; choose 'cpu' or 'paper'")


def expert_kind(cfg) -> str:
    """Where the family's datasets come from: --expert, else scripted for ML1 and SAC else."""
    return cfg.expert or ("scripted" if cfg.env in SCRIPTED else "sac")


@dataclass
class CollectConfig:
    env: str = "point_robot"        # task family (envs.py)
    expert: str = ""                # 'sac' or 'scripted' (ML1 only); "": scripted for ML1, else sac
    preset: str = "cpu"             # SAC: 'cpu' (sized for 2 cores) or 'paper' (official settings)
    quick: bool = False             # gentle --quick's data: SAC 4000 steps / 5 scripted episodes
    seed: int = 0                   # training seed; env k uses seed + k, evaluation seed + 100
    device: str = "cpu"             # 'cpu' or 'cuda'
    data_dir: str = "data"          # datasets go to <data_dir>/<env>/
    kinds: str = "expert,medium,mixed"  # datasets to write
    steps: int = 0                  # override the preset's env steps per task (0: preset)
    sac: str = ""                   # more SACConfig overrides, e.g. "hidden=128,lr=1e-3"
    n_trajectories: Annotated[int, tyro.conf.arg(help=(
        "episodes per task per dataset (0: family default, "
        f"{envs.describe('n_trajectories')})"))] = 0
    checkpoint_every: int = 0       # env steps between resumable checkpoints (0: eval_every)
    use_experts: bool = True        # roll out experts/<env>/ when it matches these settings
    export_experts: bool = False    # copy the snapshots behind the datasets to experts/<env>/
    experts_dir: str = ""           # committed experts ("": the repository's experts/)
    continue_experts: bool = False  # train on from experts/<env>/ (fresh replay) up to --steps
    export_minari: bool = False     # write the --kinds datasets as Minari datasets and exit
    # Minari's datasets folder ("": MINARI_DATASETS_PATH or ~/.minari/datasets)
    minari_dir: str = ""
    threads: int = 0                # torch CPU threads (0: torch default)
    bench: bool = False             # print batched vs sequential SAC update rates and exit


# ---------------------------------------------------------------------------------------------
# Batched networks: n independent MLPs evaluated with batched matmuls
# ---------------------------------------------------------------------------------------------
class BatchedLinear(nn.Module):
    """n independent linear layers. x [n, B, d_in] -> [n, B, d_out]."""

    def __init__(self, n: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out))
        self.bias = nn.Parameter(torch.zeros(n, 1, d_out))
        for w in self.weight.data:  # pytorch_sac: orthogonal weights, zero bias
            nn.init.orthogonal_(w.T)

    def forward(self, x, rows=None):
        """rows [n'] (optional): the layers to apply, one per leading entry of x [n', B, d_in]."""
        w, b = (self.weight, self.bias) if rows is None else (self.weight[rows], self.bias[rows])
        if w.shape[-1] == 1:  # a critic head: bmm with one output column is slow on CPU (a
            # skinny GEMM and outer-product backward); a multiply-and-sum is much faster
            return (x * w.transpose(1, 2)).sum(-1, keepdim=True) + b
        return torch.baddbmm(b, x, w)


class BatchedMLP(nn.Module):
    """n MLPs d_in -> [hidden] * layers -> d_out with ReLU (or `act`)."""

    def __init__(self, n, d_in, hidden, d_out, layers, act=nn.ReLU):
        super().__init__()
        dims = [d_in] + [hidden] * layers
        mods = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [BatchedLinear(n, a, b), act()]
        mods.append(BatchedLinear(n, dims[-1], d_out))
        self.net = nn.Sequential(*mods)

    def forward(self, x, rows=None):
        """rows [n'] (optional): which of the n MLPs each leading entry of x goes through."""
        for m in self.net:
            x = m(x, rows) if isinstance(m, BatchedLinear) else m(x)
        return x


class Actor(nn.Module):
    """Tanh-Gaussian policy per task. obs [n, B, obs] -> (mu, std) each [n, B, act]."""

    def __init__(self, n, obs_dim, act_dim, cfg: SACConfig):
        super().__init__()
        self.net = BatchedMLP(n, obs_dim, cfg.hidden, 2 * act_dim, cfg.layers)
        self.log_std_min, self.log_std_max = cfg.log_std_min, cfg.log_std_max

    def forward(self, obs):
        mu, log_std = self.net(obs).chunk(2, dim=-1)
        # pytorch_sac: squash log_std into [min, max] with tanh
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            torch.tanh(log_std) + 1)
        return mu, log_std.exp()


def tanh_gaussian_sample(mu, std):
    """Reparameterised a = tanh(u), u ~ N(mu, std). Returns (a, log pi(a)) with log-prob
    summed over action dims; log|d tanh/du| = 2 (log 2 - u - softplus(-2u)) (stable form)."""
    u = mu + std * torch.randn_like(mu)
    log_prob = (-0.5 * ((u - mu) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)
                - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    return torch.tanh(u), log_prob


@torch.no_grad()
def actor_act(actor: Actor, obs: np.ndarray, sample: bool, device, codes=None) -> np.ndarray:
    """obs [n, obs_dim] (one row per task) -> actions [n, act_dim] in [-1, 1]: a sample of the
    tanh-Gaussian, or its mode tanh(mu) when not `sample`. `codes` [n, d]: the tasks' codes,
    appended to the observations (a conditioned actor); an actor of one net acts for all rows,
    one of n nets row k with net k."""
    o = torch.as_tensor(obs, dtype=torch.float32, device=device)
    if codes is not None:
        o = torch.cat([o, torch.as_tensor(codes, device=device)], -1)
    shared = actor.net.net[0].weight.shape[0] == 1
    mu, std = actor(o[None] if shared else o[:, None])            # [1, n, .] or [n, 1, .]
    a = tanh_gaussian_sample(mu, std)[0] if sample else torch.tanh(mu)
    return (a[0] if shared else a[:, 0]).cpu().numpy()


class DoubleQ(nn.Module):
    """Twin critics for n tasks as one batched MLP over 2n members. -> (q1, q2) each [n, B]."""

    def __init__(self, n, obs_dim, act_dim, cfg: SACConfig):
        super().__init__()
        self.n = n
        self.net = BatchedMLP(2 * n, obs_dim + act_dim, cfg.hidden, 1, cfg.layers)

    def forward(self, obs, act):
        x = torch.cat([obs, act], dim=-1).repeat(2, 1, 1)  # [2n, B, obs+act]
        q = self.net(x).view(2, self.n, -1)
        return q[0], q[1]


# ---------------------------------------------------------------------------------------------
# SAC (one expert per task, all tasks batched)
# ---------------------------------------------------------------------------------------------
def soft_update(target: nn.Module, source: nn.Module, tau: float):
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


class SAC:
    """n SAC agents trained as one (per-task experts), or with `codes` [n_tasks, d] one agent
    whose inputs carry the task's code (the task-conditioned expert; n = 1)."""

    def __init__(self, n, obs_dim, act_dim, cfg: SACConfig, device="cpu", codes=None):
        self.n, self.cfg, self.device = n, cfg, torch.device(device)
        self.codes = None if codes is None else torch.as_tensor(codes, device=self.device)
        obs_in = obs_dim + (0 if codes is None else self.codes.shape[1])
        self.actor = Actor(n, obs_in, act_dim, cfg).to(self.device)
        self.critic = DoubleQ(n, obs_in, act_dim, cfg).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.full((n,), math.log(cfg.init_alpha), device=self.device,
                                    requires_grad=True)
        self.target_entropy = -cfg.target_entropy * act_dim
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)
        self.updates = 0

    def act(self, obs: np.ndarray, sample: bool) -> np.ndarray:
        """obs [n_tasks, obs_dim] -> actions [n_tasks, act_dim], row k for task k."""
        return actor_act(self.actor, obs, sample, self.device, self.codes)

    def batch(self, replay: Replay) -> dict:
        """An update's batch: per task `cfg.batch` rows of its own replay [n, B, .], or for
        the conditioned expert `cfg.batch` rows across all tasks [1, B, .]."""
        if self.codes is None:
            return replay.sample(self.cfg.batch)
        return replay.sample_across(self.cfg.batch, self.codes)

    def update(self, obs, act, rew, next_obs, not_done) -> dict:
        """One SAC step for every task. Inputs [n, B, dim]; rew, not_done [n, B]."""
        cfg = self.cfg
        alpha = self.log_alpha.exp().detach()[:, None]  # [n, 1]
        with torch.no_grad():
            a2, logp2 = tanh_gaussian_sample(*self.actor(next_obs))
            tq1, tq2 = self.critic_target(next_obs, a2)
            y = rew + not_done * cfg.discount * (torch.min(tq1, tq2) - alpha * logp2)
        q1, q2 = self.critic(obs, act)
        # mean over each task's batch, sum over tasks: every task gets its own SAC gradient
        critic_loss = ((q1 - y) ** 2 + (q2 - y) ** 2).mean(1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        info = {"critic_loss": critic_loss.item() / self.n}
        if self.updates % cfg.actor_every == 0:
            a, logp = tanh_gaussian_sample(*self.actor(obs))
            q = torch.min(*self.critic(obs, a))
            actor_loss = (alpha * logp - q).mean(1).sum()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward(inputs=list(self.actor.parameters()))
            self.actor_opt.step()
            alpha_loss = (self.log_alpha.exp()[:, None]
                          * (-logp.detach() - self.target_entropy)).mean(1).sum()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            info["actor_loss"] = actor_loss.item() / self.n
        if self.updates % cfg.target_every == 0:
            soft_update(self.critic_target, self.critic, cfg.tau)
        self.updates += 1
        return info

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict(), "updates": self.updates}

    NETWORKS = ("actor", "critic", "critic_target", "log_alpha", "updates")

    def load_networks(self, sd: dict):
        """The networks, temperature and update count of `state_dict()` (optimisers untouched)."""
        self.actor.load_state_dict(sd["actor"])
        self.critic.load_state_dict(sd["critic"])
        self.critic_target.load_state_dict(sd["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(sd["log_alpha"])
        self.updates = sd["updates"]

    def load_state_dict(self, sd: dict):
        self.load_networks(sd)
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        self.alpha_opt.load_state_dict(sd["alpha_opt"])


def make_sac(fam: envs.Family, cfg: SACConfig, device) -> SAC:
    """Per-task experts (one net per task) or the task-conditioned expert (one net)."""
    if not cfg.conditioned:
        return SAC(fam.n_tasks, fam.obs_dim, fam.act_dim, cfg, device)
    return SAC(1, fam.obs_dim, fam.act_dim, cfg, device, envs.task_codes(fam.name, cfg.task_code))


class Replay:
    """Per-task FIFO replay, one tensor [n, capacity, dim] per field; all tasks fill in step."""

    def __init__(self, n, capacity, obs_dim, act_dim, device="cpu"):
        z = lambda *s: torch.zeros(n, capacity, *s, device=device)  # noqa: E731
        self.data = {"obs": z(obs_dim), "act": z(act_dim), "rew": z(), "next_obs": z(obs_dim),
                     "not_done": z()}
        self.n, self.capacity, self.size, self.ptr, self.device = n, capacity, 0, 0, device

    def add(self, **rows):
        for k, v in rows.items():
            self.data[k][:, self.ptr] = torch.as_tensor(v, dtype=torch.float32,
                                                        device=self.device)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int) -> dict:
        idx = torch.randint(0, self.size, (self.n, batch), device=self.device)
        rows = torch.arange(self.n, device=self.device)[:, None]
        return {k: v[rows, idx] for k, v in self.data.items()}  # each [n, batch, ...]

    def sample_across(self, batch: int, codes: torch.Tensor) -> dict:
        """One batch [1, batch, ...] drawn uniformly over every task's rows (all tasks fill in
        step), each observation with its task's code [n, d] appended."""
        task = torch.randint(0, self.n, (batch,), device=self.device)
        idx = torch.randint(0, self.size, (batch,), device=self.device)
        out = {k: v[task, idx][None] for k, v in self.data.items()}
        for k in ("obs", "next_obs"):
            out[k] = torch.cat([out[k], codes[task][None]], -1)
        return out

    def state_dict(self) -> dict:
        return {"size": self.size, "ptr": self.ptr,
                "data": {k: v[:, :self.size].cpu() for k, v in self.data.items()}}

    def load_state_dict(self, sd: dict):
        self.size, self.ptr = sd["size"], sd["ptr"]
        for k, v in sd["data"].items():
            self.data[k][:, :self.size] = v.to(self.device)


# ---------------------------------------------------------------------------------------------
# Rollouts in lock-step (evaluation and dataset collection)
# ---------------------------------------------------------------------------------------------
class Rollout(NamedTuple):
    returns: np.ndarray             # [n_tasks, n_episodes]
    transitions: list | None        # per task, a dict of arrays in dataset format (`record`)
    success: np.ndarray | None      # [n_tasks, n_episodes] 1.0 where info["success"] was ever
                                    # set in the episode; None for families without success


def rollout(family: str, task_ids, policy, n_episodes: int, seed: int,
            record: bool = False, desc: str | None = None) -> Rollout:
    """Run `policy(obs [n, obs_dim]) -> actions [n, act_dim]` on one env per task until every
    task has `n_episodes` finished episodes; `desc`: a progress bar over the episodes."""
    bar = tqdm(total=n_episodes, desc=desc, unit="episode", leave=False, mininterval=5) \
        if desc else None
    venv = envs.TaskVecEnv(family, task_ids, seed=seed)
    obs, _ = venv.reset()
    n = venv.num_envs
    done_eps = np.zeros(n, dtype=np.int64)
    ep_ret, ep_succ = np.zeros(n), np.zeros(n)
    returns, success = np.zeros((n, n_episodes)), np.zeros((n, n_episodes))
    steps = []  # per env step: the recorded tasks' rows, batched (few Python objects)
    while done_eps.min() < n_episodes:
        act = policy(obs)
        next_obs, rew, term, trunc, info = venv.step(act)
        active = done_eps < n_episodes  # tasks already done keep stepping but are not recorded
        ep_ret += rew
        ep_succ = np.maximum(ep_succ, info.get("success", 0.0))
        if record:
            k = np.flatnonzero(active)
            steps.append((k, obs[k], act[k], rew[k], info["final_obs"][k], term[k], trunc[k],
                          done_eps[k]))
        for k in np.flatnonzero((term | trunc) & active):
            returns[k, done_eps[k]] = ep_ret[k]
            success[k, done_eps[k]] = ep_succ[k]
        ep_ret[term | trunc] = 0.0
        ep_succ[term | trunc] = 0.0
        done_eps += ((term | trunc) & active)
        obs = next_obs
        if bar is not None and done_eps.min() > bar.n:  # episodes every task has finished
            bar.update(int(done_eps.min()) - bar.n)
    if bar is not None:
        bar.close()
    success = success if venv.fam.has_success else None
    if not record:
        return Rollout(returns, None, success)
    row_env, *cols = (np.concatenate(c) for c in zip(*steps))
    trans = []
    for k in range(n):
        mine = row_env == k  # this task's rows, in time order
        obs_k, act_k, rew_k, next_k, term_k, trunc_k, ep_k = (c[mine] for c in cols)
        trans.append({"obs": obs_k.astype(np.float32), "act": act_k.astype(np.float32),
                      "rew": rew_k.astype(np.float32), "next_obs": next_k.astype(np.float32),
                      "terminated": term_k.astype(bool), "truncated": trunc_k.astype(bool),
                      "task": np.full(int(mine.sum()), venv.task_ids[k], np.int64),
                      "episode": ep_k.astype(np.int64)})
    return Rollout(returns, trans, success)


def random_policy(act_dim, seed):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, (len(obs), act_dim))


# ---------------------------------------------------------------------------------------------
# Dataset format: save / load (the one loader gentle.py and baselines.py use)
# ---------------------------------------------------------------------------------------------
FIELDS = {"obs": np.float32, "act": np.float32, "rew": np.float32, "next_obs": np.float32,
          "terminated": np.bool_, "truncated": np.bool_, "task": np.int64, "episode": np.int64}


class DatasetError(ValueError):
    pass


@dataclass
class Dataset:
    family: str
    kind: str
    arrays: dict            # FIELDS -> np.ndarray, rows grouped by task
    meta: dict              # the JSON sidecar

    def __len__(self):
        return len(self.arrays["rew"])

    def task(self, task_id: int) -> dict:
        """All transitions of one task, in time order."""
        m = self.arrays["task"] == task_id
        return {k: v[m] for k, v in self.arrays.items()}


def dataset_paths(data_dir, family: str, kind: str) -> tuple[Path, Path]:
    d = Path(data_dir) / family
    return d / f"{kind}.npz", d / f"{kind}.json"


def save_dataset(data_dir, family: str, kind: str, arrays: dict, meta: dict):
    npz, side = dataset_paths(data_dir, family, kind)
    arrays = {k: np.asarray(arrays[k], dtype=t) for k, t in FIELDS.items()}
    _check_arrays(arrays, envs.get_family(family), npz)
    atomic_write(npz, lambda p: np.savez(open(p, "wb"), **arrays))
    save_json(side, {"format": FORMAT_VERSION, "family": family, "kind": kind,
                     "n_transitions": int(len(arrays["rew"])), **meta})


def _check_arrays(a: dict, fam: envs.Family, path):
    n = len(a["rew"])
    want = {"obs": (n, fam.obs_dim), "act": (n, fam.act_dim), "rew": (n,),
            "next_obs": (n, fam.obs_dim), "terminated": (n,), "truncated": (n,), "task": (n,),
            "episode": (n,)}
    for k, shape in want.items():
        if a[k].shape != shape:
            raise DatasetError(f"{path}: '{k}' has shape {a[k].shape}, expected {shape} "
                               f"for {fam.name} (obs_dim {fam.obs_dim}, act_dim {fam.act_dim})")
        if a[k].dtype.kind == "f" and not np.isfinite(a[k]).all():
            raise DatasetError(f"{path}: '{k}' has {int((~np.isfinite(a[k])).sum())} "
                               f"non-finite values")
    if n == 0:
        raise DatasetError(f"{path}: the dataset is empty")
    if a["task"].min() < 0 or a["task"].max() >= fam.n_tasks:
        raise DatasetError(f"{path}: task ids {a['task'].min()}..{a['task'].max()} are outside "
                           f"{fam.name}'s 0-{fam.n_tasks - 1}")
    if np.abs(a["act"]).max() > 1.0 + 1e-6:
        raise DatasetError(f"{path}: actions leave the policy box [-1, 1]")


def load_dataset(family: str, kind: str = "expert", data_dir="data", source: str = "npz",
                 minari_dir: str = "") -> Dataset:
    """Load and check `<data_dir>/<family>/<kind>.npz` + its sidecar (or, `source` "minari",
    the family's exported Minari datasets). Raises DatasetError saying what is wrong
    (missing, unreadable, another family, bad shapes, non-finite)."""
    fam = envs.get_family(family)
    if kind not in DATA_KINDS:
        raise DatasetError(f"unknown dataset kind {kind!r}; choose one of {', '.join(DATA_KINDS)}")
    if source == "minari":
        return load_minari(family, kind, minari_dir)
    npz, side = dataset_paths(data_dir, family, kind)
    hint = f"run `python collect.py --env {family} --data-dir {data_dir}` to create it"
    for p in (npz, side):
        if not p.exists():
            raise DatasetError(f"no dataset file {p}; {hint}")
    try:
        meta = json.loads(side.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{side}: unreadable JSON sidecar ({e}); {hint}") from None
    if meta.get("family") != family or meta.get("kind") != kind:
        raise DatasetError(f"{side}: holds family {meta.get('family')!r} kind "
                           f"{meta.get('kind')!r}, but {family!r} {kind!r} was asked for")
    if meta.get("format") != FORMAT_VERSION:
        raise DatasetError(f"{side}: format {meta.get('format')!r}, this code reads "
                           f"{FORMAT_VERSION}; {hint}")
    try:
        with np.load(npz, allow_pickle=False) as z:
            missing = [k for k in FIELDS if k not in z.files]
            if missing:
                raise DatasetError(f"{npz}: missing arrays {missing}; {hint}")
            arrays = {k: z[k] for k in FIELDS}
    except DatasetError:
        raise
    except Exception as e:  # zip/pickle errors of a truncated or corrupted file
        raise DatasetError(f"{npz}: corrupted or unreadable ({type(e).__name__}: {e}); "
                           f"{hint}") from None
    for k, t in FIELDS.items():
        if arrays[k].dtype != t:
            raise DatasetError(f"{npz}: '{k}' has dtype {arrays[k].dtype}, expected "
                               f"{np.dtype(t)}")
    _check_arrays(arrays, fam, npz)
    if len(arrays["rew"]) != meta.get("n_transitions"):
        raise DatasetError(f"{npz}: {len(arrays['rew'])} transitions but the sidecar says "
                           f"{meta.get('n_transitions')}; the files do not belong together")
    return Dataset(family, kind, arrays, meta)


# ---------------------------------------------------------------------------------------------
# Minari: one local Minari dataset per task and kind, and back (the same arrays and sidecar)
# ---------------------------------------------------------------------------------------------
MINARI_INSTALL = "pip install 'minari[hdf5]==0.5.4'"


def minari_id(family: str, task: int, kind: str) -> str:
    """Minari's namespace/name-vN form, e.g. gentle/cheetah_vel/task07/expert-v0."""
    return f"gentle/{family}/task{task:02d}/{kind}-v0"


@contextlib.contextmanager
def _minari(minari_dir: str):
    """The minari module, with MINARI_DATASETS_PATH set to `minari_dir` meanwhile when one is
    given (minari reads it on every call)."""
    try:
        import minari
    except ImportError:
        raise DatasetError(f"Minari is not installed; {MINARI_INSTALL}") from None
    old = os.environ.get("MINARI_DATASETS_PATH")
    if minari_dir:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(minari_dir).resolve())
    try:
        yield minari
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def export_minari(family: str, kind: str, data_dir, minari_dir: str = "") -> list[str]:
    """Write `<data_dir>/<family>/<kind>.npz` as one Minari dataset per task. Per episode:
    observations (T + 1: the states, then the last next_obs), actions, rewards, terminations,
    truncations; the env spec (gymnasium id, task kwargs) so `recover_environment()` builds the
    task's env where `envs` is importable; ref_max_score / ref_min_score the task's expert and
    uniform-random evaluation returns; our JSON sidecar under the key `gentle`."""
    ds, fam = load_dataset(family, kind, data_dir), envs.get_family(family)
    with _minari(minari_dir) as minari:
        return _export_minari(minari, ds, fam, kind)


def _export_minari(minari, ds: Dataset, fam: envs.Family, kind: str) -> list[str]:
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    family = fam.name
    meta = ds.meta
    expert_ret = meta.get("checkpoint_returns", {})
    expert_ret = expert_ret[max(expert_ret, key=int)] if expert_ret else None
    commit, ids = git_commit(), []
    for t in sorted(set(ds.arrays["task"].tolist())):
        rows = ds.task(t)
        ends = np.flatnonzero(np.diff(rows["episode"], append=-1) != 0) + 1
        buffers, start = [], 0
        for e, end in enumerate(ends):
            ep = {k: v[start:end] for k, v in rows.items()}
            if (ep["next_obs"][:-1] != ep["obs"][1:]).any():
                raise DatasetError(f"{family} {kind} task {t} episode {e}: next_obs[t] != "
                                   f"obs[t+1], which Minari's observations cannot hold")
            buffers.append(EpisodeBuffer(
                id=e, observations=np.concatenate([ep["obs"], ep["next_obs"][-1:]]),
                actions=ep["act"], rewards=ep["rew"], terminations=ep["terminated"],
                truncations=ep["truncated"], infos={}))
            start = end
        did = minari_id(family, t, kind)
        if did in minari.list_local_datasets():
            minari.delete_dataset(did)
        spec = dataclasses.replace(gym.spec(fam.gym_id), kwargs={"task": t})
        with warnings.catch_warnings():  # no contact e-mail to give
            warnings.filterwarnings("ignore", "`author_email` is set to None")
            minari.create_dataset_from_buffers(
                did, buffers, env=spec, eval_env=spec, author="GENTLE reference implementation",
                algorithm_name=f"SAC expert ({meta.get('preset', '?')} preset), {kind}",
                code_permalink=f"GENTLE reference implementation @ {commit}",
                ref_max_score=None if expert_ret is None else float(expert_ret[t]),
                ref_min_score=None if "random_return" not in meta
                else float(meta["random_return"][t]),
                description=f"GENTLE {family} task {t} ({_task_split(fam, t)}), {kind} data; "
                            f"task parameters {json.dumps(fam.tasks[t])}",
                requirements=["mujoco==3.3.0", "gymnasium==1.4.0"])
        d = minari.load_dataset(did)
        d.storage.update_metadata({"gentle": json.dumps({
            **meta, "task": t, "task_params": fam.tasks[t], "split": _task_split(fam, t),
            "commit": commit})})
        ids.append(did)
    return ids


def _task_split(fam: envs.Family, t: int) -> str:
    return "/".join(s for s, ids in (("train", fam.train_ids), ("test", fam.test_ids))
                    if t in ids)


def load_minari(family: str, kind: str, minari_dir: str = "") -> Dataset:
    """The Minari datasets of `export_minari` back as one Dataset (the npz arrays, the sidecar)."""
    with _minari(minari_dir) as minari:
        return _load_minari(minari, envs.get_family(family), kind)


def _load_minari(minari, fam: envs.Family, kind: str) -> Dataset:
    family = fam.name
    local = minari.list_local_datasets()
    missing = [minari_id(family, t, kind) for t in range(fam.n_tasks)
               if minari_id(family, t, kind) not in local]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        where = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise DatasetError(f"no Minari dataset {missing[0]}{more} under {where}; export it "
                           f"with `python collect.py --env {family} --export-minari`")
    parts, meta = [], None
    for t in range(fam.n_tasks):
        d = minari.load_dataset(minari_id(family, t, kind))
        meta = meta or json.loads(d.storage.metadata["gentle"])
        for e, ep in enumerate(d.iterate_episodes()):
            n = len(ep.rewards)
            parts.append({"obs": ep.observations[:-1], "act": ep.actions, "rew": ep.rewards,
                          "next_obs": ep.observations[1:], "terminated": ep.terminations,
                          "truncated": ep.truncations, "task": np.full(n, t),
                          "episode": np.full(n, e)})
    arrays = {k: np.concatenate([p[k] for p in parts]).astype(t) for k, t in FIELDS.items()}
    _check_arrays(arrays, fam, minari_id(family, 0, kind))
    meta = {k: v for k, v in meta.items() if k not in ("task", "task_params", "split", "commit")}
    return Dataset(family, kind, arrays, meta)


# ---------------------------------------------------------------------------------------------
# Expert training (resumable)
# ---------------------------------------------------------------------------------------------
def _bool(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0"):
        raise ValueError(text)
    return text.lower() in ("true", "1")


_bool.__name__ = "bool (true or false)"


def parse_overrides(text: str, cls):
    """"a=1,b=2.5" -> {"a": 1, "b": 2.5}, typed by the dataclass `cls`' field types."""
    types = {f.name: {"int": int, "float": float, "str": str, "bool": _bool}.get(f.type, f.type)
             for f in dataclasses.fields(cls)}
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        k, sep, v = item.partition("=")
        if not sep or k not in types:
            raise ValueError(f"bad override {item!r}; use key=value with key one of "
                             f"{', '.join(types)}")
        try:
            out[k] = types[k](v)
        except ValueError:
            raise ValueError(f"bad value in override {item!r}: not a {types[k].__name__}") \
                from None
    return out


def resolved_sac(cfg: CollectConfig) -> SACConfig:
    sac = dataclasses.replace(sac_preset(cfg.env, cfg.preset),
                              **parse_overrides(cfg.sac, SACConfig))
    steps = cfg.steps or (QUICK_SAC_STEPS if cfg.quick else 0)
    if steps:
        cfg = dataclasses.replace(cfg, steps=steps)
        sac.steps = cfg.steps
        sac.capacity = min(sac.capacity, cfg.steps)
        sac.seed_steps = min(sac.seed_steps, cfg.steps // 4)
        sac.eval_every = min(sac.eval_every, max(1, cfg.steps // 5))
    return sac


def check_config(cfg: CollectConfig):
    envs.get_family(cfg.env)
    if cfg.expert not in ("", *EXPERTS):
        raise ValueError(f"--expert {cfg.expert!r}: choose one of {', '.join(EXPERTS)}")
    if expert_kind(cfg) == "scripted":
        if cfg.env not in SCRIPTED:
            raise ValueError(f"--expert scripted: {cfg.env} has no scripted expert; the "
                             f"families with one are {', '.join(SCRIPTED)}")
        bad = [f"--{k}" for k in ("steps", "sac") if getattr(cfg, k)] + \
            [f"--{k.replace('_', '-')}" for k in ("export_experts", "continue_experts")
             if getattr(cfg, k)]
        if bad:
            raise ValueError(f"{', '.join(bad)}: SAC options, but {cfg.env}'s datasets come "
                             f"from scripted experts (--expert sac trains SAC instead)")
    else:
        sac_preset(cfg.env, cfg.preset)
    sac = resolved_sac(cfg) if expert_kind(cfg) == "sac" else SACConfig()
    if sac.task_code not in envs.TASK_CODES:
        raise ValueError(f"--sac task_code={sac.task_code}: choose one of "
                         f"{', '.join(envs.TASK_CODES)}")
    if sac.updates_per_round < 1:
        raise ValueError(f"--sac updates_per_round={sac.updates_per_round}: must be >= 1")
    for k in cfg.kinds.split(","):
        if k not in DATA_KINDS:
            raise ValueError(f"unknown dataset kind {k!r} in --kinds; choose from "
                             f"{', '.join(DATA_KINDS)}")
    if "mixed" in cfg.kinds.split(",") and 0 < cfg.n_trajectories < MIXED_SNAPSHOTS:
        raise ValueError(f"--n-trajectories {cfg.n_trajectories}: a mixed dataset needs at "
                         f"least {MIXED_SNAPSHOTS} (one episode per snapshot); or drop mixed "
                         f"from --kinds")
    for k in ("seed", "steps", "n_trajectories", "checkpoint_every", "threads"):
        if getattr(cfg, k) < 0:
            raise ValueError(f"--{k.replace('_', '-')} {getattr(cfg, k)}: must be >= 0")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {cfg.device}: CUDA is not available on this machine")
    if not (cfg.device == "cpu" or cfg.device.startswith("cuda")):
        raise ValueError(f"--device {cfg.device!r}: use 'cpu' or 'cuda'")


def _prefix_key(key: dict) -> dict:
    """A run key without its length: nothing in SAC depends on the number of rounds (no
    schedule; evaluations and checkpoints every eval_every), so a run of N rounds is the prefix
    of one of M > N, and a checkpoint resumes under a longer --steps with its replay intact."""
    return {**key, "sac": {k: v for k, v in key["sac"].items() if k != "steps"}}


def _run_key(cfg: CollectConfig, sac: SACConfig) -> dict:
    """What a SAC run and its datasets are keyed by. The conditioned expert's fields appear only
    when it is on, so per-task runs and datasets written before they existed keep their key."""
    fields = dataclasses.asdict(sac)
    if not sac.conditioned:
        for k in ("conditioned", "task_code", "updates_per_round"):
            del fields[k]
    return {"env": cfg.env, "seed": cfg.seed, "sac": fields}


def train_experts(cfg: CollectConfig) -> Path:
    """Train one SAC expert per task (all tasks batched), or the task-conditioned one. Resumes
    from `sac/ckpt.pt` when it exists, also under a longer --steps (`_prefix_key`: the replay
    is kept, so the result is the longer run's); else, with `continue_experts`, starts from the
    committed experts' networks (`continue_from_experts`). Writes `sac/actor_step{N}.pt`
    snapshots with their evaluation returns at every evaluation, and returns the run folder."""
    fam = envs.get_family(cfg.env)
    sac_cfg = resolved_sac(cfg)
    run = Path(cfg.data_dir) / cfg.env / "sac"
    ckpt_path = run / "ckpt.pt"
    tasks = list(range(fam.n_tasks))
    n = len(tasks)
    key = _run_key(cfg, sac_cfg)
    ckpt_every = cfg.checkpoint_every or sac_cfg.eval_every

    set_seed(cfg.seed)
    agent = make_sac(fam, sac_cfg, cfg.device)
    replay = Replay(n, sac_cfg.capacity, fam.obs_dim, fam.act_dim, cfg.device)
    venv = envs.TaskVecEnv(cfg.env, tasks, seed=cfg.seed)
    obs, _ = venv.reset()
    rng = np.random.default_rng(cfg.seed)
    # wall: seconds since the run started at each evaluation (evaluations included; a resumed
    # run continues from its last evaluation's value)
    step, history = 0, {"step": [], "returns": [], "wall": []}
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False)
        if _prefix_key(ck["key"]) != _prefix_key(key):
            why = " (--continue-experts starts a new run in that folder)" \
                if cfg.continue_experts else ""
            raise bk.UserError(f"{ckpt_path} was written with other settings "
                               f"({ck['key']}){why}; use another --data-dir, or move or delete "
                               f"{run}")
        if ck["step"] > sac_cfg.steps:
            raise bk.UserError(f"{ckpt_path} is at round {ck['step']}, past --steps "
                               f"{sac_cfg.steps}; ask for at least {ck['step']} rounds")
        if ck["step"] >= sac_cfg.steps:
            summarize(ck["history"])
            return run
        agent.load_state_dict(ck["agent"])
        replay.load_state_dict(ck["replay"])
        venv.set_state(ck["venv"])
        obs, step, history = ck["obs"], ck["step"], ck["history"]
        history.setdefault("wall", [])
        rng.bit_generator.state = ck["np_rng"]
        torch.set_rng_state(ck["torch_rng"])
        if ck.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["cuda_rng"])
        print(f"[collect] resuming {cfg.env} SAC from step {step} ({ckpt_path})")
    elif cfg.continue_experts:
        step, history = continue_from_experts(cfg, agent, key, run)
        set_seed(cfg.seed + step)  # fresh streams: the continued run does not replay the first
        rng = np.random.default_rng(cfg.seed + step)
        venv = envs.TaskVecEnv(cfg.env, tasks, seed=cfg.seed + step)
        obs, _ = venv.reset()
        print(f"[collect] continuing {cfg.env} SAC from the committed experts at round {step} "
              f"(fresh replay: {sac_cfg.seed_steps} rounds of the expert's actions first)")
    else:
        rand = rollout(cfg.env, tasks, random_policy(fam.act_dim, cfg.seed + 100),
                       sac_cfg.eval_episodes, cfg.seed + 100)[0].mean(1)
        history["random"] = rand.tolist()
        if cfg.env == "point_robot":  # the scripted optimum, on the same evaluation episodes
            goals = np.array([t["goal"] for t in fam.tasks])
            history["oracle"] = rollout(cfg.env, tasks, lambda o: envs.point_robot_oracle(o, goals),
                                        sac_cfg.eval_episodes, cfg.seed + 100)[0].mean(1).tolist()

    def save_ckpt():
        torch_save(ckpt_path, {
            "key": key, "step": step, "agent": agent.state_dict(),
            "replay": replay.state_dict(), "venv": venv.get_state(), "obs": obs,
            "history": history, "np_rng": rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None})

    t0 = time.time() - (history["wall"][-1] if history["wall"] else 0.0)
    # updates start after `seed_steps` rounds: of random actions in a new run, of the policy's
    # own actions after a continuation (its replay starts empty)
    learn_after = (history["continued"][-1]["round"] if "continued" in history else 0) \
        + sac_cfg.seed_steps
    bar = tqdm(total=sac_cfg.steps, initial=step, desc=f"SAC {cfg.env} ({n} tasks)",
               unit="step", dynamic_ncols=True, file=sys.stdout, mininterval=2.0)
    info = {}
    while step < sac_cfg.steps:
        if step < sac_cfg.seed_steps and "continued" not in history:
            act = rng.uniform(-1.0, 1.0, (n, fam.act_dim))
        else:
            act = agent.act(obs, sample=True)
        next_obs, rew, term, trunc, vinfo = venv.step(act)
        # bootstrap through time limits, not through falls (pytorch_sac `not_done_no_max`)
        replay.add(obs=obs, act=act, rew=rew, next_obs=vinfo["final_obs"],
                   not_done=1.0 - term.astype(np.float32))
        obs = next_obs
        step += 1
        if step > learn_after:
            for _ in range(sac_cfg.updates_per_round if sac_cfg.conditioned else 1):
                info = agent.update(**agent.batch(replay))
        if step % sac_cfg.eval_every == 0 or step == sac_cfg.steps:
            ret = rollout(cfg.env, tasks, lambda o: agent.act(o, sample=False),
                          sac_cfg.eval_episodes, cfg.seed + 100)[0].mean(1)
            history["step"].append(step)
            history["returns"].append(ret.tolist())
            history["wall"].append(round(time.time() - t0, 1))
            torch_save(run / f"actor_step{step}.pt", agent.actor.state_dict())
            bar.set_postfix(ret=f"{ret.mean():.2f}", min=f"{ret.min():.2f}",
                            alpha=f"{agent.log_alpha.exp().mean().item():.3f}",
                            **({"q_loss": f"{info['critic_loss']:.3g}"} if info else {}))
        if step % ckpt_every == 0 or step == sac_cfg.steps:
            save_ckpt()
        bar.update(1)
    bar.close()
    summarize(history)
    return run


def summarize(history: dict):
    """Print the final evaluation returns (and, on point_robot, their ratio to the oracle)."""
    final = np.array(history["returns"][-1])
    line = (f"[collect] step {history['step'][-1]}: expert return mean {final.mean():.2f} "
            f"(min {final.min():.2f}), random {np.mean(history['random']):.2f}")
    if "oracle" in history:
        ratio = np.array(history["oracle"]) / final  # returns are negative: oracle/expert <= 1
        line += (f", oracle {np.mean(history['oracle']):.2f}; expert reaches "
                 f"{100 * ratio.min():.1f}% (worst task {int(ratio.argmin())}) to "
                 f"{100 * ratio.max():.1f}% of the oracle's return")
    print(line)
    curve = ", ".join(f"{s}: {np.mean(r):.1f}"
                      for s, r in zip(history["step"], history["returns"]))
    print(f"[collect] evaluation return by step (mean over tasks): {curve}")


# ---------------------------------------------------------------------------------------------
# Datasets from checkpoints: expert / medium / mixed (paper Table 4)
# ---------------------------------------------------------------------------------------------
def _actor_from(run: Path, fam: envs.Family, sac_cfg: SACConfig, steps_per_task, device):
    """An Actor of one net per task whose task-k weights come from the snapshot at
    steps_per_task[k] (a conditioned snapshot's single net, or its own net of a per-task
    snapshot), and the task codes it needs (None for per-task experts)."""
    snaps = {s: torch.load(run / f"actor_step{s}.pt", map_location=device)
             for s in set(steps_per_task)}
    sd = {k: torch.stack([snaps[s][k][0 if sac_cfg.conditioned else t]
                          for t, s in enumerate(steps_per_task)])
          for k in snaps[steps_per_task[0]]}
    codes = envs.task_codes(fam.name, sac_cfg.task_code) if sac_cfg.conditioned else None
    obs_in = fam.obs_dim + (0 if codes is None else codes.shape[1])
    actor = Actor(fam.n_tasks, obs_in, fam.act_dim, sac_cfg).to(device)
    actor.load_state_dict(sd)
    return actor, codes


def choose_checkpoints(history: dict, kind: str) -> list[list[int]]:
    """Snapshot steps per task. expert: the final one. medium: per task, the snapshot whose
    evaluation return is closest to the midpoint of random and final (expert) return.
    mixed: 5 snapshots spread evenly along training (20%, 40%, ..., 100%), equal shares."""
    steps = history["step"]
    rets = np.array(history["returns"])  # [n_snapshots, n_tasks]
    n_tasks = rets.shape[1]
    if kind == "expert":
        return [[steps[-1]] for _ in range(n_tasks)]
    if kind == "medium":
        mid = 0.5 * (np.array(history["random"]) + rets[-1])
        best = np.abs(rets - mid).argmin(0)
        return [[steps[j]] for j in best]
    picks = [steps[int(np.abs(np.array(steps) - (k + 1) / MIXED_SNAPSHOTS * steps[-1]).argmin())]
             for k in range(MIXED_SNAPSHOTS)]
    return [picks for _ in range(n_tasks)]


def load_history(run: Path) -> dict:
    """The evaluation history of a SAC run folder (its checkpoint) or of committed experts."""
    if (run / MANIFEST).exists():
        return json.loads((run / MANIFEST).read_text())["history"]
    return torch.load(run / "ckpt.pt", weights_only=False)["history"]


def collected(cfg: CollectConfig, kind: str, source: dict) -> bool:
    """Whether <data_dir>/<env>/<kind> exists and was collected with these settings."""
    npz, side = dataset_paths(cfg.data_dir, cfg.env, kind)
    try:
        return npz.exists() and json.loads(side.read_text()).get("source") == source
    except (OSError, ValueError):
        return False


def make_datasets(cfg: CollectConfig, run: Path) -> list[Path]:
    """expert / medium / mixed by rollouts of the snapshots in `run` (a SAC run folder or a
    committed experts folder)."""
    fam = envs.get_family(cfg.env)
    sac_cfg = resolved_sac(cfg)
    history = load_history(run)
    n_traj = cfg.n_trajectories or fam.defaults.n_trajectories
    written = []
    for kind in cfg.kinds.split(","):
        npz = dataset_paths(cfg.data_dir, cfg.env, kind)[0]
        meta_key = {"sac_run": _run_key(cfg, sac_cfg), "n_trajectories": n_traj}
        if collected(cfg, kind, meta_key):
            written.append(npz)
            continue
        picks = choose_checkpoints(history, kind)
        n_parts = len(picks[0])
        share = [n_traj // n_parts + (i < n_traj % n_parts) for i in range(n_parts)]
        parts, part_returns = [], []
        for i in range(n_parts):
            actor, codes = _actor_from(run, fam, sac_cfg, [p[i] for p in picks], cfg.device)
            with torch.random.fork_rng(devices=[]):  # the data depends on the snapshots alone
                torch.manual_seed(cfg.seed + 1 + 1000 * i)
                ret, trans, _ = rollout(cfg.env, list(range(fam.n_tasks)),
                                        lambda o: actor_act(actor, o, True, cfg.device, codes),
                                        share[i], cfg.seed + 1 + 1000 * i, record=True,
                                        desc=f"{cfg.env} {kind}")
            if i:  # episode ids continue across the parts of a mixed dataset
                for k, t in enumerate(trans):
                    t["episode"] = t["episode"] + sum(share[:i])
            parts.append(trans)
            part_returns.append(ret.mean(1).tolist())
        arrays = {k: np.concatenate([parts[i][t][k] for t in range(fam.n_tasks)
                                     for i in range(n_parts)]) for k in FIELDS}
        meta = {"source": meta_key, "obs_dim": fam.obs_dim, "act_dim": fam.act_dim,
                "tasks": fam.tasks, "train_ids": fam.train_ids, "test_ids": fam.test_ids,
                "seed": cfg.seed, "preset": cfg.preset, "sac_config": dataclasses.asdict(sac_cfg),
                "checkpoints": picks, "part_returns": part_returns,
                "dataset_return": (np.array(part_returns).T @ np.array(share) / n_traj).tolist(),
                "random_return": history["random"],
                "checkpoint_returns": dict(zip(map(str, history["step"]), history["returns"])),
                "command": "python collect.py " + " ".join(sys.argv[1:])}
        save_dataset(cfg.data_dir, cfg.env, kind, arrays, meta)
        r = np.array(meta["dataset_return"])
        print(f"[collect] {npz}: {len(arrays['rew'])} transitions, return mean {r.mean():.2f} "
              f"(min {r.min():.2f}, max {r.max():.2f})")
        written.append(npz)
    return written


# ---------------------------------------------------------------------------------------------
# Scripted experts (Meta-World ML1): the benchmark's hand-written policies with action noise
# ---------------------------------------------------------------------------------------------
SCRIPTED = {"ml1_reach": "SawyerReachV3Policy", "ml1_push": "SawyerPushV3Policy",
            "ml1_pick_place": "SawyerPickPlaceV3Policy"}
# Gaussian action noise (std; actions then clipped to [-1, 1]). expert: the scripted policy with
# little noise. medium: per task, the level of NOISE_GRID whose probe return is nearest the
# midpoint of the uniform-random and the expert return (the SAC medium's definition, noise in
# place of training time). mixed: equal shares of MIXED_NOISE, from the expert's noise to heavy
# noise (the SAC mixed's 5 snapshots along training).
EXPERT_NOISE = 0.1
NOISE_GRID = (0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0)
MIXED_NOISE = (0.1, 0.3, 0.7, 1.5, 3.0)


def scripted_policy(family: str, task_ids, noise, seed: int):
    """obs [n, 39] -> actions [n, 4]. Meta-World's scripted policies read the goal at
    obs[36:39], which ML1 hides (zeros), so the policy, and only the policy, is given each
    task's goal; the dataset keeps the observation the agent sees. `noise`: one std, or one
    per task."""
    pi = getattr(envs.metaworld().policies, SCRIPTED[family])()
    goals = envs.ml1_goals(family, task_ids)
    std = np.broadcast_to(np.asarray(noise, np.float64), (len(goals),))[:, None]
    rng = np.random.default_rng(seed)

    def act(obs):
        full = np.asarray(obs, np.float64).copy()
        full[:, 36:39] = goals
        with warnings.catch_warnings():  # "Constant(s) may be too high": clipped, as intended
            warnings.filterwarnings("ignore", "Constant", UserWarning, "metaworld.policies")
            a = np.stack([pi.get_action(o) for o in full])  # the policies take one obs
        return np.clip(a + std * rng.standard_normal(a.shape), -1.0, 1.0)
    return act


def scripted_probe(family: str, seed: int, grid: bool) -> dict:
    """One episode per task of the uniform-random policy and (`grid`) of every NOISE_GRID
    level: {"random" or std: (returns [n_tasks], success [n_tasks])}."""
    fam = envs.get_family(family)
    tasks = list(range(fam.n_tasks))
    out = {"random": rollout(family, tasks, random_policy(fam.act_dim, seed + 100), 1, seed + 100)}
    for j, std in enumerate(tqdm(NOISE_GRID if grid else (), desc=f"{family}: noise levels",
                                 file=sys.stdout, dynamic_ncols=True)):
        out[std] = rollout(family, tasks, scripted_policy(family, tasks, std, seed + 200 + j),
                           1, seed + 100)
    return {k: (r.returns[:, 0], r.success[:, 0]) for k, r in out.items()}


def scripted_noise(probe: dict, kind: str) -> list[list[float]]:
    """Noise std per task and part (as choose_checkpoints' snapshots per task and part)."""
    n = len(probe["random"][0])
    if kind == "expert":
        return [[EXPERT_NOISE] for _ in range(n)]
    if kind == "mixed":
        return [list(MIXED_NOISE) for _ in range(n)]
    rets = np.stack([probe[s][0] for s in NOISE_GRID])       # [levels, tasks]
    mid = 0.5 * (probe["random"][0] + probe[EXPERT_NOISE][0])
    return [[NOISE_GRID[j]] for j in np.abs(rets - mid).argmin(0)]


def scripted_datasets(cfg: CollectConfig) -> list[Path]:
    """expert / medium / mixed of an ML1 family by rollouts of its scripted expert, 500-step
    episodes, `n_trajectories` per task (CTMRL's 45; --quick 5). Each kind is written once
    complete (atomically); an interrupted collection redoes the kind it was in."""
    fam = envs.get_family(cfg.env)
    n_traj = cfg.n_trajectories or (QUICK_SCRIPTED_EPISODES if cfg.quick
                                    else fam.defaults.n_trajectories)
    tasks = list(range(fam.n_tasks))
    probe, written = None, []
    for kind in cfg.kinds.split(","):
        npz = dataset_paths(cfg.data_dir, cfg.env, kind)[0]
        key = {"expert": "scripted", "policy": SCRIPTED[cfg.env], "kind": kind,
               "seed": cfg.seed, "n_trajectories": n_traj,
               "noise": {"expert": EXPERT_NOISE, "grid": NOISE_GRID, "mixed": MIXED_NOISE}}
        key = json.loads(json.dumps(key))  # tuples as lists, as the sidecar reads back
        if collected(cfg, kind, key):
            written.append(npz)
            continue
        if probe is None:  # once: the noise grid only when medium is asked for
            probe = scripted_probe(cfg.env, cfg.seed, grid="medium" in cfg.kinds.split(","))
        noise = scripted_noise(probe, kind)
        n_parts = len(noise[0])
        share = [n_traj // n_parts + (i < n_traj % n_parts) for i in range(n_parts)]
        parts, part_returns, part_success = [], [], []
        for i in range(n_parts):
            pol = scripted_policy(cfg.env, tasks, [nz[i] for nz in noise],
                                  cfg.seed + 1 + 1000 * i)
            print(f"[collect] {cfg.env} {kind}: part {i + 1}/{n_parts}, {share[i]} episodes "
                  f"per task of {fam.max_steps} steps")
            ret, trans, succ = rollout(cfg.env, tasks, pol, share[i], cfg.seed + 1 + 1000 * i,
                                       record=True, desc=f"{cfg.env} {kind}")
            if i:  # episode ids continue across the parts of a mixed dataset
                for t in trans:
                    t["episode"] = t["episode"] + sum(share[:i])
            parts.append(trans)
            part_returns.append(ret.mean(1).tolist())
            part_success.append(succ.mean(1).tolist())
        arrays = {k: np.concatenate([parts[i][t][k] for t in tasks for i in range(n_parts)])
                  for k in FIELDS}
        w = np.array(share) / n_traj
        meta = {"source": key, "obs_dim": fam.obs_dim, "act_dim": fam.act_dim,
                "tasks": fam.tasks, "train_ids": fam.train_ids, "test_ids": fam.test_ids,
                "seed": cfg.seed, "noise": noise, "part_returns": part_returns,
                "part_success": part_success,
                "dataset_return": (np.array(part_returns).T @ w).tolist(),
                "dataset_success": (np.array(part_success).T @ w).tolist(),
                "random_return": probe["random"][0].tolist(),
                "probe": {str(k): {"return": v[0].tolist(), "success": v[1].tolist()}
                          for k, v in probe.items()},
                "command": "python collect.py " + " ".join(sys.argv[1:])}
        save_dataset(cfg.data_dir, cfg.env, kind, arrays, meta)
        r, sr = np.array(meta["dataset_return"]), np.array(meta["dataset_success"])
        print(f"[collect] {npz}: {len(arrays['rew'])} transitions, return mean {r.mean():.1f} "
              f"(min {r.min():.1f}), success rate {sr.mean():.2f} (min {sr.min():.2f})")
        written.append(npz)
    return written


# ---------------------------------------------------------------------------------------------
# Committed experts: the snapshots behind the datasets, small enough for git
# ---------------------------------------------------------------------------------------------
EXPERTS_DIR = Path(__file__).resolve().parent / "experts"
MANIFEST = "manifest.json"


def experts_dir(cfg: CollectConfig) -> Path:
    return Path(cfg.experts_dir or EXPERTS_DIR) / cfg.env


def committed_experts(cfg: CollectConfig) -> Path | None:
    """The committed experts folder of this family when it was trained with these settings."""
    d = experts_dir(cfg)
    try:
        manifest = json.loads((d / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return d if manifest.get("key") == _run_key(cfg, resolved_sac(cfg)) else None


# the final actor, critics, target critics and temperature (no optimiser state)
AGENT_FILE = "agent.pt"
RESIZABLE = ("steps", "capacity", "seed_steps", "eval_every")  # what --steps may rescale


def continue_from_experts(cfg: CollectConfig, agent: SAC, key: dict, run: Path):
    """Load the committed experts' final networks into `agent` to train on (fresh Adam state,
    empty replay) and return (round, history). The history keeps the evaluations whose actor
    snapshots were committed (copied into `run`, so medium / mixed can still pick them) and
    records each continuation (its round and the settings trained before it) under
    "continued"."""
    d = experts_dir(cfg)
    try:
        manifest = json.loads((d / MANIFEST).read_text())
    except (OSError, ValueError):
        raise bk.UserError(f"--continue-experts: no committed experts in {d}; train with "
                           f"python collect.py --env {cfg.env} --export-experts") from None
    if not (d / AGENT_FILE).exists():
        raise bk.UserError(f"--continue-experts: {d} holds actor snapshots only (no "
                           f"{AGENT_FILE}); export them again from their run with "
                           f"--export-experts")
    old = manifest["key"]
    differ = sorted(k for k in set(old["sac"]) | set(key["sac"])
                    if k not in RESIZABLE and old["sac"].get(k) != key["sac"].get(k))
    differ += [k for k in ("env", "seed") if old[k] != key[k]]
    if differ:
        raise bk.UserError(f"--continue-experts: {d} was trained with other settings ("
                           + ", ".join(f"{k}: {old['sac'].get(k, old.get(k))} there, "
                                       f"{key['sac'].get(k, key.get(k))} here" for k in differ)
                           + f"); only {', '.join(RESIZABLE)} may change")
    h = manifest["history"]
    at = h["step"][-1]
    if key["sac"]["steps"] <= at:
        raise bk.UserError(f"--continue-experts: the experts in {d} are at round {at}; ask for "
                           f"more with --steps (e.g. --steps {2 * at})")
    keep = [i for i, s in enumerate(h["step"]) if s in manifest["snapshots"]]
    history = {**h, **{k: [h[k][i] for i in keep] for k in ("step", "returns", "wall")
                        if k in h}}
    history["continued"] = h.get("continued", []) + [{"round": at, "key": old}]
    run.mkdir(parents=True, exist_ok=True)
    for s in manifest["snapshots"]:
        (run / f"actor_step{s}.pt").write_bytes((d / f"actor_step{s}.pt").read_bytes())
    agent.load_networks(torch.load(d / AGENT_FILE, map_location=agent.device))
    return at, history


def export_experts(cfg: CollectConfig, run: Path) -> Path:
    """Copy the actor snapshots that expert, medium and mixed use to experts/<family>/, with a
    manifest: the run's settings, its evaluation history, and each dataset's per-task return
    as collected here (rollouts on another CPU differ slightly: MuJoCo is not bit-portable)."""
    history, d = load_history(run), experts_dir(cfg)
    steps = sorted({s for kind in DATA_KINDS for p in choose_checkpoints(history, kind)
                    for s in p})
    d.mkdir(parents=True, exist_ok=True)
    for old in d.glob("actor_step*.pt"):
        old.unlink()
    for s in steps:
        (d / f"actor_step{s}.pt").write_bytes((run / f"actor_step{s}.pt").read_bytes())
    ck = torch.load(run / "ckpt.pt", weights_only=False)["agent"]
    torch_save(d / AGENT_FILE, {k: ck[k] for k in SAC.NETWORKS})
    returns = {}
    for kind in DATA_KINDS:
        side = dataset_paths(cfg.data_dir, cfg.env, kind)[1]
        if side.exists():
            returns[kind] = json.loads(side.read_text())["dataset_return"]
    save_json(d / MANIFEST, {"key": _run_key(cfg, resolved_sac(cfg)), "snapshots": steps,
                             "history": history, "dataset_return": returns,
                             "command": "python collect.py " + " ".join(sys.argv[1:])})
    return d


def build_datasets(cfg: CollectConfig) -> list[Path]:
    """The family's datasets: rolled out from the committed experts when they match these
    settings (minutes), else from newly trained ones (hours). ML1: Meta-World's scripted
    experts (`scripted_datasets`)."""
    if expert_kind(cfg) == "scripted":
        return scripted_datasets(cfg)
    src = committed_experts(cfg) if cfg.use_experts and not cfg.continue_experts else None
    if src is not None:
        print(f"[collect] {cfg.env}: rolling out the committed experts in {src}")
    else:
        src = train_experts(cfg)
    paths = make_datasets(cfg, src)
    if cfg.export_experts and src != experts_dir(cfg):
        print(f"[collect] experts written to {export_experts(cfg, src)}")
    return paths


# ---------------------------------------------------------------------------------------------
# Benchmark: batched vs sequential SAC updates
# ---------------------------------------------------------------------------------------------
def bench(n_tasks=10, obs_dim=20, act_dim=6, hidden=256, batch=256, seconds=8.0):
    """Updates/s of `n_tasks` tasks trained as one batched SAC vs the same tasks trained one
    after another (default 2x256, batch 256, cheetah dims), measured in this run."""
    cfg = SACConfig(hidden=hidden, batch=batch)

    def rate(n, repeat):
        agent = SAC(n, obs_dim, act_dim, cfg)
        g = torch.Generator().manual_seed(0)
        b = {"obs": torch.randn(n, batch, obs_dim, generator=g),
             "act": torch.rand(n, batch, act_dim, generator=g) * 2 - 1,
             "rew": torch.randn(n, batch, generator=g),
             "next_obs": torch.randn(n, batch, obs_dim, generator=g),
             "not_done": torch.ones(n, batch)}
        for _ in range(5):
            agent.update(**b)
        t0, k = time.perf_counter(), 0
        while time.perf_counter() - t0 < seconds:
            agent.update(**b)
            k += 1
        return k / (time.perf_counter() - t0) / repeat

    batched = rate(n_tasks, 1)          # one update = all 10 tasks
    sequential = rate(1, n_tasks)       # one task's update; 10 of them per round
    print(f"SAC 2x{hidden}, batch {batch}, obs {obs_dim}, act {act_dim}, torch threads "
          f"{torch.get_num_threads()}")
    print(f"  batched    ({n_tasks} tasks in one net): {batched:8.1f} rounds/s "
          f"({batched * n_tasks:.0f} task-updates/s)")
    print(f"  sequential ({n_tasks} tasks one by one): {sequential:8.1f} rounds/s "
          f"({sequential * n_tasks:.0f} task-updates/s)")
    print(f"  speed-up: {batched / sequential:.2f}x")
    return batched, sequential


# ---------------------------------------------------------------------------------------------
def main(argv=None):
    """`python collect.py [options]`: every option is checked before any work starts."""
    cfg = bk.cli(CollectConfig, argv, description="Train SAC experts and write the offline "
                 "datasets of one GENTLE task family.", checks=check_config)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.bench:
        bench()  # the size the issue asks for: 10 tasks, 2x256, batch 256
        bench(n_tasks=20, obs_dim=2, act_dim=2, hidden=64)  # the point_robot CPU preset
        return
    t0 = time.time()
    try:
        if cfg.export_minari:
            for kind in cfg.kinds.split(","):
                ids = export_minari(cfg.env, kind, cfg.data_dir, cfg.minari_dir)
                print(f"[collect] {kind}: {len(ids)} Minari datasets, {ids[0]} ... {ids[-1]}")
            return
        build_datasets(cfg)
    except (DatasetError, bk.UserError) as e:
        bk.fail(str(e))
    print(f"[collect] {cfg.env}: done in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
