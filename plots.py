"""Tables and figures of GENTLE (Zhou et al., AAAI 2024, Sec. 5), regenerated from run outputs.

Reads only what gentle.py and baselines.py write, `<root>/<env>/<algo>/<tag>/seed<k>/`
{config.json, metrics.csv, final.json, z_test.npz} (ckpt.pt is never read), and writes

    paper                                         here (under --out, default: --root)
    Table 1   given-context and one-shot, all     tables/table1.md (with each row's order
              families, FOCAL/CORRO/BOReL/GENTLE  of the methods beside the paper's),
                                                  tables/table1_ci.md (bootstrap intervals)
    Table 3   GENTLE variants, one-shot           tables/table3.md
    Table 4   context data expert/medium/mixed    tables/table4.md, tables/table4_ci.md
              of the encoder, one-shot            (bootstrap intervals)
    Fig. t-SNE (Sec. 5.3)  z from online context  figures/tsne_<env>.png
              on the test tasks
    Fig. ratio (Sec. 5.4)  K1:K2 = 1:0 ... 1:15   figures/ratio_<env>.png, tables/ratio.md
    Fig. tasks (Sec. 5.4)  4-10 training tasks    figures/tasks_<env>.png, tables/tasks.md
    (learning curves)      return vs gradient     figures/curves_<env>.png
                           steps, per protocol
    (--quick preset)       Table 1's layout for   tables/quick.md
                           the 3k-step preset
    (beyond the paper)     Meta-World ML1:        tables/ml1.md
                           success rate + return
    (inventory)            every run found and    tables/runs.md
                           why it is (not) counted

Rules (the same for every table and figure):
  * A run belongs to a cell by its config.json, never by its tag: algorithm, family and the
    ablation fields (objective, relabel, policy_relabel, ratio, n_train_tasks, context_data;
    ratio and policy_relabel do not exist without relabeling; the baselines have neither).
  * Only finished runs of the family's documented budget count (--budget documented:
    point_robot at the paper's 500 x 400 = 200k gradient steps, the MuJoCo and ML1 families at
    the CPU schedule `--budget cpu`, docs/mujoco.md; bookkeeping.BUDGETS): iterations x
    steps_per_iter == that many and final.json at that many gradient steps. Everything else is
    listed under "Not counted" with its reason, never averaged in.
  * Within one family and algorithm, the counted runs must agree on every other setting that
    changes results (all config fields except seed, tag, device, threads, out_dir, data_dir,
    bench, quick, eval_every and the budget split): the setting shared by most runs is kept (a tie:
    the one with the opt-in switches off, OPT_IN_DEFAULTS), runs that differ are not counted
    and the differing fields are named. One run per configuration and
    seed (a second, e.g. under another tag, is a duplicate).
  * A cell is mean ± sample standard deviation (ddof=1) over seeds of final.json's value (the
    last checkpoint, as in the paper), with n = seeds; `missing` where no run counts.
    The paper's numbers (PAPER_* below, transcribed from the tex) stand beside ours.

Run: `python plots.py` (read results/, write results/tables and results/figures),
`python plots.py --collect runs` (copy the small files of finished runs from runs/ into
results/), `python plots.py --commands table1 [table3 table4 ratio tasks] [--seeds 8] [--missing]`
(one training command per run of the grid, for GNU parallel or a SLURM job array; --missing:
only the runs that do not count yet under --root).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

import bookkeeping as bk
import envs


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------
@dataclass
class PlotConfig:
    root: str = "results"           # run outputs: <root>/<env>/<algo>/<tag>/seed<k>/
    out: str = ""                   # tables -> <out>/tables, figures -> <out>/figures ("": root)
    budget: str = "documented"      # the budget a run must have to count (BUDGET_CHOICES)
    tsne_seed: int = 0              # the seed whose z_test.npz is drawn (else the lowest one)
    tsne_per_task: int = 400        # z vectors per test task (Sec. 5.3: 400)
    tsne_perplexity: float = 30.0   # sklearn's default; capped below the number of points
    commands: list = field(default_factory=list)  # grids to print commands for (GRIDS)
    seeds: str = "plan"             # --commands: plan (PLAN_SEEDS), N (seeds 0..N-1) or 0-3,7
    envs: str = ""                  # --commands, figures: comma list of families ("": all)
    run_args: str = ""              # --commands: appended to every command, e.g. --device cuda
    missing: bool = False           # --commands: only runs not yet counted in root
    collect: str = ""               # copy finished runs' small files from here into root


def parse_args(argv=None) -> PlotConfig:
    d = PlotConfig()
    p = argparse.ArgumentParser(description="GENTLE tables and figures from run outputs.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--root", default=d.root, help="folder of run outputs")
    p.add_argument("--out", default=d.out, help="output folder (default: --root)")
    p.add_argument("--budget", default=d.budget, choices=BUDGET_CHOICES,
                   help="the budget a run needs to count: documented (point_robot: paper, the "
                        "MuJoCo and ML1 families: cpu), or paper / cpu for every family; "
                        "--commands prints it as gentle.py's --budget")
    p.add_argument("--tsne-seed", type=int, default=d.tsne_seed, help="seed of the run drawn")
    p.add_argument("--tsne-per-task", type=int, default=d.tsne_per_task,
                   help="z vectors per test task (paper: 400; fewer is faster)")
    p.add_argument("--tsne-perplexity", type=float, default=d.tsne_perplexity,
                   help="t-SNE perplexity (scikit-learn's default; capped below the points)")
    p.add_argument("--commands", nargs="+", default=[], metavar="GRID",
                   help=f"print one command per run of these grids: {', '.join(GRIDS)}, all")
    p.add_argument("--seeds", default=d.seeds,
                   help="plan: the documented grid's seeds per grid and budget (MuJoCo/ML1 at "
                        "--budget cpu: 2 seeds, the ratio and training-task ablations seed 0 "
                        "at 4, 6, 8 tasks; point_robot at the paper's budget: 3 seeds); or N "
                        "(seeds 0..N-1, every grid and all of the paper's task counts) or a "
                        "list like 0-3,7")
    p.add_argument("--envs", default=d.envs,
                   help="comma list of families: --commands prints only their runs (default: "
                        "each grid's own); without --commands only their figures are drawn "
                        "(t-SNE is the slow part), the tables always cover every family")
    p.add_argument("--run-args", default=d.run_args, help="appended to every printed command")
    p.add_argument("--missing", action="store_true",
                   help="--commands: only the runs that do not count yet in --root")
    p.add_argument("--collect", default=d.collect, metavar="SRC",
                   help="copy config/metrics/final/z_test of finished runs from SRC into --root")
    cfg = PlotConfig(**{k.replace("-", "_"): v for k, v in vars(p.parse_args(argv)).items()})
    bad = [g for g in cfg.commands if g not in (*GRIDS, "all")]
    if bad:
        p.error(f"--commands {' '.join(bad)}: unknown grid; choose from {', '.join(GRIDS)}, all")
    try:
        if cfg.seeds != "plan":
            parse_seeds(cfg.seeds)
    except ValueError as e:
        p.error(str(e))
    unknown = [e for e in env_list(cfg) if e not in FAMILIES + ML1]
    if unknown:
        p.error(f"--envs {','.join(unknown)}: unknown family; choose from "
                f"{', '.join(FAMILIES + ML1)}")
    if cfg.missing and not cfg.commands:
        p.error("--missing goes with --commands GRID")
    if cfg.missing and not Path(cfg.root).is_dir():
        p.error(f"--root {cfg.root}: no such folder (--missing compares with its runs)")
    if not cfg.commands:
        if cfg.collect and not Path(cfg.collect).is_dir():
            p.error(f"--collect {cfg.collect}: no such folder")
        if not cfg.collect and not Path(cfg.root).is_dir():
            p.error(f"--root {cfg.root}: no such folder (run outputs are expected there; "
                    f"copy finished runs with --collect runs, or pass --root runs)")
    if cfg.tsne_per_task <= 0 or cfg.tsne_perplexity <= 0:
        p.error("--tsne-per-task and --tsne-perplexity must be positive")
    return cfg


def env_list(cfg: PlotConfig) -> list[str]:
    """--envs as a list ([]: not given)."""
    return [e for e in cfg.envs.split(",") if e]


def parse_seeds(text: str) -> list[int]:
    """'8' -> 0..7; '0-3,7' -> 0, 1, 2, 3, 7."""
    t = text.strip()
    try:
        if t.isdigit():
            seeds = list(range(int(t)))
        else:
            seeds = []
            for part in filter(None, t.split(",")):
                a, _, b = part.partition("-")
                seeds += list(range(int(a), int(b or a) + 1))
    except ValueError:
        seeds = []
    if not seeds:
        raise ValueError(f"--seeds {text!r}: expected plan, a count such as 8 or a list such "
                         f"as 0-3,7")
    return list(dict.fromkeys(seeds))


# ---------------------------------------------------------------------------------------------
# The paper's numbers (mean, std over 8 seeds), transcribed from gentle_aaai24.tex
# ---------------------------------------------------------------------------------------------
# Table 1 (label sec5.2:baselines); top: given-context, bottom: one-shot. Columns in this order:
PAPER_TABLE1_COLUMNS = ("focal", "corro", "borel", "gentle")
PAPER_TABLE1 = {
    ("given_context", "train"): {
        "point_robot": ((-10.04, 3.68), (-5.76, 1.02), (-15.38, 3.37), (-6.46, 1.57)),
        "ant_dir": ((490.21, 73.80), (-2.48, 14.30), (70.32, 48.77), (570.20, 60.81)),
        "cheetah_vel": ((-221.97, 44.04), (-384.03, 28.34), (-257.82, 23.87), (-210.77, 42.32)),
        "cheetah_dir": ((1449.08, 182.48), (1350.09, 124.88), (770.86, 25.98), (1559.95, 33.89)),
        "hopper_params": ((343.82, 27.83), (154.62, 23.86), (185.33, 36.91), (354.58, 35.77)),
        "walker_params": ((578.42, 53.58), (295.91, 34.11), (213.21, 45.96), (627.77, 41.10)),
    },
    ("given_context", "test"): {
        "point_robot": ((-13.94, 2.66), (-11.38, 0.67), (-16.33, 2.74), (-9.71, 1.31)),
        "ant_dir": ((451.63, 80.82), (20.70, 17.28), (87.57, 38.90), (501.67, 98.49)),
        "cheetah_vel": ((-342.14, 66.90), (-552.49, 34.44), (-451.63, 29.05), (-362.83, 46.08)),
        "hopper_params": ((224.56, 48.78), (125.75, 39.81), (149.74, 14.44), (251.60, 14.81)),
        "walker_params": ((277.71, 40.32), (245.75, 19.05), (175.24, 25.14), (335.59, 51.55)),
    },
    ("one_shot", "train"): {
        "point_robot": ((-17.44, 3.77), (-15.12, 1.68), (-21.64, 6.23), (-13.50, 3.26)),
        "ant_dir": ((188.25, 54.58), (5.68, 30.59), (96.71, 17.34), (596.06, 78.20)),
        "cheetah_vel": ((-301.06, 32.43), (-450.85, 23.98), (-278.21, 27.74), (-278.95, 71.80)),
        "cheetah_dir": ((75.28, 108.24), (1099.45, 546.08), (764.59, 12.80), (1525.66, 70.05)),
        "hopper_params": ((192.08, 45.43), (129.44, 22.15), (44.95, 16.24), (234.63, 24.74)),
        "walker_params": ((294.75, 34.19), (279.76, 52.59), (207.87, 47.08), (356.70, 40.32)),
    },
    ("one_shot", "test"): {
        "point_robot": ((-18.39, 3.47), (-17.16, 1.56), (-20.37, 2.05), (-17.02, 2.60)),
        "ant_dir": ((103.20, 56.39), (16.44, 21.47), (63.08, 33.67), (464.11, 95.74)),
        "cheetah_vel": ((-377.62, 86.74), (-616.02, 31.93), (-466.94, 39.26), (-369.93, 64.77)),
        "hopper_params": ((194.61, 65.53), (135.77, 21.46), (53.58, 21.00), (221.35, 27.32)),
        "walker_params": ((244.03, 31.35), (217.82, 38.90), (174.85, 20.93), (300.66, 48.78)),
    },
}
# Table 3 (label sec5.3:ablation), one-shot. Columns: GENTLE-Contrastive, GENTLE w/o Relabel,
# GENTLE w/o PolicyRelabel, GENTLE.
PAPER_TABLE3_COLUMNS = ("contrastive", "no_relabel", "no_policy_relabel", "gentle")
PAPER_TABLE3 = {
    "train": {
        "point_robot": ((-18.50, 3.20), (-12.80, 0.98), (-16.91, 3.59), (-13.50, 3.26)),
        "ant_dir": ((509.20, 106.19), (206.56, 78.00), (437.68, 91.65), (596.06, 78.20)),
        "cheetah_vel": ((-263.57, 39.01), (-367.84, 51.50), (-304.29, 60.17), (-278.95, 71.80)),
        "cheetah_dir": ((1465.21, 141.88), (91.33, 726.57), (1512.32, 89.38), (1525.66, 70.05)),
        "hopper_params": ((199.94, 34.45), (164.95, 51.91), (200.13, 35.19), (234.63, 24.74)),
        "walker_params": ((284.66, 53.11), (329.40, 46.80), (336.03, 50.99), (356.70, 40.32)),
    },
    "test": {
        "point_robot": ((-19.21, 1.47), (-15.51, 1.36), (-17.71, 3.32), (-17.02, 2.60)),
        "ant_dir": ((376.37, 110.18), (125.99, 61.42), (356.20, 75.99), (464.11, 95.74)),
        "cheetah_vel": ((-415.44, 45.16), (-439.77, 63.57), (-448.27, 76.54), (-369.93, 64.77)),
        "hopper_params": ((199.78, 31.75), (144.22, 56.86), (188.71, 29.90), (221.35, 27.32)),
        "walker_params": ((232.79, 36.21), (279.40, 66.80), (292.05, 61.89), (300.66, 48.78)),
    },
}
# Table 4 (label table:diversity), Ant-Dir, one-shot. Columns: Expert, Medium, Mixed.
PAPER_TABLE4_COLUMNS = ("expert", "medium", "mixed")
PAPER_TABLE4 = {
    "ant_dir": {
        ("focal", "train"): ((188.25, 54.58), (235.69, 97.81), (353.43, 68.28)),
        ("focal", "test"): ((103.20, 56.39), (124.58, 58.95), (213.48, 81.40)),
        ("gentle", "train"): ((596.06, 78.20), (507.32, 50.18), (571.41, 97.11)),
        ("gentle", "test"): ((464.11, 95.74), (475.11, 85.40), (481.10, 80.07)),
    },
}
# CTMRL's ML1 table (beyond the paper), transcribed from its repository's README
# (hehongc/CTMRL, "Additional Experimental Results in the Meta-World ML1 Environment"): the
# rows of this project's ML1 families, in the column order below (the caveats: ml1_table)
CTMRL_ML1_COLUMNS = ("dataset_return", "ctmrl", "focal", "corro", "borel", "gentle")
CTMRL_ML1 = {"ml1_push": (3016.54, (0.80, 0.04), (0.34, 0.14), (0.57, 0.08), (0.00, 0.00),
                          (0.82, 0.06))}
PAPER_NAMES = {"point_robot": "Point-Robot", "ant_dir": "Ant-Dir", "cheetah_vel": "Cheetah-Vel",
               "cheetah_dir": "Cheetah-Dir", "hopper_params": "Hopper-Params",
               "walker_params": "Walker-Params"}


def paper_value(table: dict, columns: tuple, row_key, column) -> tuple | None:
    row = table.get(row_key)
    return None if row is None else row[columns.index(column)]


# ---------------------------------------------------------------------------------------------
# The grid: which runs make which cell (shared by the tables, the figures and --commands)
# ---------------------------------------------------------------------------------------------
# the paper's six, in its order (point_robot ... walker_params); the Meta-World ML1 families
# (beyond the paper) have their own table, tables/ml1.md
FAMILIES = [f for f in envs.FAMILIES if f not in envs.ML1_FAMILIES]
ML1 = list(envs.ML1_FAMILIES)
ML1_GRID = ["ml1_reach", "ml1_push"]  # the ML1 families the grid runs by default
ML1_NAMES = {"ml1_reach": "ML1 Reach", "ml1_push": "ML1 Push", "ml1_pick_place": "ML1 Pick-Place"}
METHODS = ("focal", "corro", "borel", "gentle")  # Table 1 column order
METHOD_NAMES = {"focal": "FOCAL", "corro": "CORRO", "borel": "BOReL", "gentle": "GENTLE"}
ABLATION_ENV = "ant_dir"                     # the paper's family for Table 4 and both figures
ABLATION_PROTOCOL = "one_shot"               # Table 3, Table 4 and the ablations: one-shot
RATIOS = ("1:0", "1:1", "1:3", "1:6", "1:9", "1:12", "1:15")  # Sec. 5.4, "sampling ratio"
TASK_COUNTS = tuple(range(4, 11))            # Sec. 5.4, "training tasks" 4-10
CONTEXT_KINDS = ("expert", "medium", "mixed")
SPLITS = ("train", "test")
PROTOCOLS = ("given_context", "one_shot")
PROTOCOL_NAMES = {"given_context": "given-context", "one_shot": "one-shot"}
MISSING = "missing"
BOOT_REPS = 2000  # bootstrap replicates of tables/table1_ci.md and table4_ci.md


def family_defaults(env: str) -> dict:
    """The ablation fields' defaults, as gentle.resolve fills them from envs.py."""
    fam = envs.FAMILIES[env]
    return {"objective": "recon", "relabel": True, "policy_relabel": True,
            "ratio": f"1:{fam.defaults.n_aug_neg_tasks}", "n_train_tasks": len(fam.train_ids),
            "context_data": "expert"}


