"""The CPU schedule's rule (docs/mujoco.md, "The schedule"): how far each evaluation of a run
lies from the run's last evaluation, in the paper's stds (Table 1, the same method and family),
and the shortest schedule whose four returns are all within one std of it. A run at a constant
learning rate is a prefix of any longer one, so its metrics.csv gives every shorter schedule,
and `--until` reads a longer run as the shorter one it continued (the same evaluations).

    python bench/schedule_check.py results/cheetah_vel/gentle/paper/seed0 [more run dirs]
    python bench/schedule_check.py --until 40000 results/ant_dir/gentle/curve/seed0
"""
import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import plots  # noqa: E402  (owner of the paper's numbers)

RETURNS = ("given_context_train", "given_context_test", "one_shot_train", "one_shot_test")


def check(run: Path, until: int = 0) -> tuple[list, int]:
    """-> rows (grad_steps, {return: distance in stds}) and the shortest steps within one;
    `until` > 0 drops the evaluations after that many gradient steps first."""
    cfg = json.loads((run / "config.json").read_text())
    stds = plots.paper_stds(cfg["env"], plots.V(cfg.get("algo") or "gentle"))  # Table 1
    with open(run / "metrics.csv") as f:
        evals = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]
    evals = [e for e in evals if not until or e["grad_steps"] <= until]
    if not evals:
        raise ValueError(f"{run}: no evaluation at or before {until} gradient steps")
    last = evals[-1]
    rows = [(int(e["grad_steps"]), {k: abs(e[k] - last[k]) / stds[k] for k in stds})
            for e in evals]
    shortest = next(steps for steps, d in rows if all(v <= 1.0 for v in d.values()))
    return rows, shortest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run folders with config.json and "
                                                       "metrics.csv")
    p.add_argument("--until", type=int, default=0, metavar="STEPS",
                   help="read each run as stopped at this many gradient steps: its evaluations "
                        "after STEPS are dropped and the last one kept is the reference "
                        "(default: 0, the whole run)")
    args = p.parse_args(argv)
    if args.until < 0:
        p.error(f"--until {args.until}: give a number of gradient steps >= 0")
    for run in args.runs:
        if not (run / "metrics.csv").is_file() or not (run / "config.json").is_file():
            p.error(f"{run}: no config.json and metrics.csv there")
        try:
            rows, shortest = check(run, args.until)
        except ValueError as e:
            p.error(str(e))
        keys = [k for k in RETURNS if k in rows[0][1]]
        print(f"{run}: last evaluation at {rows[-1][0]} steps; distance in paper stds "
              f"({', '.join(keys)})")
        for steps, d in rows:
            within = "  within" if all(v <= 1.0 for v in d.values()) else ""
            print(f"  {steps:>7} " + " ".join(f"{d[k]:6.2f}" for k in keys) + within)
        print(f"  shortest within one paper std: {shortest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
