"""Run bookkeeping shared by every script: none of it is in the paper.

Seeds, files written atomically, the command line (config dataclasses -> flat flags with help and
defaults), run folders, the metrics CSV, checkpoint compatibility and data fingerprints. The
algorithm files (`gentle.py`, `baselines.py`, `collect.py`) import these helpers so that their
own code paths hold only what the paper describes.

Configs are dataclasses of groups (e.g. `gentle.Config` = experiment, data, schedule, networks,
TD3+BC, evaluation, TAE, relabeling, dynamics), each group a dataclass of fields with a one-line
docstring. On the command line and in `config.json` they are flat: `--steps-per-iter 400`,
`{"steps_per_iter": 400, ...}`; field names are unique across the groups of one config.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import os
import random
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import tyro


# ---------------------------------------------------------------------------------------------
# Seeds and files
# ---------------------------------------------------------------------------------------------
def set_seed(seed: int):
    """Seed python, numpy and torch (and CUDA when present)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def atomic_write(path: Path, write):
    """Call write(tmp_path) then rename onto `path`: readers never see a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save_json(path: Path, obj):
    atomic_write(path, lambda p: p.write_text(json.dumps(obj, indent=1)))


def torch_save(path: Path, obj):
    atomic_write(path, lambda p: torch.save(obj, p))


def fingerprint(x) -> str:
    """Short hash of an array's or tensor's bytes: files derived from a dataset carry it in
    their name, and final.json records it, so runs on other data can be told apart."""
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()[:10]


# ---------------------------------------------------------------------------------------------
# Grouped configs, flat on the command line and in config.json
# ---------------------------------------------------------------------------------------------
def _groups(cfg):
    return [getattr(cfg, f.name) for f in dataclasses.fields(cfg)]


def flat(cfg) -> dict:
    """{field: value} over all groups of a grouped config (what config.json holds)."""
    return {k: v for g in _groups(cfg) for k, v in dataclasses.asdict(g).items()}


def field_names(cls) -> list[str]:
    return list(flat(cls()))


def from_flat(cls, **values):
    """A grouped config from flat field values (unknown names are an error)."""
    unknown = set(values) - set(field_names(cls))
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {', '.join(sorted(unknown))}")
    cfg = cls()
    return replace(cfg, **values)


def replace(cfg, **values):
    """A copy of a grouped config with some flat fields changed."""
    groups = {}
    for f in dataclasses.fields(cfg):
        g = getattr(cfg, f.name)
        own = {k: v for k, v in values.items() if k in {x.name for x in dataclasses.fields(g)}}
        groups[f.name] = dataclasses.replace(g, **own)
    return dataclasses.replace(cfg, **groups)


def check_ranges(cfg, positive=(), nonneg=(), unit=()):
    """Raise ValueError naming the first flat field of `cfg` outside its range: > 0, >= 0 or
    in [0, 1]."""
    values = flat(cfg)
    for keys, ok, what in ((positive, lambda v: v > 0, "must be positive"),
                           (nonneg, lambda v: v >= 0, "must be >= 0"),
                           (unit, lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]")):
        for k in keys:
            if not ok(values[k]):
                raise ValueError(f"--{k.replace('_', '-')} {values[k]}: {what}")


class UserError(ValueError):
    """A mistake of the user's found at run time (e.g. a checkpoint of another configuration):
    the command line reports it in one line, exit code 2."""


def fail(message: str, prog: str | None = None):
    """A user mistake: one line on stderr, exit code 2, no traceback."""
    prog = prog or Path(sys.argv[0]).name
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def quiet_on_closed_pipe():
    """A listing piped into a reader that stops early (`| head`) ends like any Unix tool, without
    a BrokenPipeError traceback. Only for a script's own process, never an in-process call."""
    import signal
    if hasattr(signal, "SIGPIPE"):  # not on Windows
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)


_BOX = re.compile(r"[\u2500-\u257f]+")


def _one_line(panel: str) -> str:
    """tyro's multi-line error panel -> its message in one line (no box, no help repeat)."""
    lines = [_BOX.sub(" ", ln).strip() for ln in panel.splitlines()]
    lines = [ln for ln in lines if ln]
    keep = []
    for ln in lines[1:] if len(lines) > 1 else lines:  # lines[0]: the panel title
        if ln.startswith(("Argument helptext", "For full helptext", "usage:")):
            break
        keep.append(ln)
    return " ".join(keep) or " ".join(lines)


def preset_clash(preset: str, values: dict, keys) -> str:
    """The refusal when a preset (e.g. --quick) would override fields the user set."""
    return (f"--{preset} sets {', '.join(f'{k}={values[k]}' for k in keys)}; drop --{preset} "
            f"to choose {', '.join('--' + k.replace('_', '-') for k in keys)} yourself")


