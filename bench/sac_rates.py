"""Steady-state rate of `collect.py`'s training loop per family: one lock-step round (an env
step in every task) plus the round's SAC update(s), measured over `--rounds` rounds after
warm-up. `--preset cpu` (default): the task-conditioned expert of the MuJoCo families (one
batch across all tasks per update) and point_robot's per-task experts; `--preset paper` at CPU
sizes with `--sac` overrides, e.g. `--sac hidden=256,batch=256`.

    python bench/sac_rates.py [--rounds 200] [--families cheetah_vel,hopper_params]
"""
import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import collect  # noqa: E402
import envs  # noqa: E402


def rate(family: str, rounds: int, cfg: collect.SACConfig) -> float:
    """Rounds per second of collect.train_experts' loop (the same calls, no evaluation)."""
    fam = envs.get_family(family)
    agent = collect.make_sac(fam, cfg, "cpu")
    replay = collect.Replay(fam.n_tasks, 10_000, fam.obs_dim, fam.act_dim)
    venv = envs.TaskVecEnv(family, list(range(fam.n_tasks)), seed=0)
    obs, _ = venv.reset()
    warm = cfg.batch // fam.n_tasks + 10
    for i in range(warm + rounds):
        if i == warm:
            t0 = time.perf_counter()
        act = agent.act(obs, sample=True)
        nxt, rew, term, trunc, info = venv.step(act)
        replay.add(obs=obs, act=act, rew=rew, next_obs=info["final_obs"],
                   not_done=1.0 - term.astype(np.float32))
        obs = nxt
        if i >= warm // 2:
            for _ in range(cfg.updates_per_round if cfg.conditioned else 1):
                agent.update(**agent.batch(replay))
    return rounds / (time.perf_counter() - t0)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=200)
    p.add_argument("--families", default=",".join(envs.FAMILIES))
    p.add_argument("--preset", default="cpu", choices=("cpu", "paper"))
    p.add_argument("--sac", default="", help="SACConfig overrides, e.g. hidden=256,batch=256")
    a = p.parse_args()
    print(f"torch threads {torch.get_num_threads()}")
    for family in a.families.split(","):
        cfg = dataclasses.replace(collect.sac_preset(family, a.preset),
                                  **collect.parse_overrides(a.sac, collect.SACConfig))
        r = rate(family, a.rounds, cfg)
        kind = (f"conditioned, {cfg.updates_per_round} update(s) of {cfg.batch} across tasks"
                if cfg.conditioned else f"per-task, {cfg.batch} per task")
        print(f"{family:14s} {r:7.1f} rounds/s ({kind}, 2x{cfg.hidden}) -> {cfg.steps} rounds "
              f"= {cfg.steps / r / 3600:.2f} h")
