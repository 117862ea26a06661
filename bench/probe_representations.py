"""Probes of a finished run's task representation and of how its meta-policy uses it (the
figures behind docs/baselines.md's CORRO discussion). For each run directory (with ckpt.pt):

  z spread   within-task RMS spread of z from C random expert transitions of a training task
             (C = 20, one point_robot episode, and 256, the training context) against the mean
             distance between task centroids;
  z use      on the training tasks' expert data: mean |pi(s, z) - a_data| and min Q(s, pi, z)
             with the task's own z, another task's z and z = 0, and Q of the data's actions;
  task probe R^2 on the test tasks of a linear map z -> the task's parameters fitted on the
             training tasks (z from 256 expert transitions; the parameters as
             envs.task_codes gives them: point_robot's goal, cheetah_vel's speed, ant_dir's
             (cos, sin) of the angle, hopper / walker's log-multipliers); with the run's
             z_test.npz, the same map's R^2 on the test tasks' z from online context (collected
             by the meta-policy, Sec. 5.3) and how far those lie from the expert-context z.
             Where the training tasks are no more than z's dimensions + 1 (hopper / walker:
             10 tasks, latent 10) the fit interpolates them, the least-norm one, and says so.
             Where the test tasks are the training tasks (cheetah_dir) there is no probe, but
             the online z's distance from the expert-context z is still printed;
  negatives  (CORRO with the CVAE) how far the CVAE's negative rewards fall from the anchor's
             reward, and, on point_robot, how far the true rewards of the other training tasks
             at the same (s, a) do (r = -||s' - goal||);
  model err  (--model-error; GENTLE on ant_dir) the error of the pre-trained reward models M_i
             on one D_aug of Algorithm 1 as the run builds it (its ratio, its policy's
             actions), split into pairs whose state comes from the ego dataset and from the
             other tasks' datasets; the true reward of task i at (s, a) by one simulated step
             from s (the ant's dynamics do not depend on its x, y, which the observation
             omits). Sec. 5.4 blames the large ratios' drop on this error. Loads the run's
             cached ensembles, or trains them (minutes) when the cache is missing;
  episodes   (--episodes N) N single-episode evaluations of the training tasks per protocol,
             at evaluation seeds 0..N-1: the first episode of gentle.evaluate's protocol, each
             with its own online context one-shot; per task the mean, its standard error and
             the range, and the mean over tasks with its standard error. A 3-episode
             final.json cell is one draw from this spread (cheetah_dir: a task-blind policy
             that runs either way, set by the initial state, returns +-1500 per episode);
  returns    (with the run's final.json) R^2 over all tasks of a linear fit of the per-task
             final returns on the task parameters: a policy that ignores the task behaves
             alike everywhere, so on ant_dir it walks one way and returns A cos(theta - phi) + c
             (R^2 near 1, A and phi printed); a task-following one returns alike on every task.
             Skipped where the tasks are no more than the unknowns (hopper / walker: 20 tasks,
             41 / 65 parameters), which any returns would fit with R^2 1.
             On ant_dir it also lists the tasks (id, direction) whose return is below 0;
  context    (where data/<env>/medium.npz, mixed.npz exist; Table 4) z of the training tasks
             from the medium / mixed behaviour policies' context: their spread, how far their
             centroids lie from the expert-context ones (in units of the distance between
             tasks), and mean |pi(s, z) - a_data| on expert states with such a z.

    python bench/probe_representations.py runs/point_robot/corro/TAG/seed0 [more run dirs]
    python bench/probe_representations.py runs/.../seed0/ckpt_it50.pt  (a checkpoint file)
    python bench/probe_representations.py results/ant_dir/*/paper/seed0  (returns only)
    python bench/probe_representations.py --model-error runs/ant_dir/gentle/ratio1-15/seed0
    python bench/probe_representations.py --episodes 10 runs/cheetah_dir/corro/paper/seed0
"""
import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import baselines  # noqa: E402
import bookkeeping as bk  # noqa: E402
import collect  # noqa: E402
import envs  # noqa: E402
import gentle  # noqa: E402
import plots  # noqa: E402


