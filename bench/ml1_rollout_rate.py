"""Cost of an ML1 scripted-expert collection: wall time per 500-step episode round of
`collect.rollout` (recording on, as `collect.py` writes datasets) with the family's scripted
policy at the expert noise, for `--tasks` tasks and `--episodes` episodes per task. A constant
time per round means the collection's cost is linear in the episodes; ms per env step is the
figure to multiply by a collection's steps (docs/metaworld.md).

    python bench/ml1_rollout_rate.py [--env ml1_reach] [--tasks 2] [--episodes 45]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import collect  # noqa: E402
import envs  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="ml1_reach", choices=sorted(collect.SCRIPTED))
    ap.add_argument("--tasks", type=int, default=2, help="the first n tasks (1-50)")
    ap.add_argument("--episodes", type=int, default=45, help="episodes per task")
    args = ap.parse_args()
    fam = envs.get_family(args.env)
    if not 1 <= args.tasks <= fam.n_tasks:
        ap.error(f"--tasks {args.tasks}: choose 1-{fam.n_tasks}")
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes}: choose at least 1")
    tasks = list(range(args.tasks))
    policy = collect.scripted_policy(args.env, tasks, collect.EXPERT_NOISE, seed=0)
    marks, calls = [], [0]

    def timed(obs):  # every env steps once per call: a round ends every max_steps calls
        if calls[0] % fam.max_steps == 0:
            marks.append(time.perf_counter())
        calls[0] += 1
        return policy(obs)

    collect.rollout(args.env, tasks, timed, args.episodes, seed=0, record=True)
    marks.append(time.perf_counter())
    per_round = np.diff(marks)                      # [episodes] seconds per episode round
    ms = 1000 * per_round / (args.tasks * fam.max_steps)
    half = len(per_round) // 2
    print(f"{args.env}: {args.tasks} tasks x {args.episodes} episodes of {fam.max_steps} steps")
    print("seconds per episode round:", " ".join(f"{x:.2f}" for x in per_round))
    print(f"ms per env step: mean {ms.mean():.3f}, first half {ms[:half].mean():.3f}, "
          f"second half {ms[half:].mean():.3f}" if half else f"ms per env step: {ms.mean():.3f}")


if __name__ == "__main__":
    main()