def has_test_split(env: str) -> bool:
    fam = envs.FAMILIES[env]
    return set(fam.train_ids) != set(fam.test_ids)  # cheetah_dir: train = test = {0, 1}


def norm_ratio(r) -> str:
    k1, _, k2 = str(r).partition(":")
    return f"{int(k1)}:{int(k2)}"


def cell_key(env: str, algo: str, **fields) -> tuple:
    """What decides a run's cell: family, algorithm and the ablation fields that apply to it
    (paper defaults filled in; ratio and policy_relabel only with relabeling, GENTLE only)."""
    f = {**family_defaults(env), **{k: v for k, v in fields.items() if v is not None}}
    key = {"env": env, "algo": algo, "n_train_tasks": int(f["n_train_tasks"]),
           "context_data": f["context_data"]}
    if algo == "gentle":
        key.update(objective=f["objective"], relabel=bool(f["relabel"]))
        if f["relabel"]:
            key.update(policy_relabel=bool(f["policy_relabel"]), ratio=norm_ratio(f["ratio"]))
    return tuple(sorted(key.items()))


# config fields added after runs were recorded -> the behaviour of runs written before them
LATER_FIELDS = {"bf16": False, "encoder_pretrain": 0, "probing": "exact",
                "real_context": "dataset"}
