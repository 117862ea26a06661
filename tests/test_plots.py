"""plots.py on a small synthetic results folder: cells, means and stds, what is not counted,
figures as files, the command grid, --collect and CLI errors."""

import csv
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

import baselines
import bookkeeping as bk
import gentle
import plots

HEADLINE = ("given_context_train", "given_context_test", "one_shot_train", "one_shot_test")


def resolved(env="point_robot", algo="gentle", **over) -> dict:
    """config.json as gentle.py / baselines.py write it (their own resolve, no training), at
    the family's documented budget unless told otherwise."""
    if not over.get("quick"):
        over.setdefault("budget", plots.budget_of(env))
    if algo == "gentle":
        return bk.flat(gentle.resolve(gentle.make_config(env=env, **over)))
    return bk.flat(baselines.resolve(baselines.make_config(env=env, algo=algo, **over)))


def write_run(root, cfg: dict, value: float | None, tag="t", z_tasks=0):
    """A run directory. value: every headline metric is value + offset (None: unfinished)."""
    algo = cfg.get("algo") or "gentle"
    d = root / cfg["env"] / algo / tag / f"seed{cfg['seed']}"
    d.mkdir(parents=True)
    cfg = {**cfg, "tag": tag}
    (d / "config.json").write_text(json.dumps(cfg))
    total = cfg["iterations"] * cfg["steps_per_iter"]
    vals = {k: (value or 0.0) + i for i, k in enumerate(HEADLINE)}  # distinct per metric
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["iteration", "grad_steps", *HEADLINE, "critic_loss"])
        w.writeheader()
        for frac in (0.5, 1.0) if value is not None else (0.5,):
            w.writerow({"iteration": int(cfg["iterations"] * frac),
                        "grad_steps": int(total * frac), "critic_loss": 0.1,
                        **{k: v * frac for k, v in vals.items()}})
    if value is not None:
        per_task = {k: [v - 1.0, v + 1.0] * 5 for k, v in vals.items()}  # 10 tasks, mean v
        (d / "final.json").write_text(json.dumps({**vals, "per_task": per_task,
                                                  "grad_steps": total,
                                                  "iteration": cfg["iterations"],
                                                  "env": cfg["env"], "algo": algo,
                                                  "seed": cfg["seed"], "tag": tag}))
    if z_tasks:  # z [tasks, 6, latent] around a per-task centre, task [tasks * 6]
        rng = np.random.default_rng(cfg["seed"])
        z = rng.normal(size=(z_tasks, 1, 5)) * 3 + rng.normal(size=(z_tasks, 6, 5)) * 0.1
        np.savez(d / "z_test.npz", z=z.astype(np.float32), task=np.repeat(np.arange(10, 10 +
                                                                                    z_tasks), 6))
    return d


GC = [1.0, 2.0, 4.0]  # given_context_train of the three counted point_robot GENTLE seeds


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    for s, v in enumerate(GC):
        cfg = resolved(seed=s)
        if s == 2:  # written before the bf16 field existed: counts with the bf16=False runs
            del cfg["bf16"]
        write_run(root, cfg, v, tag="paper", z_tasks=10)
    write_run(root, resolved(seed=6, bf16=True), 600.0, tag="bf16")           # other setting
    write_run(root, resolved(seed=3, quick=True), 1000.0, tag="short")       # 3k steps
    write_run(root, resolved(seed=4, quick=True, bf16=True), 2000.0, tag="a_bf16")  # a tie
    for s in (0, 1):  # --quick baselines on a MuJoCo family (tables/quick.md only)
        write_run(root, resolved("cheetah_vel", "corro", seed=s, quick=True), -100.0 * (s + 1),
                  tag="quick")
    write_run(root, resolved(seed=4), None, tag="paper")                      # unfinished
    write_run(root, resolved(seed=5, relabel_frac=0.5), 500.0, tag="rf05")    # other setting
    write_run(root, resolved(seed=0), 700.0, tag="rerun")                     # duplicate seed 0
    for s in (0, 1):
        write_run(root, resolved(algo="focal", seed=s), 10.0 * (s + 1), tag="paper", z_tasks=10)
        write_run(root, resolved(seed=s, objective="contrastive"), -s, tag="contrastive")
        write_run(root, resolved("ant_dir", "focal", seed=s, context_data="medium"), 100.0 + s,
                  tag="ctx_medium")
        write_run(root, resolved("ant_dir", seed=s, ratio="1:0"), 50.0 * s, tag="ratio1-0")
    write_run(root, resolved(seed=0, relabel=False, policy_relabel=False), -7.0, tag="norel")
    write_run(root, resolved("ant_dir", seed=0), 300.0, tag="paper")
    write_run(root, resolved("ant_dir", seed=0, n_train_tasks=4), 200.0, tag="tasks4")
    write_run(root, resolved("ant_dir", seed=1, budget="paper"), 900.0, tag="paper200k")
    drawn = {}  # figure name -> [(axes title, [(label, x, y) per line], n scatter sets)]
    save = plots.save

    def record(fig, path, written):
        drawn[path.name] = [(ax.get_title(), [(ln.get_label(), ln.get_xdata(), ln.get_ydata())
                                              for ln in ax.lines], len(ax.collections))
                            for ax in fig.axes]
        save(fig, path, written)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(plots, "save", record)
        out = plots.make_all(plots.PlotConfig(root=str(root), tsne_per_task=6,
                                              tsne_perplexity=5))
    out["drawn"] = drawn
    return root, out, {p.stem: p.read_text() for p in out["tables"]}


