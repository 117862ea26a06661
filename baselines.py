"""FOCAL, CORRO and BOReL as task-representation learners on GENTLE's TD3+BC backbone.

The GENTLE paper (Sec. 5, "Baselines") re-implements its three baselines on TD3+BC so that the
comparison is about the task representation alone. This file does exactly that: each method is
a `gentle.Encoder` (infer, loss, prepare) put under gentle.py's `Agent` (the TD3+BC backbone and
its update), and data loading, the meta-batch, Algorithm 2's loop without relabeling, both
evaluation protocols, outputs, checkpoints and resume are gentle.py's, imported. Read next to
`shared/reference/baselines.md` (cited as "spec §n").

    method                                   here                               spec
    FOCAL  (Li, Yang, Luo, ICLR 2021)        `focal_loss`, `FOCAL`              §1, §4
           distance-metric loss on task embeddings, inverse-power repulsion
    CORRO  (Yuan, Lu, ICML 2022)             `CVAE`, `fit_cvae`,                §2, §4
           InfoNCE over single transitions,  `corro_negatives`, `infonce`,
           negatives sharing the anchor's    `CORRO`
           (s, a) from a generative model
    BOReL  (Dorfman, Shenfeld, Tamar,        `BeliefEncoder`, `BeliefDecoder`,  §3, §4
           NeurIPS 2021), without oracle     `gauss_kl`, `borel_elbo`, `BOReL`
           reward relabelling: VariBAD-style
           VAE, GRU over the context

Shared by all three (spec §4): GENTLE's TD3+BC settings, latent size (5; 10 for hopper and
walker), 256-transition real contexts (no relabeling: `relabels` is False), z detached into
actor and critics, the encoder stepped only by its own loss (Adam, lr 3e-4) once per TD3+BC step.
Every choice the spec leaves open is listed, with its reason, in docs/paper_code.md; the code
comments name them where they are made.

Run: `python baselines.py --algo focal|corro|borel --env point_robot [--quick]`, with every flag
of gentle.py; outputs go to runs/<env>/<algo>/<tag>/seed<k>/ exactly as gentle.py's.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

import bookkeeping as bk
import envs
import gentle
from gentle import context_of, mlp


# ---------------------------------------------------------------------------------------------
# Config: gentle.py's shared settings plus the baselines' own (official values, spec §1.2-§3.1)
# ---------------------------------------------------------------------------------------------
@dataclass
class Method:
    """Method and encoder schedule."""
    algo: str = ""
    """focal, corro or borel (required)"""
    encoder_pretrain: int = 0
    """steps of the encoder alone, then frozen (official CORRO, BOReL; 0: trained alongside RL)"""


@dataclass
class FOCALSettings:
    """FOCAL (FOCAL-ICLR sac.py::z_loss)."""
    focal_weight: float = 10.0
    """z_loss_weight"""


@dataclass
class CORROSettings:
    """CORRO (train_contrastive.py, models/generative.py, relabel_model_config/*)."""
    corro_negatives: str = "generative"
    """generative (a CVAE) or reward_randomize (r + N(0, std^2))"""
    corro_anchors: int = 64
    """anchors per step (contrastive_batch_size)"""
    corro_negs: int = 16
    """negatives per anchor (n_negative_per_positive)"""
    corro_temperature: float = 0.1
    """InfoNCE temperature"""
    corro_hidden: Annotated[int, gentle.family_default("transition encoder width, 2 layers",
                                                       "corro_hidden")] = 0
    corro_reward_std: float = 0.5
    """reward_randomize: r~ = r + N(0, std^2)"""
    cvae_hidden: Annotated[int, gentle.family_default("CVAE width, one hidden layer",
                                                      "cvae_hidden")] = 0
    cvae_latent: Annotated[int, gentle.family_default("CVAE latent size", "cvae_latent")] = 0
    cvae_beta: float = 0.2
    """CVAE KL weight"""
    cvae_epochs: int = 100
    """CVAE epochs (--quick: 20)"""
    cvae_batch: int = 128
    """CVAE batch"""


@dataclass
class BOReLSettings:
    """BOReL (models/encoder.py, models/decoder.py, vae_config/*)."""
    borel_gru: int = 128
    """GRU hidden size"""
    borel_decoder_hidden: int = 32
    """decoders' width, 2 hidden layers"""
    borel_kl_weight: float = 0.05
    """KL weight of the ELBO"""
    borel_elbo_terms: int = 16
    """posteriors q_t decoded per context (0: all C+1, official)"""


@dataclass
class BaselineConfig(gentle.Shared):
    """gentle.py's shared settings (data, schedule, networks, TD3+BC, evaluation) plus the
    method's. The baselines learn from real context only: no relabeling settings."""
    method: Method = field(default_factory=Method)
    focal: FOCALSettings = field(default_factory=FOCALSettings)
    corro: CORROSettings = field(default_factory=CORROSettings)
    borel: BOReLSettings = field(default_factory=BOReLSettings)


QUICK = {**gentle.SHARED_QUICK, "cvae_epochs": 20}  # --quick (gentle.py's preset, smaller CVAE)


def make_config(**values) -> BaselineConfig:
    """A config from flat field values, e.g. make_config(algo="focal", iterations=10)."""
    return gentle.make_config(BaselineConfig, **values)


def resolve(cfg: BaselineConfig) -> BaselineConfig:
    """gentle.resolve_shared (family defaults, --quick, checks) plus the baselines' defaults
    (envs.FamilyDefaults) and checks. Idempotent."""
    algo = cfg.method.algo
    if algo not in AGENTS:
        raise ValueError(f"--algo {algo!r}: choose one of {', '.join(AGENTS)}" if algo
                         else f"--algo is required: choose one of {', '.join(AGENTS)}")
    c = gentle.resolve_shared(cfg, QUICK)
    d = envs.get_family(c.run.env).defaults
    k = c.corro
    c = bk.replace(c, corro_hidden=k.corro_hidden or d.corro_hidden,
                   cvae_hidden=k.cvae_hidden or d.cvae_hidden,
                   cvae_latent=k.cvae_latent or d.cvae_latent)
    if c.corro.corro_negatives not in ("generative", "reward_randomize"):
        raise ValueError(f"--corro-negatives {c.corro.corro_negatives!r}: choose generative or "
                         f"reward_randomize")
    if algo == "corro" and c.corro.corro_negatives == "reward_randomize" and d.use_next_obs:
        raise ValueError(f"--corro-negatives reward_randomize: {c.run.env} tasks differ in "
                         f"dynamics, not in reward, and these negatives keep s'; use generative")
    bk.check_ranges(c, positive=("focal_weight", "corro_anchors", "corro_negs",
                                 "corro_temperature", "corro_reward_std", "cvae_epochs",
                                 "cvae_batch", "borel_gru", "borel_decoder_hidden"),
                    nonneg=("cvae_beta", "borel_kl_weight", "borel_elbo_terms",
                            "encoder_pretrain"))
    if c.schedule.context < 2:
        raise ValueError(f"--context {c.schedule.context}: the baselines need at least 2 "
                         f"transitions (FOCAL: two halves; CORRO: anchor and positive)")
    return c


# ---------------------------------------------------------------------------------------------
# Shared: the baselines' side of gentle.Encoder, and small pieces
# ---------------------------------------------------------------------------------------------
class BaselineEncoder(gentle.Encoder):
    """gentle.Encoder for a baseline: `objective(ctx_batch, rows) -> (loss, z, logs)` is the
    method's loss; `loss` is that objective, or nothing once the encoder is pretrained and
    frozen (--encoder-pretrain); `prepare` runs the pretraining. No relabeling."""

    def __init__(self, cfg: BaselineConfig, fam: envs.Family):
        super().__init__()
        self.cfg, self.use_next_obs = cfg, fam.defaults.use_next_obs
        self.ctx_dim = fam.obs_dim * (2 if self.use_next_obs else 1) + fam.act_dim + 1

    def objective(self, ctx_batch, rows):
        raise NotImplementedError

    def loss(self, ctx_batch, rows):
        if self.cfg.method.encoder_pretrain:
            z = self.infer(context_of(ctx_batch, self.use_next_obs))
            return z.new_zeros(()), z, {}
        return self.objective(ctx_batch, rows)

    def prepare(self, data: dict, opt):
        """--encoder-pretrain N: N steps of the encoder alone on real context batches (same
        meta-batch and context size as training), then frozen (official CORRO and BOReL)."""
        cfg, d = self.cfg, data["ctx"]
        n, T, dev = cfg.method.encoder_pretrain, len(d.task_ids), d.packed.device
        autocast = lambda: torch.autocast(dev.type, torch.bfloat16,  # noqa: E731
                                          enabled=cfg.run.bf16)
        for _ in tqdm(range(n), desc=f"{cfg.method.algo} encoder", unit="step",
                      file=sys.stdout, dynamic_ncols=True, mininterval=2.0, disable=not n):
            rows = gentle.meta_batch_rows(cfg.schedule.meta_batch, T, dev)
            with autocast():
                loss = self.objective(d.sample(rows, cfg.schedule.context), rows)[0]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if n:
            print(f"[{cfg.method.algo}] encoder pretrained for {n} steps "
                  f"(final loss {loss.item():.4g}), then frozen")


class PooledEncoder(BaselineEncoder):
    """Per-transition MLP, then tanh (FOCAL) or L2 normalisation (CORRO), mean-pooled over the
    context: ctx [..., C, d] -> z [..., m]."""

    def __init__(self, cfg, fam, hidden, layers, out: str):
        super().__init__(cfg, fam)
        self.net, self.out = mlp(self.ctx_dim, hidden, cfg.nets.latent, layers), out

    def embed(self, x):                                     # [..., d] -> [..., m]
        e = self.net(x)
        return torch.tanh(e) if self.out == "tanh" else F.normalize(e, dim=-1)

    def forward(self, ctx):                                 # [..., C, d] -> [..., m]
        return self.embed(ctx).mean(dim=-2)

    @torch.no_grad()
    def infer(self, ctx):
        return self(ctx)


def gauss_kl(mu_q, logvar_q, mu_p, logvar_p):
    """KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)) per dimension (broadcasting)."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp()
                  - 1.0)


# ---------------------------------------------------------------------------------------------
# FOCAL (spec §1): distance-metric learning on mean-pooled task embeddings
# ---------------------------------------------------------------------------------------------
def focal_pairs(labels):
    """All unordered pairs i < j of K embeddings: (i, j, same-task mask), each [K(K-1)/2]."""
    i, j = torch.triu_indices(len(labels), len(labels), 1, device=labels.device)
    return i, j, labels[i] == labels[j]


def focal_loss(z, labels, weight: float = 10.0):
    """FOCAL's loss in its official-code form (FOCAL-ICLR sac.py::z_loss; spec §1.1 item 3) on
    task embeddings z [K, m] with task labels [K]. With D = mean over dims of (z_i - z_j)^2:
      same task:      sqrt(D + 1e-3)        (attraction, an RMS distance)
      different task: 1 / (D + 0.1)         (inverse-power repulsion, n = 2)
    each averaged over its own pairs, summed, x weight. (The paper's form, squared attraction,
    is gentle.py's `contrastive_loss`: `gentle.py --objective contrastive --no-relabel`.)"""
    i, j, same = focal_pairs(labels)
    d = ((z[i] - z[j]) ** 2).mean(-1)                                     # [P]
    same = same.float()
    pos = (same * torch.sqrt(d + 1e-3)).sum() / (same.sum() + 1e-3)
    neg = ((1 - same) / (d + 0.1)).sum() / ((1 - same).sum() + 1e-3)
    return weight * (pos + neg)


class FOCAL(PooledEncoder):
    """Encoder: GENTLE's TAE encoder (3 x hidden MLP, tanh, mean over the context; FOCAL's is
    3 x 200 with tanh). Positive pairs (spec §4, fix (b)): the harness draws each training task
    once per meta-batch, so each task's context batch is split into two disjoint halves, giving
    two embeddings per task: T positive pairs and 4 * C(T, 2) negative pairs per step. The
    policy's z is the mean of the two, i.e. the encoding of the whole context batch."""

    def __init__(self, cfg, fam):
        super().__init__(cfg, fam, cfg.nets.hidden, 3, "tanh")

    def objective(self, ctx_batch, rows):
        ctx = context_of(ctx_batch, self.use_next_obs)                    # [T, C, d]
        h = ctx.shape[1] // 2
        z2 = self(torch.stack([ctx[:, :h], ctx[:, h:2 * h]]))             # [2, T, m]
        loss = focal_loss(z2.flatten(0, 1), torch.cat([rows, rows]), self.cfg.focal.focal_weight)
        return loss, z2.mean(0), {}


# ---------------------------------------------------------------------------------------------
# CORRO (spec §2): InfoNCE over single transitions, negatives that share the anchor's (s, a)
# ---------------------------------------------------------------------------------------------
def outcome(b: dict, use_next_obs: bool):
    """What a transition says about the task given (s, a): y = r, or [r, s' - s] [..., 1(+o)]."""
    y = b["rew"][..., None]
    return torch.cat([y, b["next_obs"] - b["obs"]], -1) if use_next_obs else y


class CVAE(nn.Module):
    """CORRO's negative-sample generator p(y | s, a), pooled over the training tasks (so that
    z ~ N(0, I) samples the task-marginal p(r, s' | s, a)). Encoder [s, a, y] -> (mu, logvar),
    decoder [s, a, u] -> y, one hidden layer each (models/generative.py)."""

    def __init__(self, obs_dim, act_dim, y_dim, hidden, latent):
        super().__init__()
        self.latent = latent
        self.enc = mlp(obs_dim + act_dim + y_dim, hidden, 2 * latent, layers=1)
        self.dec = mlp(obs_dim + act_dim + latent, hidden, y_dim, layers=1)

    def loss(self, x, y, beta: float):
        """x = [s, a] [.., o+a], y [.., y]: MSE(r) (+ MSE(s' - s)) + beta * KL(q(u|x,y) || N(0,I)),
        each mean over the batch (the KL summed over u's dimensions)."""
        mu, logvar = self.enc(torch.cat([x, y], -1)).chunk(2, -1)
        u = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
        err = ((self.dec(torch.cat([x, u], -1)) - y) ** 2).reshape(-1, y.shape[-1]).mean(0)
        recon = err[0] + (err[1:].mean() if len(err) > 1 else 0.0)
        kl = gauss_kl(mu, logvar, torch.zeros_like(mu), torch.zeros_like(mu)).sum(-1).mean()
        return recon + beta * kl

    @torch.no_grad()
    def sample(self, x, k: int):                            # [N, o+a] -> [N, k, y], u ~ N(0, I)
        u = torch.randn(*x.shape[:-1], k, self.latent, device=x.device)
        return self.dec(torch.cat([x[..., None, :].expand(*u.shape[:-1], -1), u], -1))


def fit_cvae(data: gentle.TaskData, use_next_obs: bool, cfg: CORROSettings, lr: float) -> CVAE:
    """Fit on every transition of the training tasks' encoder data (and nothing else: the
    official script also read the test tasks, spec §2.5). Adam, `cvae_epochs` shuffled passes."""
    dev = data.packed.device
    valid = torch.arange(data.N, device=dev)[None] < data.n[:, None]      # [T, N_max]
    b = data.split(data.packed[valid])                                    # [M, .] each
    x, y = torch.cat([b["obs"], b["act"]], -1), outcome(b, use_next_obs)
    model = CVAE(data.obs.shape[-1], data.act.shape[-1], y.shape[-1], cfg.cvae_hidden,
                 cfg.cvae_latent).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(cfg.cvae_epochs):
        perm = torch.randperm(len(x), device=dev)
        for i in range(0, len(x), cfg.cvae_batch):
            idx = perm[i:i + cfg.cvae_batch]
            loss = model.loss(x[idx], y[idx], cfg.cvae_beta)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    with torch.no_grad():
        model.final_loss = model.loss(x, y, cfg.cvae_beta).item()
    return model.requires_grad_(False).eval()


@torch.no_grad()
def corro_negatives(anchor: dict, k: int, mode: str, use_next_obs: bool, cvae: CVAE | None = None,
                    reward_std: float = 0.5) -> dict:
    """k negatives per anchor transition (anchor: dict of [N, .]) that keep the anchor's (s, a)
    and relabel its outcome (spec §2.1 `create_negatives`) -> dict of [N, k, .]:
      generative:       (r~, s~') from the CVAE decoder with u ~ N(0, I);
      reward_randomize: r~ = r + N(0, reward_std^2), s~' = s'."""
    N = anchor["rew"].shape[0]
    obs = anchor["obs"][:, None].expand(N, k, -1)
    act = anchor["act"][:, None].expand(N, k, -1)
    nxt = anchor["next_obs"][:, None].expand(N, k, -1)
    if mode == "generative":
        y = cvae.sample(torch.cat([anchor["obs"], anchor["act"]], -1), k)  # [N, k, y]
        rew = y[..., 0]
        if use_next_obs:
            nxt = obs + y[..., 1:]
    elif mode == "reward_randomize":
        rew = anchor["rew"][:, None] + reward_std * torch.randn(N, k, device=obs.device)
    else:
        raise ValueError(f"unknown CORRO negative generator {mode!r}")
    return {"obs": obs, "act": act, "rew": rew, "next_obs": nxt}


@torch.no_grad()
def negative_gap(cvae: CVAE, data: gentle.TaskData, n: int = 500, k: int = 16) -> dict:
    """How far the generative negatives' rewards r~ fall from the anchor's own reward r, over
    n anchors per training task: mean |r~ - r| and the std of the k draws at one (s, a). A
    generator that has learned p(r | s, a) of a single task (expert data reveal the task
    through (s, a)) gives negatives that are near-copies of the positive (docs/baselines.md,
    CORRO)."""
    rows = torch.arange(len(data.task_ids), device=data.packed.device)
    b = data.gather(rows, data.index(rows, n))                              # [T, n, .]
    r_neg = cvae.sample(torch.cat([b["obs"], b["act"]], -1), k)[..., 0]    # [T, n, k]
    return {"mean_abs_gap": (r_neg - b["rew"][..., None]).abs().mean().item(),
            "std_at_sa": r_neg.std(-1).mean().item()}


def infonce(q, key, neg, temperature: float):
    """InfoNCE with one positive and K negatives per anchor, cosine scores (the embeddings are
    unit vectors): q, key [N, m], neg [N, K, m] -> mean cross-entropy with the positive first."""
    logits = torch.cat([(q * key).sum(-1, keepdim=True),                  # [N, 1]
                        torch.einsum("nm,nkm->nk", q, neg)], 1) / temperature  # [N, 1+K]
    return F.cross_entropy(logits, torch.zeros(len(q), dtype=torch.long, device=q.device))


class CORRO(PooledEncoder):
    """Transition encoder E1 (s, a, r[, s']) -> unit vector in R^m: MLP 2 x corro_hidden.
    Per step: `corro_anchors` anchors (a task of the meta-batch, then a transition of its context
    batch, both uniform), the positive another transition of the same context batch, and
    `corro_negs` negatives per anchor from `corro_negatives`; loss `infonce`. Task embedding:
    the mean of the unit transition embeddings (spec §4 CORRO option (b))."""

    def __init__(self, cfg, fam):
        super().__init__(cfg, fam, cfg.corro.corro_hidden, 2, "l2")
        k = cfg.corro
        self.cvae = None  # fitted (or loaded) by `prepare`; part of the state, frozen
        if k.corro_negatives == "generative":
            y_dim = 1 + (fam.obs_dim if self.use_next_obs else 0)
            self.cvae = CVAE(fam.obs_dim, fam.act_dim, y_dim, k.cvae_hidden,
                             k.cvae_latent).requires_grad_(False).eval()

    def cvae_path(self, data: gentle.TaskData) -> Path:
        c, k = self.cfg, self.cfg.corro
        return Path(c.run.data_dir) / c.run.env / (
            f"corro_cvae_{c.data.context_data}_{bk.fingerprint(data.packed)}_seed{c.run.seed}_"
            f"tasks{len(data.task_ids)}_h{k.cvae_hidden}_"
            f"z{k.cvae_latent}_beta{k.cvae_beta:g}_ep{k.cvae_epochs}_bs{k.cvae_batch}_"
            f"lr{c.nets.lr:g}.pt")

    def prepare(self, data: dict, opt, cache: bool = True):
        """Fit the CVAE on the training tasks' encoder data, cached under data_dir (like the
        dynamics models); it is also part of state_dict, so a checkpoint is self-contained.
        Then the encoder pretraining, if any."""
        if self.cvae is None:
            return super().prepare(data, opt)
        k, dev = self.cfg.corro, data["ctx"].packed.device
        path = self.cvae_path(data["ctx"])
        if cache and path.exists():
            self.cvae.load_state_dict(torch.load(path, map_location=dev))
        else:
            t0 = time.time()
            model = fit_cvae(data["ctx"], self.use_next_obs, k, self.cfg.nets.lr)
            self.cvae.load_state_dict(model.state_dict())
            if cache:
                bk.torch_save(path, model.state_dict())
            print(f"[corro] CVAE: {k.cvae_epochs} epochs, {time.time() - t0:.0f} s, "
                  f"final loss {model.final_loss:.4g}" + (f" -> {path}" if cache else ""))
        gap = negative_gap(self.cvae, data["ctx"])
        print(f"[corro] CVAE negatives: mean |r~ - r| {gap['mean_abs_gap']:.3f}, std at a fixed "
              f"(s, a) {gap['std_at_sa']:.3f} (reward_randomize: "
              f"{k.corro_reward_std * math.sqrt(2 / math.pi):.3f}, "
              f"{k.corro_reward_std:.3f})")
        super().prepare(data, opt)

    def objective(self, ctx_batch, rows):
        k = self.cfg.corro
        emb = self.embed(context_of(ctx_batch, self.use_next_obs))         # [T, C, m] unit
        T, C = emb.shape[:2]
        dev, n = emb.device, k.corro_anchors
        task = torch.randint(T, (n,), device=dev)                          # [n]
        i = torch.randint(C, (n,), device=dev)
        j = (i + torch.randint(1, C, (n,), device=dev)) % C                # positive: j != i
        anchor = {key: ctx_batch[key][task, i] for key in ("obs", "act", "rew", "next_obs")}
        neg = corro_negatives(anchor, k.corro_negs, k.corro_negatives, self.use_next_obs,
                              self.cvae, k.corro_reward_std)               # [n, K, .]
        e_neg = self.embed(context_of(neg, self.use_next_obs))             # [n, K, m]
        loss = infonce(emb[task, i], emb[task, j], e_neg, k.corro_temperature)
        return loss, emb.mean(1), {}


# ---------------------------------------------------------------------------------------------
# BOReL (spec §3): VariBAD-style VAE, GRU over the context, reward (and s') decoders
# ---------------------------------------------------------------------------------------------
class Features(nn.Module):
    """ReLU(Linear) feature extractor per input part, concatenated (BOReL's embeddings)."""

    def __init__(self, dims, widths):
        super().__init__()
        self.fcs = nn.ModuleList(nn.Linear(d, w) for d, w in zip(dims, widths))
        self.out_dim = sum(widths)

    def forward(self, parts):
        return torch.cat([F.relu(fc(x)) for fc, x in zip(self.fcs, parts)], -1)


def split_ctx(ctx, obs_dim, act_dim, use_next_obs):
    """ctx [..., d] -> [s, a, r (, s')] (the layout of gentle.context_of)."""
    o, a = obs_dim, act_dim
    parts = [ctx[..., :o], ctx[..., o:o + a], ctx[..., o + a:o + a + 1]]
    return parts + [ctx[..., o + a + 1:]] if use_next_obs else parts


class BeliefEncoder(nn.Module):
    """q(m | c_1..c_t) for every prefix of a context sequence: features s -> 32, a -> 16,
    r -> 16 (s' -> 32 where dynamics vary), a 1-layer GRU (orthogonal weights, zero biases),
    a linear head -> (mu_t, logvar_t). t = 0 is the head on the zero hidden state (the prior).
    BOReL encodes (a_t, r_t, s_{t+1}) of a trajectory; GENTLE's contexts are unordered single
    transitions, so each step gets its own (s, a, r[, s'])."""

    def __init__(self, obs_dim, act_dim, latent, gru_hidden, use_next_obs):
        super().__init__()
        self.dims = (obs_dim, act_dim, use_next_obs)
        self.feat = Features([obs_dim, act_dim, 1] + ([obs_dim] if use_next_obs else []),
                             [32, 16, 16] + ([32] if use_next_obs else []))
        self.gru = nn.GRU(self.feat.out_dim, gru_hidden, batch_first=True)
        for name, p in self.gru.named_parameters():
            if "weight" in name:
                nn.init.orthogonal_(p)
            else:
                nn.init.zeros_(p)
        self.head = nn.Linear(gru_hidden, 2 * latent)

    def forward(self, ctx):                     # [B, C, d] -> mu, logvar [B, C+1, m]
        h, _ = self.gru(self.feat(split_ctx(ctx, *self.dims)))             # [B, C, H]
        h = torch.cat([h.new_zeros(h.shape[0], 1, h.shape[2]), h], 1)      # [B, C+1, H]
        return self.head(h).chunk(2, -1)


class BeliefDecoder(nn.Module):
    """Reward decoder [z, phi(s) 32, phi(a) 16, phi(s') 32] -> r (BOReL's, MLP 2 x hidden) and,
    where dynamics vary, a state decoder [z, phi(s), phi(a)] -> s' = s + delta. Each decoder has
    its own feature extractors."""

    def __init__(self, obs_dim, act_dim, latent, hidden, use_next_obs):
        super().__init__()
        self.use_next_obs = use_next_obs
        self.rew_feat = Features([obs_dim, act_dim, obs_dim], [32, 16, 32])
        self.rew = mlp(self.rew_feat.out_dim + latent, hidden, 1, layers=2)
        if use_next_obs:
            self.state_feat = Features([obs_dim, act_dim], [32, 16])
            self.state = mlp(self.state_feat.out_dim + latent, hidden, obs_dim, layers=2)

    def errors(self, b: dict, z):
        """Summed squared errors over all C transitions b (dict of [T, C, .]) for each of k
        latent samples z [T, k, m] -> reward [T, k], state [T, k] (zeros without s')."""
        f_r = self.rew_feat([b["obs"], b["act"], b["next_obs"]])[:, None]  # [T, 1, C, F]
        r_hat = pairwise_mlp(self.rew, f_r, z[:, :, None])[..., 0]         # [T, k, C]
        rew_err = ((r_hat - b["rew"][:, None]) ** 2).sum(-1)               # [T, k]
        if not self.use_next_obs:
            return rew_err, torch.zeros_like(rew_err)
        f_s = self.state_feat([b["obs"], b["act"]])[:, None]
        s_hat = b["obs"][:, None] + pairwise_mlp(self.state, f_s, z[:, :, None])  # [T, k, C, o]
        return rew_err, ((s_hat - b["next_obs"][:, None]) ** 2).sum((-2, -1))


def pairwise_mlp(net: nn.Sequential, f, z):
    """net(cat([f, z])) for every broadcast pair of f [.., 1, C, F] and z [.., k, 1, m] ->
    [.., k, C, out], without building the concatenation: the first layer is W_f f + W_z z + b,
    each part computed once (3x faster than concatenating at BOReL's sizes)."""
    lin, n_f = net[0], f.shape[-1]
    h = F.linear(f, lin.weight[:, :n_f]) + F.linear(z, lin.weight[:, n_f:], lin.bias)
    return net[1:](h)


def borel_elbo(enc: BeliefEncoder, dec: BeliefDecoder, b: dict, use_next_obs: bool,
               kl_weight: float, n_terms: int):
    """Negative ELBO on a context batch b (dict of [T, C, .]) seen as one sequence per task, in
    BOReL's code form (spec §3.1): for each posterior q_t, t = 0..C, one sample z_t ~ q_t
    decodes all C transitions (R_t reward, S_t state squared errors), and
    KL_t = KL(q_t || q_{t-1}) with q_{-1} = N(0, I). Loss = mean_t (R_t + S_t) + kl_weight *
    mean_t KL_t, averaged over tasks (the official sums over t: the same up to a factor C+1).
    The reconstruction mean uses `n_terms` distinct random t per task (0: all); the KL all.
    Returns (loss, z = mu_C [T, m], parts)."""
    mu, logvar = enc(context_of(b, use_next_obs))                          # [T, C+1, m]
    T, C1, _ = mu.shape
    prior = torch.zeros_like(mu[:, :1])
    kl = gauss_kl(mu, logvar, torch.cat([prior, mu[:, :-1]], 1),
                  torch.cat([prior, logvar[:, :-1]], 1)).sum(-1)           # [T, C+1]
    if n_terms and n_terms < C1:                                           # k distinct t
        t = torch.rand(T, C1, device=mu.device).argsort(1)[:, :n_terms]   # [T, k]
    else:
        t = torch.arange(C1, device=mu.device).expand(T, -1)
    r = torch.arange(T, device=mu.device)[:, None]
    z = mu[r, t] + (0.5 * logvar[r, t]).exp() * torch.randn_like(mu[r, t])  # [T, k, m]
    rew_err, state_err = dec.errors(b, z)                                  # [T, k] each
    loss = (rew_err + state_err).mean() + kl_weight * kl.mean()
    parts = {"reward": rew_err.mean(), "state": state_err.mean(), "kl": kl.mean()}
    return loss, mu[:, -1], parts


class BOReL(BaselineEncoder):
    """The belief encoder and the decoders above, trained on the harness's context batches
    (one module, so one Adam steps encoder and decoders). The policy's z is the mean mu_C of
    the posterior after the whole context (spec §4 BOReL option (b)), at training and in both
    protocols alike. No reward relabelling.
    The GRU is trained on `context`-long sequences (256) and evaluated on the protocols' 200-600
    (point_robot: 20-600): a length shift the other encoders, being averages, do not have."""

    def __init__(self, cfg, fam):
        super().__init__(cfg, fam)
        b, m = cfg.borel, cfg.nets.latent
        self.enc = BeliefEncoder(fam.obs_dim, fam.act_dim, m, b.borel_gru, self.use_next_obs)
        self.dec = BeliefDecoder(fam.obs_dim, fam.act_dim, m, b.borel_decoder_hidden,
                                 self.use_next_obs)

    @torch.no_grad()
    def infer(self, ctx):                                   # [T, C, d] -> [T, m]
        return self.enc(ctx)[0][:, -1]

    def objective(self, ctx_batch, rows):
        b = self.cfg.borel
        loss, z, _ = borel_elbo(self.enc, self.dec, ctx_batch, self.use_next_obs,
                                b.borel_kl_weight, b.borel_elbo_terms)
        return loss, z, {}


# ---------------------------------------------------------------------------------------------
# Running: gentle.train with a baseline agent; benchmark; CLI
# ---------------------------------------------------------------------------------------------
AGENTS = {"focal": FOCAL, "corro": CORRO, "borel": BOReL}


def make_agent(cfg: BaselineConfig, fam: envs.Family, device) -> gentle.Agent:
    """The --algo encoder under gentle.py's TD3+BC backbone."""
    return gentle.Agent(cfg.method.algo, AGENTS[cfg.method.algo](cfg, fam), cfg, fam, device)


def train(cfg: BaselineConfig) -> dict:
    """gentle.train (Algorithm 2 without relabeling) with the --algo agent. Returns final.json."""
    return gentle.train(cfg, make_agent, resolve)


def bench(algo: str, family: str, seconds: float = 10.0, device="cpu",
          bf16: bool = False) -> float:
    """Gradient steps/s of one baseline update at the official sizes (meta-batch 10 x 256),
    on synthetic data (CORRO's CVAE fitted for one epoch, not cached)."""
    cfg = resolve(make_config(algo=algo, env=family, device=device, cvae_epochs=1, bf16=bf16))
    dev = torch.device(device)
    fam, data, agent = gentle.bench_setup(cfg, make_agent, dev)
    if algo == "corro":
        agent.encoder.prepare({"ctx": data}, agent.encoder_opt, cache=False)
    T, sch = len(fam.train_ids), cfg.schedule

    def step():
        rows = gentle.meta_batch_rows(sch.meta_batch, T, dev)
        agent.update(data.sample(rows, sch.batch), data.sample(rows, sch.context), rows)

    rate = bk.steps_per_second(step, seconds)
    print(f"{algo} {family}: {rate:.1f} gradient steps/s (meta-batch {min(sch.meta_batch, T)} "
          f"x {sch.batch}, nets 3x{cfg.nets.hidden}, {torch.get_num_threads()} threads, {device}"
          f"{', bf16' if bf16 else ''})")
    return rate


def main(argv=None):
    """`python baselines.py --algo A [options]`: every option is checked before any work."""
    cfg = bk.cli(BaselineConfig, argv, description="FOCAL, CORRO and BOReL on GENTLE's TD3+BC "
                 "(--algo focal|corro|borel).", checks=resolve, presets={"quick": QUICK})
    gentle.run_cli(cfg, train_fn=train,
                   bench_fn=lambda family, **kw: bench(cfg.method.algo, family, **kw))


if __name__ == "__main__":
    main()