# settings that matter only with --real-context pool
POOL_FIELDS = ("pool_init", "pool_refill_tasks", "pool_refill")
# opt-in switches at their defaults: among equally common settings, the one with more of these
OPT_IN_DEFAULTS = {**LATER_FIELDS, "corro_negatives": "generative"}
KEY_FIELDS = ("env", "algo", "objective", "relabel", "policy_relabel", "ratio", "n_train_tasks",
              "context_data")
# Fields that do not change a run's result (or are checked on their own: the budget).
# GENTLE's own settings (gentle.py's TAE, relabeling and dynamics groups): the baselines'
# configs do not have them (those written before 2026-12-16 carry them at unused values).
GENTLE_ONLY = ("objective", "recon_weight", "relabel", "policy_relabel", "relabel_action",
               "probing", "ratio", "relabel_size", "relabel_frac", "ensemble", "dyn_lr",
               "dyn_batch", "dyn_patience", "dyn_max_epochs")
# (data_dir is where the datasets lie, not which: final.json's `data` hash names those.)
RUN_FIELDS = ("seed", "tag", "device", "out_dir", "data_dir", "data_source", "minari_dir",
              "threads", "bench", "quick", "eval_every", "budget", "iterations",
              "steps_per_iter")


def run_cell_key(cfg: dict) -> tuple:
    """A config.json's cell key ("" or 0 in a field means the family default, as in gentle.py)."""
    fields = {k: cfg.get(k) for k in KEY_FIELDS[2:]}
    return cell_key(cfg["env"], cfg.get("algo") or "gentle",
                    **{k: None if v in ("", 0) and not isinstance(v, bool) else v
                       for k, v in fields.items()})


# Settings outside the cells that our reported runs use, so the grid reruns those (BOReL:
# the official schedule, encoder pretrained then frozen; docs/baselines.md).
GRID_SETTINGS = {"borel": "--encoder-pretrain 2000"}
# The ratio figure draws return curves, pooled over the evaluation steps its runs share, and
# the schedule is checked on a curve of GENTLE and FOCAL there: every run on its family
# evaluates every 10 iterations (4k steps at --budget cpu, as the cheetah_vel schedule curves).
CURVE_SETTINGS = {ABLATION_ENV: "--eval-every 10"}


@dataclass(frozen=True)
class Variant:
    """One column of a grid: an algorithm and its ablation fields away from the defaults."""
    algo: str
    fields: tuple = ()              # sorted (field, value) pairs

    def key(self, env: str) -> tuple:
        return cell_key(env, self.algo, **dict(self.fields))

    def command(self, env: str, seed: int, budget: str = "documented") -> str:
        """The training command; the tag names the configuration (not the table), so a run
        shared by several tables is one command and one run directory."""
        over = {k: v for k, v in self.fields if family_defaults(env)[k] != v}
        flags, tag = [], []
        for k, v in sorted(over.items()):
            if isinstance(v, bool):
                flags.append(f"--{'' if v else 'no-'}{k.replace('_', '-')}")
                tag.append(("" if v else "no_") + k)
            else:
                flags.append(f"--{k.replace('_', '-')} {v}")
                tag.append({"objective": "", "ratio": "ratio", "n_train_tasks": "tasks",
                            "context_data": "ctx_"}[k] + str(v).replace(":", "-"))
        script = "gentle.py" if self.algo == "gentle" else f"baselines.py --algo {self.algo}"
        b = budget_of(env, budget)
        return " ".join([f"python {script} --env {env} --seed {seed}", *flags,
                         *([f"--budget {b}"] if b != "paper" else []),
                         *([GRID_SETTINGS[self.algo]] if self.algo in GRID_SETTINGS else []),
                         *([CURVE_SETTINGS[env]] if env in CURVE_SETTINGS else []),
                         f"--tag {'_'.join(tag) or 'paper'}"])


def V(algo: str, **fields) -> Variant:
    return Variant(algo, tuple(sorted(fields.items())))


TABLE3_VARIANTS = {  # Table 3 columns -> config fields (Sec. 5.4, "Ablation on components")
    "contrastive": V("gentle", objective="contrastive"),      # FOCAL-style TAE objective
    "no_relabel": V("gentle", relabel=False),                 # TAE on the offline data only
    "no_policy_relabel": V("gentle", policy_relabel=False),   # relabel with dataset actions
    "gentle": V("gentle"),
}
TABLE3_NAMES = {"contrastive": "GENTLE-Contrastive", "no_relabel": "GENTLE w/o Relabel",
                "no_policy_relabel": "GENTLE w/o PolicyRelabel", "gentle": "GENTLE"}

# grid name -> (families it runs on by default, its variants for one family)
GRIDS = {
    "table1": (FAMILIES, lambda env: [V(a) for a in METHODS]),
    "table3": (FAMILIES, lambda env: list(TABLE3_VARIANTS.values())),
    "table4": ([ABLATION_ENV], lambda env: [V(a, context_data=k) for a in ("focal", "gentle")
                                            for k in CONTEXT_KINDS]),
    "ratio": ([ABLATION_ENV], lambda env: [V("gentle", ratio=r) for r in RATIOS]),
    "tasks": ([ABLATION_ENV], lambda env: [V("gentle", n_train_tasks=n) for n in TASK_COUNTS]),
    "ml1": (ML1_GRID, lambda env: [V(a) for a in METHODS]),
}
# The documented grid (--seeds plan): seeds per grid at each budget. At the CPU schedule, the
# MuJoCo issue's grid: 2 seeds per cell; the ratio and training-task ablations one seed beside
# Table 1's (whose 1:3 and 10-task runs they share), at 4, 6 and 8 training tasks. At the
# paper's budget, the 3 seeds of the point_robot reproduction (the paper has 8).
PLAN_SEEDS = {"cpu": {"table1": 2, "table3": 2, "table4": 2, "ratio": 1, "tasks": 1, "ml1": 2},
              "paper": dict.fromkeys(GRIDS, 3)}