def load_run(run: Path):
    ck = torch.load(run if run.is_file() else run / "ckpt.pt", map_location="cpu",
                    weights_only=False)
    algo = ck["config"].get("algo") or "gentle"
    C, resolve, make = (gentle.Config, gentle.resolve, gentle.make_agent) if algo == "gentle" \
        else (baselines.BaselineConfig, baselines.resolve, baselines.make_agent)
    fields = set(bk.field_names(C))
    cfg = resolve(bk.from_flat(C, **{k: v for k, v in ck["config"].items() if k in fields}))
    fam = envs.get_family(cfg.run.env)
    agent = make(cfg, fam, torch.device("cpu"))
    agent.load_state_dict(ck["agent"])
    return cfg, fam, agent


def with_bias(x):  # [n, d] -> [n, d + 1] float64 (float32 fits moved their last digits
    # from one identical run to the next, and cannot resolve z that differ by 2e-5)
    x = torch.as_tensor(x, dtype=torch.float64)
    return torch.cat([x, torch.ones(len(x), 1, dtype=torch.float64)], 1)


def r_squared(pred, target):  # [n, d] or [n]: 1 - residual / total sum of squares
    return 1 - ((pred - target) ** 2).sum() / ((target - target.mean(0)) ** 2).sum()


def interpolates(A):  # A [n, k] with its bias column: as many unknowns as rows fit any target
    return len(A) <= A.shape[1]


def return_fit(returns, codes):
    """Least squares returns [n] ~ codes [n, d] @ w + c -> (w [d], c, R^2)."""
    A = with_bias(codes)
    r = torch.as_tensor(returns, dtype=torch.float64)
    sol = torch.linalg.lstsq(A, r[:, None]).solution[:, 0]
    return sol[:-1], float(sol[-1]), float(r_squared(A @ sol, r))


def task_probe(z, codes, z_test, codes_test):
    """Least squares codes [T, d] ~ z [T, m] @ W + b, scored on new tasks (z_test [n, m],
    codes_test [n, d]) -> (W [m + 1, d], R^2 on the new tasks, exact). exact: T <= m + 1, the
    fit interpolates the training tasks (the least-norm interpolant)."""
    A = with_bias(z)
    w = torch.linalg.lstsq(A, torch.as_tensor(codes, dtype=torch.float64)).solution
    g = torch.as_tensor(codes_test, dtype=torch.float64)
    return w, float(r_squared(with_bias(z_test) @ w, g)), interpolates(A)


def mean_between(cent):
    """cent [T, m] -> the mean distance between two different tasks' centroids."""
    return torch.cdist(cent, cent)[~torch.eye(len(cent), dtype=torch.bool)].mean()


def spread(zs):
    """zs [T, S, m], S draws of z per task -> (RMS within-task spread, centroids [T, m], mean
    distance between centroids)."""
    cent = zs.mean(1)
    return zs.var(1).sum(-1).mean().sqrt(), cent, mean_between(cent)


def centroid_shift(ref, other):
    """Mean distance of each task's centroid in `other` [T, m] from its centroid in `ref`
    [T, m], in units of ref's mean distance between tasks (0: context-independent z; about 1:
    as far as another task)."""
    return float((other - ref).norm(dim=-1).mean() / mean_between(ref))


def final_of(run: Path, n_train: int) -> dict:
    """final.json's per-task returns, train read as plots.py reads them (the n tasks trained on)."""
    return plots.trained_tasks_only(json.loads((run / "final.json").read_text()),
                                    n_train)["per_task"]


def print_return_fit(per_task: dict, env: str, train_ids: list, test_ids: list):
    codes = envs.task_codes(env)
    new_test = test_ids != train_ids  # cheetah_dir tests on its training tasks
    ids = train_ids + (test_ids if new_test else [])
    for proto in ("given_context", "one_shot"):
        ret = per_task[f"{proto}_train"] + (per_task[f"{proto}_test"] if new_test else [])
        if interpolates(with_bias(codes[ids])):  # an in-sample R^2 would be 1 whatever the returns
            print(f"  returns, {proto:>13}: no linear fit ({len(ids)} tasks, "
                  f"{codes.shape[1]} task parameters + 1 unknowns)")
            continue
        w, c, r2 = return_fit(ret, codes[ids])
        line = f"  returns, {proto:>13}: linear fit on the task parameters R^2 {r2:.3f}, c {c:.1f}"
        if env == "ant_dir":  # w = A (cos phi, sin phi)
            phi = torch.rad2deg(torch.atan2(w[1], w[0])) % 360
            line += f", A {w.norm():.1f}, phi {phi:.0f} deg"
            deg = np.degrees(np.arctan2(codes[ids, 1], codes[ids, 0])) % 360
            below = [f"{i} ({a:.0f} deg)" for i, a, x in zip(ids, deg, ret) if x < 0]
            line += f"; below 0 (walking away): {', '.join(below) or 'none'}"
        print(line)


