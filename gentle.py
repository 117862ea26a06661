"""GENTLE: Task Auto-Encoder, relabeling (Algorithm 1) and meta-training (Algorithm 2).

Zhou, Gao, Zhang, Yu. "Generalizable Task Representation Learning for Offline Meta-Reinforcement
Learning with Data Limitations", AAAI 2024. Read next to Sections 4.1-4.4 of the paper.

    paper                                  here
    Sec. 4.1-4.2, Eq. (4)  TAE             `TAE` (encoder + decoder), `tae_loss`
    Sec. 4.3, Alg. 1       relabeling      `relabel`
    Sec. 4.4, Alg. 2       meta-training   `GENTLE.update` (one gradient step), `train`
    Sec. 3.2               TD3+BC          `td3bc_losses`
    Sec. 5                 protocols       `evaluate` (given-context and one-shot), shared with
                                           baselines.py
    Alg. 2 line 1          dynamics models `Dynamics` (7-member ensemble per training task)

Everything the paper leaves open follows the official code (LAMDA-RL/GENTLE @ ba064e9,
`rlkit/torch/algo/gentle.py`, `rlkit/torch/autoencoder.py`, `rlkit/core/rl_algorithm.py`,
`pretrain_dynamics.py`); where paper and code disagree this file follows the paper. Every
deliberate difference is listed in the README's "Paper <-> code" table.

Run: `python gentle.py` (point_robot, the paper configuration), `python gentle.py --quick`
(3k steps without relabeling, ~2 min; collects small datasets first when they are missing) or
`python gentle.py --env cheetah_vel --ratio 1:3`.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

import collect
import envs
from collect import BatchedMLP, atomic_write, parse_config, save_json, set_seed, torch_save


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------
@dataclass
class Config:
    # Experiment
    env: str = "point_robot"        # task family (envs.py)
    seed: int = 0
    device: str = "cpu"             # 'cpu' or 'cuda'
    data_dir: str = "data"          # datasets (collect.py) and cached dynamics models
    out_dir: str = "runs"           # outputs go to <out_dir>/<env>/<algo>/<tag>/seed<k>/
    tag: str = "default"
    quick: bool = False             # small budget that finishes in minutes on a CPU
    threads: int = 0                # torch CPU threads (0: torch default)
    bench: bool = False             # print gradient steps/s at the official sizes and exit
    bf16: bool = False              # bfloat16 autocast in the gradient step (speed; README)
    # Schedule (official: 500 iterations x 400 gradient steps)
    iterations: int = 500
    steps_per_iter: int = 400
    eval_every: int = 25            # iterations between evaluations (and the last one)
    # Batches (official: meta-batch 10 tasks (cheetah_dir 4) x 256)
    meta_batch: int = 0             # tasks per gradient step (0: family default)
    batch: int = 256                # RL transitions per task
    context: int = 256              # context transitions per task
    # Networks (0: family default; official net_size 256, point_robot 64; latent 5 or 10)
    hidden: int = 0
    latent: int = 0
    lr: float = 3e-4                # policy, critics and TAE (Adam)
    # TD3+BC (Sec. 3.2; official variant)
    discount: float = 0.0           # 0: family default (0.99; point_robot 0.9)
    tau: float = 0.005
    reward_scale: float = 5.0
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_freq: int = 2
    bc_alpha: float = 2.5           # lambda = alpha / mean|Q|
    timeout_terminal: bool = True   # official: the last transition of every episode is terminal
    # TAE (Sec. 4.2, Eq. 4)
    objective: str = "recon"        # 'recon' (GENTLE) or 'contrastive' (GENTLE-Contrastive)
    recon_weight: float = 10.0
    # Relabeling (Sec. 4.3, Algorithm 1)
    relabel: bool = True            # --no-relabel: the context is real data only
    policy_relabel: bool = True     # --no-policy-relabel: keep the dataset's actions
    relabel_action: str = "sample"  # 'sample' a ~ pi(.|s, z_i) (paper), 'mean' tanh(mu(s, z_i)),
    #                                 'official' target policy's tanh(mu(s, z_source)) (code)
    ratio: str = ""                 # K1:K2, ego : other-task states ("": 1:3, cheetah_dir 1:1)
    relabel_size: int = 2560        # probing pairs per task per iteration (official 10 x 256)
    relabel_frac: float = 0.95      # share of relabeled transitions in a context batch
    # Data
    n_train_tasks: int = 0          # 4-10 (0: all); test tasks unchanged
    context_data: str = "expert"    # the encoder's data: expert | medium | mixed
    # Dynamics ensemble (official pretrain_dynamics.py)
    ensemble: int = 7
    dyn_lr: float = 1e-3
    dyn_batch: int = 256
    dyn_patience: int = 5
    dyn_max_epochs: int = 300


# --quick: 3k gradient steps. Relabeling is off there (Table 3's "w/o relabeling" variant):
# it pays off only after ~20k steps (measured, README "GENTLE"): before that the TAE, trained
# on 95 % relabeled context, gives the policy a z that real contexts at evaluation do not.
QUICK = dict(iterations=30, steps_per_iter=100, eval_every=10, relabel=False)
QUICK_COLLECT_STEPS = 4000  # SAC steps per task when --quick has to collect its own datasets


RELABEL_ACTIONS = ("sample", "mean", "official")


def parse_ratio(text: str) -> tuple[int, int]:
    """'K1:K2' with non-negative integers, not both zero."""
    parts = text.split(":")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"--ratio {text!r}: expected K1:K2 with non-negative integers, "
                         f"e.g. 1:3")
    k1, k2 = int(parts[0]), int(parts[1])
    if k1 + k2 == 0:
        raise ValueError(f"--ratio {text!r}: K1 and K2 cannot both be 0")
    return k1, k2


def resolve(cfg: Config) -> Config:
    """Fill family defaults (official configs/<env>.json) and the quick preset; validate."""
    fam = envs.get_family(cfg.env)
    hp = fam.hparams
    c = dataclasses.replace(cfg, **(QUICK if cfg.quick else {}))
    if c.quick and c.data_dir == "data":  # quick datasets are weaker: keep them apart
        c.data_dir = "data/quick"
    c.meta_batch = c.meta_batch or hp["meta_batch"]
    c.hidden = c.hidden or hp["net_size"]
    c.latent = c.latent or hp["latent_dim"]
    c.discount = c.discount or hp["discount"]
    c.ratio = c.ratio or f"1:{hp['n_aug_neg_tasks']}"
    parse_ratio(c.ratio)
    n_train = len(fam.train_ids)
    c.n_train_tasks = c.n_train_tasks or n_train
    if not (min(4, n_train) <= c.n_train_tasks <= n_train):
        raise ValueError(f"--n-train-tasks {cfg.n_train_tasks}: {cfg.env} allows "
                         f"{min(4, n_train)}-{n_train}")
    if c.objective not in ("recon", "contrastive"):
        raise ValueError(f"--objective {c.objective!r}: choose 'recon' or 'contrastive'")
    if c.relabel_action not in RELABEL_ACTIONS:
        raise ValueError(f"--relabel-action {c.relabel_action!r}: choose one of "
                         f"{', '.join(RELABEL_ACTIONS)}")
    if c.context_data not in collect.DATA_KINDS:
        raise ValueError(f"--context-data {c.context_data!r}: choose one of "
                         f"{', '.join(collect.DATA_KINDS)}")
    for k in ("iterations", "steps_per_iter", "eval_every", "batch", "context", "relabel_size"):
        if getattr(c, k) <= 0:
            raise ValueError(f"--{k.replace('_', '-')} must be positive, got {getattr(c, k)}")
    if not 0.0 <= c.relabel_frac <= 1.0:
        raise ValueError(f"--relabel-frac {c.relabel_frac}: must be in [0, 1]")
    if c.device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {c.device}: CUDA is not available on this machine")
    return c


# ---------------------------------------------------------------------------------------------
# Data: offline datasets as padded per-task tensors [tasks, N_max, dim]
# ---------------------------------------------------------------------------------------------
class TaskData:
    """Transitions of several tasks, padded to a common length; rows are drawn per task
    uniformly from that task's own n_i rows. Observations are normalised with the statistics
    of the training tasks' observations (official: one RunningMeanStd over all train obs).
    All fields live in one packed tensor [T, N_max, D] so a batch is a single index_select."""

    def __init__(self, ds: collect.Dataset, task_ids, mean, std, device, timeout_terminal):
        parts = [ds.task(t) for t in task_ids]
        self.task_ids = list(task_ids)
        self.n = torch.tensor([len(p["rew"]) for p in parts], device=device)
        o, a = parts[0]["obs"].shape[1], parts[0]["act"].shape[1]
        self.slices = {"obs": slice(0, o), "act": slice(o, o + a), "rew": o + a,
                       "next_obs": slice(o + a + 1, 2 * o + a + 1), "done": 2 * o + a + 1}
        self.N = n_max = int(self.n.max())
        packed = np.zeros((len(parts), n_max, 2 * o + a + 2), np.float32)
        for i, p in enumerate(parts):
            done = p["terminated"].copy()
            if timeout_terminal:  # official loader: every stored trajectory ends terminal
                done[:-1] |= p["episode"][1:] != p["episode"][:-1]
                done[-1] = True
            packed[i, :len(done)] = np.concatenate(
                [(p["obs"] - mean) / std, p["act"], p["rew"][:, None],
                 (p["next_obs"] - mean) / std, done[:, None]], 1)
        self.packed = torch.as_tensor(packed, device=device)
        for k, v in self.split(self.packed).items():  # views: data.obs [T, N, obs], ...
            setattr(self, k, v)

    def split(self, x: torch.Tensor) -> dict:
        return {k: x[..., s] for k, s in self.slices.items()}

    def index(self, rows: torch.Tensor, size: int) -> torch.Tensor:
        """Uniform row indices [len(rows), size] within each selected task's own data."""
        u = torch.rand(len(rows), size, device=self.n.device)
        return (u * self.n[rows, None]).long()

    def gather(self, rows: torch.Tensor, idx: torch.Tensor) -> dict:
        """Rows idx [K, B] of tasks rows [K] (or idx [K, B] of per-entry tasks rows [K, B])."""
        r = rows if rows.dim() == 2 else rows[:, None]
        flat = (r * self.N + idx).reshape(-1)
        out = self.packed.view(-1, self.packed.shape[-1]).index_select(0, flat)
        return self.split(out.view(*idx.shape, -1))

    def sample(self, rows: torch.Tensor, size: int) -> dict:
        return self.gather(rows, self.index(rows, size))