PLAN_TASK_COUNTS = {"cpu": (4, 6, 8, 10), "paper": TASK_COUNTS}


def paper_stds(env: str, v: Variant) -> dict:
    """final.json key -> the paper's std for this cell (Table 1; Table 4's one-shot columns)."""
    if v.algo in PAPER_TABLE1_COLUMNS and v.key(env) == V(v.algo).key(env):
        i = PAPER_TABLE1_COLUMNS.index(v.algo)
        return {f"{p}_{s}": rows[env][i][1] for (p, s), rows in PAPER_TABLE1.items()
                if env in rows}
    kind, table = dict(v.fields).get("context_data"), PAPER_TABLE4.get(env, {})
    if kind in PAPER_TABLE4_COLUMNS and (v.algo, "train") in table:
        i = PAPER_TABLE4_COLUMNS.index(kind)
        return {f"{ABLATION_PROTOCOL}_{s}": table[v.algo, s][i][1] for s in SPLITS}
    return {}


def plan_seeds(grid: str, env: str, v: Variant, budget: str, done: dict | None) -> range:
    """The documented plan's seeds for one cell. At the CPU schedule a 2-seed cell gets a third
    seed once its seeds 0 and 1 both count and differ by more than the paper's std on any
    return the paper reports for it (the MuJoCo issue's rule 2d; needs `done`, --missing)."""
    b = budget_of(env, budget)
    n = PLAN_SEEDS[b][grid]
    runs = {r.seed: r.final for r in (done or {}).get(v.key(env), [])}
    if b == "cpu" and n == 2 and {0, 1} <= set(runs) and any(
            abs(runs[0][k] - runs[1][k]) > std for k, std in paper_stds(env, v).items()):
        n = 3
    return range(n)


# ---------------------------------------------------------------------------------------------
# Budgets: which schedule a family's runs must have to count
# ---------------------------------------------------------------------------------------------
# point_robot was reproduced at the paper's budget; the MuJoCo and ML1 families run the CPU
# schedule (docs/mujoco.md). Runs at another budget are listed, never pooled.
DOCUMENTED_BUDGET = {"point_robot": "paper"}  # every other family: "cpu"
BUDGET_CHOICES = ("documented", *bk.BUDGETS)


def budget_of(env: str, budget: str = "documented") -> str:
    """The --budget name a family's runs must have: `budget`, or the documented one."""
    return DOCUMENTED_BUDGET.get(env, "cpu") if budget == "documented" else budget


def budget_steps(env: str, budget: str = "documented") -> int:
    return bk.budget_iterations(budget_of(env, budget), env) * bk.STEPS_PER_ITER


def budget_text(budget: str = "documented") -> str:
    """What the tables' captions say is counted."""
    own = "".join(f", {PAPER_NAMES[e]} {budget_steps(e, 'cpu')}"
                  for e in bk.CPU_BUDGET_BY_FAMILY)
    if budget != "documented":
        return (f"{budget_steps('point_robot', budget)} gradient steps (`--budget {budget}`"
                f"{own if budget == 'cpu' else ''})")
    return (f"the documented budget: Point-Robot {budget_steps('point_robot')} gradient steps "
            f"(the paper's, `--budget paper`), the MuJoCo and ML1 families "
            f"{budget_steps('cheetah_vel')}{own} (`--budget cpu`, docs/mujoco.md)")


# ---------------------------------------------------------------------------------------------
# Reading runs
# ---------------------------------------------------------------------------------------------
@dataclass
class Run:
    path: Path
    config: dict | None = None
    final: dict | None = None
    metrics: list = field(default_factory=list)  # metrics.csv rows as floats
    key: tuple | None = None                     # cell key (None: config unusable)
    reason: str | None = None                    # why it is not counted (None: counted)

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def env_algo(self) -> str:
        return f"{self.config['env']}/{self.config.get('algo') or 'gentle'}"

    def settings(self) -> dict:
        """Every result-changing field that is not part of the cell key (fields added to the
        configs later read as the value that older runs used)."""
        skip = KEY_FIELDS + RUN_FIELDS + (() if self.env_algo.endswith("/gentle") else GENTLE_ONLY)
        if self.config.get("real_context", "dataset") != "pool":
            skip += POOL_FIELDS
        return {**LATER_FIELDS, **{k: v for k, v in self.config.items() if k not in skip}}


def load_runs(root: Path) -> list[Run]:
    runs = []
    for cfg_path in sorted(root.rglob("config.json")):
        d = cfg_path.parent
        run = Run(d.relative_to(root))
        try:
            run.config = json.loads(cfg_path.read_text())
            if (d / "final.json").exists():
                run.final = trained_tasks_only(json.loads((d / "final.json").read_text()),
                                               int(run.config.get("n_train_tasks", 0)))
            if (d / "metrics.csv").exists():
                with open(d / "metrics.csv", newline="") as f:
                    run.metrics = [numeric(r) for r in csv.DictReader(f)]
            if run.config.get("env") not in FAMILIES + ML1:
                run.reason = f"unknown family {run.config.get('env')!r}"
            else:
                run.key = run_cell_key(run.config)
                run.seed  # noqa: B018  (raises without a seed)
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            run.reason = run.reason or f"unreadable: {type(e).__name__}: {e}"
        runs.append(run)
    return runs


def trained_tasks_only(final: dict, n: int) -> dict:
    """Runs with fewer training tasks than their family's that evaluated "train" on all of the
    family's training tasks (before gentle.load_data followed the official code): read their
    train returns as those of the n tasks trained on, the first n of the per-task lists."""
    per_task = final.get("per_task", {})
    for k, v in per_task.items():
        if "_train" in k and 0 < n < len(v):
            per_task[k] = v[:n]
            final[k] = float(np.mean(v[:n]))
    return final


def numeric(row: dict) -> dict:
    out = {}
    for k, v in row.items():
        try:
            out[k] = float(v)
        except (TypeError, ValueError):
            pass  # a non-numeric column is not plotted
    return out


def budget_problem(run: Run, steps: int) -> str | None:
    c = run.config
    budget = int(c.get("iterations", 0)) * int(c.get("steps_per_iter", 0))
    if budget != steps:
        return (f"budget {budget} gradient steps ({c.get('iterations')} x "
                f"{c.get('steps_per_iter')}), not {steps}")
    if run.final is None:
        done = int(run.metrics[-1]["grad_steps"]) if run.metrics else 0
        return f"unfinished: no final.json ({done} of {budget} steps evaluated)"
    if int(run.final.get("grad_steps", -1)) != steps:
        return f"final.json at {run.final.get('grad_steps')} gradient steps, not {steps}"
    return None


def classify(runs: list[Run], steps_of) -> dict[tuple, list[Run]]:
    """Set run.reason for every run that does not count; cell key -> counted runs.
    `steps_of(env)`: the gradient steps a run of that family must have."""
    for r in runs:
        if r.reason is None:
            r.reason = budget_problem(r, steps_of(r.config["env"]))
    groups = defaultdict(list)  # (env, algo) -> full, finished runs
    for r in runs:
        if r.reason is None:
            groups[r.env_algo].append(r)
    for name, group in groups.items():
        sigs = [json.dumps(r.settings(), sort_keys=True) for r in group]
        count = Counter(sigs)  # the most common; ties: opt-in switches off, then path order
        ref = max(count, key=lambda sig: (count[sig], sum(
            json.loads(sig).get(k, v) == v for k, v in OPT_IN_DEFAULTS.items())))
        ref_settings = json.loads(ref)
        for r, s in zip(group, sigs):
            if s != ref:
                mine = r.settings()
                diff = [f"{k}={mine.get(k, 'absent')!r} (others: {ref_settings.get(k, 'absent')!r})"
                        for k in sorted(set(mine) | set(ref_settings))
                        if mine.get(k, "absent") != ref_settings.get(k, "absent")]
                r.reason = f"settings differ from the other {name} runs: " + ", ".join(diff)
    cells, first = defaultdict(list), {}
    for r in runs:
        if r.reason is None:
            if (r.key, r.seed) in first:
                r.reason = f"duplicate: same configuration and seed as {first[r.key, r.seed]}"
            else:
                first[r.key, r.seed] = r.path
                cells[r.key].append(r)
    return cells