def row(text: str, *first: str) -> list[str]:
    """The cells of the first markdown row that starts with these cells."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[:len(first)] == list(first):
            return cells
    raise AssertionError(f"no row {first} in:\n{text}")


def test_table1_cell_is_mean_and_sample_std_over_counted_seeds(made):
    _, _, t = made
    gc = row(t["table1"].split("## One-shot")[0], "Point-Robot", "Train")
    m, s = np.mean(GC), np.std(GC, ddof=1)
    assert gc[8] == f"{m:.2f} ± {s:.2f} (n=3)" and gc[9] == "-6.46 ± 1.57"  # GENTLE | paper
    assert f"{np.std(GC):.2f}" not in gc[8]  # not the population std
    os_test = np.array(GC) + 3  # one_shot_test = value + 3 in write_run
    r = row(t["table1"].split("## One-shot")[1], "Point-Robot", "Test")
    assert r[8] == f"{os_test.mean():.2f} ± {os_test.std(ddof=1):.2f} (n=3)"
    assert r[2] == f"{18.0:.2f} ± {np.std([13, 23], ddof=1):.2f} (n=2)"  # FOCAL: 10+3, 20+3
    assert "ddof=1" in t["table1"]


def test_stratified_bootstrap_resamples_seeds_within_tasks():
    same = np.tile(np.arange(10.0), (3, 1))          # 3 seeds that agree on every task
    assert plots.stratified_bootstrap(same) == (4.5, 4.5)
    rng = np.random.default_rng(0)
    few, many = rng.normal(size=(2, 10)), rng.normal(size=(40, 10))
    lo, hi = plots.stratified_bootstrap(many)
    assert lo < many.mean() < hi
    assert hi - lo < np.subtract(*plots.stratified_bootstrap(few)[::-1])  # more seeds: tighter


def test_table1_ci_cells(made):
    _, _, t = made
    gc = row(t["table1_ci"].split("## One-shot")[0], "Point-Robot", "Train")
    lo, hi = plots.stratified_bootstrap(np.array([[v - 1, v + 1] * 5 for v in GC]))
    assert gc[8] == f"{np.mean(GC):.2f} [{lo:.2f}, {hi:.2f}] (n=3)" and gc[9] == "-6.46 ± 1.57"
    assert row(t["table1_ci"], "Point-Robot", "Train")[4] == plots.MISSING
    assert "stratified bootstrap" in t["table1_ci"]


def test_table1_orders_the_methods_beside_the_papers_order(tmp_path, made):
    # cheetah_vel given-context train, the paper: GENTLE > FOCAL > BOReL > CORRO
    for algo, v in (("gentle", 10.0), ("focal", 30.0), ("corro", -50.0), ("borel", 20.0)):
        write_run(tmp_path, resolved("cheetah_vel", algo, seed=0), v, tag="paper")
    t = plots.make_all(plots.PlotConfig(root=str(tmp_path), envs="cheetah_vel"))["tables"]
    text = next(p for p in t if p.stem == "table1").read_text()
    order = text.split("## The order of the four methods")[1]
    r = row(order, "Cheetah-Vel", "Train", "given-context")
    assert r[3:] == ["FOCAL > BOReL > GENTLE > CORRO", "GENTLE > FOCAL > BOReL > CORRO",
                     "4 / 6", "3 / 1"]  # FOCAL and BOReL both wrongly above GENTLE
    r = row(order, "Cheetah-Vel", "Test", "one-shot")  # the paper: GENTLE > FOCAL > BOReL > CORRO
    assert r[3:] == ["FOCAL > BOReL > GENTLE > CORRO", "GENTLE > FOCAL > BOReL > CORRO",
                     "4 / 6", "3 / 1"]
    _, _, made_tables = made  # point_robot lacks CORRO and BOReL there
    r = row(made_tables["table1"].split("## The order")[1], "Point-Robot", "Train", "one-shot")
    assert r[3] == f"{plots.MISSING} (CORRO, BOReL)" and r[5:] == ["", ""]
    assert row(order, "Walker-Params", "Test", "one-shot")[3] == plots.MISSING  # no run at all
    assert plots.pairs_in_order(["a", "b", "c"], ["a", "b", "c"]) == 3
    assert plots.pairs_in_order(["c", "b", "a"], ["a", "b", "c"]) == 0
    assert "## The order" not in next(p for p in t if p.stem == "table1_ci").read_text()


def test_table4_ci_cells(made):
    _, _, t = made
    focal = row(t["table4_ci"], "FOCAL", "Test")   # Ant-Dir medium; one-shot test = value + 3
    lo, hi = plots.stratified_bootstrap(np.array([[v - 1, v + 1] * 5 for v in (103, 104)]))
    assert focal[4] == f"{103.5:.2f} [{lo:.2f}, {hi:.2f}] (n=2)" and focal[5] == "124.58 ± 58.95"
    assert focal[2] == plots.MISSING and "stratified bootstrap" in t["table4_ci"]


def test_missing_cells_are_marked_and_paper_numbers_stand_beside(made):
    _, _, t = made
    r = row(t["table1"], "Point-Robot", "Train")
    assert r[4] == plots.MISSING and r[5] == "-5.76 ± 1.02"  # CORRO: no runs
    r = row(t["table1"], "Walker-Params", "Test")
    assert r[2::2] == [plots.MISSING] * 4 and r[9] == "335.59 ± 51.55"
    assert not any(line.startswith("| Cheetah-Dir | Test") for line in t["table1"].splitlines())


def test_short_unfinished_differing_and_duplicate_runs_are_not_counted(made):
    _, _, t = made
    def reason(table, run):
        return row(t[table], f"`point_robot/gentle/{run}`")[-1]
    # --quick turns relabeling off: that short run belongs to Table 3's w/o Relabel cell
    assert reason("table3", "short/seed3").startswith("budget 3000 gradient steps (30 x 100)")
    assert reason("table1", "paper/seed4").startswith("unfinished")
    assert "relabel_frac=0.5 (others: 0.95)" in reason("table1", "rf05/seed5")
    assert "bf16=True (others: False)" in reason("table1", "bf16/seed6")
    assert reason("table1", "rerun/seed0") == \
        "duplicate: same configuration and seed as point_robot/gentle/paper/seed0"
    for run in ("short/seed3", "paper/seed4", "rf05/seed5", "rerun/seed0", "bf16/seed6"):
        assert not reason("runs", run).startswith("counted")
    assert "counted: ratio, table1, table3, table4, tasks" in \
        row(t["runs"], "`point_robot/gentle/paper/seed0`")[-1]


def test_runs_table_names_the_datasets_each_run_trained_on(made, tmp_path):
    """runs.md's data column: final.json's dataset hashes, the context's only where it differs
    from the policy data's, "-" for a final.json without them (runs from before the field)."""
    _, _, t = made
    assert row(t["runs"], "run")[5] == "data"
    assert row(t["runs"], "`point_robot/gentle/paper/seed0`")[5] == "-"
    for s, data in enumerate(({"train": "aaa1", "context": "aaa1"},
                              {"train": "bbb2", "context": "ccc3"})):
        d = write_run(tmp_path, resolved("ant_dir", seed=s), 1.0, tag="paper")
        final = json.loads((d / "final.json").read_text())
        (d / "final.json").write_text(json.dumps({**final, "data": data}))
    out = plots.make_all(plots.PlotConfig(root=str(tmp_path), tsne_per_task=6,
                                          tsne_perplexity=5))
    runs = next(p for p in out["tables"] if p.stem == "runs").read_text()
    assert row(runs, "`ant_dir/gentle/paper/seed0`")[5] == "`aaa1`"
    assert row(runs, "`ant_dir/gentle/paper/seed1`")[5] == "`bbb2` / ctx `ccc3`"