def context_of(b: dict, use_next_obs: bool) -> torch.Tensor:
    """Context transitions (s, a, r[, s']): [..., ctx_dim]. s, s' normalised, r raw."""
    parts = [b["obs"], b["act"], b["rew"][..., None]]
    if use_next_obs:
        parts.append(b["next_obs"])
    return torch.cat(parts, dim=-1)


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
def adam(params, lr):
    """Adam with the fused kernel (CPU and CUDA): one kernel per step instead of several per
    parameter tensor; the same update rule."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def mlp(d_in, hidden, d_out, layers=3):
    mods, d = [], d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class TAE(nn.Module):
    """Task Auto-Encoder (Sec. 4.2). Encoder: per-transition MLP -> tanh, mean-pooled over the
    context, z in (-1, 1)^m. Decoder: [s, a, z] -> r (and s' = s + delta where dynamics vary)."""

    def __init__(self, obs_dim, act_dim, latent, hidden, use_next_obs):
        super().__init__()
        self.use_next_obs = use_next_obs
        ctx_dim = 2 * obs_dim + act_dim + 1 if use_next_obs else obs_dim + act_dim + 1
        self.encoder = mlp(ctx_dim, hidden, latent)
        self.decoder = mlp(obs_dim + act_dim + latent, hidden, 1 + (obs_dim if use_next_obs
                                                                      else 0))

    def encode(self, ctx):                                 # [..., C, ctx] -> [..., m]
        return torch.tanh(self.encoder(ctx)).mean(dim=-2)

    def decode(self, obs, act, z):                         # [T, B, .], z [T, m] -> [T, B, out]
        z = z[:, None, :].expand(-1, obs.shape[1], -1)
        out = self.decoder(torch.cat([obs, act, z], dim=-1))
        if self.use_next_obs:
            return torch.cat([out[..., :1], obs + out[..., 1:]], dim=-1)  # residual s'
        return out


def tae_loss(tae: TAE, ctx_batch: dict, z, weight: float):
    """Eq. (4): reconstruct (r, s') of the context transitions from (s, a, z), where z is the
    pooled encoding of the same context. Mean squared error over all elements, x weight."""
    pred = tae.decode(ctx_batch["obs"], ctx_batch["act"], z)
    target = ctx_batch["rew"][..., None]
    if tae.use_next_obs:
        target = torch.cat([target, ctx_batch["next_obs"]], dim=-1)
    return weight * F.mse_loss(pred, target)


def contrastive_loss(z, task_rows, eps=0.1):
    """GENTLE-Contrastive / FOCAL's distance-metric loss on task embeddings z [K, m] with task
    labels [K]: same task -> squared distance, different tasks -> 1 / (d^2 + eps)."""
    d2 = ((z[:, None] - z[None]) ** 2).sum(-1)
    same = (task_rows[:, None] == task_rows[None]).float()
    off = 1 - torch.eye(len(z), device=z.device)
    pos = (same * off * d2).sum() / (same * off).sum().clamp(min=1)
    neg = ((1 - same) / (d2 + eps)).sum() / (1 - same).sum().clamp(min=1)
    return pos + neg


class Policy(nn.Module):
    """Tanh-Gaussian policy pi(a | s, z) (official TanhGaussianPolicy, log_std in [-20, 0])."""

    def __init__(self, obs_dim, act_dim, latent, hidden):
        super().__init__()
        self.trunk = mlp(obs_dim + latent, hidden, 2 * act_dim)
        nn.init.uniform_(self.trunk[-1].weight, -1e-3, 1e-3)  # official: heads U(+-1e-3)
        nn.init.uniform_(self.trunk[-1].bias, -1e-3, 1e-3)

    def forward(self, obs, z, deterministic=False):
        mu, log_std = self.trunk(torch.cat([obs, z], -1)).chunk(2, -1)
        if deterministic:
            return torch.tanh(mu)
        return torch.tanh(mu + log_std.clamp(-20.0, 0.0).exp() * torch.randn_like(mu))


class Critics(nn.Module):
    """Two Q-networks Q(s, a, z) -> [2, ...]. (Two plain MLPs: on CPU they beat one batched
    2-member MLP at these sizes, 1.2-1.4x measured.)"""

    def __init__(self, obs_dim, act_dim, latent, hidden):
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim + latent, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim + latent, hidden, 1)

    def forward(self, obs, act, z):
        x = torch.cat([obs, act, z], -1)
        return torch.stack([self.q1(x), self.q2(x)]).squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Dynamics models (Algorithm 2, line 1): one 7-member ensemble per training task, all batched