# ---------------------------------------------------------------------------------------------
# Statistics and cell text
# ---------------------------------------------------------------------------------------------
def mean_std(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1; nan for a single seed)."""
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else math.nan


def cell_text(runs: list[Run], metric: str) -> str:
    values = [r.final[metric] for r in runs]
    if not values:
        return MISSING
    m, s = mean_std(values)
    return f"{m:.2f} ± {s:.2f} (n={len(values)})" if len(values) > 1 else f"{m:.2f} (n=1)"


def stratified_bootstrap(per_task: np.ndarray, reps: int = BOOT_REPS, level: float = 0.95,
                         seed: int = 0) -> tuple[float, float]:
    """Percentile interval of the mean over seeds and tasks of per_task [seeds, tasks]: each
    replicate resamples the seeds with replacement, independently within every task (tasks
    are the strata, as rliable's StratifiedBootstrap)."""
    n, k = per_task.shape
    idx = np.random.default_rng(seed).integers(0, n, size=(reps, n, k))
    boot = per_task[idx, np.arange(k)].mean((1, 2))
    lo, hi = np.quantile(boot, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def ci_text(runs: list[Run], metric: str) -> str:
    if not runs:
        return MISSING
    per_task = np.array([r.final["per_task"][metric] for r in runs], dtype=float)
    m = per_task.mean()
    if len(runs) == 1:
        return f"{m:.2f} (n=1)"
    lo, hi = stratified_bootstrap(per_task)
    return f"{m:.2f} [{lo:.2f}, {hi:.2f}] (n={len(runs)})"


STD_STAT = "mean ± sample standard deviation (ddof=1) over seeds"
CI_STAT = (f"mean over seeds and tasks [95 % percentile interval of a stratified bootstrap, "
           f"{BOOT_REPS} replicates: per task, the seeds' returns (final.json's per_task) "
           f"resampled with replacement; with 2-3 seeds it understates the spread more seeds "
           f"would show]")


def paper_text(ms: tuple | None) -> str:
    return "n/a" if ms is None else f"{ms[0]:.2f} ± {ms[1]:.2f}"


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------
def md_table(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows])


def caption(counted: str, paper: str | None, stat: str = STD_STAT) -> str:
    """`paper`: what the "paper" columns hold (None: the table has none)."""
    return (f"Return of the last checkpoint (final.json): {stat}, n = number of seeds. "
            f"Counted: finished runs of exactly "
            f"{counted}, one per seed, with the settings shared by the other runs "
            f"of their family and algorithm (tables/runs.md); `{MISSING}` = no such run." +
            ("" if paper is None else f" \"paper\" = {paper} (8 seeds; n/a: not reported there)."))


def not_counted(runs: list[Run], keys: set) -> str:
    rows = [(f"`{r.path}`", r.reason) for r in runs if r.reason and r.key in keys]
    if not rows:
        return "Not counted: none."
    return "Not counted (runs of these cells left out, with the reason):\n\n" + md_table(
        ["run", "reason"], rows)


def split_rows(envs_: list):
    """(env, split) rows in the paper's order: all train rows, then test rows."""
    return [(e, s) for s in SPLITS for e in envs_ if s == "train" or has_test_split(e)]


def table1(cells, runs, counted, ci: bool = False) -> str:
    """Table 1; `ci`: each cell the mean with a 95 % stratified-bootstrap interval over the
    seeds' per-task returns (tables/table1_ci.md) instead of mean ± std."""
    cell = ci_text if ci else cell_text
    stat = CI_STAT if ci else STD_STAT
    out = ["# Table 1: FOCAL, CORRO, BOReL and GENTLE on all families" +
           (", bootstrap intervals" if ci else ""), "",
           caption(counted, "the paper's Table 1", stat) + " Cheetah-Dir has no separate test "
           "tasks (train = test = {0, 1}), so it has a train row only, as in the paper."]
    keys = set()
    for protocol in PROTOCOLS:
        header = ["Environment", "Task set"]
        for a in METHODS:
            header += [METHOD_NAMES[a], "paper"]
        rows = []
        for env, split in split_rows(FAMILIES):
            row = [PAPER_NAMES.get(env, env), split.capitalize()]
            for a in METHODS:
                key = V(a).key(env)
                keys.add(key)
                row += [cell(cells.get(key, []), f"{protocol}_{split}"),
                        paper_text(paper_value(PAPER_TABLE1[protocol, split],
                                               PAPER_TABLE1_COLUMNS, env, a))]
            rows.append(row)
        pos = "top" if protocol == "given_context" else "bottom"
        out += ["", f"## {PROTOCOL_NAMES[protocol].capitalize()} (paper Table 1, {pos})", "",
                md_table(header, rows)]
    if not ci:
        out += ["", table1_order(cells)]
    return "\n".join(out + ["", not_counted(runs, keys), ""])


def ranking(means: dict) -> list:
    """Methods from best to worst by their mean (a tie keeps Table 1's column order)."""
    return sorted(means, key=lambda a: -means[a])


def pairs_in_order(ours: list, paper: list) -> int:
    """How many of the method pairs `ours` ranks as `paper` does (6 of 6: the same order)."""
    place = {a: i for i, a in enumerate(paper)}
    return sum(place[a] < place[b] for i, a in enumerate(ours) for b in ours[i + 1:])


def order_text(order: list) -> str:
    return " > ".join(METHOD_NAMES[a] for a in order)


def table1_order(cells) -> str:
    """Table 1's rows as orders of the four methods, beside the paper's: the paper's claims
    are orders (GENTLE first, CORRO last), and a row of means hides them."""
    rows = []
    for env, split in split_rows(FAMILIES):
        for protocol in PROTOCOLS:
            metric = f"{protocol}_{split}"
            paper = {a: paper_value(PAPER_TABLE1[protocol, split], PAPER_TABLE1_COLUMNS, env, a)
                     for a in METHODS}
            if any(v is None for v in paper.values()):
                continue
            paper_order = ranking({a: v[0] for a, v in paper.items()})
            lacking = [METHOD_NAMES[a] for a in METHODS if not cells.get(V(a).key(env))]
            if lacking:
                here = MISSING + (f" ({', '.join(lacking)})" if len(lacking) < len(METHODS)
                                  else "")
                pairs = gentle = ""
            else:
                order = ranking({a: np.mean([r.final[metric] for r in cells[V(a).key(env)]])
                                 for a in METHODS})
                here, pairs = order_text(order), f"{pairs_in_order(order, paper_order)} / 6"
                gentle = f"{order.index('gentle') + 1} / {paper_order.index('gentle') + 1}"
            rows.append([PAPER_NAMES.get(env, env), split.capitalize(),
                         PROTOCOL_NAMES[protocol], here, order_text(paper_order), pairs, gentle])
    return "\n".join([
        "## The order of the four methods, here and in the paper", "",
        "Best first, by the means above (the paper's by its means). Pairs: how many of the six "
        "pairs of methods are in the paper's order (6 / 6: the same order). GENTLE: its place "
        "here / in the paper. The order says nothing of whether a gap is resolved: "
        "tables/table1_ci.md has the intervals.", "",
        md_table(["Environment", "Task set", "Protocol", "here", "paper", "pairs", "GENTLE"],
                 rows)])


def table3(cells, runs, counted) -> str:
    header = ["Environment", "Task set"]
    for v in TABLE3_VARIANTS:
        header += [TABLE3_NAMES[v], "paper"]
    rows, keys = [], set()
    for env, split in split_rows(FAMILIES):
        row = [PAPER_NAMES.get(env, env), split.capitalize()]
        for name, v in TABLE3_VARIANTS.items():
            keys.add(v.key(env))
            row += [cell_text(cells.get(v.key(env), []), f"{ABLATION_PROTOCOL}_{split}"),
                    paper_text(paper_value(PAPER_TABLE3[split], PAPER_TABLE3_COLUMNS, env, name))]
        rows.append(row)
    return "\n".join([
        "# Table 3: GENTLE variants, one-shot protocol", "",
        caption(counted, "the paper's Table 3") + " Config fields: GENTLE-Contrastive = "
        "`objective: contrastive`; w/o Relabel = `relabel: false`; w/o PolicyRelabel = "
        "`policy_relabel: false`; GENTLE = the defaults (the same runs as Table 1's GENTLE).",
        "", md_table(header, rows), "", not_counted(runs, keys), ""])


def ablation_envs(cells, variants_of) -> list:
    """The paper's ablation family, then every other family with a counted run that differs
    from the defaults in this ablation."""
    default = lambda e: {V("gentle").key(e), V("focal").key(e)}  # noqa: E731
    return [ABLATION_ENV] + [e for e in FAMILIES if e != ABLATION_ENV and any(
        cells.get(v.key(e)) for v in variants_of(e) if v.key(e) not in default(e))]


def table4(cells, runs, counted, ci: bool = False) -> str:
    """Table 4; `ci`: bootstrap intervals as in table1 (tables/table4_ci.md)."""
    cell = ci_text if ci else cell_text
    stat = CI_STAT if ci else STD_STAT
    out = ["# Table 4: context data of the encoder (expert / medium / mixed), one-shot" +
           (", bootstrap intervals" if ci else ""), "",
           caption(counted, "the paper's Table 4 (Ant-Dir only)", stat) + " `context_data` "
           "sets the encoder's data only; the policy always learns from the expert data. "
           "Expert = the same runs as Table 1."]
    keys = set()
    for env in ablation_envs(cells, GRIDS["table4"][1]):
        header = ["Algorithm", "Task set"]
        for k in CONTEXT_KINDS:
            header += [k.capitalize(), "paper"]
        rows = []
        for a in ("focal", "gentle"):
            for split in SPLITS:
                row = [METHOD_NAMES[a], split.capitalize()]
                for k in CONTEXT_KINDS:
                    key = V(a, context_data=k).key(env)
                    keys.add(key)
                    row += [cell(cells.get(key, []), f"{ABLATION_PROTOCOL}_{split}"),
                            paper_text(paper_value(PAPER_TABLE4.get(env, {}),
                                                   PAPER_TABLE4_COLUMNS, (a, split), k))]
                rows.append(row)
        out += ["", f"## {PAPER_NAMES.get(env, env)}", "", md_table(header, rows)]
    return "\n".join(out + ["", not_counted(runs, keys), ""])


def ablation_table(cells, runs, counted, grid: str, title: str, label: str) -> str:
    """The final values behind the ratio / training-tasks figures (the paper has no table)."""
    out = [f"# {title}, one-shot protocol (the numbers behind figures/{grid}_<env>.png)", "",
           caption(counted, "no numbers: the paper shows this ablation as a figure only")]
    keys = set()
    for env in ablation_envs(cells, GRIDS[grid][1]):
        rows = []
        for v in GRIDS[grid][1](env):
            keys.add(v.key(env))
            rows.append([str(dict(v.fields)[label])] + [
                cell_text(cells.get(v.key(env), []), f"{ABLATION_PROTOCOL}_{s}") for s in SPLITS])
        out += ["", f"## {PAPER_NAMES.get(env, env)}", "",
                md_table([label, "Train", "Test"], rows)]
    return "\n".join(out + ["", not_counted(runs, keys), ""])


QUICK_STEPS = 3000  # gentle.QUICK: 30 iterations x 100 gradient steps


def quick_table(runs: list[Run]) -> str:
    """Table 1's layout for the `--quick` preset (3k gradient steps, its own small datasets):
    runs with `quick: true` only (copies: classify marks them), the same counting rules at
    QUICK_STEPS. GENTLE's preset has relabeling off, so its column is the w/o-relabel
    configuration. No paper numbers: the paper has no such budget."""
    runs = [replace(r) for r in runs if r.config and r.config.get("quick")]
    cells = classify(runs, lambda env: QUICK_STEPS)
    variant = {a: V(a, relabel=False) if a == "gentle" else V(a) for a in METHODS}
    out = ["# The --quick preset on every family (not a paper table)", "",
           f"Return of the last checkpoint of `--quick` runs ({QUICK_STEPS} gradient steps, "
           f"on the preset's own datasets, collected by a 4k-step SAC run per task; GENTLE "
           f"without relabeling): mean ± sample standard deviation (ddof=1) over seeds, "
           f"n = number of seeds; `{MISSING}` = no such run. A check that every method runs "
           f"end to end on every family and learns something, not a reproduction."]
    keys = {v.key(e) for v in variant.values() for e in FAMILIES}
    for protocol in PROTOCOLS:
        rows = []
        for env, split in split_rows(FAMILIES):
            rows.append([PAPER_NAMES.get(env, env), split.capitalize()] + [
                cell_text(cells.get(variant[a].key(env), []), f"{protocol}_{split}")
                for a in METHODS])
        out += ["", f"## {PROTOCOL_NAMES[protocol].capitalize()}", "",
                md_table(["Environment", "Task set"] + [METHOD_NAMES[a] for a in METHODS], rows)]
    return "\n".join(out + ["", not_counted(runs, keys), ""])


def ml1_table(cells, runs, counted) -> str:
    """Meta-World ML1 (beyond the paper): per protocol and task set, each method's success
    rate (info["success"] at any step of the episode) and return; then CTMRL's numbers for
    these families (CTMRL_ML1), another metric and protocol, in a table of their own."""
    out = ["# Meta-World ML1 (beyond the paper): success rate and return", "",
           caption(counted, None) + " Each method has two columns: the success rate (the share "
           "of tasks whose episode reached `info[\"success\"]` at any step; mean ± std over "
           "seeds as the returns) and the return. Train = goals 0-39 of `ML1(skill, "
           "seed=1337).train_tasks`, test = goals 40-49 (docs/metaworld.md). CTMRL's numbers "
           "for these families are in their own table at the end: they are not success rates "
           "and not of this protocol."]
    keys = set()
    for protocol in PROTOCOLS:
        header = ["Family", "Task set"]
        for a in METHODS:
            header += [f"{METHOD_NAMES[a]} success", f"{METHOD_NAMES[a]} return"]
        rows = []
        for env, split in split_rows(ML1):
            row = [ML1_NAMES.get(env, env), split.capitalize()]
            for a in METHODS:
                key = V(a).key(env)
                keys.add(key)
                row += [cell_text(cells.get(key, []), f"{protocol}_{split}_success"),
                        cell_text(cells.get(key, []), f"{protocol}_{split}")]
            rows.append(row)
        out += ["", f"## {PROTOCOL_NAMES[protocol].capitalize()}", "",
                md_table(header, rows)]
    ctmrl = []
    for env in ML1:
        v = CTMRL_ML1.get(env)
        ctmrl.append([ML1_NAMES.get(env, env)] + (
            ["not reported"] * len(CTMRL_ML1_COLUMNS) if v is None else
            [f"{v[0]:.2f}"] + [f"{m:.2f} ± {sd:.2f}" for m, sd in v[1:]]))
    out += ["", "## CTMRL's ML1 table (not this protocol)", "",
            "As printed in CTMRL's repository README (hehongc/CTMRL, \"Additional Experimental "
            "Results in the Meta-World ML1 Environment\"), mean ± std. That table names "
            "neither its metric (values above 1 in other rows, beside the dataset's return: "
            "not a success rate, likely a return normalised by the dataset's) nor a protocol or task set, "
            "and its configs name Meta-World v2 tasks (`reach-v2`); reach and pick-place appear there only as "
            "reach-wall and pick-place-wall, other tasks. docs/metaworld.md compares the "
            "protocols.", "",
            md_table(["Family", "Dataset return", "CTMRL"]
                     + [METHOD_NAMES[a] for a in CTMRL_ML1_COLUMNS[2:]], ctmrl)]
    return "\n".join(out + ["", not_counted(runs, keys), ""])


def runs_table(runs: list[Run], counted: str) -> str:
    member = defaultdict(list)  # cell key -> grids that use it
    for grid, (fams, variants_of) in GRIDS.items():
        for env in (ML1 if set(fams) <= set(ML1) else FAMILIES):
            for v in variants_of(env):
                member[v.key(env)].append(grid)
    rows = []
    for r in runs:
        grids = sorted(set(member.get(r.key, []))) if r.reason is None else []
        status = r.reason or (f"counted: {', '.join(grids)}" if grids else "counted: no table")
        steps_done = r.final.get("grad_steps") if r.final else \
            (int(r.metrics[-1]["grad_steps"]) if r.metrics else 0)
        rows.append([f"`{r.path}`", r.config.get("env", "?") if r.config else "?",
                     (r.config.get("algo") or "gentle") if r.config else "?",
                     r.config.get("seed", "?") if r.config else "?", steps_done,
                     data_text(r.final), status])
    return "\n".join([f"# Every run found ({len(runs)})", "",
                      f"Counted: finished, {counted}, the settings of the other runs "
                      f"of its family and algorithm, one per configuration and seed. "
                      f"data: the hash of the datasets the run trained on (policy data, and "
                      f"the encoder's context data where it differs; re-collected datasets "
                      f"differ across CPU models), - where final.json predates it.", "",
                      md_table(["run", "env", "algo", "seed", "steps", "data", "status"], rows),
                      ""])


def data_text(final: dict | None) -> str:
    """final.json's dataset hashes: `train`, or `train / ctx context` when they differ."""
    data = (final or {}).get("data") or {}
    if "train" not in data:
        return "-"
    ctx = data.get("context", data["train"])
    return f"`{data['train']}`" + ("" if ctx == data["train"] else f" / ctx `{ctx}`")


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def curve(runs: list[Run], metric: str):
    """Mean and sample std over seeds at the gradient steps every run evaluated."""
    rows = [{int(m["grad_steps"]): m[metric] for m in r.metrics if metric in m} for r in runs]
    rows = [r for r in rows if r]
    if not rows:
        return None
    steps = sorted(set.intersection(*(set(r) for r in rows)))
    v = np.array([[r[s] for s in steps] for r in rows])
    std = v.std(0, ddof=1) if len(v) > 1 else np.zeros(len(steps))
    return np.array(steps), v.mean(0), std


BAND = "mean ± sample std (ddof=1) over seeds; counted runs only"


def plot_band(ax, c, label, **kw):
    x, m, s = c
    line, = ax.plot(x, m, label=label, **kw)
    ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2, linewidth=0)