def test_each_family_counts_at_its_documented_budget(made, tmp_path):
    """point_robot at the paper's 200k steps, ant_dir at the CPU schedule: an ant_dir run of
    200k steps is listed, not pooled; `--budget paper` counts it and drops the CPU runs."""
    root, _, t = made
    cpu = plots.budget_steps("ant_dir")
    assert plots.budget_steps("point_robot") == 200_000
    assert cpu == bk.budget_iterations("cpu", "ant_dir") * 400 != plots.budget_steps("cheetah_vel")
    assert row(t["runs"], "`ant_dir/gentle/paper200k/seed1`")[-1] == \
        f"budget 200000 gradient steps (500 x 400), not {cpu}"
    assert row(t["table1"], "Ant-Dir", "Train")[8] == "300.00 (n=1)"  # the CPU-schedule seed 0
    assert f"families {plots.budget_steps('cheetah_vel')}, Ant-Dir {cpu} (`--budget cpu`" in \
        t["table1"]
    out = plots.make_all(plots.PlotConfig(root=str(root), out=str(tmp_path), budget="paper",
                                          tsne_per_task=6, tsne_perplexity=5))
    paper = {p.stem: p.read_text() for p in out["tables"]}
    assert row(paper["table1"], "Ant-Dir", "Train")[8] == "900.00 (n=1)"
    assert row(paper["runs"], "`ant_dir/gentle/paper/seed0`")[-1].startswith(
        f"budget {cpu} gradient steps")
    assert row(paper["table1"], "Point-Robot", "Train")[8].endswith("(n=3)")  # unchanged


def test_quick_table_counts_only_quick_runs_at_the_preset_budget(made):
    _, _, t = made
    q = t["quick"].split("## One-shot")[0]
    r = row(q, "Point-Robot", "Train")           # columns: FOCAL, CORRO, BOReL, GENTLE
    # the 3k-step fp32 GENTLE run only: it ties with a bf16 one earlier in path order, and
    # ties keep the opt-in switches off
    assert r[2:] == [plots.MISSING] * 3 + ["1000.00 (n=1)"]
    assert "bf16=True (others: False)" in row(t["quick"], "`point_robot/gentle/a_bf16/seed4`")[-1]
    r = row(q, "Cheetah-Vel", "Test")            # given-context test = value + 1
    assert r[3] == f"{-149.0:.2f} ± {np.std([-99, -199], ddof=1):.2f} (n=2)"
    assert row(t["table1"], "Cheetah-Vel", "Test")[4] == plots.MISSING  # not in Table 1


def test_table3_and_table4_cells_come_from_config_fields(made):
    _, _, t = made
    r = row(t["table3"], "Point-Robot", "Train")   # one-shot train = value + 2
    assert r[2] == f"{1.5:.2f} ± {np.std([2, 1], ddof=1):.2f} (n=2)"  # Contrastive
    assert r[4] == "-5.00 (n=1)"                   # w/o Relabel (policy_relabel is moot then)
    assert r[6] == plots.MISSING and r[7] == "-16.91 ± 3.59"  # w/o PolicyRelabel
    assert r[8].endswith("(n=3)")                  # GENTLE = Table 1's runs
    focal = row(t["table4"], "FOCAL", "Test")      # Ant-Dir; one-shot test = value + 3
    assert focal[2] == plots.MISSING and focal[3] == "103.20 ± 56.39"
    assert focal[4] == f"{103.5:.2f} ± {np.std([103, 104], ddof=1):.2f} (n=2)"
    r = row(t["ratio"], "1:0")
    assert r[1:] == [f"{27.0:.2f} ± {np.std([2, 52], ddof=1):.2f} (n=2)",
                     f"{28.0:.2f} ± {np.std([3, 53], ddof=1):.2f} (n=2)"]
    assert row(t["tasks"], "4")[1] == "202.00 (n=1)" and row(t["tasks"], "5")[1] == plots.MISSING


