"""collect.py: batched SAC, resumable expert training, dataset format and loader errors."""

import copy
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import collect
import envs
from conftest import run_main

ROOT = Path(__file__).resolve().parents[1]
TINY = "hidden=32,batch=64,seed_steps=200,eval_every=300,eval_episodes=2"


def tiny_cfg(tmp_path, steps=600, **kw):
    return collect.CollectConfig(env="point_robot", data_dir=str(tmp_path), steps=steps,
                                 sac=TINY, n_trajectories=5, **kw)


# ---------------------------------------------------------------------------- batched SAC
def test_batched_tasks_are_independent():
    """Each task's update depends only on its own batch: changing task 1's data leaves task 0's
    new weights unchanged (losses are summed over tasks, Adam is elementwise)."""
    cfg = collect.SACConfig(hidden=16, batch=32)

    def run(perturb):
        torch.manual_seed(0)
        agent = collect.SAC(2, 3, 2, cfg)
        g = torch.Generator().manual_seed(1)
        b = {"obs": torch.randn(2, 32, 3, generator=g), "act": torch.rand(2, 32, 2, generator=g),
             "rew": torch.randn(2, 32, generator=g), "next_obs": torch.randn(2, 32, 3, generator=g),
             "not_done": torch.ones(2, 32)}
        if perturb:
            for k in ("obs", "rew", "next_obs"):
                b[k][1] = b[k][1] * 3 + 1
        torch.manual_seed(2)
        for _ in range(3):
            agent.update(**b)
        return agent

    a, b = run(False), run(True)
    for (name, p), q in zip(a.actor.named_parameters(), b.actor.parameters()):
        torch.testing.assert_close(p[0], q[0], rtol=0, atol=0, msg=name)
        assert not torch.equal(p[1], q[1])
    # critic members are [Q1 of tasks 0..n-1, Q2 of tasks 0..n-1]
    for p, q in zip(a.critic.parameters(), b.critic.parameters()):
        torch.testing.assert_close(p[[0, 2]], q[[0, 2]], rtol=0, atol=0)
    assert a.log_alpha[0] == b.log_alpha[0] and a.log_alpha[1] != b.log_alpha[1]


def test_tanh_gaussian_log_prob_matches_torch():
    torch.manual_seed(0)
    mu, std = torch.randn(3, 5, 2), torch.rand(3, 5, 2) + 0.1
    a, logp = collect.tanh_gaussian_sample(mu, std)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, std), [torch.distributions.TanhTransform(cache_size=1)])
    torch.testing.assert_close(logp, dist.log_prob(a).sum(-1), rtol=1e-4, atol=1e-4)
    assert a.abs().max() < 1


def test_critic_head_fast_path_equals_bmm():
    layer = collect.BatchedLinear(4, 7, 1)
    x = torch.randn(4, 9, 7)
    torch.testing.assert_close(layer(x), torch.baddbmm(layer.bias, x, layer.weight))


# ---------------------------------------------------------------------- learning + datasets
@pytest.mark.slow
def test_sac_learns_point_robot_tiny_budget(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=1500)
    run = collect.train_experts(cfg)
    hist = torch.load(run / "ckpt.pt", weights_only=False)["history"]
    random, final = np.mean(hist["random"]), np.mean(hist["returns"][-1])
    assert random < -18 and final > -12, (random, final)  # standing still is about -20
    paths = collect.make_datasets(cfg, run)
    assert [p.name for p in paths] == ["expert.npz", "medium.npz", "mixed.npz"]
    ds = collect.load_dataset("point_robot", "expert", tmp_path)
    assert len(ds) == 20 * 5 * 20  # 20 tasks x 5 episodes x 20 steps
    assert ds.arrays["truncated"].sum() == 100 and not ds.arrays["terminated"].any()
    np.testing.assert_allclose(np.mean(ds.meta["dataset_return"]), final, atol=3.0)
    # consecutive rows of an episode chain: next_obs[t] == obs[t+1]
    t0 = ds.task(0)
    same_ep = t0["episode"][1:] == t0["episode"][:-1]
    np.testing.assert_array_equal(t0["next_obs"][:-1][same_ep], t0["obs"][1:][same_ep])
    mixed = collect.load_dataset("point_robot", "mixed", tmp_path)
    assert len(mixed) == len(ds) and len(mixed.meta["checkpoints"][0]) == 5
    assert sorted(set(mixed.task(3)["episode"])) == list(range(5))