# ---------------------------------------------------------------------------------------------
class Dynamics(nn.Module):
    """T tasks x E members as one batched MLP with swish activations. Input [s, a]
    (normalised s); output r, or [r, s' - s] when dynamics vary. Weight decays per layer as
    the official EnsembleDynamicsModel: 2.5e-5, 5e-5, 7.5e-5 (, 7.5e-5)."""

    def __init__(self, n_tasks, ensemble, obs_dim, act_dim, hidden, use_next_obs):
        super().__init__()
        self.T, self.E, self.use_next_obs = n_tasks, ensemble, use_next_obs
        layers = 3 if use_next_obs else 2
        self.net = BatchedMLP(n_tasks * ensemble, obs_dim + act_dim, hidden,
                              1 + (obs_dim if use_next_obs else 0), layers, act=nn.SiLU)
        self.decays = [2.5e-5, 5e-5, 7.5e-5, 7.5e-5][:layers + 1]
        for lin in self.linears():  # official: truncated normal, std 1 / (2 sqrt(fan_in))
            nn.init.trunc_normal_(lin.weight, std=1 / (2 * math.sqrt(lin.weight.shape[1])))
            nn.init.zeros_(lin.bias)

    def linears(self):
        return [m for m in self.net.net if isinstance(m, collect.BatchedLinear)]

    def decay_loss(self):
        return sum(wd * 0.5 * (lin.weight ** 2).sum() for wd, lin in zip(self.decays,
                                                                          self.linears()))

    def members(self, x):  # x [T*E, B, in] -> [T*E, B, out]
        return self.net(x)

    @torch.no_grad()
    def predict(self, obs, act):
        """obs [T, B, o], act [T, B, a] -> mean over members: r [T, B], s' [T, B, o] or None."""
        T, B = obs.shape[:2]
        x = torch.cat([obs, act], -1).repeat_interleave(self.E, 0)    # [T*E, B, o+a]
        out = self.members(x).view(T, self.E, B, -1).mean(1)           # [T, B, out]
        nxt = obs + out[..., 1:] if self.use_next_obs else None
        return out[..., 0], nxt