@torch.no_grad()
def probe(run: Path, n: int = 2000):
    cfg, fam, agent = load_run(run)
    data = gentle.load_data(cfg, fam, torch.device("cpu"))
    d, use_next = data["train"], fam.defaults.use_next_obs
    policy, critics = agent.backbone.policy, agent.backbone.critics
    T = len(d.task_ids)
    rows = torch.arange(T)

    def z_of(C, src=d):  # z of every training task from C random transitions of src -> [T, m]
        return agent.infer_z(gentle.context_of(src.gather(rows, src.index(rows, C)), use_next))

    it = torch.load(run if run.is_file() else run / "ckpt.pt", map_location="cpu",
                    weights_only=False)["iteration"]
    print(f"{run} ({agent.algo}, {cfg.run.env}, {T} training tasks, iteration {it})")
    for C in (fam.max_steps, cfg.schedule.context):
        zs = torch.stack([z_of(C) for _ in range(200)], 1)                   # [T, 200, m]
        within, cent, between = spread(zs)
        print(f"  z spread, C={C}: within-task {within:.3f}, between centroids {between:.4g}"
              f" (ratio {within / between:.3f}), mean |z| {cent.norm(dim=-1).mean():.3f}")
    cent_expert = cent                          # [T, m], the centroids at the training context
    z = z_of(cfg.schedule.context)                                           # [T, m]
    dt = data["eval_test"]
    rt = torch.arange(len(dt.task_ids))
    z_test = agent.infer_z(gentle.context_of(dt.gather(rt, dt.index(rt, cfg.schedule.context)),
                                             use_next))                      # [T_test, m]
    codes = torch.as_tensor(envs.task_codes(cfg.run.env), dtype=torch.float64)  # [n, d]
    g, w = codes[dt.task_ids], None
    if set(dt.task_ids) - set(d.task_ids):
        # are the task's parameters a linear function of z, beyond the training tasks?
        w, r2, exact = task_probe(z, codes[d.task_ids], z_test, g)           # w [m+1, d]
        print(f"  task probe: linear z -> task parameters fitted on the {T} training tasks, "
              f"R^2 on the {len(dt.task_ids)} test tasks {r2:.3f}"
              + (f" (an exact fit: {T} tasks, {z.shape[1] + 1} unknowns per parameter; "
                 "the least-norm one)" if exact else ""))
    if not run.is_file() and (run / "z_test.npz").exists():
        # Sec. 5.3's z, from context the meta-policy collected itself (z = 0): does it land
        # where the same task's expert context puts it? (Also where test = training tasks.)
        zo = torch.as_tensor(np.load(run / "z_test.npz")["z"]).double().mean(1)  # [T_test, m]
        r2o = "" if w is None else f"task probe R^2 {r_squared(with_bias(zo) @ w, g):.3f}; "
        print(f"  online z (z_test.npz): {r2o}mean distance from the same task's "
              f"expert-context z {centroid_shift(z_test, zo):.2f} x that between test tasks")
    b = d.sample(rows, n)
    expand = lambda zz: zz[:, None].expand(-1, n, -1)  # noqa: E731
    for name, zz in (("own z", z), ("other task's z", z.roll(1, 0)),
                     ("z = 0", torch.zeros_like(z))):
        a = policy(b["obs"], expand(zz), deterministic=True)
        q = critics(b["obs"], a, expand(zz)).min(0).values.mean()
        print(f"  z use, {name:>14}: |pi - a_data| {(a - b['act']).abs().mean():.3f}, "
              f"Q(s, pi) {q:.2f}")
    a_own, a_other = (policy(b["obs"], expand(zz), deterministic=True) for zz in (z, z.roll(1, 0)))
    print(f"  z use, |pi(own z) - pi(other task's z)| {(a_own - a_other).abs().mean():.3g}")
    q_data = critics(b["obs"], b["act"], expand(z)).min(0).values.mean()
    print(f"  z use, Q(s, a_data) with own z: {q_data:.2f}")
    cvae = getattr(agent.encoder, "cvae", None)
    if cvae is not None:  # its weights come from the checkpoint
        gap = baselines.negative_gap(cvae, data["ctx"])
        print(f"  negatives: CVAE mean |r~ - r| {gap['mean_abs_gap']:.3f}, std at a fixed "
              f"(s, a) {gap['std_at_sa']:.3f}")
        if cfg.run.env == "point_robot":
            c = data["ctx"]
            mean, std = (torch.as_tensor(x) for x in data["norm"])
            goals = torch.tensor([fam.tasks[t]["goal"] for t in c.task_ids])  # [T, 2]
            p = c.gather(rows, c.index(rows, 500))
            nxt = p["next_obs"] * std + mean                                  # raw s'
            r_all = -(nxt[:, :, None] - goals[None, None]).norm(dim=-1)       # [T, 500, T]
            other = (r_all - p["rew"][..., None]).abs().sum(-1) / (T - 1)
            print(f"  negatives: true rewards of the other training tasks at the same (s, a): "
                  f"mean |r_j - r| {other.mean():.3f}, std over tasks {r_all.std(-1).mean():.3f}")
    if not run.is_file() and (run / "final.json").exists():  # the last checkpoint's returns
        print_return_fit(final_of(run, len(d.task_ids)), cfg.run.env, list(d.task_ids),
                         list(data["eval_test"].task_ids))
    # Table 4: does z depend on who collected the context? The same tasks' context from the
    # medium / mixed behaviour policies against the expert context of the z spread lines. On a
    # forked RNG, so that the other figures (and --model-error's) draw what they drew without it
    with torch.random.fork_rng():
        for kind in collect.DATA_KINDS[1:]:
            if not collect.dataset_paths(cfg.run.data_dir, cfg.run.env, kind)[0].exists():
                continue
            other = gentle.load_data(replace(cfg, data=replace(cfg.data, context_data=kind)), fam,
                                     torch.device("cpu"))["ctx"]
            zk = torch.stack([z_of(cfg.schedule.context, other) for _ in range(200)], 1)
            within, cent_k, between = spread(zk)
            a = policy(b["obs"], expand(zk[:, 0]), deterministic=True)  # one draw, as "own z"
            print(f"  {kind} context, C={cfg.schedule.context}: within-task {within:.3f}, between "
                  f"centroids {between:.4g} (ratio {within / between:.3f}); its centroids "
                  f"{centroid_shift(cent_expert, cent_k):.2f} x the expert between-task distance "
                  f"from the expert-context ones; |pi - a_data| with its z "
                  f"{(a - b['act']).abs().mean():.3f}")