@pytest.mark.slow
def test_interrupted_run_resumes_identically(tmp_path):
    a = tiny_cfg(tmp_path / "a", checkpoint_every=200)
    collect.make_datasets(a, collect.train_experts(a))
    b = tiny_cfg(tmp_path / "b", checkpoint_every=200)
    update = collect.SAC.update

    def dying(self, **batch):  # killed at env step 450, between checkpoints 400 and 600
        if self.updates == 450 - 200:  # (updates start after the 200 seed steps)
            raise KeyboardInterrupt("simulated kill")
        return update(self, **batch)

    with pytest.MonkeyPatch.context() as m, pytest.raises(KeyboardInterrupt):
        m.setattr(collect.SAC, "update", dying)
        collect.train_experts(b)
    ck = torch.load(tmp_path / "b/point_robot/sac/ckpt.pt", weights_only=False)
    assert ck["step"] == 400
    collect.make_datasets(b, collect.train_experts(b))
    wa = torch.load(tmp_path / "a/point_robot/sac/ckpt.pt", weights_only=False)
    wb = torch.load(tmp_path / "b/point_robot/sac/ckpt.pt", weights_only=False)
    for k, v in wa["agent"]["actor"].items():
        torch.testing.assert_close(v, wb["agent"]["actor"][k], rtol=0, atol=0)
    for kind in collect.DATA_KINDS:
        da = collect.load_dataset("point_robot", kind, tmp_path / "a")
        db = collect.load_dataset("point_robot", kind, tmp_path / "b")
        for k in collect.FIELDS:
            np.testing.assert_array_equal(da.arrays[k], db.arrays[k])


@pytest.mark.slow
def test_rerun_with_other_settings_is_refused(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=300)
    collect.train_experts(cfg)
    with pytest.raises(ValueError, match="other settings"):  # --steps 400 rescales capacity
        collect.train_experts(tiny_cfg(tmp_path, steps=400))


@pytest.mark.slow
def test_longer_steps_resume_the_run_as_one_longer_run(tmp_path):
    """A finished run asked for more rounds resumes from its checkpoint with its replay: the
    result equals one run of the longer length (settings that --steps would rescale pinned);
    a checkpoint past --steps is refused."""
    sac = TINY + ",capacity=300,seed_steps=50,eval_every=60"
    mk = lambda d, n: collect.CollectConfig(env="point_robot", data_dir=str(d),  # noqa: E731
                                            steps=n, sac=sac, n_trajectories=5)
    collect.train_experts(mk(tmp_path / "a", 600))
    collect.train_experts(mk(tmp_path / "b", 300))
    collect.train_experts(mk(tmp_path / "b", 600))
    wa, wb = (torch.load(tmp_path / f"{x}/point_robot/sac/ckpt.pt", weights_only=False)
              for x in "ab")
    assert wb["step"] == 600 and wa["history"]["returns"] == wb["history"]["returns"]
    for k, v in wa["agent"]["actor"].items():
        torch.testing.assert_close(v, wb["agent"]["actor"][k], rtol=0, atol=0)
    with pytest.raises(collect.bk.UserError, match="past --steps 540"):
        collect.train_experts(mk(tmp_path / "b", 540))