def train_dynamics(data: TaskData, cfg: Config, fam, gen: torch.Generator) -> Dynamics:
    """Holdout min(20 %, 1000) per task; each member trains on its own bootstrap of the rest;
    a member's weights are kept when its holdout MSE improves by > 1 %; stop after `patience`
    epochs without any member improving (official MultiTaskDynamics.train)."""
    T, E, dev = len(data.task_ids), cfg.ensemble, data.obs.device
    use_next = fam.hparams["use_next_obs"]
    model = Dynamics(T, E, fam.obs_dim, fam.act_dim, cfg.hidden, use_next).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.dyn_lr)
    n = data.n.cpu()
    perm = [torch.randperm(int(k), generator=gen) for k in n]
    n_hold = torch.clamp((0.2 * n).long(), max=1000)
    hold = [p[:h] for p, h in zip(perm, n_hold)]
    train_rows = [p[h:] for p, h in zip(perm, n_hold)]
    # bootstrap per member: [T*E, n_train_i] indices into that task's rows (padded by reuse)
    n_tr = max(len(r) for r in train_rows)
    boot = torch.stack([train_rows[t][torch.randint(len(train_rows[t]), (n_tr,), generator=gen)]
                        for t in range(T) for _ in range(E)]).to(dev)        # [T*E, n_tr]
    task_of = torch.arange(T, device=dev).repeat_interleave(E)               # [T*E]

    def xy(rows_t, idx):
        b = data.gather(rows_t, idx)
        x = torch.cat([b["obs"], b["act"]], -1)
        y = b["rew"][..., None]
        if use_next:
            y = torch.cat([y, b["next_obs"] - b["obs"]], -1)
        return x, y

    h_max = int(n_hold.max())
    h_idx = torch.stack([h[torch.arange(h_max) % len(h)] for h in hold]).to(dev)  # [T, h]
    hx, hy = xy(torch.arange(T, device=dev), h_idx)
    hx, hy = hx.repeat_interleave(E, 0), hy.repeat_interleave(E, 0)

    best = torch.full((T * E,), float("inf"), device=dev)
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    # early stopping per task, as if each task's ensemble were trained on its own: a task stops
    # (its snapshots freeze) after `patience` epochs in which none of its members improved
    stale = torch.zeros(T, dtype=torch.long, device=dev)
    active = torch.ones(T, dtype=torch.bool, device=dev)
    for epoch in range(cfg.dyn_max_epochs):
        order = torch.argsort(torch.rand(T * E, n_tr, generator=gen), dim=1).to(dev)
        shuffled = torch.gather(boot, 1, order)
        for i in range(0, n_tr, cfg.dyn_batch):
            x, y = xy(task_of, shuffled[:, i:i + cfg.dyn_batch])
            loss = ((model.members(x) - y) ** 2).mean((1, 2)).sum() + model.decay_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            mse = ((model.members(hx) - hy) ** 2).mean((1, 2))
        # > 1 % relative improvement (official), only for tasks still training
        improved = (mse < 0.99 * best) & active.repeat_interleave(E)
        for k, v in model.state_dict().items():  # keep the improved members' weights
            best_state[k][improved] = v[improved]
        best = torch.where(improved, mse, best)
        stale = torch.where(improved.view(T, E).any(1), 0, stale + 1)
        active &= stale < cfg.dyn_patience
        if not active.any():
            break
    model.load_state_dict(best_state)
    model.holdout_mse = best.view(T, E).mean(1).tolist()
    model.epochs = epoch + 1
    return model.requires_grad_(False).eval()