def save(fig, path: Path, written: list):
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    pyplot().close(fig)
    written.append(path)


def fig_curves(cells, env: str, path: Path, written: list):
    """Learning curves of the Table 1 methods: protocols in rows, train/test in columns."""
    splits = SPLITS if has_test_split(env) else ("train",)
    plt = pyplot()
    fig, axes = plt.subplots(2, len(splits), figsize=(5 * len(splits), 7), squeeze=False,
                             layout="constrained")
    for i, protocol in enumerate(PROTOCOLS):
        for j, split in enumerate(splits):
            ax, absent = axes[i, j], []
            for a in METHODS:
                runs = cells.get(V(a).key(env), [])
                c = curve(runs, f"{protocol}_{split}") if runs else None
                if c is None:
                    absent.append(METHOD_NAMES[a])
                else:
                    plot_band(ax, c, f"{METHOD_NAMES[a]} (n={len(runs)})")
            ax.set_title(f"{PAPER_NAMES.get(env, env)}, {PROTOCOL_NAMES[protocol]}, {split}")
            ax.set_xlabel("gradient steps")
            ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
            ax.set_ylabel("return")
            if absent:
                ax.text(0.02, 0.02, f"{MISSING}: {', '.join(absent)}", transform=ax.transAxes,
                        fontsize=8, color="gray")
            if ax.lines:
                ax.legend(fontsize=8)
    fig.suptitle(BAND)
    save(fig, path, written)