@torch.no_grad()
def episode_spread(run: Path, n: int):
    """n single-episode evaluations per protocol of the training tasks (seeds 0..n-1)."""
    cfg, fam, agent = load_run(run)
    data = gentle.load_data(cfg, fam, torch.device("cpu"))
    d = data["eval_train"]

    def one(protocol, seed):  # one-shot's stochastic actions draw from torch's RNG: seeded
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return gentle.evaluate(agent, cfg.run.env, d.task_ids, protocol, data["norm"], d,
                                   seed, torch.device("cpu"), episodes=1)[0]

    for protocol in ("given_context", "one_shot"):
        r = np.array([one(protocol, seed) for seed in range(n)])            # [n, T]
        se = r.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.full(r.shape[1], np.nan)
        m = r.mean(1)  # [n] the mean over tasks, as a final.json cell averages them
        print(f"  episodes, {protocol:>13}: {n} per training task, mean ± s.e. (min .. max): "
              + "; ".join(f"{t} {mt:.1f} ± {st:.1f} ({lo:.0f} .. {hi:.0f})" for t, mt, st, lo, hi
                          in zip(d.task_ids, r.mean(0), se, r.min(0), r.max(0)))
              + f"; over tasks {m.mean():.1f} ± "
              + (f"{m.std(ddof=1) / np.sqrt(n):.1f}" if n > 1 else "nan"))