# ---------------------------------------------------------------------------------------------
# TD3+BC losses (Sec. 3.2; the official variant: min(Q1, Q2) and a stochastic actor sample)
# ---------------------------------------------------------------------------------------------
def td3bc_critic_loss(b, z, policy_t, critics, critics_t, cfg: Config):
    with torch.no_grad():
        a2 = policy_t(b["next_obs"], z, deterministic=True)
        noise = (torch.randn_like(a2) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
        a2 = (a2 + noise).clamp(-1.0, 1.0)
        q_t = critics_t(b["next_obs"], a2, z).min(0).values
        y = cfg.reward_scale * b["rew"] + (1 - b["done"]) * cfg.discount * q_t
    q = critics(b["obs"], b["act"], z)                                   # [2, T, B]
    return ((q - y) ** 2).mean(dim=(1, 2)).sum(), q.detach()


def td3bc_actor_loss(b, z, policy, critics, cfg: Config):
    a = policy(b["obs"], z)                                 # reparameterised stochastic sample
    q = critics(b["obs"], a, z).min(0).values
    lam = cfg.bc_alpha / q.abs().mean().detach()
    return -lam * q.mean() + F.mse_loss(a, b["act"])


# ---------------------------------------------------------------------------------------------
# Relabeling (Algorithm 1)
# ---------------------------------------------------------------------------------------------
def ratio_counts(ratio: str, total: int) -> tuple[int, int]:
    """Exact ego / other-task state counts for K1:K2 out of `total` probing pairs."""
    k1, k2 = parse_ratio(ratio)
    n1 = round(total * k1 / (k1 + k2))
    return n1, total - n1


@torch.no_grad()
def relabel(data: TaskData, dyn: Dynamics, tae: TAE, policy: Policy, cfg: Config,
            policy_t: Policy | None = None) -> dict:
    """For every training task i: K1 states from D_i and K2 from the other training tasks'
    datasets (uniform over the other tasks), actions a ~ pi(. | s, z_i) from the up-to-date
    meta-policy, labels (r, s') from task i's model M_i. z_i is the task representation of a
    real context of task i. Returns a context buffer {obs, act, rew, next_obs} [T, K1+K2, .]."""
    T, dev = len(data.task_ids), data.obs.device
    n1, n2 = ratio_counts(cfg.ratio, cfg.relabel_size)
    rows = torch.arange(T, device=dev)
    src = rows[:, None].expand(T, n1)                                    # ego states
    if n2:
        other = (rows[:, None] + torch.randint(1, T, (T, n2), device=dev)) % T  # j != i
        src = torch.cat([src, other], 1)                                 # [T, K1+K2]
    idx = (torch.rand(src.shape, device=dev) * data.n[src]).long()
    probe = data.gather(src, idx)
    obs, act = probe["obs"], probe["act"]
    if cfg.policy_relabel:
        real = data.sample(rows, cfg.relabel_size)
        z = tae.encode(context_of(real, tae.use_next_obs))               # [T, m]
        if cfg.relabel_action == "official":  # target policy's mean, z of the states' own task
            act = policy_t(obs, z[src], deterministic=True)
        else:
            act = policy(obs, z[:, None].expand(-1, obs.shape[1], -1),
                         deterministic=cfg.relabel_action == "mean")
    rew, nxt = dyn.predict(obs, act)
    return {"obs": obs, "act": act, "rew": rew, "next_obs": nxt if nxt is not None
            else probe["next_obs"], "src": src, "n_ego": n1, "n_other": n2}


# ---------------------------------------------------------------------------------------------
# GENTLE: one gradient step (Algorithm 2, lines 5-11)
# ---------------------------------------------------------------------------------------------
class GENTLE:
    algo = "gentle"

    def __init__(self, cfg: Config, fam: envs.Family, device):
        o, a, m, h = fam.obs_dim, fam.act_dim, cfg.latent, cfg.hidden
        self.cfg, self.fam, self.device = cfg, fam, device
        self.use_next_obs = fam.hparams["use_next_obs"]
        self.tae = TAE(o, a, m, h, self.use_next_obs).to(device)
        self.policy = Policy(o, a, m, h).to(device)
        self.policy_t = Policy(o, a, m, h).to(device).requires_grad_(False)
        self.policy_t.load_state_dict(self.policy.state_dict())
        self.critics = Critics(o, a, m, h).to(device)
        self.critics_t = Critics(o, a, m, h).to(device).requires_grad_(False)
        self.critics_t.load_state_dict(self.critics.state_dict())
        self.tae_opt = adam(self.tae.parameters(), cfg.lr)
        self.policy_opt = adam(self.policy.parameters(), cfg.lr)
        self.critic_opt = adam(self.critics.parameters(), cfg.lr)
        self.steps = 0
        # --bf16: the gradient step's forward passes in bfloat16 (weights, optimisers, backward
        # accumulation, relabeling and evaluation stay float32)
        self.autocast = lambda: torch.autocast(torch.device(device).type, torch.bfloat16,
                                               enabled=cfg.bf16)

    # -- encoder interface used by `evaluate` (baselines implement the same two methods) --
    @torch.no_grad()
    def infer_z(self, ctx):  # [T, C, ctx_dim] -> [T, m]
        return self.tae.encode(ctx)

    @torch.no_grad()
    def act(self, obs, z, deterministic=True):  # [T, o], [T, m] -> [T, a]
        return self.policy(obs, z, deterministic)

    def context_loss(self, ctx_batch, rows):
        """The representation objective on one context batch; returns (loss, z)."""
        ctx = context_of(ctx_batch, self.use_next_obs)                     # [T, C, ctx]
        if self.cfg.objective == "recon":
            z = self.tae.encode(ctx)                                       # [T, m]
            return tae_loss(self.tae, ctx_batch, z, self.cfg.recon_weight), z
        # GENTLE-Contrastive: two disjoint halves of each context give two embeddings per task
        h = ctx.shape[1] // 2
        z2 = self.tae.encode(torch.stack([ctx[:, :h], ctx[:, h:2 * h]], 0))  # [2, T, m]
        labels = torch.cat([rows, rows])
        return contrastive_loss(z2.reshape(-1, z2.shape[-1]), labels), z2.mean(0)

    def update(self, rl: dict, ctx_batch: dict, rows) -> dict:
        cfg = self.cfg
        with self.autocast():
            loss_c, z = self.context_loss(ctx_batch, rows)
            # task representation detached into actor and critics: no RL gradient into the encoder
            z_b = z.detach()[:, None].expand(-1, rl["obs"].shape[1], -1)   # [T, B, m]
            q_loss, q = td3bc_critic_loss(rl, z_b, self.policy_t, self.critics, self.critics_t,
                                          cfg)
        # the two losses share no parameters (z is detached): one backward pass for both
        self.tae_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        (loss_c + q_loss).backward()
        self.tae_opt.step()
        self.critic_opt.step()
        info = {"context_loss": loss_c.item(), "critic_loss": q_loss.item(),
                "q": q.mean().item()}
        if self.steps % cfg.policy_freq == 0:
            with self.autocast():
                pi_loss = td3bc_actor_loss(rl, z_b, self.policy, self.critics, cfg)
            self.policy_opt.zero_grad(set_to_none=True)
            pi_loss.backward(inputs=list(self.policy.parameters()))
            self.policy_opt.step()
            collect.soft_update(self.critics_t, self.critics, cfg.tau)
            collect.soft_update(self.policy_t, self.policy, cfg.tau)
            info["actor_loss"] = pi_loss.item()
        self.steps += 1
        return info

    def rl_modules(self):
        """The TD3+BC meta-policy's state (shared with the baselines)."""
        return {"policy": self.policy, "policy_t": self.policy_t, "critics": self.critics,
                "critics_t": self.critics_t, "policy_opt": self.policy_opt,
                "critic_opt": self.critic_opt}

    def modules(self):
        return {"tae": self.tae, "tae_opt": self.tae_opt, **self.rl_modules()}

    def state_dict(self):
        return {**{k: m.state_dict() for k, m in self.modules().items()}, "steps": self.steps}

    def load_state_dict(self, sd):
        for k, m in self.modules().items():
            m.load_state_dict(sd[k])
        self.steps = sd["steps"]


# ---------------------------------------------------------------------------------------------
# Evaluation protocols (shared with baselines.py): given-context and one-shot
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(agent, family: str, task_ids, protocol: str, norm, offline: TaskData | None,
             seed: int, device, episodes: int | None = None) -> np.ndarray:
    """Mean undiscounted return per task [len(task_ids)], all tasks stepped together.

    Per task, `episodes` episodes (official: 600 env steps, i.e. 30 for point_robot and 3 for
    the 200-step families) with a deterministic policy. Before each episode, max_steps context
    transitions are appended to the task's context, which accumulates over its episodes, and z
    is inferred from all of it.
      given-context: the transitions are drawn i.i.d. from the task's offline expert data.
      one-shot:      the meta-policy first collects online_context transitions per task with
                     z = 0 (the prior) and stochastic actions; each episode then appends as many
                     transitions resampled with replacement from those.
    `agent` provides infer_z(ctx [T, C, d]) and act(obs [T, o], z [T, m], deterministic)."""
    fam = envs.get_family(family)
    T, L = len(task_ids), fam.max_steps
    episodes = episodes or max(1, 600 // L)
    nz = normalizer(norm, device)
    use_next = fam.hparams["use_next_obs"]
    rows = torch.arange(T, device=device)
    venv = envs.TaskVecEnv(family, task_ids, seed=seed)
    g = torch.Generator(device=device).manual_seed(seed)
    if protocol == "one_shot":
        pool = collect_online_context(agent, venv, fam.hparams["online_context"], nz, device)
    elif protocol == "given_context":
        if offline is None or offline.task_ids != list(task_ids):
            raise ValueError("given-context evaluation needs the tasks' offline data")
    else:
        raise ValueError(f"unknown protocol {protocol!r}")
    ctx = []
    returns = np.zeros((T, episodes))
    obs, _ = venv.reset()
    for ep in range(episodes):
        if protocol == "given_context":
            idx = (torch.rand(T, L, generator=g, device=device) * offline.n[:, None]).long()
            ctx.append(context_of(offline.gather(rows, idx), use_next))
        else:
            idx = torch.randint(pool.shape[1], (T, L), generator=g, device=device)
            ctx.append(pool[rows[:, None], idx])
        z = agent.infer_z(torch.cat(ctx, 1))                               # [T, m]
        running = np.ones(T, dtype=bool)
        for _ in range(L):
            a = agent.act(nz(obs), z, deterministic=True).cpu().numpy()
            obs, r, term, trunc, _ = venv.step(a)
            returns[running, ep] += r[running]
            running &= ~(term | trunc)
            if not running.any():
                break
        if running.any():
            raise RuntimeError("an episode outlived the time limit")  # cannot happen
        obs = venv.reset()[0] if ep + 1 < episodes else obs  # align all tasks on a new episode
    return returns.mean(1)


def normalizer(norm, device):
    """Raw env observations (numpy [T, o]) -> normalised float32 tensors, with the dataset's
    (mean, std) of the training tasks (official: installed into the env wrapper)."""
    mean, std = (torch.as_tensor(x, device=device) for x in norm)
    return lambda o: (torch.as_tensor(o, dtype=torch.float32, device=device) - mean) / std


def collect_online_context(agent, venv, n: int, nz, device) -> torch.Tensor:
    """n online transitions per task from the meta-policy with z = 0 and stochastic actions,
    restarting episodes on done. -> [T, n, ctx_dim] (s, s' normalised; r raw)."""
    fam = venv.fam
    T = venv.num_envs
    z0 = torch.zeros(T, agent.cfg.latent, device=device)
    obs, _ = venv.reset()
    out = []
    for _ in range(n):
        o = nz(obs)
        a = agent.act(o, z0, deterministic=False)
        obs, r, term, trunc, info = venv.step(a.cpu().numpy())
        parts = [o, a, torch.as_tensor(r, dtype=torch.float32, device=device)[:, None]]
        if fam.hparams["use_next_obs"]:
            parts.append(nz(info["final_obs"]))
        out.append(torch.cat(parts, -1))
    return torch.stack(out, 1)


# ---------------------------------------------------------------------------------------------
# Training loop (Algorithm 2) with outputs, checkpoints and resume
# ---------------------------------------------------------------------------------------------
def run_dir(cfg: Config, algo: str) -> Path:
    return Path(cfg.out_dir) / cfg.env / algo / cfg.tag / f"seed{cfg.seed}"


def load_data(cfg: Config, fam, device):
    """Expert data for the policy (and given-context evaluation), `context_data` for the
    encoder. Collects the datasets first when they are missing."""
    try:
        expert = collect.load_dataset(cfg.env, "expert", cfg.data_dir)
        ctx_ds = expert if cfg.context_data == "expert" else \
            collect.load_dataset(cfg.env, cfg.context_data, cfg.data_dir)
    except collect.DatasetError as e:
        if not str(e).startswith("no dataset file"):
            raise
        print(f"[gentle] {e.args[0].split(';')[0]}: collecting the {cfg.env} datasets first "
              f"(python collect.py --env {cfg.env} --data-dir {cfg.data_dir})")
        c = collect.CollectConfig(env=cfg.env, data_dir=cfg.data_dir, seed=0, device=cfg.device,
                                  steps=QUICK_COLLECT_STEPS if cfg.quick else 0)
        collect.make_datasets(c, collect.train_experts(c))
        return load_data(cfg, fam, device)
    train_ids = fam.train_ids[:cfg.n_train_tasks]
    obs = np.concatenate([expert.task(t)["obs"] for t in train_ids])
    mean, std = obs.mean(0), np.sqrt(obs.var(0) + 1e-8)
    mk = lambda ds, ids: TaskData(ds, ids, mean, std, device, cfg.timeout_terminal)  # noqa
    return {"train": mk(expert, train_ids), "ctx": mk(ctx_ds, train_ids),
            "eval_train": mk(expert, fam.train_ids), "eval_test": mk(expert, fam.test_ids),
            "norm": (mean.astype(np.float32), std.astype(np.float32)), "train_ids": train_ids}


def fingerprint(data: TaskData) -> str:
    """Short hash of a TaskData's contents (normalised transitions of its tasks): cache files
    derived from a dataset carry it in their name, so new datasets never meet stale models."""
    return hashlib.sha1(data.packed.cpu().numpy().tobytes()).hexdigest()[:10]


def get_dynamics(cfg: Config, fam, data: TaskData) -> Dynamics:
    """Dynamics ensembles cached per (family, dataset contents, seed, train tasks, dynamics
    settings) and reused."""
    settings = (cfg.hidden, cfg.ensemble, cfg.dyn_lr, cfg.dyn_batch, cfg.dyn_patience,
                cfg.dyn_max_epochs)
    key = hashlib.sha1(repr(settings).encode()).hexdigest()[:6]
    path = Path(cfg.data_dir) / cfg.env / (f"dynamics_{cfg.context_data}_{fingerprint(data)}_"
                                           f"seed{cfg.seed}_tasks{len(data.task_ids)}_"
                                           f"h{cfg.hidden}_e{cfg.ensemble}_{key}.pt")
    T = len(data.task_ids)
    model = Dynamics(T, cfg.ensemble, fam.obs_dim, fam.act_dim, cfg.hidden,
                     fam.hparams["use_next_obs"]).to(data.obs.device)
    if path.exists():
        model.load_state_dict(torch.load(path, map_location=data.obs.device))
        return model.requires_grad_(False).eval()
    t0 = time.time()
    gen = torch.Generator().manual_seed(cfg.seed)
    model = train_dynamics(data, cfg, fam, gen)
    torch_save(path, model.state_dict())
    print(f"[gentle] dynamics: {T} tasks x {cfg.ensemble} members, {model.epochs} epochs, "
          f"{time.time() - t0:.0f} s, holdout MSE {np.mean(model.holdout_mse):.4g} -> {path}")
    return model


def sample_context(data: TaskData, relabeled: dict | None, rows, cfg: Config) -> dict:
    """Context batch per task: relabel_frac of it from the relabeled buffer, the rest real."""
    n_rel = int(cfg.context * cfg.relabel_frac) if relabeled is not None else 0
    real = data.sample(rows, cfg.context - n_rel)
    if not n_rel:
        return real
    idx = torch.randint(relabeled["obs"].shape[1], (len(rows), n_rel), device=rows.device)
    r = rows[:, None]
    rel = {k: relabeled[k][r, idx] for k in ("obs", "act", "rew", "next_obs")}
    return {k: torch.cat([real[k], rel[k]], 1) for k in rel}


def evaluate_all(agent, cfg, data, seed) -> dict:
    """Both protocols on train and test tasks. Runs on its own RNG stream (seeded), so it
    neither depends on nor disturbs the training stream."""
    out = {}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for split, key in (("train", "eval_train"), ("test", "eval_test")):
            d = data[key]
            for protocol in ("given_context", "one_shot"):
                r = evaluate(agent, cfg.env, d.task_ids, protocol, data["norm"], d, seed,
                             agent.device)
                out[f"{protocol}_{split}"] = float(r.mean())
                out[f"{protocol}_{split}_tasks"] = r.tolist()
    return out


def meta_batch_rows(cfg: Config, T: int, device) -> torch.Tensor:
    """The training tasks of one meta-batch: drawn without replacement (cheetah_dir: its
    meta_batch of 4 drawn with replacement from its 2 tasks, as official)."""
    mb = cfg.meta_batch if cfg.env == "cheetah_dir" else min(cfg.meta_batch, T)
    return torch.randint(T, (mb,), device=device) if mb > T else \
        torch.randperm(T, device=device)[:mb]


RESUME_FREE = ("threads", "bench")  # settings a run may be resumed with changed
HEADLINE = ("given_context_train", "given_context_test", "one_shot_train", "one_shot_test")


def train(cfg: Config, agent_cls=None, _interrupt_at: int | None = None) -> dict:
    """Algorithm 2. Returns final.json's content. Resumes from <run>/ckpt.pt when present."""
    cfg = resolve(cfg)
    agent_cls = agent_cls or GENTLE
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    fam = envs.get_family(cfg.env)
    device = torch.device(cfg.device)
    out = run_dir(cfg, agent_cls.algo)
    out.mkdir(parents=True, exist_ok=True)
    set_seed(cfg.seed)
    data = load_data(cfg, fam, device)
    with torch.random.fork_rng(devices=[]):  # cached or not, the training stream is the same
        torch.manual_seed(cfg.seed)
        dyn = get_dynamics(cfg, fam, data["ctx"]) if cfg.relabel else None
    agent = agent_cls(cfg, fam, device)
    ckpt_path, it, t_train, t_eval, res = out / "ckpt.pt", 0, 0.0, 0.0, None
    # baselines: fit what the encoder needs before training (CORRO's negative-sample generator,
    # a pretrained encoder); on resume the checkpoint holds it
    if hasattr(agent, "prepare") and not ckpt_path.exists():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed + 300)
            agent.prepare(data)
    resolved = dataclasses.asdict(cfg)
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location=device, weights_only=False)
        default = {f.name: f.default for f in dataclasses.fields(cfg)}  # for fields added
        differ = sorted(k for k in resolved if k not in RESUME_FREE     # after the checkpoint
                        and ck["config"].get(k, default[k]) != resolved[k])
        if differ:
            raise ValueError(f"{ckpt_path} was written with another configuration ("
                             f"{', '.join(differ)} differ); use another --tag or --out-dir, or "
                             f"delete {out}")
        agent.load_state_dict(ck["agent"])
        it, t_train, t_eval = ck["iteration"], ck["train_s"], ck["eval_s"]
        torch.set_rng_state(ck["torch_rng"])
        _truncate_csv(out / "metrics.csv", it)  # rows written after the checkpoint are redone
        print(f"[{agent.algo}] resuming {out} from iteration {it}")
    else:
        save_json(out / "config.json", resolved)
        if (out / "metrics.csv").exists():
            (out / "metrics.csv").unlink()
    T = len(data["train_ids"])
    bar = tqdm(total=cfg.iterations, initial=it, desc=f"{agent.algo} {cfg.env}", unit="it",
               file=sys.stdout, dynamic_ncols=True, mininterval=2.0)
    while it < cfg.iterations:
        t0 = time.time()
        relabeled = relabel(data["ctx"], dyn, agent.tae, agent.policy, cfg, agent.policy_t) \
            if cfg.relabel and hasattr(agent, "tae") else None
        for _ in range(cfg.steps_per_iter):
            if _interrupt_at is not None and agent.steps == _interrupt_at:
                raise KeyboardInterrupt(f"simulated kill at step {agent.steps}")
            rows = meta_batch_rows(cfg, T, device)
            rl = data["train"].sample(rows, cfg.batch)
            ctx = sample_context(data["ctx"], relabeled, rows, cfg)
            info = agent.update(rl, ctx, rows)
        it += 1
        t_train += time.time() - t0
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            t0 = time.time()
            res = evaluate_all(agent, cfg, data, cfg.seed + 100)
            t_eval += time.time() - t0
            row = {"iteration": it, "grad_steps": agent.steps,
                   **{k: res[k] for k in HEADLINE}, **info,
                   "train_s": round(t_train, 1), "eval_s": round(t_eval, 1)}
            _append_csv(out / "metrics.csv", row)
            bar.set_postfix(gc_test=f"{res['given_context_test']:.2f}",
                            os_test=f"{res['one_shot_test']:.2f}")
            torch_save(ckpt_path, {"config": resolved, "agent": agent.state_dict(),
                                   "iteration": it, "torch_rng": torch.get_rng_state(),
                                   "train_s": t_train, "eval_s": t_eval})
        bar.update(1)
    bar.close()
    if res is None:  # resumed after the last iteration: evaluate the final agent
        res = evaluate_all(agent, cfg, data, cfg.seed + 100)
    final = {**{k: res[k] for k in HEADLINE}, "per_task": {k: res[k + "_tasks"] for k in HEADLINE},
             "iteration": it, "grad_steps": agent.steps, "env": cfg.env, "algo": agent.algo,
             "seed": cfg.seed, "tag": cfg.tag,
             # which datasets the run saw: seeds trained on re-collected data can be told apart
             "data": {"train": fingerprint(data["train"]), "context": fingerprint(data["ctx"])}}
    if not (out / "z_test.npz").exists():
        save_representations(agent, cfg, data, out / "z_test.npz")
    save_json(out / "final.json", final)
    return final