def tsne_2d(z: np.ndarray, perplexity: float, seed: int = 0) -> np.ndarray:
    """scikit-learn's t-SNE (imported here: only this figure needs scikit-learn)."""
    from sklearn.manifold import TSNE
    perplexity = min(perplexity, (len(z) - 1) / 3)  # sklearn needs perplexity < n_samples
    return TSNE(n_components=2, perplexity=perplexity, init="pca",
                random_state=seed).fit_transform(z.astype(np.float64))


def nearest_centroid_accuracy(z: np.ndarray) -> float:
    """z [tasks, n, latent] -> the share of the z vectors nearer (Euclidean, in z space, not
    in the 2-D projection) to their own task's mean z than to any other task's: 1 when the
    tasks form apart clusters, ~1/tasks when they are intertwined. Scale-free, as the t-SNE
    is: z that differ by 1e-5 (CORRO's collapsed encoder on cheetah_vel) still separate."""
    centroids = z.mean(1)                                                   # [T, latent]
    dist = ((z[:, :, None, :] - centroids[None, None]) ** 2).sum(-1)       # [T, n, T]
    return float((dist.argmin(-1) == np.arange(len(z))[:, None]).mean())


def fig_tsne(cells, env: str, cfg: PlotConfig, root: Path, path: Path, written: list):
    """Sec. 5.3: z of each test task from online context, one panel per method, titled with
    the z's nearest-centroid accuracy (how far the clusters the paper reads off the picture
    are apart in z itself)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(METHODS), figsize=(4 * len(METHODS), 4), squeeze=False,
                             layout="constrained")
    for ax, a in zip(axes[0], METHODS):
        runs = [r for r in cells.get(V(a).key(env), []) if (root / r.path / "z_test.npz").exists()]
        ax.set_xticks([])
        ax.set_yticks([])
        if not runs:
            ax.set_title(METHOD_NAMES[a])
            ax.text(0.5, 0.5, MISSING, ha="center", va="center", transform=ax.transAxes)
            continue
        run = next((r for r in runs if r.seed == cfg.tsne_seed), min(runs, key=lambda r: r.seed))
        with np.load(root / run.path / "z_test.npz") as f:
            z, task = f["z"], f["task"]
        n = min(cfg.tsne_per_task, z.shape[1])                    # z [T, 400, latent]
        acc = nearest_centroid_accuracy(z[:, :n])
        task = task.reshape(z.shape[0], -1)[:, :n].reshape(-1)    # [T * n]
        z = z[:, :n].reshape(-1, z.shape[-1])                     # [T * n, latent]
        xy = tsne_2d(z, cfg.tsne_perplexity, seed=0)
        for i, t in enumerate(np.unique(task)):
            pts = xy[task == t]
            ax.scatter(pts[:, 0], pts[:, 1], s=3, color=plt.cm.tab20(i % 20), label=str(t))
        ax.set_title(f"{METHOD_NAMES[a]} (seed {run.seed}), nearest-centroid {acc:.2f}")
        print(f"[plots] tsne_{env}: {METHOD_NAMES[a]} seed {run.seed}, nearest-centroid "
              f"accuracy of z {acc:.3f} ({len(np.unique(task))} test tasks x {n})")
    drawn = [ax for ax in axes[0] if ax.collections]
    if drawn:
        drawn[-1].legend(title="task", fontsize=6, markerscale=3, loc="center left",
                         bbox_to_anchor=(1.0, 0.5))
    fig.suptitle(f"t-SNE of task representations, {PAPER_NAMES.get(env, env)} test tasks")
    save(fig, path, written)


def fig_ratio(cells, env: str, path: Path, written: list):
    """Sec. 5.4: one-shot return curves of GENTLE for each K1:K2, train and test tasks."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), squeeze=False, layout="constrained")
    for ax, split in zip(axes[0], SPLITS):
        absent = []
        for i, v in enumerate(GRIDS["ratio"][1](env)):
            runs = cells.get(v.key(env), [])
            c = curve(runs, f"{ABLATION_PROTOCOL}_{split}") if runs else None
            r = dict(v.fields)["ratio"]
            if c is None:
                absent.append(r)
            else:
                plot_band(ax, c, f"{r} (n={len(runs)})", color=plt.cm.viridis(i / len(RATIOS)))
        ax.set_title(f"{PAPER_NAMES.get(env, env)}, K1:K2, {PROTOCOL_NAMES[ABLATION_PROTOCOL]}, "
                     f"{split}")
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("return")
        if absent:
            ax.text(0.02, 0.02, f"{MISSING}: {', '.join(absent)}", transform=ax.transAxes,
                    fontsize=8, color="gray")
        if ax.lines:
            ax.legend(fontsize=8)
    fig.suptitle(BAND)
    save(fig, path, written)