def test_figures_are_png_files(made):
    _, out, _ = made
    names = {p.name for p in out["figures"]}
    assert {"curves_point_robot.png", "tsne_point_robot.png", "curves_ant_dir.png",
            "ratio_ant_dir.png", "tasks_ant_dir.png"} <= names
    assert "tsne_ant_dir.png" not in names  # no z_test.npz there: not drawn, not invented
    for p in out["figures"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_envs_limits_the_figures_not_the_tables(made, tmp_path):
    root, _, tables = made
    out = plots.make_all(plots.PlotConfig(root=str(root), out=str(tmp_path), envs="ant_dir"))
    assert {p.name for p in out["figures"]} == {"curves_ant_dir.png", "ratio_ant_dir.png",
                                                "tasks_ant_dir.png"}
    assert {p.stem: p.read_text() for p in out["tables"]} == tables


def test_figures_plot_the_tables_values(made):
    """The curves are the counted seeds' mean (the table's cell at the last step); one panel
    per protocol x split, one t-SNE panel per method with one point set per test task."""
    _, out, t = made
    curves = out["drawn"]["curves_point_robot.png"]
    assert len(curves) == 4                                   # 2 protocols x train / test
    title, lines, _ = curves[0]
    assert title == "Point-Robot, given-context, train"
    gentle_line = [ln for ln in lines if ln[0].startswith("GENTLE")]
    assert len(gentle_line) == 1 and gentle_line[0][0] == "GENTLE (n=3)"
    x, y = gentle_line[0][1], gentle_line[0][2]
    assert list(x) == [100_000, 200_000]
    np.testing.assert_allclose(y, [np.mean(GC) / 2, np.mean(GC)])   # metrics at 50 %, 100 %
    assert row(t["table1"], "Point-Robot", "Train")[8].startswith(f"{np.mean(GC):.2f} ± ")
    focal = [ln for ln in lines if ln[0].startswith("FOCAL")]
    np.testing.assert_allclose(focal[0][2][-1], np.mean([10.0, 20.0]))
    tsne = out["drawn"]["tsne_point_robot.png"]
    assert len(tsne) == 4 and [p[2] for p in tsne] == [10, 0, 0, 10]  # FOCAL, CORRO, BOReL, GENTLE


def test_tsne_uses_sklearn_and_separates_clusters():
    rng = np.random.default_rng(0)
    z = np.repeat(np.eye(3, 5) * 10, 12, 0) + rng.normal(size=(36, 5)) * 0.1
    xy = plots.tsne_2d(z, perplexity=5)
    assert xy.shape == (36, 2)
    c = xy.reshape(3, 12, 2).mean(1)  # the three clusters stay apart
    spread = np.linalg.norm(xy.reshape(3, 12, 2) - c[:, None], axis=-1).max()
    assert min(np.linalg.norm(c[i] - c[j]) for i in range(3) for j in range(i)) > 2 * spread


def test_nearest_centroid_accuracy_tells_apart_clusters_from_intertwined_tasks():
    rng = np.random.default_rng(0)
    apart = np.eye(3, 5)[:, None] * 10 + rng.normal(size=(3, 12, 5)) * 0.1   # [T, n, latent]
    assert plots.nearest_centroid_accuracy(apart) == 1.0
    mixed = rng.normal(size=(3, 400, 5))              # one cloud for every task: chance, 1/3
    assert abs(plots.nearest_centroid_accuracy(mixed) - 1 / 3) < 0.1
    half = apart.copy()
    half[1, :6] = apart[2, :6]                        # half of task 1's z lie in task 2's cluster
    assert abs(plots.nearest_centroid_accuracy(half) - (36 - 6) / 36) < 1e-9


def test_cell_keys_match_the_configs_gentle_and_baselines_write():
    for env in plots.FAMILIES:  # plots' family defaults == gentle.resolve's
        assert plots.run_cell_key(resolved(env)) == plots.V("gentle").key(env)
        assert plots.run_cell_key(resolved(env, "borel")) == plots.V("borel").key(env)
    assert plots.run_cell_key(resolved("ant_dir", ratio="1:3")) == plots.V("gentle").key("ant_dir")
    assert plots.run_cell_key(resolved(relabel=False, ratio="1:9")) == \
        plots.TABLE3_VARIANTS["no_relabel"].key("point_robot")
    assert plots.run_cell_key(resolved(policy_relabel=False)) == \
        plots.TABLE3_VARIANTS["no_policy_relabel"].key("point_robot") != \
        plots.V("gentle").key("point_robot")


@pytest.mark.parametrize("grid,n", [("table1", 6 * 4 * 2), ("table3", 6 * 4 * 2),
                                    ("table4", 2 * 3 * 2), ("ratio", 7 * 2), ("tasks", 7 * 2),
                                    ("ml1", 2 * 4 * 2),
                                    pytest.param("all", 116 + 2 * 4 * 2, marks=pytest.mark.slow)])
def test_commands_print_one_line_per_run_and_make_the_intended_cell(capsys, grid, n):
    assert plots.main(["--commands", grid, "--seeds", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(set(lines)) == n
    names = list(plots.GRIDS) if grid == "all" else [grid]
    want = {(v.key(e), s) for g in names for e in plots.GRIDS[g][0]
            for v in plots.GRIDS[g][1](e) for s in (0, 1)}
    got = set()
    for line in lines:  # each command, parsed by the training script's own CLI, hits its cell
        cfg, _ = parsed(line)
        got.add((plots.run_cell_key(cfg), cfg["seed"]))
    assert got == want


def test_the_default_seeds_are_the_documented_plan(capsys):
    """--seeds plan (the default): ant_dir's grid is the MuJoCo issue's 25 runs (Table 1 and
    Table 4 at 2 seeds; the six other ratios and 4, 6, 8 training tasks at seed 0, since 1:3 and
    10 tasks are Table 1's runs); point_robot, at the paper's budget, 3 seeds; --seeds N runs
    every task count of the paper's figure."""
    plots.main(["--commands", "table1", "ratio", "tasks", "table4", "--envs", "ant_dir"])
    lines = capsys.readouterr().out.splitlines()
    got = {(plots.run_cell_key(parsed(line)[0]), parsed(line)[0]["seed"]) for line in lines}
    key = lambda algo, **f: plots.V(algo, **f).key("ant_dir")  # noqa: E731
    want = {(key(a), s) for a in plots.METHODS for s in (0, 1)}
    want |= {(key("gentle", ratio=r), 0) for r in ("1:0", "1:1", "1:6", "1:9", "1:12", "1:15")}
    want |= {(key("gentle", n_train_tasks=n), 0) for n in (4, 6, 8)}
    want |= {(key(a, context_data=k), s) for a in ("focal", "gentle") for k in ("medium", "mixed")
             for s in (0, 1)}
    assert len(lines) == len(got) == 25 and got == want
    plots.main(["--commands", "table1", "--envs", "point_robot"])
    assert sorted(parsed(line)[0]["seed"] for line in capsys.readouterr().out.splitlines()) == \
        sorted([0, 1, 2] * len(plots.METHODS))
    plots.main(["--commands", "tasks", "--envs", "ant_dir", "--seeds", "1"])
    assert sorted(parsed(line)[0]["n_train_tasks"] for line in
                  capsys.readouterr().out.splitlines()) == list(range(4, 11))


def test_the_plan_adds_a_third_seed_where_two_seeds_differ_by_more_than_the_papers_std(
        tmp_path, capsys):
    """Rule 2d of the MuJoCo issue: cheetah_vel FOCAL seeds 20 apart (paper stds 32-87) keep
    2 seeds, 40 apart (one-shot train std 32.43) get seed 2; Table 4 cells by its one-shot
    stds (ant_dir GENTLE medium: 50.18 / 85.40); a cell with one seed counted gets no third."""
    def commands(*argv):
        plots.main(["--root", str(tmp_path), "--missing", *argv])
        return {(parsed(line)[0].get("algo", "gentle"), parsed(line)[0]["seed"])
                for line in capsys.readouterr().out.splitlines()}
    for s, v in enumerate((-200.0, -220.0)):
        write_run(tmp_path, resolved("cheetah_vel", "focal", seed=s), v, tag="paper")
    write_run(tmp_path, resolved("cheetah_vel", "borel", seed=0), -200.0, tag="paper")
    assert commands("--commands", "table1", "--envs", "cheetah_vel") == \
        {("corro", 0), ("corro", 1), ("borel", 1), ("gentle", 0), ("gentle", 1)}
    write_run(tmp_path, resolved("cheetah_vel", "focal", seed=1), -240.0, tag="paper2")
    (tmp_path / "cheetah_vel/focal/paper/seed1/final.json").unlink()  # seeds 0, 1: 40 apart
    assert ("focal", 2) in commands("--commands", "table1", "--envs", "cheetah_vel")
    for s, v in enumerate((500.0, 440.0)):
        write_run(tmp_path, resolved("ant_dir", seed=s, context_data="medium"), v, tag="m")
        write_run(tmp_path, resolved("ant_dir", seed=s, context_data="mixed"), v / 2, tag="x")
    got = commands("--commands", "table4", "--envs", "ant_dir")
    assert ("gentle", 2) in got and len([1 for a, s in got if a == "gentle" and s == 2]) == 1


def test_missing_prints_only_the_runs_that_do_not_count_yet(made, capsys):
    """--missing: a counted run (point_robot GENTLE seeds 0-2, FOCAL 0-1) drops out; an
    unfinished, differing or duplicate one does not make its seed count."""
    root = made[0]
    plots.main(["--root", str(root), "--commands", "table1", "--seeds", "5",
                "--envs", "point_robot", "--missing"])
    got = {(parsed(line)[0].get("algo", "gentle"), parsed(line)[0]["seed"])
           for line in capsys.readouterr().out.splitlines()}
    want = {(a, s) for a in plots.METHODS for s in range(5)} - {
        ("gentle", 0), ("gentle", 1), ("gentle", 2), ("focal", 0), ("focal", 1)}
    assert got == want  # seed 4 (unfinished) and 5/6 (other settings) stay missing


def parsed(line: str):
    """A printed command, parsed by its training script's own CLI -> (flat config, argv)."""
    argv = shlex.split(line)
    cls, check = (gentle.Config, gentle.resolve) if argv[1] == "gentle.py" else \
        (baselines.BaselineConfig, baselines.resolve)
    return bk.flat(check(bk.cli(cls, argv[2:]))), argv


def test_commands_options(capsys):
    """--seeds, --envs and --run-args reach every command; BOReL's carry the schedule of the
    reported runs; table3's commands name their variant's switches and a tag per variant."""
    plots.main(["--commands", "table1", "--seeds", "0-2,7", "--envs", "ant_dir",
                "--run-args", "--device cpu --threads 1"])
    cfgs = [parsed(line)[0] for line in capsys.readouterr().out.splitlines()]
    assert sorted((c["algo"] if "algo" in c else "gentle", c["seed"]) for c in cfgs) == sorted(
        (a, s) for a in plots.METHODS for s in (0, 1, 2, 7))
    assert all(c["env"] == "ant_dir" and c["threads"] == 1 for c in cfgs)
    assert all(c["budget"] == "cpu" and c["iterations"] == bk.budget_iterations("cpu", "ant_dir")
               for c in cfgs)
    assert all(c["encoder_pretrain"] == (2000 if c.get("algo") == "borel" else 0)
               for c in cfgs if "algo" in c)
    # runs on the ratio figure's family evaluate every 10 iterations (its curves' steps)
    assert all(c["eval_every"] == 10 for c in cfgs)
    plots.main(["--commands", "table1", "--seeds", "1", "--envs", "cheetah_vel"])
    assert all(parsed(line)[0]["eval_every"] == 25 for line in capsys.readouterr().out.split("\n")
               if line)
    plots.main(["--commands", "table3", "--seeds", "1", "--envs", "point_robot"])
    runs = [parsed(line) for line in capsys.readouterr().out.splitlines()]
    got = {name: plots.run_cell_key(c) for c, _ in runs
           for name, v in plots.TABLE3_VARIANTS.items() if v.key("point_robot") ==
           plots.run_cell_key(c)}
    assert set(got) == set(plots.TABLE3_VARIANTS) and len(runs) == 4
    tags = [argv[argv.index("--tag") + 1] for _, argv in runs]
    assert len(set(tags)) == 4 and all(c["seed"] == 0 for c, _ in runs)
    assert all(c["iterations"] == 500 and "--budget" not in argv for c, argv in runs)
    plots.main(["--commands", "table1", "--seeds", "1", "--envs", "ant_dir", "--budget", "paper"])
    assert all(parsed(line)[0]["iterations"] == 500 for line in capsys.readouterr().out.split("\n")
               if line)


@pytest.mark.parametrize("argv,words", [
    (["--commands", "table9"], ["table9", "table1", "tasks"]),
    (["--root", "/nonexistent/results"], ["/nonexistent/results", "--collect"]),
    (["--commands", "table1", "--envs", "pointrobot"], ["pointrobot", "point_robot"]),
    (["--commands", "table1", "--seeds", "x"], ["'x'"]),
])
def test_cli_errors_exit_2_and_name_the_bad_value(capsys, argv, words):
    with pytest.raises(SystemExit) as e:
        plots.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and all(w in err for w in words)


def test_tasks_grid_refuses_a_family_without_ten_training_tasks(capsys):
    assert plots.main(["--commands", "tasks", "--envs", "cheetah_dir"]) == 2
    assert "cheetah_dir" in capsys.readouterr().err


def test_collect_copies_small_files_of_finished_runs(tmp_path, capsys):
    src, dst = tmp_path / "runs", tmp_path / "results"
    done = write_run(src, resolved(seed=0), 1.0, z_tasks=2)
    (done / "ckpt.pt").write_bytes(b"big")
    write_run(src, resolved(seed=1), None)
    assert plots.main(["--collect", str(src), "--root", str(dst)]) == 0
    copied = dst / done.relative_to(src)
    assert sorted(p.name for p in copied.iterdir()) == sorted(plots.SMALL_FILES)
    assert not (dst / "point_robot/gentle/t/seed1").exists()
    assert "skipped unfinished" in capsys.readouterr().out


def test_paper_numbers_agree_across_tables():
    """Table 1 one-shot GENTLE = Table 3's GENTLE column; Table 4 expert = Table 1 one-shot."""
    for split in plots.SPLITS:
        for env, cols in plots.PAPER_TABLE3[split].items():
            assert cols[-1] == plots.PAPER_TABLE1["one_shot", split][env][-1]
        for a in ("focal", "gentle"):
            assert plots.PAPER_TABLE4["ant_dir"][a, split][0] == \
                plots.PAPER_TABLE1["one_shot", split]["ant_dir"][plots.METHODS.index(a)]
    for key, rows in plots.PAPER_TABLE1.items():
        assert list(rows) == [e for e in plots.FAMILIES if key[1] == "train" or
                              plots.has_test_split(e)]


def test_baseline_runs_from_before_the_config_split_pool_with_new_ones(tmp_path):
    """Baseline configs written before 2026-12-16 also carry GENTLE's own fields (at values the
    baselines never used); they count with the new configs, which do not have them."""
    old = {**resolved(algo="focal", seed=1), "relabel": False, "objective": "recon",
           "recon_weight": 10.0, "policy_relabel": True, "relabel_action": "sample",
           "ratio": "1:3", "relabel_size": 2560, "relabel_frac": 0.95, "ensemble": 7,
           "dyn_lr": 1e-3, "dyn_batch": 256, "dyn_patience": 5, "dyn_max_epochs": 300}
    write_run(tmp_path, resolved(algo="focal", seed=0), 1.0, tag="new")
    write_run(tmp_path, old, 3.0, tag="old")
    write_run(tmp_path, {**resolved(algo="focal", seed=2), "lr": 1e-3}, 5.0, tag="other")
    runs = plots.load_runs(tmp_path)
    plots.classify(runs, lambda env: 200_000)
    reasons = {r.path.parts[2]: r.reason for r in runs}
    assert reasons["new"] is None and reasons["old"] is None
    assert "lr=0.001" in reasons["other"]  # a shared setting that differs still splits them


def test_official_probing_and_pool_runs_stand_apart_and_old_configs_pool_with_new(tmp_path):
    """Configs written before --probing / --real-context existed count with new default ones;
    a run with either official switch is listed as differing; the pool's sizes matter only
    with the pool on, and where the data came from (npz or Minari) not at all."""
    new = resolved(seed=0)
    old = {k: v for k, v in resolved(seed=1).items() if k not in (
        "probing", "real_context", "pool_init", "pool_refill_tasks", "pool_refill",
        "data_source", "minari_dir")}
    write_run(tmp_path, new, 1.0, tag="new")
    write_run(tmp_path, old, 2.0, tag="old")
    write_run(tmp_path, {**resolved(seed=2), "data_source": "minari"}, 3.0, tag="minari")
    write_run(tmp_path, resolved(seed=3, probing="official"), 4.0, tag="probing")
    write_run(tmp_path, resolved(seed=4, real_context="pool"), 5.0, tag="pool")
    runs = plots.load_runs(tmp_path)
    plots.classify(runs, lambda env: 200_000)
    reasons = {r.path.parts[2]: r.reason for r in runs}
    assert reasons["new"] is None and reasons["old"] is None and reasons["minari"] is None
    assert "probing='official'" in reasons["probing"]
    assert "real_context='pool'" in reasons["pool"] and "pool_init=200" in reasons["pool"]


def test_runs_with_fewer_tasks_read_train_returns_of_the_trained_tasks_only(tmp_path):
    """A run on 4 of 10 training tasks whose final.json evaluated all 10 as "train" (before
    load_data evaluated the trained ones only) counts with the first 4; test stays all ten."""
    for n in (4, 10):
        d = write_run(tmp_path, resolved("ant_dir", seed=0, n_train_tasks=n), 1.0, tag=f"t{n}")
        final = json.loads((d / "final.json").read_text())
        final["per_task"]["one_shot_train"] = list(range(10))
        final["per_task"]["one_shot_test"] = list(range(10, 20))
        (d / "final.json").write_text(json.dumps(final))
    runs = {r.path.parts[2]: r.final for r in plots.load_runs(tmp_path)}
    assert runs["t4"]["per_task"]["one_shot_train"] == [0, 1, 2, 3]
    assert runs["t4"]["one_shot_train"] == 1.5 and runs["t10"]["one_shot_train"] == 3.0
    assert runs["t4"]["one_shot_test"] == runs["t10"]["one_shot_test"] == 4.0  # untouched
    assert len(runs["t10"]["per_task"]["one_shot_train"]) == 10


def test_ml1_table_gives_success_rate_and_return_per_method(tmp_path, capsys):
    """ML1 runs (beyond the paper) count in tables/ml1.md: per method a success-rate and a
    return column, both protocols, train and test goals; runs.md names the grid."""
    for s in (0, 1):
        d = write_run(tmp_path, resolved("ml1_reach", seed=s), 100.0 * (s + 1), tag="paper")
        final = json.loads((d / "final.json").read_text())
        final.update({f"{k}_success": 0.5 + 0.25 * s for k in HEADLINE})
        (d / "final.json").write_text(json.dumps(final))
    plots.make_all(plots.PlotConfig(root=str(tmp_path)))
    text = (tmp_path / "tables" / "ml1.md").read_text()
    header = row(text, "Family", "Task set")
    cells = dict(zip(header, row(text, "ML1 Reach", "Train")))   # given-context comes first
    assert cells["GENTLE success"] == "0.62 ± 0.18 (n=2)"
    assert cells["GENTLE return"] == "150.00 ± 70.71 (n=2)"       # given_context_train: 100, 200
    assert cells["FOCAL success"] == cells["FOCAL return"] == plots.MISSING
    assert row(text, "ML1 Push", "Test")[2] == plots.MISSING
    # CTMRL's numbers in their own table, as transcribed, under that table's own header
    ctmrl = text[text.index("## CTMRL's ML1 table"):]
    push = dict(zip(row(ctmrl, "Family", "Dataset return"), row(ctmrl, "ML1 Push", "3016.54")))
    assert push["GENTLE"] == "0.82 ± 0.06" and push["CTMRL"] == "0.80 ± 0.04"
    assert push["BOReL"] == "0.00 ± 0.00" and "not reported" in row(ctmrl, "ML1 Reach")
    assert "counted: ml1" in (tmp_path / "tables" / "runs.md").read_text()
    assert plots.main(["--commands", "ml1", "--seeds", "2"]) == 0
    lines = capsys.readouterr().out.split("\n")
    assert sum("--env ml1_reach" in ln for ln in lines) == sum("--env ml1_push" in ln
                                                                for ln in lines) == 8


def test_schedule_check_finds_the_shortest_evaluation_within_one_paper_std(tmp_path, capsys):
    """bench/schedule_check.py (the CPU schedule's rule): halfway values of -20 + i lie 10-11.5
    from the last, under every cheetah_vel GENTLE std (42-72): the half schedule is within; of
    -200 + i, 100-101.5, over every std: only the last evaluation is."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "schedule_check", Path(__file__).resolve().parents[1] / "bench" / "schedule_check.py")
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    near = write_run(tmp_path, resolved("cheetah_vel", seed=0), -20.0, tag="near")
    far = write_run(tmp_path, resolved("cheetah_vel", seed=1), -200.0, tag="far")
    total = bk.BUDGETS["cpu"] * bk.STEPS_PER_ITER
    rows, shortest = check.check(near)
    assert shortest == total // 2 and abs(rows[0][1]["given_context_train"] - 10 / 42.32) < 1e-9
    assert check.check(far)[1] == total
    cut, shortest = check.check(far, until=total // 2)  # the half run it continued
    assert [r[0] for r in cut] == [total // 2] and shortest == total // 2
    assert check.main([str(near)]) == 0 and f"shortest within one paper std: {total // 2}" in \
        capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        check.main(["--until", "1", str(near)])
    assert e.value.code == 2 and "no evaluation at or before 1" in capsys.readouterr().err


def load_probe():
    """bench/probe_representations.py as a module (bench/ is not a package)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "probe", Path(__file__).resolve().parents[1] / "bench" / "probe_representations.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    return probe


def test_probe_return_fit_finds_a_task_blind_ant_walking_one_way(tmp_path, capsys):
    """bench/probe_representations.py on a committed result (final.json only): per-task returns
    300 cos(theta - 90 deg) + 20, what a policy that walks north on every task earns, fit with
    R^2 1, A 300 and phi 90; returns alike on every task fit with R^2 near 0."""
    import envs
    probe = load_probe()
    theta = np.array([t["direction"] for t in envs.get_family("ant_dir").tasks])
    blind = (300 * np.cos(theta - np.pi / 2) + 20).tolist()
    w, c, r2 = probe.return_fit(blind, envs.task_codes("ant_dir"))
    assert r2 == pytest.approx(1.0) and c == pytest.approx(20.0)
    assert w.tolist() == pytest.approx([0.0, 300.0], abs=1e-3)  # float32 codes
    d = write_run(tmp_path, resolved("ant_dir"), 400.0)
    final = json.loads((d / "final.json").read_text())
    final["per_task"] = {"given_context_train": blind[:10], "given_context_test": blind[10:],
                         "one_shot_train": [400.0] * 9 + [401.0], "one_shot_test": [400.0] * 10}
    (d / "final.json").write_text(json.dumps(final))
    probe.main([str(d)])
    out = capsys.readouterr().out
    assert "given_context: linear fit on the task parameters R^2 1.000, c 20.0, A 300.0, " \
           "phi 90 deg; below 0 (walking away): " in out
    south = [f"{i} ({np.degrees(a) % 360:.0f} deg)" for i, a in enumerate(theta)
             if 300 * np.cos(a - np.pi / 2) + 20 < 0]  # the tasks a north-walker walks away from
    assert south and f"phi 90 deg; below 0 (walking away): {', '.join(south)}\n" in out
    assert "one_shot: linear fit" in out and out.rstrip().endswith("below 0 (walking away): none")
    r2_flat = float(out.split("one_shot: linear fit on the task parameters R^2 ")[1].split(",")[0])
    assert r2_flat < 0.5
    # a 4-task run whose final.json lists all ten training tasks: the fit uses the first four
    d4 = write_run(tmp_path, resolved("ant_dir", n_train_tasks=4), 400.0, tag="tasks4")
    final["per_task"]["given_context_train"] = blind[:4] + [1e4] * 6  # the untrained six
    (d4 / "final.json").write_text(json.dumps(final))
    probe.main([str(d4)])
    assert "given_context: linear fit on the task parameters R^2 1.000, c 20.0, A 300.0" in \
        capsys.readouterr().out
    # hopper_params: 20 tasks, 41 parameters: any returns fit exactly, so no fit is printed
    dh = write_run(tmp_path, resolved("hopper_params"), 200.0)
    fh = json.loads((dh / "final.json").read_text())
    fh["per_task"] = {f"{p}_{s}": [float(i) for i in range(10)]
                      for p in ("given_context", "one_shot") for s in ("train", "test")}
    (dh / "final.json").write_text(json.dumps(fh))
    probe.main([str(dh)])
    out = capsys.readouterr().out
    assert "one_shot: no linear fit (20 tasks, 41 task parameters + 1 unknowns)" in out
    assert "R^2" not in out
    with pytest.raises(SystemExit) as e:
        probe.main([str(tmp_path / "nothing")])
    assert e.value.code == 2 and "no ckpt.pt or final.json" in capsys.readouterr().err


@pytest.mark.slow
def test_probe_of_a_trained_run_places_the_online_z(tiny_data, tmp_path, capsys, monkeypatch):
    """The probe of a checkpoint: the task probe where the test tasks are new, and the online
    z's distance from the expert-context z also where they are the training tasks (cheetah_dir,
    train = test), without a task probe there; --episodes's per-task spread of returns."""
    gentle.train(gentle.make_config(data_dir=str(tiny_data), out_dir=str(tmp_path), iterations=2,
                                    steps_per_iter=10, eval_every=2, relabel_size=128, batch=32,
                                    context=32, dyn_max_epochs=3, hidden=32))
    run = tmp_path / "point_robot/gentle/default/seed0"
    probe = load_probe()
    probe.main([str(run)])
    out = capsys.readouterr().out
    assert "task probe: linear z -> task parameters fitted on the 10 training tasks, R^2 on " \
           "the 10 test tasks " in out
    shift = r"mean distance from the same task's expert-context z (\d+\.\d\d) x"
    assert re.search(r"online z \(z_test.npz\): task probe R\^2 -?\d+\.\d{3}; " + shift, out)
    load = gentle.load_data
    monkeypatch.setattr(gentle, "load_data",
                        lambda *a: (lambda d: {**d, "eval_test": d["eval_train"]})(load(*a)))
    probe.main([str(run)])
    out = capsys.readouterr().out
    assert "task probe" not in out and re.search(r"online z \(z_test.npz\): " + shift, out)
    # --episodes: per training task the mean and range of single-episode returns, seeded
    outs = []
    for _ in range(2):
        probe.main(["--episodes", "3", str(run)])
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1]
    for protocol in ("given_context", "one_shot"):
        line = re.search(rf"episodes, +{protocol}: 3 per training task, mean ± s.e. \(min .. "
                         r"max\): (.*)\n", outs[0]).group(1)
        *tasks, over = line.split("; ")
        cells = [re.fullmatch(r"(\d+) (-?[\d.]+) ± ([\d.]+) \((-?\d+) .. (-?\d+)\)", c)
                 for c in tasks]
        assert [int(c.group(1)) for c in cells] == list(range(10))  # the training tasks
        assert all(float(c.group(4)) - 0.5 <= float(c.group(2)) <= float(c.group(5)) + 0.5
                   for c in cells)
        mean_over = float(re.fullmatch(r"over tasks (-?[\d.]+) ± [\d.]+", over).group(1))
        assert mean_over == pytest.approx(np.mean([float(c.group(2)) for c in cells]), abs=0.06)
    for bad, msg in ((["--episodes", "-1", str(run)], "--episodes -1: give a number"),
                     (["--episodes", "2", str(tmp_path / "results_only")], "needs the run's "
                                                                           "ckpt.pt")):
        (tmp_path / "results_only").mkdir(exist_ok=True)
        (tmp_path / "results_only/final.json").write_text("{}")
        with pytest.raises(SystemExit) as e:
            probe.main(bad)
        assert e.value.code == 2 and msg in capsys.readouterr().err


def test_probe_task_probe_recovers_a_linear_code_and_flags_an_exact_fit():
    """The task probe's map z -> task parameters: codes linear in 5-dim z are recovered on new
    tasks (R^2 1) from 10 training tasks, an overdetermined fit; with 10-dim z and 10 tasks
    the fit interpolates the training tasks and is flagged exact."""
    probe = load_probe()
    gen = torch.Generator().manual_seed(0)
    W = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    z, zt = torch.randn(10, 5, generator=gen), torch.randn(4, 5, generator=gen)
    w, r2, exact = probe.task_probe(z, z.double() @ W + 1.0, zt, zt.double() @ W + 1.0)
    assert not exact and r2 == pytest.approx(1.0) and w.shape == (6, 3)
    z10, g = torch.randn(10, 10, generator=gen), torch.randn(10, 3, generator=gen)
    _, r2, exact = probe.task_probe(z10, g, z10[:4], g[:4])  # the training tasks themselves
    assert exact and r2 == pytest.approx(1.0)
    _, r2_new, _ = probe.task_probe(z10, g, torch.randn(4, 10, generator=gen), g[:4])
    assert r2_new < 0.9  # unrelated codes: the interpolant says nothing of new tasks


def test_probe_spread_and_centroid_shift_are_in_units_of_the_distance_between_tasks():
    """The probe's z geometry: within-task RMS spread, and how far one context's task
    centroids lie from another's, over the mean distance between tasks."""
    import torch
    probe = load_probe()
    ref = torch.tensor([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])           # 3 task centroids
    between = (2 + 2 + 8 ** 0.5) / 3
    zs = ref[:, None] + torch.tensor([[1.0, 0.0], [-1.0, 0.0]])[None]  # 2 draws per task
    within, cent, b = probe.spread(zs)
    assert float(within) == pytest.approx(2 ** 0.5) and float(b) == pytest.approx(between)
    torch.testing.assert_close(cent, ref)
    assert probe.centroid_shift(ref, ref) == 0.0
    assert probe.centroid_shift(ref, ref + torch.tensor([0.3, 0.4])) == \
        pytest.approx(0.5 / between)
    assert probe.centroid_shift(ref, ref.roll(1, 0)) == pytest.approx(1.0)  # each off by one task


def test_probe_simulates_ant_dir_rewards_from_observations_alone():
    """--model-error's truth: one step simulated from an observation (x, y set to 0) gives the
    reward the env gave there, for any task, and a different reward for another direction."""
    import envs
    probe = load_probe()
    fam = envs.get_family("ant_dir")
    env = fam.make(3)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(30):  # reset noise and the steps put the ant off x = y = 0
        a = rng.uniform(-1, 1, 8).astype(np.float32)
        nxt, r, term, _, _ = env.step(a)
        rows.append((obs, a, r))
        obs = nxt
        if term:
            break
    o, a, r = (np.array(x) for x in zip(*rows))
    sim = fam.make(0)
    sim.reset(seed=0)
    sim.set_task(3)
    same = np.abs(probe.ant_dir_rewards(sim, o, a) - r)  # float32 obs; contacts amplify it
    assert same.mean() < 0.01 and same.max() < 0.1
    sim.set_task(13)  # 354 deg against task 3's 165 deg: the forward term changes sign
    assert np.abs(probe.ant_dir_rewards(sim, o, a) - r).mean() > 10 * same.mean()
