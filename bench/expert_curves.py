"""Evaluation return against wall time for the task-conditioned SAC expert (the MuJoCo CPU
preset) and for `--preset paper`'s per-task SAC at CPU sizes, each alone for the same time,
one after the other (run nothing else meanwhile). Each is `python collect.py` in a fresh data
folder, stopped after `--minutes`; its checkpoint's history gives (training seconds, rounds,
mean evaluation return) at every evaluation.

    python bench/expert_curves.py [--env cheetah_vel] [--minutes 20] [--threads 2]
                                  [--runs conditioned,per_task,onehot]
"""
import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import collect  # noqa: E402

RUNS = {  # name -> (what it is, collect.py arguments)
    "conditioned": ("conditioned expert, CPU preset (task parameters)", ["--preset", "cpu"]),
    "per_task": ("per-task experts, paper preset at 2x256, batch 256 per task", [
        "--preset", "paper", "--sac", "hidden=256,batch=256,lr=3e-4,seed_steps=2000,"
                                      "capacity=200000,eval_every=1000"]),
    "onehot": ("conditioned expert, CPU preset, one-hot task id",
               ["--preset", "cpu", "--sac", "task_code=onehot"]),
}


def curve(env: str, args: list, seconds: float, threads: int, data_dir: Path) -> dict:
    cmd = [sys.executable, str(ROOT / "collect.py"), "--env", env, "--data-dir", str(data_dir),
           "--threads", str(threads), "--kinds", "expert", "--no-use-experts", *args]
    try:
        subprocess.run(cmd, cwd=ROOT, timeout=seconds, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        pass  # stopped on time; the checkpoint holds every evaluation so far
    ck = torch.load(data_dir / env / "sac" / "ckpt.pt", weights_only=False)
    return {**ck["history"], "updates": ck["agent"]["updates"], "step_at_ckpt": ck["step"]}


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="cheetah_vel")
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", default="conditioned,per_task", help=f"of {', '.join(RUNS)}")
    a = p.parse_args()
    for run in a.runs.split(","):
        name, args = RUNS[run]
        with tempfile.TemporaryDirectory() as d:
            h = curve(a.env, args, 60 * a.minutes, a.threads, Path(d))
        print(f"{a.env}, {name}: {h['updates']} updates in the checkpointed "
              f"{h['step_at_ckpt']} rounds; random policy {np.mean(h['random']):.1f}")
        for s, r, w in zip(h["step"], h["returns"], h.get("wall", [])):
            print(f"  {w:7.0f} s  round {s:7d}  return {np.mean(r):8.1f} (min {np.min(r):.1f})",
                  flush=True)