def cli(cls, argv=None, description: str = "", checks=None, presets=None):
    """Parse argv into the grouped config `cls` (tyro: every field a flat `--field-name` with
    its docstring and default in --help, grouped as the dataclass is). `checks(cfg)` may raise
    ValueError. `presets` {flag: {field: value}}: a preset flag given together with a flag of a
    field it sets is refused (even at that field's default). Any mistake ends in one line on
    stderr and exit code 2, before any work."""
    argv = sys.argv[1:] if argv is None else list(argv)
    flags = {a.split("=")[0] for a in argv}
    for preset, values in (presets or {}).items():
        if f"--{preset}" in flags:
            given = [k for k in values if {f"--{k.replace('_', '-')}",
                                           f"--no-{k.replace('_', '-')}"} & flags]
            if given:
                fail(preset_clash(preset, values, given))
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            cfg = tyro.cli(cls, args=argv, description=description,
                           config=(tyro.conf.OmitArgPrefixes,))
    except SystemExit as e:
        if e.code not in (0, None):
            fail(_one_line(err.getvalue()))
        raise
    if checks is not None:
        try:
            checks(cfg)
        except ValueError as e:
            fail(str(e))
    return cfg


# ---------------------------------------------------------------------------------------------
# Budgets (--budget): iterations E of Alg. 2 at the official 400 gradient steps each
# ---------------------------------------------------------------------------------------------
# paper: the official 500 x 400 = 200k gradient steps. cpu: 100 x 400 = 40k, the MuJoCo
# schedule read off the cheetah_vel curves of GENTLE and FOCAL (docs/mujoco.md): the shortest
# whose four returns lie within one paper std of the last evaluation of a run as long as 2.5 h
# allow on a 2-core CPU (two threads, one job at a time). The schedule is part of a run's
# settings: plots.py counts each family at its documented budget, never pooling budgets.
# ant_dir's curves (docs/mujoco.md) put FOCAL's plateau at ~48k, so its cpu budget is longer.
BUDGETS = {"paper": 500, "cpu": 100}
CPU_BUDGET_BY_FAMILY = {"ant_dir": 130}  # 52k gradient steps
STEPS_PER_ITER = 400  # S in Alg. 2 (official), the default of every budget


def budget_iterations(budget: str, env: str) -> int:
    """Iterations that --budget sets for family `env` (cpu: the family's own where it has one)."""
    return CPU_BUDGET_BY_FAMILY.get(env, BUDGETS["cpu"]) if budget == "cpu" else BUDGETS[budget]


# ---------------------------------------------------------------------------------------------
# Run folders: config.json, metrics.csv, ckpt.pt, final.json
# ---------------------------------------------------------------------------------------------
def provenance() -> dict:
    """This process's command and git commit ("dirty": uncommitted changes to tracked files;
    commit None outside a git checkout). Take it when a run starts: the code a process runs is
    the code it imported, and HEAD may move on while it trains."""
    root = Path(__file__).resolve().parent

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=root, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    commit = git("rev-parse", "HEAD") or None
    return {"command": "python " + shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "commit": commit, "dirty": bool(commit and git("status", "--porcelain", "-uno"))}


def run_dir(out_dir, env: str, algo: str, tag: str, seed: int) -> Path:
    return Path(out_dir) / env / algo / tag / f"seed{seed}"


def config_mismatch(saved: dict, now: dict, free=(), defaults: dict | None = None) -> list[str]:
    """Fields whose value differs between a checkpoint's config and this run's. A field the
    checkpoint lacks (added later) counts at its default; fields the checkpoint has but this
    config does not (another script's, or removed) are ignored; `free` fields may change."""
    defaults = defaults or {}
    return sorted(k for k in now if k not in free and saved.get(k, defaults.get(k)) != now[k])


def truncate_csv(path: Path, iteration: int):
    """Drop rows written after `iteration` (a resumed run redoes them)."""
    if path.exists():
        rows = list(csv.DictReader(open(path)))
        keep = [r for r in rows if int(r["iteration"]) <= iteration]
        if len(keep) != len(rows):
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(keep)


def append_csv(path: Path, row: dict):
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


# ---------------------------------------------------------------------------------------------
# Benchmarks
# ---------------------------------------------------------------------------------------------
def steps_per_second(step, seconds: float) -> float:
    """Calls of step() per second over `seconds`, after 5 warm-up calls."""
    for _ in range(5):
        step()
    t0, k = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        step()
        k += 1
    return k / (time.perf_counter() - t0)