def _truncate_csv(path: Path, iteration: int):
    if path.exists():
        rows = list(csv.DictReader(open(path)))
        keep = [r for r in rows if int(r["iteration"]) <= iteration]
        if len(keep) != len(rows):
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(keep)


def _append_csv(path: Path, row: dict):
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


@torch.no_grad()
def save_representations(agent, cfg, data, path: Path, n: int = 400):
    """Sec. 5.3: per test task, n task representations from online context (collected by the
    meta-policy with z = 0, then resampled with replacement, online_context transitions each)."""
    fam = agent.fam
    d = data["eval_test"]
    nz = normalizer(data["norm"], agent.device)
    venv = envs.TaskVecEnv(cfg.env, d.task_ids, seed=cfg.seed + 200)
    k = fam.hparams["online_context"]
    T = len(d.task_ids)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed + 200)
        pool = collect_online_context(agent, venv, k, nz, agent.device)        # [T, k, d]
        idx = torch.randint(k, (T, n, k), device=agent.device)
    rows = torch.arange(T, device=agent.device)[:, None, None]
    z = agent.infer_z(pool[rows, idx].reshape(T * n, k, -1)).view(T, n, -1)
    atomic_write(path, lambda p: np.savez(open(p, "wb"), z=z.cpu().numpy(),
                                          task=np.repeat(d.task_ids, n)))