def test_choose_checkpoints():
    """Tasks that pick different snapshots for `medium`, and more snapshots than `mixed` uses."""
    steps = [100, 200, 300, 400, 500, 600, 700, 800]
    hist = {"step": steps, "random": [-20.0, -10.0, -30.0],
            "returns": np.array([[-19, -17, -15, -13, -11, -8, -6, -5],        # task 0
                                 [-9.5, -6.2, -5, -4, -3, -2.5, -2.2, -2],     # task 1
                                 [-29, -28, -27, -26, -25, -21, -18, -10]]).T.tolist()}
    assert collect.choose_checkpoints(hist, "expert") == [[800]] * 3
    # midpoints of random and final return: -12.5 -> -13 @400; -6 -> -6.2 @200; -20 -> -21 @600
    assert collect.choose_checkpoints(hist, "medium") == [[400], [200], [600]]
    # 20/40/60/80/100 % of 800 steps = 160, 320, 480, 640, 800 -> the nearest snapshots
    assert collect.choose_checkpoints(hist, "mixed") == [[200, 300, 500, 600, 800]] * 3


# ------------------------------------------------------------------------- dataset format
def _fake(n=40, fam=envs.get_family("point_robot"), seed=0):
    rng = np.random.default_rng(seed)
    return {"obs": rng.normal(size=(n, fam.obs_dim)), "act": rng.uniform(-1, 1, (n, fam.act_dim)),
            "rew": rng.normal(size=n), "next_obs": rng.normal(size=(n, fam.obs_dim)),
            "terminated": np.zeros(n, bool), "truncated": np.arange(n) % 20 == 19,
            "task": np.repeat([0, 1], n // 2), "episode": np.zeros(n)}


def test_dataset_round_trip(tmp_path):
    arrays = _fake()
    collect.save_dataset(tmp_path, "point_robot", "expert", arrays, {"seed": 3})
    ds = collect.load_dataset("point_robot", "expert", tmp_path)
    assert ds.meta["seed"] == 3 and ds.meta["family"] == "point_robot" and len(ds) == 40
    for k, t in collect.FIELDS.items():
        assert ds.arrays[k].dtype == t
        np.testing.assert_array_equal(ds.arrays[k], np.asarray(arrays[k]).astype(t))
    assert len(ds.task(1)["rew"]) == 20
    assert not list(tmp_path.rglob(".*tmp*"))  # atomic writes leave no temporary files


def test_dataset_errors(tmp_path):
    with pytest.raises(collect.DatasetError, match=r"no dataset file .*expert.npz.*collect.py"):
        collect.load_dataset("point_robot", "expert", tmp_path)
    with pytest.raises(collect.DatasetError, match="unknown dataset kind 'best'"):
        collect.load_dataset("point_robot", "best", tmp_path)
    with pytest.raises(ValueError, match="unknown task family"):
        collect.load_dataset("pointrobot", "expert", tmp_path)
    collect.save_dataset(tmp_path, "point_robot", "expert", _fake(), {})
    npz, side = collect.dataset_paths(tmp_path, "point_robot", "expert")
    good = npz.read_bytes()
    # corrupted (truncated) archive
    npz.write_bytes(good[: len(good) // 2])
    with pytest.raises(collect.DatasetError, match="corrupted or unreadable"):
        collect.load_dataset("point_robot", "expert", tmp_path)
    npz.write_bytes(good)
    # sidecar of another family, or broken
    meta = json.loads(side.read_text())
    side.write_text(json.dumps({**meta, "family": "ant_dir"}))
    with pytest.raises(collect.DatasetError, match="holds family 'ant_dir'"):
        collect.load_dataset("point_robot", "expert", tmp_path)
    side.write_text("{not json")
    with pytest.raises(collect.DatasetError, match="unreadable JSON"):
        collect.load_dataset("point_robot", "expert", tmp_path)
    side.write_text(json.dumps({**meta, "n_transitions": 41}))
    with pytest.raises(collect.DatasetError, match="do not belong together"):
        collect.load_dataset("point_robot", "expert", tmp_path)
    side.write_text(json.dumps(meta))
    # a point_robot file read as cheetah_vel: wrong dims
    d2 = tmp_path / "cheetah_vel"
    d2.mkdir()
    (d2 / "expert.npz").write_bytes(good)
    (d2 / "expert.json").write_text(json.dumps({**meta, "family": "cheetah_vel"}))
    with pytest.raises(collect.DatasetError,
                       match=r"'obs' has shape \(40, 2\), expected \(40, 20\)"):
        collect.load_dataset("cheetah_vel", "expert", tmp_path)
    # non-finite and out-of-range values are refused at save time too
    bad = _fake()
    bad["rew"][3] = np.nan
    with pytest.raises(collect.DatasetError, match="'rew' has 1 non-finite"):
        collect.save_dataset(tmp_path, "point_robot", "expert", bad, {})
    bad = _fake()
    bad["task"][0] = 20
    with pytest.raises(collect.DatasetError, match="task ids"):
        collect.save_dataset(tmp_path, "point_robot", "expert", bad, {})
    collect.load_dataset("point_robot", "expert", tmp_path)  # the good file is untouched


# ------------------------------------------------------------------------------------ CLI
@pytest.mark.parametrize("args,msg", [
    (["--env", "cheetah"], "unknown task family 'cheetah'"),
    (["--kinds", "expert,best"], "unknown dataset kind 'best'"),
    (["--sac", "width=3"], "bad override 'width=3'"),
    (["--sac", "hidden=big"], "not a int"),
    (["--preset", "gpu"], "unknown preset 'gpu'"),
    (["--steps", "-5"], "must be >= 0"),
])
def test_cli_errors(args, msg, tmp_path, capsys):
    code, err = run_main(collect.main, ["--data-dir", str(tmp_path / "d"), *args], capsys)
    assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists()  # refused before any work


def test_cli_smoke_subprocess(tmp_path):
    """The script as a user runs it: --help documents every option; a bad value exits 2."""
    p = subprocess.run([sys.executable, str(ROOT / "collect.py"), "--help"], capture_output=True,
                       text=True, cwd=ROOT)
    assert p.returncode == 0
    for f in dataclasses.fields(collect.CollectConfig):
        assert "--" + f.name.replace("_", "-") in p.stdout, f.name
    p = subprocess.run([sys.executable, str(ROOT / "collect.py"), "--seed", "-1"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and p.stderr.strip() == "collect.py: error: --seed -1: must be >= 0"


def test_bench_rates_are_per_round_of_all_tasks(monkeypatch, capsys):
    """On a clock that advances 1 s per reading both loops run 2 updates in 4 s; a batched
    update serves all n tasks, a sequential one a single task: a speed-up of exactly n."""
    clock = iter(range(10_000))
    monkeypatch.setattr(collect.time, "perf_counter", lambda: float(next(clock)))
    batched, sequential = collect.bench(n_tasks=3, obs_dim=3, act_dim=2, hidden=8, batch=4,
                                        seconds=2.5)
    assert batched == 0.5 and sequential == pytest.approx(0.5 / 3)
    out = capsys.readouterr().out
    assert "speed-up: 3.00x" in out and "(2 task-updates/s)" in out


def _write_raw(tmp_path, arrays, meta_over=None):
    """A point_robot expert dataset written without save_dataset's checks."""
    npz, side = collect.dataset_paths(tmp_path, "point_robot", "expert")
    npz.parent.mkdir(parents=True, exist_ok=True)
    np.savez(open(npz, "wb"), **arrays)
    meta = {"format": collect.FORMAT_VERSION, "family": "point_robot", "kind": "expert",
            "n_transitions": int(len(arrays.get("rew", []))), **(meta_over or {})}
    side.write_text(json.dumps(meta))


@pytest.mark.parametrize("change,msg", [
    (lambda a, m: m.update(kind="medium"), "holds family 'point_robot' kind 'medium'"),
    (lambda a, m: m.update(format=0), "format 0, this code reads 1"),
    (lambda a, m: a.pop("episode"), r"missing arrays \['episode'\]"),
    (lambda a, m: a.update(rew=a["rew"].astype(np.float64)), "'rew' has dtype float64"),
    (lambda a, m: a.update({k: v[:0] for k, v in a.items()}) or m.update(n_transitions=0),
     "the dataset is empty"),
    (lambda a, m: a["act"].__setitem__((5, 1), 1.5), r"actions leave the policy box \[-1, 1\]"),
    (lambda a, m: a["next_obs"].__setitem__((2, 0), np.inf), "'next_obs' has 1 non-finite"),
    (lambda a, m: a["task"].__setitem__(0, -1), "task ids -1..1 are outside point_robot's 0-19"),
])
def test_loader_refuses_every_bad_field(tmp_path, change, msg):
    arrays = {k: np.asarray(v, t) for (k, t), v in zip(collect.FIELDS.items(),
                                                       (_fake()[k] for k in collect.FIELDS))}
    meta = {}
    change(arrays, meta)
    _write_raw(tmp_path, arrays, meta)
    with pytest.raises(collect.DatasetError, match=msg):
        collect.load_dataset("point_robot", "expert", tmp_path)


# ------------------------------------------------------------- task-conditioned expert
def test_task_codes_tell_tasks_apart_in_the_unit_box():
    for name, fam in envs.FAMILIES.items():
        c = envs.task_codes(name)
        assert c.dtype == np.float32 and len(c) == fam.n_tasks and np.abs(c).max() <= 1.0
        assert len(np.unique(c.round(4), axis=0)) == fam.n_tasks, name
    th = envs.get_family("ant_dir").tasks[3]["direction"]
    np.testing.assert_allclose(envs.task_codes("ant_dir")[3], [np.cos(th), np.sin(th)], 1e-6)
    assert envs.task_codes("hopper_params").shape == (20, 5 + 15 + 6 + 15)
    np.testing.assert_array_equal(envs.task_codes("cheetah_vel", "onehot"), np.eye(20))
    with pytest.raises(ValueError, match="task code 'id': choose one of params, onehot"):
        envs.task_codes("ant_dir", "id")


def test_conditioned_batch_mixes_tasks_and_carries_each_rows_code():
    """One batch of B rows across all tasks (not B per task), each observation followed by the
    code of the task its row came from; the actor acts for every task with one net."""
    fam = envs.get_family("point_robot")
    cfg = collect.SACConfig(hidden=16, batch=300, conditioned=True)
    agent = collect.make_sac(fam, cfg, "cpu")
    assert agent.actor.net.net[0].weight.shape == (1, 2 + 2, 16)
    replay = collect.Replay(20, 50, 2, 2)
    for _ in range(30):  # the task id in the reward, to check the codes against
        replay.add(obs=np.random.randn(20, 2), act=np.zeros((20, 2)), rew=np.arange(20.0),
                   next_obs=np.random.randn(20, 2), not_done=np.ones(20))
    b = agent.batch(replay)
    assert b["obs"].shape == (1, 300, 4) and b["rew"].shape == (1, 300)
    task = b["rew"][0].long()
    codes = torch.as_tensor(envs.task_codes("point_robot"))
    torch.testing.assert_close(b["obs"][0, :, 2:], codes[task])
    torch.testing.assert_close(b["next_obs"][0, :, 2:], codes[task])
    assert len(task.unique()) > 15
    agent.update(**b)
    obs = np.random.randn(20, 2).astype(np.float32)
    a = agent.act(obs, sample=False)
    with torch.no_grad():
        one = torch.tanh(agent.actor(torch.cat([torch.as_tensor(obs[5]), codes[5]])[None, None])[0])
    np.testing.assert_allclose(a[5], one[0, 0].numpy(), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_conditioned_expert_trains_resumes_and_rebuilds_from_committed_experts(tmp_path):
    """The conditioned expert end to end on point_robot: the stacked per-task actor that rolls
    out the datasets acts exactly as the conditioned net; exported experts rebuild the same
    datasets on a fresh data folder without training."""
    sac = TINY + ",conditioned=True,updates_per_round=2,batch=128"
    cfg = collect.CollectConfig(env="point_robot", data_dir=str(tmp_path / "d"), steps=600,
                                sac=sac, n_trajectories=5, export_experts=True,
                                experts_dir=str(tmp_path / "experts"))
    collect.build_datasets(cfg)
    run = tmp_path / "d/point_robot/sac"
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    fam = envs.get_family("point_robot")
    sac_cfg = collect.resolved_sac(cfg)
    assert ck["agent"]["updates"] == 2 * (600 - sac_cfg.seed_steps)  # 2 per round
    actor, codes = collect._actor_from(run, fam, sac_cfg, [600] * 20, "cpu")
    agent = collect.make_sac(fam, sac_cfg, "cpu")
    agent.actor.load_state_dict(torch.load(run / "actor_step600.pt"))
    obs = np.random.randn(20, 2).astype(np.float32)
    np.testing.assert_allclose(collect.actor_act(actor, obs, False, "cpu", codes),
                               agent.act(obs, False), rtol=1e-5, atol=1e-6)
    exp = tmp_path / "experts/point_robot"
    manifest = json.loads((exp / "manifest.json").read_text())
    files = sorted(p.name for p in exp.glob("actor_step*.pt"))
    assert files == sorted(f"actor_step{s}.pt" for s in manifest["snapshots"])
    assert set(manifest["dataset_return"]) == set(collect.DATA_KINDS)
    # a fresh data folder: the committed experts are rolled out, nothing is trained
    fresh = dataclasses.replace(cfg, data_dir=str(tmp_path / "fresh"), export_experts=False)
    assert collect.committed_experts(fresh) == exp
    with pytest.MonkeyPatch.context() as m:
        m.setattr(collect, "train_experts", lambda c: pytest.fail("trained instead"))
        collect.build_datasets(fresh)
    for kind in collect.DATA_KINDS:
        a = collect.load_dataset("point_robot", kind, tmp_path / "d")
        b = collect.load_dataset("point_robot", kind, tmp_path / "fresh")
        for k in collect.FIELDS:  # point_robot is numpy physics: equal on one machine
            np.testing.assert_array_equal(a.arrays[k], b.arrays[k])
    # other settings do not match the committed experts
    other = dataclasses.replace(fresh, seed=1)
    assert collect.committed_experts(other) is None


def test_training_continues_from_committed_experts_with_a_fresh_replay(tmp_path):
    """--continue-experts on another machine (a fresh data folder): the committed networks go on
    training, with their evaluation history, to the new --steps; the datasets and a new export
    come from the continued run; other settings and too few steps are refused."""
    sac = TINY + ",conditioned=True,batch=128"
    exp = tmp_path / "experts"
    first = collect.CollectConfig(env="point_robot", data_dir=str(tmp_path / "a"), steps=600,
                                  sac=sac, n_trajectories=5, export_experts=True,
                                  experts_dir=str(exp))
    collect.build_datasets(first)
    saved = torch.load(exp / "point_robot" / collect.AGENT_FILE)
    assert set(saved) == set(collect.SAC.NETWORKS)
    more = dataclasses.replace(first, data_dir=str(tmp_path / "b"), steps=900,
                               continue_experts=True)
    loaded = {}
    real = collect.continue_from_experts

    def spy(cfg, agent, key, run):
        out = real(cfg, agent, key, run)
        loaded.update(actor=copy.deepcopy(agent.actor.state_dict()), updates=agent.updates)
        return out
    with pytest.MonkeyPatch.context() as m:
        m.setattr(collect, "continue_from_experts", spy)
        collect.build_datasets(more)
    for k, v in saved["actor"].items():      # training started from the committed networks
        torch.testing.assert_close(loaded["actor"][k], v)
    assert loaded["updates"] == saved["updates"]
    sac_cfg = collect.resolved_sac(more)
    ck = torch.load(tmp_path / "b/point_robot/sac/ckpt.pt", weights_only=False)
    # the fresh replay fills for seed_steps rounds with the expert's actions, then one update
    # per round
    assert ck["agent"]["updates"] == saved["updates"] + 900 - 600 - sac_cfg.seed_steps
    assert ck["history"]["continued"][0]["round"] == 600
    assert ck["history"]["continued"][0]["key"]["sac"]["steps"] == 600
    assert ck["history"]["step"][-1] == 900 and ck["history"]["step"][0] <= 600
    manifest = json.loads((exp / "point_robot/manifest.json").read_text())
    assert manifest["key"]["sac"]["steps"] == 900 and manifest["history"]["continued"]
    assert collect.committed_experts(dataclasses.replace(more, continue_experts=False)) \
        == exp / "point_robot"
    for kind in collect.DATA_KINDS:
        collect.load_dataset("point_robot", kind, tmp_path / "b")
    with pytest.raises(collect.bk.UserError, match="at round 900"):
        collect.train_experts(dataclasses.replace(more, data_dir=str(tmp_path / "c")))
    with pytest.raises(collect.bk.UserError, match="hidden: 32 there, 48 here"):
        collect.train_experts(dataclasses.replace(more, data_dir=str(tmp_path / "d"),
                                                  steps=1200, sac=sac + ",hidden=48"))


COMMITTED = sorted(p.parent.name for p in collect.EXPERTS_DIR.glob("*/manifest.json"))


@pytest.mark.parametrize("family", COMMITTED)
def test_committed_experts_match_the_preset_and_rebuild_their_returns(family):
    """The committed experts of each family are the ones `python collect.py --env F` uses (the
    manifest's key is the preset's), and rolling them out again gives the recorded per-task
    returns of the expert data, statistically: new episodes (another seed) on this machine,
    whose MuJoCo floats may differ from the machine that recorded them."""
    cfg = collect.CollectConfig(env=family)
    d = collect.committed_experts(cfg)
    assert d == collect.EXPERTS_DIR / family, "committed experts do not match the CPU preset"
    manifest = json.loads((d / collect.MANIFEST).read_text())
    fam, sac_cfg = envs.get_family(family), collect.resolved_sac(cfg)
    history = collect.load_history(d)
    n_eps = 8
    actor, codes = collect._actor_from(d, fam, sac_cfg, [history["step"][-1]] * fam.n_tasks,
                                       "cpu")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(12345)
        ret, _, _ = collect.rollout(family, list(range(fam.n_tasks)),
                                 lambda o: collect.actor_act(actor, o, True, "cpu", codes),
                                 n_eps, 12345)
    recorded = np.array(manifest["dataset_return"]["expert"])      # mean of the stored episodes
    n_rec = fam.defaults.n_trajectories
    # episode-to-episode spread per task, at least the median task's (8 episodes estimate a
    # spread loosely; a task's can come out near zero by chance)
    s = ret.std(1, ddof=1)
    spread = np.maximum(s, np.median(s))
    se = spread * np.sqrt(1 / n_eps + 1 / n_rec)                      # s.e. of each difference
    diff = ret.mean(1) - recorded
    # thresholds: over 100 seeds (point_robot) and 15 (cheetah_vel) of the right experts the
    # largest values seen were 3.1 and 6.3 (both point_robot; the other families not
    # calibrated); on cheetah_vel a reversed task code gives 345 and 406, the snapshot one
    # evaluation before the final one 14 and 26
    assert abs(diff.mean()) <= 5 * np.sqrt((se ** 2).sum()) / fam.n_tasks, (diff, se)
    assert (np.abs(diff) <= 8 * se).all(), (diff, se)               # no task far off


def test_rollout_progress_bar_leaves_the_data_unchanged(capsys):
    """The bar is over the episodes per task, and showing it changes nothing."""
    tasks = list(range(envs.get_family("point_robot").n_tasks))
    plain = collect.rollout("point_robot", tasks, collect.random_policy(2, 0), 3, 0, record=True)
    capsys.readouterr()
    shown = collect.rollout("point_robot", tasks, collect.random_policy(2, 0), 3, 0, record=True,
                            desc="point_robot test")
    err = capsys.readouterr().err
    assert "point_robot test" in err and "0/3 " in err
    np.testing.assert_array_equal(plain.returns, shown.returns)
    for a, b in zip(plain.transitions, shown.transitions):
        for k in collect.FIELDS:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ---------------------------------------------------------------------------------- Minari
def random_point_robot_data(d, n_episodes=3):
    """A small random-policy point_robot dataset in the npz format."""
    fam = envs.get_family("point_robot")
    _, trans, _ = collect.rollout("point_robot", list(range(fam.n_tasks)),
                               collect.random_policy(2, 0), n_episodes, 0, record=True)
    arrays = {k: np.concatenate([t[k] for t in trans]) for k in collect.FIELDS}
    collect.save_dataset(d, "point_robot", "expert", arrays,
                         {"random_return": [-20.0] * 20, "checkpoint_returns": {"5": [-5.0] * 20},
                          "preset": "test"})
    return collect.load_dataset("point_robot", "expert", d)


def test_minari_round_trip_gives_identical_arrays(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari", reason="minari[hdf5] is not installed")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = random_point_robot_data(tmp_path / "d")
    ids = collect.export_minari("point_robot", "expert", tmp_path / "d")
    assert ids[7] == "gentle/point_robot/task07/expert-v0" and len(ids) == 20
    back = collect.load_dataset("point_robot", "expert", source="minari")
    for k in collect.FIELDS:
        assert back.arrays[k].dtype == ds.arrays[k].dtype
        np.testing.assert_array_equal(back.arrays[k], ds.arrays[k], err_msg=k)
    assert back.meta == ds.meta
    m = minari.load_dataset(ids[7])
    assert m.total_episodes == 3 and m.storage.metadata["ref_min_score"] == -20.0
    ep = next(m.iterate_episodes())
    assert ep.observations.shape == (21, 2) and ep.actions.shape == (20, 2)
    env = m.recover_environment()  # the task's own env, from the stored spec
    assert env.unwrapped.task == 7 or env.unwrapped.goal.tolist() == envs.get_family(
        "point_robot").tasks[7]["goal"]
    # gentle.py's data from Minari: the same tensors as from the npz
    import gentle
    packed = {}
    for src in ("npz", "minari"):
        cfg = gentle.resolve(gentle.make_config(data_dir=str(tmp_path / "d"), data_source=src))
        packed[src] = gentle.load_data(cfg, envs.get_family("point_robot"), "cpu")["train"].packed
    assert torch.equal(packed["npz"], packed["minari"])
    # missing datasets: one clear error naming the exporter, never a collection
    with pytest.raises(collect.DatasetError, match="export it with `python collect.py --env "
                                                   "point_robot --export-minari`"):
        collect.load_dataset("point_robot", "medium", source="minari")
    cfg = gentle.resolve(gentle.make_config(data_dir=str(tmp_path / "none"), data_source="minari",
                                            context_data="medium"))
    with pytest.raises(collect.DatasetError, match="no Minari dataset"):
        gentle.load_data(cfg, envs.get_family("point_robot"), "cpu")
    assert not (tmp_path / "none").exists()


def test_run_key_of_per_task_experts_is_the_one_written_before_the_conditioned_expert():
    """Datasets and SAC checkpoints key on the settings: per-task runs keep the key they had
    before the conditioned expert's fields existed (so they still resume and are reused)."""
    cfg = collect.CollectConfig(env="point_robot")
    key = collect._run_key(cfg, collect.resolved_sac(cfg))
    assert not {"conditioned", "task_code", "updates_per_round"} & set(key["sac"])
    cv = collect.CollectConfig(env="cheetah_vel")
    assert collect._run_key(cv, collect.resolved_sac(cv))["sac"]["conditioned"] is True
    other = collect.CollectConfig(env="cheetah_vel", sac="task_code=onehot")
    assert collect._run_key(other, collect.resolved_sac(other)) != \
        collect._run_key(cv, collect.resolved_sac(cv))
