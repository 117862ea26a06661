"""Steady-state rate of `collect.py`'s training loop per family, CPU preset: one lock-step env
step for every task + one batched SAC update, measured over `--steps` iterations after warm-up.

    python bench/sac_rates.py [--steps 200] [--families cheetah_vel,hopper_params]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import collect  # noqa: E402
import envs  # noqa: E402


def rate(family: str, steps: int) -> float:
    fam = envs.get_family(family)
    cfg = collect.sac_preset(family, "cpu")
    n = fam.n_tasks
    agent = collect.SAC(n, fam.obs_dim, fam.act_dim, cfg)
    replay = collect.Replay(n, 10_000, fam.obs_dim, fam.act_dim)
    venv = envs.TaskVecEnv(family, list(range(n)), seed=0)
    obs, _ = venv.reset()
    for i in range(cfg.batch + steps + 10):
        if i == cfg.batch + 10:
            t0 = time.perf_counter()
        act = agent.act(obs, sample=True)
        nxt, rew, term, trunc, info = venv.step(act)
        replay.add(obs=obs, act=act, rew=rew, next_obs=info["final_obs"],
                   not_done=1.0 - term.astype(np.float32))
        obs = nxt
        if i >= cfg.batch:
            agent.update(**replay.sample(cfg.batch))
    return steps / (time.perf_counter() - t0)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--families", default=",".join(envs.FAMILIES))
    a = p.parse_args()
    print(f"torch threads {torch.get_num_threads()}")
    for family in a.families.split(","):
        r = rate(family, a.steps)
        steps = collect.sac_preset(family, "cpu").steps
        print(f"{family:14s} {r:7.1f} steps/s (all {envs.get_family(family).n_tasks} tasks; "
              f"1 env step + 1 SAC update each) -> CPU preset {steps} steps = "
              f"{steps / r / 3600:.1f} h")