def synthetic_data(family: str, n_per_task: int = 2000, seed: int = 0) -> collect.Dataset:
    """Random transitions in dataset format (for benchmarks and tests without collection)."""
    fam = envs.get_family(family)
    rng = np.random.default_rng(seed)
    n = n_per_task * fam.n_tasks
    arrays = {"obs": rng.normal(size=(n, fam.obs_dim)).astype(np.float32),
              "act": rng.uniform(-1, 1, (n, fam.act_dim)).astype(np.float32),
              "rew": rng.normal(size=n).astype(np.float32),
              "next_obs": rng.normal(size=(n, fam.obs_dim)).astype(np.float32),
              "terminated": np.zeros(n, bool), "truncated": np.zeros(n, bool),
              "task": np.repeat(np.arange(fam.n_tasks), n_per_task),
              "episode": np.tile(np.arange(n_per_task) // fam.max_steps, fam.n_tasks)}
    return collect.Dataset(family, "expert", arrays, {})


def steps_per_second(step, seconds: float) -> float:
    """Calls of step() per second over `seconds`, after 5 warm-up calls."""
    for _ in range(5):
        step()
    t0, k = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        step()
        k += 1
    return k / (time.perf_counter() - t0)


def bench(family: str, seconds: float = 10.0, device="cpu", bf16: bool = False) -> float:
    """Gradient steps/s of Algorithm 2's inner step (TAE + TD3+BC, relabeled context) at the
    official sizes: meta-batch 10 x 256, the family's network width."""
    cfg = resolve(Config(env=family, device=device, bf16=bf16))
    fam = envs.get_family(family)
    dev = torch.device(device)
    ds = synthetic_data(family)
    m = np.zeros(fam.obs_dim, np.float32)
    data = TaskData(ds, fam.train_ids, m, m + 1, dev, True)
    agent = GENTLE(cfg, fam, dev)
    dyn = Dynamics(len(fam.train_ids), cfg.ensemble, fam.obs_dim, fam.act_dim, cfg.hidden,
                   fam.hparams["use_next_obs"]).to(dev).eval()
    rel = relabel(data, dyn, agent.tae, agent.policy, cfg)
    T = len(fam.train_ids)

    def step():
        rows = meta_batch_rows(cfg, T, dev)
        agent.update(data.sample(rows, cfg.batch), sample_context(data, rel, rows, cfg), rows)

    rate = steps_per_second(step, seconds)
    print(f"{family}: {rate:.1f} gradient steps/s (meta-batch {min(cfg.meta_batch, T)} x "
          f"{cfg.batch}, nets 3x{cfg.hidden}, {torch.get_num_threads()} threads, {device}"
          f"{', bf16' if bf16 else ''})")
    return rate


def main(cfg: Config, train_fn=None, bench_fn=None):
    """CLI body shared with baselines.py: --bench at both official sizes, else train."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if cfg.bench:
        for family in ("point_robot", "cheetah_vel"):
            (bench_fn or bench)(family, device=cfg.device, bf16=cfg.bf16)
        return
    final = (train_fn or train)(cfg)
    print(f"[{final['algo']}] {cfg.env}: " + ", ".join(f"{k} {final[k]:.2f}" for k in HEADLINE))


if __name__ == "__main__":
    main(parse_config(Config, description="GENTLE meta-training (Algorithm 2).",
                      checks=resolve))