def ant_dir_rewards(env, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """True rewards of env's task at raw ant_dir observations [P, 27] and actions [P, 8]: one
    simulated step from each state, placed at x = y = 0 (obs = qpos[2:], qvel)."""
    out = np.empty(len(obs))
    for k, (o, a) in enumerate(zip(obs, act)):
        env.set_state(np.concatenate([[0.0, 0.0], o[:13]]), o[13:])
        out[k] = env.step(a)[1]
    return out


@torch.no_grad()
def model_error(run: Path):
    """|M_i(s, a) - r_i(s, a)| on one D_aug (Alg. 1), ego states against other tasks' states."""
    cfg, fam, agent = load_run(run)
    if agent.algo != "gentle" or cfg.run.env != "ant_dir":
        bk.fail(f"{run}: --model-error needs a GENTLE run on ant_dir (this is {agent.algo} on "
                f"{cfg.run.env})")
    if cfg.relabeling.probing != "exact":
        bk.fail(f"{run}: --model-error reads D_aug as --probing exact builds it (this run: "
                f"--probing {cfg.relabeling.probing})")
    data = gentle.load_data(cfg, fam, torch.device("cpu"))
    with torch.random.fork_rng(devices=[]):  # as gentle.train: the cache key is the seed's
        torch.manual_seed(cfg.run.seed)
        dyn = gentle.get_dynamics(cfg, fam, data["ctx"])
    aug = gentle.relabel(data["ctx"], dyn, agent.encoder, agent.backbone, cfg.relabeling)
    mean, std = data["norm"]
    obs = aug["obs"].numpy() * std + mean                                    # raw s [T, P, 27]
    act, pred = aug["act"].numpy(), aug["rew"].numpy()                       # [T, P, 8], [T, P]
    true = np.empty_like(pred)
    env = fam.make(data["train_ids"][0]).unwrapped
    env.reset(seed=0)
    for i, task in enumerate(data["train_ids"]):
        env.set_task(task)
        true[i] = ant_dir_rewards(env, obs[i], act[i])
    err = np.abs(pred - true)
    ego = (aug["src"] == torch.arange(len(err))[:, None]).numpy()
    print(f"  model error ({aug['n_ego']} ego + {aug['n_other']} other-task pairs per task, "
          f"ratio {cfg.relabeling.ratio}): mean |M_i - r_i| ego {err[ego].mean():.3f}, other "
          f"tasks {err[~ego].mean():.3f}; std of r_i over D_aug {true.std():.3f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--model-error", action="store_true",
                   help="also the reward models' error on ego and other-task probing states "
                        "(GENTLE on ant_dir; trains the ensembles when they are not cached)")
    p.add_argument("--episodes", type=int, default=0, metavar="N",
                   help="also N single-episode evaluations of the training tasks per protocol "
                        "(seeds 0..N-1): per task the mean, its standard error and the range, "
                        "the spread that a 3-episode final.json value is drawn from [0: none]")
    torch.set_num_threads(1)
    args = p.parse_args(argv)
    if args.episodes < 0:
        bk.fail(f"--episodes {args.episodes}: give a number of episodes >= 1, or 0 for none")
    for r in args.runs:
        torch.manual_seed(0)  # a run's figures do not depend on the runs probed before it
        if r.is_file() or (r / "ckpt.pt").exists():
            probe(r)
            if args.model_error:
                model_error(r)
            if args.episodes:
                episode_spread(r, args.episodes)
        elif (r / "final.json").exists() and args.episodes:
            bk.fail(f"{r}: --episodes evaluates the policy, which needs the run's ckpt.pt "
                    f"(runs/..., not results/...)")
        elif (r / "final.json").exists():  # a committed result: its returns only
            cfg = json.loads((r / "config.json").read_text())
            fam = envs.get_family(cfg["env"])
            print(f"{r} ({cfg.get('algo', 'gentle')}, {cfg['env']}, final.json only)")
            train_ids = fam.train_ids[:cfg.get("n_train_tasks") or fam.n_train]
            print_return_fit(final_of(r, len(train_ids)), cfg["env"], train_ids, fam.test_ids)
        else:
            bk.fail(f"{r}: no ckpt.pt or final.json (a run directory under "
                    f"runs/<env>/<algo>/<tag>/seed<k> or results/..., or a checkpoint file)")


if __name__ == "__main__":
    main()