def fig_tasks(cells, env: str, path: Path, written: list):
    """Sec. 5.4: final one-shot return against the number of training tasks; test solid,
    train dotted (as in the paper's figure)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4), layout="constrained")
    absent = []
    for split, style in (("test", "-"), ("train", ":")):
        xs, ms, ss = [], [], []
        for v in GRIDS["tasks"][1](env):
            runs = cells.get(v.key(env), [])
            n = dict(v.fields)["n_train_tasks"]
            if not runs:
                absent.append(n)
                continue
            m, s = mean_std([r.final[f"{ABLATION_PROTOCOL}_{split}"] for r in runs])
            xs.append(n)
            ms.append(m)
            ss.append(0.0 if math.isnan(s) else s)
        if xs:
            plot_band(ax, (np.array(xs), np.array(ms), np.array(ss)), split, linestyle=style,
                      marker="o", color="C0")
    ax.set_xticks(TASK_COUNTS)
    ax.set_xlabel("number of training tasks")
    ax.set_ylabel(f"{PROTOCOL_NAMES[ABLATION_PROTOCOL]} return")
    ax.set_title(f"{PAPER_NAMES.get(env, env)}: GENTLE, test tasks (solid), train tasks (dotted)"
                 f"\n{BAND}", fontsize=9)
    if absent:
        ax.text(0.02, 0.02, f"{MISSING}: {', '.join(map(str, sorted(set(absent))))} tasks",
                transform=ax.transAxes, fontsize=8, color="gray")
    ax.legend(fontsize=8)
    save(fig, path, written)


# ---------------------------------------------------------------------------------------------
# --commands and --collect
# ---------------------------------------------------------------------------------------------
def grid_commands(names: list, seeds: list | None, envs_: list | None, run_args: str = "",
                  done: dict | None = None, budget: str = "documented") -> list:
    """One command per run, in order family -> variant -> seed, at the family's `budget`; a
    run several grids share appears once. `seeds` None: the documented plan's (plan_seeds,
    PLAN_TASK_COUNTS). `done` (cell key -> counted runs, from `classify`): leave out the runs
    that already count (--missing)."""
    lines = []
    for name in (list(GRIDS) if "all" in names else names):
        fams, variants_of = GRIDS[name]
        for env in envs_ or fams:
            if name == "tasks" and len(envs.FAMILIES[env].train_ids) < max(TASK_COUNTS):
                raise ValueError(f"--commands tasks: {env} has only "
                                 f"{len(envs.FAMILIES[env].train_ids)} training tasks "
                                 f"(the ablation needs {max(TASK_COUNTS)})")
            plan = budget_of(env, budget)
            variants = variants_of(env)
            if name == "tasks" and seeds is None:
                variants = [v for v in variants
                            if dict(v.fields)["n_train_tasks"] in PLAN_TASK_COUNTS[plan]]
            for v in variants:
                have = {r.seed for r in (done or {}).get(v.key(env), [])}
                for s in (plan_seeds(name, env, v, budget, done) if seeds is None else seeds):
                    if s not in have:
                        lines.append(v.command(env, s, budget) +
                                     (f" {run_args}" if run_args else ""))
    return list(dict.fromkeys(lines))


SMALL_FILES = ("config.json", "metrics.csv", "final.json", "z_test.npz")  # never ckpt.pt


def collect_runs(src: Path, dst: Path) -> tuple[int, list]:
    """Copy the small files of every finished run (final.json present) from src into dst,
    keeping <env>/<algo>/<tag>/seed<k>. Returns (copied, skipped unfinished paths)."""
    copied, skipped = 0, []
    for cfg_path in sorted(src.rglob("config.json")):
        d = cfg_path.parent
        rel = d.relative_to(src)
        if not (d / "final.json").exists():
            skipped.append(rel)
            continue
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for name in SMALL_FILES:
            if (d / name).exists():
                shutil.copy2(d / name, dst / rel / name)
        copied += 1
    return copied, skipped


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------
def make_all(cfg: PlotConfig) -> dict:
    """Read <root>, write every table and figure. Returns {'tables': [...], 'figures': [...]}."""
    root = Path(cfg.root)
    out = Path(cfg.out or cfg.root)
    runs = load_runs(root)
    quick = quick_table(runs)  # before classify marks the runs for the documented budget
    cells = classify(runs, lambda env: budget_steps(env, cfg.budget))
    counted = budget_text(cfg.budget)
    tables = {
        "table1": table1(cells, runs, counted),
        "table1_ci": table1(cells, runs, counted, ci=True),
        "table3": table3(cells, runs, counted),
        "table4": table4(cells, runs, counted),
        "table4_ci": table4(cells, runs, counted, ci=True),
        "ratio": ablation_table(cells, runs, counted, "ratio", "K1:K2 sampling ratio, GENTLE",
                                "ratio"),
        "tasks": ablation_table(cells, runs, counted, "tasks", "Number of training tasks, "
                                "GENTLE (Train: the tasks trained on, the first n; Test: the "
                                "ten test tasks, unchanged)", "n_train_tasks"),
        "ml1": ml1_table(cells, runs, counted),
        "quick": quick,
        "runs": runs_table(runs, counted),
    }
    (out / "tables").mkdir(parents=True, exist_ok=True)
    written_tables = []
    for name, text in tables.items():
        (out / "tables" / f"{name}.md").write_text(text)
        written_tables.append(out / "tables" / f"{name}.md")
    figs, skipped = [], []
    fig_dir = out / "figures"
    chosen = env_list(cfg)
    fig_envs = [e for e in FAMILIES if not chosen or e in chosen]  # --envs; ML1: tables only
    for env in fig_envs:
        table1_runs = [r for a in METHODS for r in cells.get(V(a).key(env), [])]
        if table1_runs:
            fig_curves(cells, env, fig_dir / f"curves_{env}.png", figs)
        if any((root / r.path / "z_test.npz").exists() for r in table1_runs):
            fig_tsne(cells, env, cfg, root, fig_dir / f"tsne_{env}.png", figs)
        if not table1_runs:
            skipped.append(f"curves_{env}.png, tsne_{env}.png (no counted Table 1 run)")
        elif not figs or figs[-1].name != f"tsne_{env}.png":
            skipped.append(f"tsne_{env}.png (no z_test.npz in the counted Table 1 runs)")
    for grid, draw in (("ratio", fig_ratio), ("tasks", fig_tasks)):
        for env in fig_envs:
            if any(cells.get(v.key(env)) for v in GRIDS[grid][1](env)) and \
                    (env == ABLATION_ENV or env in ablation_envs(cells, GRIDS[grid][1])):
                draw(cells, env, fig_dir / f"{grid}_{env}.png", figs)
            elif env == ABLATION_ENV:
                skipped.append(f"{grid}_{env}.png (no counted run)")
    n_counted = sum(r.reason is None for r in runs)
    print(f"[plots] {root}: {len(runs)} runs found, {n_counted} counted (finished, at "
          f"{counted}); the others are listed with their reason in tables/runs.md")
    for p in written_tables + figs:
        print(f"[plots] wrote {p}")
    for s in skipped:
        print(f"[plots] not drawn: {s}")
    return {"tables": written_tables, "figures": figs}


def main(argv=None) -> int:
    cfg = parse_args(argv)
    if cfg.commands:
        if argv is None:
            bk.quiet_on_closed_pipe()
        done = classify(load_runs(Path(cfg.root)), lambda env: budget_steps(env, cfg.budget)) \
            if cfg.missing else None
        try:
            lines = grid_commands(cfg.commands,
                                  None if cfg.seeds == "plan" else parse_seeds(cfg.seeds),
                                  env_list(cfg) or None, cfg.run_args,
                                  done, cfg.budget)
        except ValueError as e:
            print(f"plots.py: error: {e}", file=sys.stderr)
            return 2
        print("\n".join(lines))
        return 0
    if cfg.collect:
        src, dst = Path(cfg.collect), Path(cfg.root)
        if src.resolve() == dst.resolve():
            print(f"plots.py: error: --collect {src} is --root itself", file=sys.stderr)
            return 2
        copied, skipped = collect_runs(src, dst)
        print(f"[plots] copied {copied} finished runs from {src} into {dst} "
              f"({', '.join(SMALL_FILES)}; never ckpt.pt)")
        for rel in skipped:
            print(f"[plots] skipped unfinished (no final.json): {src / rel}")
        return 0
    make_all(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
