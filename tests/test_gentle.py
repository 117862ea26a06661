"""gentle.py: relabeling counts and actions, TAE, protocols, outputs and resume, CLI errors."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import bookkeeping as bk
import collect
import envs
import gentle
from conftest import outcome, run_main

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(iterations=4, steps_per_iter=10, eval_every=2, relabel_size=128, batch=32,
            context=32, dyn_max_epochs=3, hidden=32)


def setup(tiny_data, **kw):
    cfg = gentle.resolve(gentle.make_config(data_dir=str(tiny_data), **{**TINY, **kw}))
    fam = envs.get_family(cfg.run.env)
    data = gentle.load_data(cfg, fam, torch.device("cpu"))
    agent = gentle.make_agent(cfg, fam, torch.device("cpu"))
    return cfg, fam, data, agent


def relabel(data, agent, cfg, model=None):
    return gentle.relabel(data["ctx"], model or MeanModel(), agent.encoder, agent.backbone,
                          cfg.relabeling)


class MeanModel:
    """A stand-in dynamics model that differs per task: M_i (row i) gives r = sum(a) + 10 i."""
    use_next_obs = False

    def predict(self, obs, act, models=None):
        i = torch.arange(obs.shape[0]) if models is None else models
        return act.sum(-1) + 10 * i[:, None].to(act.dtype), None


@pytest.mark.parametrize("ratio,n1,n2", [("1:3", 32, 96), ("1:0", 128, 0), ("1:1", 64, 64),
                                         ("1:15", 8, 120), ("0:1", 0, 128)])
def test_relabel_ratio_is_exact(tiny_data, ratio, n1, n2):
    cfg, fam, data, agent = setup(tiny_data, ratio=ratio)
    torch.manual_seed(0)
    out = relabel(data, agent, cfg)
    src = out["src"]
    assert (out["n_ego"], out["n_other"]) == (n1, n2) and src.shape == (10, 128)
    for i in range(10):
        assert (src[i] == i).sum() == n1  # exactly K1 ego states, and K2 from other tasks
    # the probing states really are rows of the source tasks' datasets
    obs = data["ctx"].obs
    for i in (0, 7):
        for k in (0, 127):
            j = int(src[i, k])
            assert (obs[j, :data["ctx"].n[j]] == out["obs"][i, k]).all(-1).any()


def test_relabel_actions_come_from_current_policy(tiny_data):
    cfg, fam, data, agent = setup(tiny_data)
    policy, policy_t = agent.backbone.policy, agent.backbone.policy_t
    with torch.no_grad():  # make the Gaussian's std vanish: samples == tanh(mu)
        policy.trunk[-1].bias[fam.act_dim:] = -100.0
    seen = []
    infer = agent.encoder.infer
    agent.encoder.infer = lambda ctx: seen.append(infer(ctx)) or seen[-1]  # record z_i
    out = relabel(data, agent, cfg)
    z = seen[0]
    assert z.shape == (10, 5) and not torch.allclose(z[0], z[1])  # one z per task
    want = policy(out["obs"], z[:, None].expand(-1, 128, -1), deterministic=True)
    torch.testing.assert_close(out["act"], want, rtol=1e-5, atol=1e-5)
    # labels come from the target task's model M_i, also for states of other tasks
    torch.testing.assert_close(out["rew"], want.sum(-1) + 10 * torch.arange(10.0)[:, None])
    assert (out["src"] != torch.arange(10)[:, None]).any()
    # a changed policy changes the relabeled actions (no stale copy)
    with torch.no_grad():
        policy.trunk[-1].bias[:fam.act_dim] += 1.0
    out2 = relabel(data, agent, cfg)
    assert not torch.allclose(out2["act"], out["act"])
    # 'mean' (official code) relabels with tanh(mu) exactly; 'sample' (paper) draws from pi
    with torch.no_grad():
        policy.trunk[-1].bias[fam.act_dim:] = 0.0               # std 1 again
    cfg_m = gentle.resolve(gentle.make_config(data_dir=str(tiny_data), relabel_action="mean",
                                              **TINY))
    for c, is_mean in ((cfg_m, True), (cfg, False)):
        o = relabel(data, agent, c)
        mu = policy(o["obs"], seen[-1][:, None].expand(-1, 128, -1), deterministic=True)
        assert torch.allclose(o["act"], mu, atol=1e-6) == is_mean
    # 'official' (official code): the target policy's tanh(mu), conditioned on the z of the task
    # the probing state comes from (not the target task's)
    cfg_o = gentle.resolve(gentle.make_config(data_dir=str(tiny_data),
                                              relabel_action="official", **TINY))
    with torch.no_grad():
        policy_t.trunk[-1].bias[:fam.act_dim] -= 0.5   # target != current policy
    o = relabel(data, agent, cfg_o)
    z_o = seen[-1]
    assert (o["src"] != torch.arange(10)[:, None]).any()
    torch.testing.assert_close(o["act"], policy_t(o["obs"], z_o[o["src"]], deterministic=True))
    assert not torch.allclose(o["act"], policy(o["obs"], z_o[:, None].expand(-1, 128, -1),
                                               deterministic=True), atol=1e-3)
    # --no-policy-relabel keeps the dataset's own actions
    cfg2 = gentle.resolve(gentle.make_config(data_dir=str(tiny_data), policy_relabel=False,
                                             **TINY))
    out3 = relabel(data, agent, cfg2)
    acts = data["ctx"].act
    for i, k in ((0, 0), (3, 100)):
        j = int(out3["src"][i, k])
        assert (acts[j] == out3["act"][i, k]).all(-1).any()


def test_context_batch_mix(tiny_data):
    """Alg. 2, line 6: per task of the meta-batch, int(0.95 C) relabeled transitions of that
    task's D_aug and the rest real transitions of its own dataset."""
    cfg, fam, data, agent = setup(tiny_data)
    rel = relabel(data, agent, cfg)
    rows = torch.tensor([7, 2, 9, 0])                       # a meta-batch, not in order
    b = gentle.sample_context(data["ctx"], rel, rows, cfg.schedule.context,
                              cfg.relabeling.relabel_frac)
    assert b["obs"].shape == (4, 32, 2)
    n_real = 32 - int(32 * 0.95)
    assert n_real == 2
    label = b["act"][:, n_real:].sum(-1) + 10 * rows[:, None]  # task rows[k]'s model
    torch.testing.assert_close(b["rew"][:, n_real:], label)
    d = data["ctx"]
    for k, t in enumerate(rows.tolist()):
        own = torch.cat([d.obs[t], d.act[t], d.rew[t, :, None]], -1)[:d.n[t]]
        for j in range(32):
            x = torch.cat([b["obs"][k, j], b["act"][k, j], b["rew"][k, j, None]])
            assert ((own == x).all(-1).any()) == (j < n_real), (k, j)  # real <=> in D_t


def test_official_probing_labels_each_pair_by_its_own_and_n_other_models(tiny_data):
    """--probing official: every source task's K pairs (its states, actions conditioned on its
    own z) go to its own D_aug and to those of K2/K1 distinct other tasks, labelled there by the
    receiving task's model; a target task gets K ego pairs plus a random number of others."""
    cfg, fam, data, agent = setup(tiny_data, probing="official")
    policy = agent.backbone.policy
    with torch.no_grad():  # samples == tanh(mu)
        policy.trunk[-1].bias[fam.act_dim:] = -100.0
    seen = []
    infer = agent.encoder.infer
    agent.encoder.infer = lambda ctx: seen.append(infer(ctx)) or seen[-1]
    torch.manual_seed(0)
    out = relabel(data, agent, cfg)
    K, T, n = 128, 10, 3
    count, start, src = out["count"], out["start"], out["src"]
    assert int(count.sum()) == T * (1 + n) * K and out["obs"].shape == (T * (1 + n) * K, 2)
    assert (count >= K).all() and (count % K == 0).all() and count.min() < count.max()
    target = torch.repeat_interleave(torch.arange(T), count)
    torch.testing.assert_close(start, torch.cumsum(count, 0) - count)
    # labels from the receiving task's model, actions from the source task's z
    torch.testing.assert_close(out["rew"], out["act"].sum(-1) + 10 * target.float())
    want = policy(out["obs"], seen[0][src], deterministic=True)
    torch.testing.assert_close(out["act"], want, rtol=1e-5, atol=1e-5)
    for i in range(T):
        rows = slice(int(start[i]), int(start[i] + count[i]))
        assert (src[rows] == i).sum() == K  # its own K pairs, the rest from other tasks
    for j in range(T):  # each source's pairs reach itself and n distinct other tasks, K each
        got = torch.bincount(target[src == j], minlength=T)
        assert got[j] == K and (got > 0).sum() == 1 + n and set(got.tolist()) <= {0, K}
    # the states are rows of the source task's dataset
    obs = data["ctx"].obs
    for k in (0, 500, 5000):
        j = int(src[k])
        assert (obs[j, :data["ctx"].n[j]] == out["obs"][k]).all(-1).any()
    # a context batch of task t draws its relabeled part from t's own D_aug
    rows = torch.tensor([7, 2, 9, 0])
    b = gentle.sample_context(data["ctx"], out, rows, 32, 0.95)
    torch.testing.assert_close(b["rew"][:, 2:], b["act"][:, 2:].sum(-1) + 10 * rows[:, None])


def test_dynamics_predict_with_chosen_models_matches_own_rows():
    """Dynamics.predict(models=m) labels row k with task m[k]'s ensemble: models = arange(T)
    is the default, a permutation permutes the rows' labels."""
    torch.manual_seed(0)
    dyn = gentle.Dynamics(3, 2, 4, 2, 16, use_next_obs=True)
    obs, act = torch.randn(3, 5, 4), torch.randn(3, 5, 2)
    r, nxt = dyn.predict(obs, act)
    r2, nxt2 = dyn.predict(obs, act, torch.arange(3))
    torch.testing.assert_close(r2, r)
    torch.testing.assert_close(nxt2, nxt)
    perm = torch.tensor([2, 0, 1])
    r3, _ = dyn.predict(obs[:, None].expand(-1, 3, -1, -1).reshape(9, 5, 4),
                        act[:, None].expand(-1, 3, -1, -1).reshape(9, 5, 2),
                        torch.arange(3).repeat(3))
    for k in range(3):  # row 3k + m: obs of row k labelled by model m
        for m in range(3):
            own = dyn.predict(obs[k][None].expand(3, -1, -1), act[k][None].expand(3, -1, -1))[0]
            torch.testing.assert_close(r3[3 * k + m], own[m], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(dyn.predict(obs, act, perm)[0], r)


def test_context_pool_draws_real_transitions_from_its_refilled_subsets(tiny_data):
    """--real-context pool: init rows per task at first; each refill replaces refill_tasks
    random tasks' pools by `refill` fresh rows; context batches use only pooled rows."""
    cfg, fam, data, agent = setup(tiny_data)
    d = data["ctx"]
    torch.manual_seed(0)
    pool = gentle.ContextPool(d, 20, 40, 3)
    assert pool.size.tolist() == [20] * 10 and pool.idx.shape == (10, 40)
    before = pool.idx.clone()
    pool.refill()
    changed = (pool.size == 40)
    assert 1 <= int(changed.sum()) <= 3
    assert (pool.idx[~changed] == before[~changed]).all()
    assert ((pool.idx < d.n[:, None]) & (pool.idx >= 0)).all()
    rows = torch.tensor([3, 3, 8])
    b = pool.sample(rows, 500)
    for k, t in enumerate(rows.tolist()):
        used = pool.idx[t, :pool.size[t]]
        own = torch.cat([d.obs[t, used], d.act[t, used]], -1)
        x = torch.cat([b["obs"][k], b["act"][k]], -1)
        assert (x[:, None] == own[None]).all(-1).any(1).all()   # every row from the pool
        assert len(torch.unique(x, dim=0)) <= int(pool.size[t]) < len(x)
    # the real part of a context batch comes from the pool
    rel = relabel(data, agent, cfg)
    c = gentle.sample_context(pool, rel, torch.tensor([3]), 32, 0.5)
    used = pool.idx[3, :pool.size[3]]
    own = torch.cat([d.obs[3, used], d.act[3, used]], -1)
    real = torch.cat([c["obs"][0, :16], c["act"][0, :16]], -1)
    assert (real[:, None] == own[None]).all(-1).any(1).all()
    state = pool.state_dict()
    other = gentle.ContextPool(d, 20, 40, 3)
    other.load_state_dict(state)
    assert (other.idx == pool.idx).all() and (other.size == pool.size).all()


class ZeroPriorProbe:
    """Records the z the protocols hand to the policy."""

    def __init__(self, latent=5):
        self.latent = latent
        self.seen = []

    def infer_z(self, ctx):
        return torch.full((ctx.shape[0], 5), 0.5)

    def act(self, obs, z, deterministic=True):
        self.seen.append((z.clone(), deterministic))
        return torch.zeros(obs.shape[0], 2)


def test_one_shot_uses_zero_prior(tiny_data):
    cfg, fam, data, _ = setup(tiny_data)
    probe = ZeroPriorProbe()
    d = data["eval_test"]
    r, success = gentle.evaluate(probe, "point_robot", d.task_ids, "one_shot", data["norm"], d,
                                 0, "cpu", episodes=2)
    assert r.shape == (10,) and success is None  # point_robot reports no success
    collect_calls = probe.seen[:20]   # online_context = 20 transitions, z = 0, stochastic
    assert all((z == 0).all() and not det for z, det in collect_calls)
    assert all((z == 0.5).all() and det for z, det in probe.seen[20:])
    assert len(probe.seen) == 20 + 2 * 20


def test_tae_learns_two_task_toy():
    """Two tasks differing only in reward (r = +a0 vs r = -a0): the loss falls and z separates."""
    torch.manual_seed(0)
    tae = gentle.TAE(obs_dim=2, act_dim=2, latent=5, hidden=32, use_next_obs=False)
    opt = torch.optim.Adam(tae.parameters(), lr=1e-3)

    def batch():
        obs, act = torch.randn(2, 64, 2), torch.rand(2, 64, 2) * 2 - 1
        rew = act[..., 0] * torch.tensor([1.0, -1.0])[:, None]
        return {"obs": obs, "act": act, "rew": rew, "next_obs": obs}

    losses = []
    for _ in range(300):
        b = batch()
        z = tae.encode(gentle.context_of(b, False))
        loss = gentle.tae_loss(tae, b, z, 10.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])
    with torch.no_grad():
        zs = torch.stack([tae.encode(gentle.context_of(batch(), False)) for _ in range(20)])
    between = (zs[:, 0].mean(0) - zs[:, 1].mean(0)).norm()
    within = zs.std(0).norm(dim=-1).max()
    assert between > 5 * within


def test_decoder_input_includes_z():
    tae = gentle.TAE(obs_dim=3, act_dim=2, latent=5, hidden=16, use_next_obs=True)
    assert tae.decoder[0].in_features == 3 + 2 + 5
    obs, act = torch.randn(2, 4, 3), torch.randn(2, 4, 2)
    out1 = tae.decode(obs, act, torch.zeros(2, 5))
    out2 = tae.decode(obs, act, torch.ones(2, 5))
    assert out1.shape == (2, 4, 1 + 3) and not torch.allclose(out1, out2)


def kill_at_step(monkeypatch, n, run):
    """Run `run()` with the agent's update raising KeyboardInterrupt at gradient step n (a
    killed process), then restore the update."""
    update = gentle.Agent.update

    def dying(self, *a):
        if self.steps == n:
            raise KeyboardInterrupt(f"simulated kill at step {n}")
        return update(self, *a)

    with monkeypatch.context() as m:
        m.setattr(gentle.Agent, "update", dying)
        run()


@pytest.mark.slow
def test_end_to_end_outputs_and_resume(tiny_data, tmp_path, monkeypatch):
    kw = dict(data_dir=str(tiny_data), out_dir=str(tmp_path / "a"), **TINY)
    final = gentle.train(gentle.make_config(**kw))
    run = tmp_path / "a/point_robot/gentle/default/seed0"
    for f in ("config.json", "metrics.csv", "final.json", "ckpt.pt", "z_test.npz"):
        assert (run / f).exists(), f
    assert set(gentle.HEADLINE) <= set(final) and all(np.isfinite(final[k])
                                                      for k in gentle.HEADLINE)
    assert json.loads((run / "config.json").read_text())["ratio"] == "1:3"
    # final.json names the datasets: the context fingerprint is the dynamics cache's
    assert list((tiny_data / "point_robot").glob(f"dynamics_expert_{final['data']['context']}_*"))
    assert final["data"]["train"] == final["data"]["context"]  # both the expert data here
    assert final["provenance"]["command"].startswith("python ") and "commit" in final["provenance"]
    # a checkpoint of another configuration is refused, naming what differs
    with pytest.raises(ValueError, match=r"\(lr differ\)"):
        gentle.train(gentle.make_config(**{**kw, "lr": 1e-3}))
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2  # header + evaluations at iterations 2 and 4
    z = np.load(run / "z_test.npz")
    assert z["z"].shape == (10, 400, 5) and list(np.unique(z["task"])) == list(range(10, 20))
    # a killed run resumed from its checkpoint ends with the same result
    kw_b = {**kw, "out_dir": str(tmp_path / "b")}
    with pytest.raises(KeyboardInterrupt):
        kill_at_step(monkeypatch, 30, lambda: gentle.train(gentle.make_config(**kw_b)))
    assert torch.load(tmp_path / "b/point_robot/gentle/default/seed0/ckpt.pt",
                      weights_only=False)["iteration"] == 2
    # a checkpoint written before a config field existed resumes with that field's default
    ck_path = tmp_path / "b/point_robot/gentle/default/seed0/ckpt.pt"
    ck = torch.load(ck_path, weights_only=False)
    del ck["config"]["bf16"]
    del ck["parts"]  # nor did it keep the parts of the run: the first is marked unknown
    torch.save(ck, ck_path)
    final_b = gentle.train(gentle.make_config(**kw_b))
    assert outcome(final_b) == outcome(final)
    assert [p["from_iteration"] for p in final_b["provenance"]["parts"]] == [0, 2]
    assert final_b["provenance"]["parts"][0]["commit"] is None
    rows_b = (tmp_path / "b/point_robot/gentle/default/seed0/metrics.csv").read_text()
    strip_times = lambda lines: [r.rsplit(",", 2)[0] for r in lines]  # noqa: E731
    assert strip_times(rows_b.strip().splitlines()[1:]) == strip_times(rows[1:])
    # the schedule's length may change on resume: a 2-iteration run, extended to 4, is the
    # 4-iteration run (a prefix: constant learning rate); a checkpoint past the end is refused
    kw_c = {**kw, "out_dir": str(tmp_path / "c"), "iterations": 2}
    run_c = tmp_path / "c/point_robot/gentle/default/seed0"
    short = gentle.train(gentle.make_config(**kw_c))
    assert short["grad_steps"] == 20 and short != final
    assert json.loads((run_c / "config.json").read_text())["iterations"] == 2
    longer = gentle.train(gentle.make_config(**{**kw_c, "iterations": 4}))
    assert outcome(longer) == outcome(final)
    assert json.loads((run_c / "config.json").read_text())["iterations"] == 4
    assert np.array_equal(np.load(run_c / "z_test.npz")["z"], z["z"])  # redone at 4
    with pytest.raises(ValueError, match="is at iteration 4, past this run's 2"):
        gentle.train(gentle.make_config(**kw_c))
    # a run folder copied under another tag resumes there, with its evaluations redone
    shutil.copytree(run_c, tmp_path / "c/point_robot/gentle/moved/seed0")
    (tmp_path / "c/point_robot/gentle/moved/seed0/final.json").unlink()
    moved = gentle.train(gentle.make_config(**{**kw_c, "iterations": 4, "tag": "moved"}))
    assert outcome(moved) == {**outcome(final), "tag": "moved"}


@pytest.mark.slow
def test_official_probing_and_pool_run_and_resume(tiny_data, tmp_path, monkeypatch):
    """--probing official --real-context pool end to end; the pool is in the checkpoint, so a
    killed run resumes to the same result."""
    kw = dict(data_dir=str(tiny_data), probing="official", real_context="pool", pool_init=30,
              pool_refill=50, **TINY)
    final = gentle.train(gentle.make_config(out_dir=str(tmp_path / "a"), **kw))
    assert all(np.isfinite(final[k]) for k in gentle.HEADLINE)
    with pytest.raises(KeyboardInterrupt):
        kill_at_step(monkeypatch, 30, lambda: gentle.train(
            gentle.make_config(out_dir=str(tmp_path / "b"), **kw)))
    ck = torch.load(tmp_path / "b/point_robot/gentle/default/seed0/ckpt.pt", weights_only=False)
    assert ck["iteration"] == 2 and ck["pool"]["idx"].shape == (10, 50)
    assert outcome(gentle.train(gentle.make_config(out_dir=str(tmp_path / "b"), **kw))) == \
        outcome(final)
    # the default draws differ: the switches change training
    base = gentle.train(gentle.make_config(out_dir=str(tmp_path / "c"), data_dir=str(tiny_data),
                                           **TINY))
    assert base["given_context_test"] != final["given_context_test"]


def test_budget_sets_the_iterations():
    """--budget paper (default): 500 iterations; cpu: bookkeeping.BUDGETS; --iterations alone
    overrides the paper budget; resolve stays idempotent."""
    sched = lambda **kw: gentle.resolve(gentle.make_config(env="cheetah_vel", **kw))  # noqa
    assert sched().schedule.iterations == 500 and sched(iterations=7).schedule.iterations == 7
    cpu = sched(budget="cpu")
    assert (cpu.schedule.iterations, cpu.schedule.steps_per_iter) == (bk.BUDGETS["cpu"], 400)
    ant = gentle.resolve(gentle.make_config(env="ant_dir", budget="cpu"))  # its own cpu budget
    assert ant.schedule.iterations == bk.CPU_BUDGET_BY_FAMILY["ant_dir"] != bk.BUDGETS["cpu"]
    assert gentle.resolve(cpu) == cpu


@pytest.mark.parametrize("args,msg", [
    (["--ratio", "1:-3"], "--ratio '1:-3'"), (["--ratio", "a:b"], "--ratio 'a:b'"),
    (["--ratio", "0:0"], "--ratio '0:0': K1 and K2 cannot both be 0"),
    (["--ratio", "1"], "--ratio '1'"),
    (["--env", "cheetah"], "unknown task family 'cheetah'"),
    (["--n-train-tasks", "3"], "allows 4-10"), (["--objective", "mse"], "--objective 'mse'"),
    (["--context-data", "random"], "--context-data 'random'"),
    (["--relabel-action", "max"], "--relabel-action 'max': choose one of sample, mean, official"),
    (["--lr", "-1"], "--lr -1.0: must be positive"), (["--hidden", "-1"], "--hidden -1"),
    (["--ensemble", "0"], "--ensemble 0: must be positive"),
    (["--meta-batch", "-1"], "--meta-batch -1"), (["--seed", "-1"], "--seed -1: must be >= 0"),
    (["--relabel-frac", "1.5"], "--relabel-frac 1.5: must be in [0, 1]"),
    (["--device", "tpu"], "--device 'tpu'"), (["--lr", "abc"], "--lr: could not convert"),
    (["--no-such-flag"], "Unrecognized options: --no-such-flag"),
    (["--quick", "--iterations", "7"], "--quick sets iterations=30; drop --quick"),
    (["--quick", "--relabel"], "--quick sets relabel=False"),
    (["--probing", "all"], "--probing 'all': choose one of exact, official"),
    (["--probing", "official", "--ratio", "1:12"], "K2/K1, must be a whole number from 0 to 9"),
    (["--probing", "official", "--ratio", "2:3"], "--probing official --ratio 2:3"),
    (["--real-context", "buffer"], "--real-context 'buffer': choose one of dataset, pool"),
    (["--pool-init", "-5"], "--pool-init -5: must be positive"),
    (["--data-source", "hdf5"], "--data-source 'hdf5': choose npz or minari"),
    (["--budget", "gpu"], "--budget 'gpu': choose one of paper, cpu"),
    (["--budget", "cpu", "--iterations", "7"], f"--budget cpu sets iterations="
                                               f"{bk.BUDGETS['cpu']} for point_robot; drop --budget"),
    (["--quick", "--budget", "cpu"], "--quick has its own budget (30 iterations)"),
])
def test_cli_errors(args, msg, tmp_path, capsys):
    """Every bad value ends at once (before any data is read or collected) in one line, exit 2."""
    code, err = run_main(gentle.main, ["--data-dir", str(tmp_path / "d"), *args], capsys)
    assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


def test_cli_smoke_subprocess(tiny_data, tmp_path):
    """The script as a user runs it: --help names every option with its default, grouped, and
    shows what a family default resolves to; a corrupted dataset ends in one line, exit 2."""
    p = subprocess.run([sys.executable, str(ROOT / "gentle.py"), "--help"], capture_output=True,
                       text=True, cwd=ROOT, env={**os.environ, "COLUMNS": "200"})
    assert p.returncode == 0
    for name in bk.field_names(gentle.Config):
        assert "--" + name.replace("_", "-") in p.stdout, name
    for group in ("data options", "schedule options", "tae options", "relabeling options",
                  "td3 options", "evaluation options"):
        assert group in p.stdout
    assert "discount (0: family default, 0.99; 0.9 for point_robot)" in p.stdout
    bad = tmp_path / "data/point_robot"
    bad.mkdir(parents=True)
    for f in ("expert.npz", "expert.json"):
        (bad / f).write_bytes((tiny_data / "point_robot" / f).read_bytes())
    (bad / "expert.npz").write_bytes(b"not a zip")
    p = subprocess.run([sys.executable, str(ROOT / "gentle.py"), "--data-dir",
                        str(tmp_path / "data")], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "expert.npz: corrupted" in p.stderr


def test_steps_per_second_counts_calls_over_the_clock(monkeypatch):
    clock = iter(np.arange(0.0, 100.0, 0.5))               # every reading advances 0.5 s
    monkeypatch.setattr(bk.time, "perf_counter", lambda: next(clock))
    calls = []
    # 5 warm-up calls, then t0 = 0; calls while now - t0 < 2: at 0.5, 1.0, 1.5; then 2.5 s
    assert bk.steps_per_second(lambda: calls.append(1), 2.0) == pytest.approx(3 / 2.5)
    assert len(calls) == 5 + 3


def test_bench_times_real_gradient_steps_at_the_official_size(monkeypatch, capsys):
    """--bench measures Algorithm 2's inner step (relabeled context, meta-batch 10 x 256)."""
    seen = []
    update = gentle.Agent.update

    def counted(self, rl, ctx, rows):
        seen.append((rl["obs"].shape, ctx["obs"].shape))
        return update(self, rl, ctx, rows)

    monkeypatch.setattr(gentle.Agent, "update", counted)
    monkeypatch.setattr(bk, "steps_per_second", lambda step, seconds: [step() for _ in range(3)]
                        and 42.0)
    assert gentle.bench("point_robot", seconds=0.1) == 42.0
    assert seen == [((10, 256, 2), (10, 256, 2))] * 3
    assert "point_robot: 42.0 gradient steps/s (meta-batch 10 x 256, nets 3x64" in \
        capsys.readouterr().out


def test_bf16_step_keeps_float32_state(tiny_data):
    """--bf16: the forward passes run in bfloat16; weights and optimiser state stay float32
    and every network still learns."""
    cfg, fam, data, agent = setup(tiny_data, bf16=True)
    rows = torch.arange(cfg.schedule.meta_batch)
    nets = {"tae": agent.encoder, "policy": agent.backbone.policy,
            "critics": agent.backbone.critics}
    before = {k: [p.clone() for p in m.parameters()] for k, m in nets.items()}
    for _ in range(2):  # the actor steps every policy_freq = 2 steps
        info = agent.update(data["train"].sample(rows, cfg.schedule.batch),
                            data["ctx"].sample(rows, cfg.schedule.context), rows)
    assert all(np.isfinite(v) for v in info.values())
    for k, params in before.items():
        now = list(nets[k].parameters())
        assert all(p.dtype == torch.float32 for p in now), k
        assert any(not torch.equal(a, b) for a, b in zip(params, now)), f"{k} did not change"
    with agent.autocast():  # and the matmuls really run in bfloat16
        assert agent.backbone.critics(data["train"].sample(rows, 4)["obs"],
                                      data["train"].sample(rows, 4)["act"],
                                      torch.zeros(len(rows), 4, cfg.nets.latent)
                                      ).dtype == torch.bfloat16


def test_data_hash_names_the_datasets_and_the_dynamics_cache(tiny_data, tmp_path):
    """final.json's data hash and the dynamics cache's name are the sha1 of the normalised
    transitions: another dataset (medium) or one changed reward gives another hash, so a
    cached model never serves other data."""
    data_dir = tmp_path / "data"
    shutil.copytree(tiny_data, data_dir)
    for cached in (data_dir / "point_robot").glob("dynamics_*.pt"):
        cached.unlink()                  # caches other tests left in the shared fixture
    cfg, fam, data, _ = setup(data_dir, context_data="medium")
    sha = lambda d: hashlib.sha1(d.packed.numpy().tobytes()).hexdigest()[:10]  # noqa: E731
    assert bk.fingerprint(data["ctx"].packed) == sha(data["ctx"])
    assert sha(data["ctx"]) != sha(data["train"])           # medium vs expert data
    gentle.get_dynamics(cfg, fam, data["ctx"])
    names = [p.name for p in (data_dir / "point_robot").glob("dynamics_*.pt")]
    assert names and all(n.startswith(f"dynamics_medium_{sha(data['ctx'])}_seed0_tasks10_")
                         for n in names)
    ds = collect.load_dataset("point_robot", "medium", data_dir)
    ds.arrays["rew"][0] += 1.0                               # one reward of task 0 changes
    collect.save_dataset(data_dir, "point_robot", "medium", ds.arrays, ds.meta)
    data2 = gentle.load_data(cfg, fam, torch.device("cpu"))
    assert sha(data2["ctx"]) != sha(data["ctx"])
    gentle.get_dynamics(cfg, fam, data2["ctx"])
    assert len(list((data_dir / "point_robot").glob("dynamics_*.pt"))) == len(names) + 1


# ---------------------------------------------------------------------------------------------
# TD3+BC, the detached z, the contrastive objective, dynamics models, protocols, seeds
# ---------------------------------------------------------------------------------------------
def test_td3bc_target_and_losses_by_hand():
    """y = 5 r + (1 - done) * gamma * min(Q1', Q2')(s', pi'(s')) with gamma 0.9 (point_robot);
    critic loss = sum over the two critics of the mean squared error; actor loss =
    -lambda * mean min(Q1, Q2)(s, pi(s)) + MSE(pi(s), a_data), lambda = 2.5 / mean|Q|."""
    s = gentle.TD3BCSettings(discount=0.9, policy_noise=0.0)  # no smoothing noise: exact
    b = {"obs": torch.tensor([[[1.0], [2.0]]]), "act": torch.tensor([[[0.5], [-0.5]]]),
         "rew": torch.tensor([[1.0, -2.0]]), "next_obs": torch.tensor([[[3.0], [4.0]]]),
         "done": torch.tensor([[0.0, 1.0]])}
    z = torch.zeros(1, 2, 1)
    pi_t = lambda o, z, deterministic: 0.1 * o                              # noqa: E731
    q_t = lambda o, a, z: torch.stack([o[..., 0] + a[..., 0], 2 * o[..., 0]])  # noqa: E731
    q = lambda o, a, z: torch.stack([o[..., 0] * 0 + 1.0, o[..., 0] * 0 + 3.0])  # noqa: E731
    loss, _ = gentle.td3bc_critic_loss(b, z, pi_t, q, q_t, s)
    y1 = 5 * 1.0 + 0.9 * min(3.0 + 0.3, 6.0)                 # s' = 3, a' = 0.3
    y2 = 5 * -2.0                                            # terminal: no bootstrap
    want = np.mean([(1 - y1) ** 2, (1 - y2) ** 2]) + np.mean([(3 - y1) ** 2, (3 - y2) ** 2])
    assert loss.item() == pytest.approx(want, rel=1e-6)
    pi = lambda o, z: torch.full_like(o, 0.25)                              # noqa: E731
    q_a = lambda o, a, z: torch.stack([o[..., 0] + a[..., 0], -o[..., 0]])  # noqa: E731
    q_min = np.array([-1.0, -2.0])                           # min(s + 0.25, -s)
    lam = 2.5 / np.abs(q_min).mean()
    want = -lam * q_min.mean() + np.mean([(0.25 - 0.5) ** 2, (0.25 + 0.5) ** 2])
    assert gentle.td3bc_actor_loss(b, z, pi, q_a, s).item() == pytest.approx(want, rel=1e-6)


def test_rl_gradient_never_reaches_the_encoder(tiny_data):
    """With Eq. (4)'s weight at 0, an update changes the critics and the actor, not the TAE:
    the z given to them is detached."""
    cfg, fam, data, agent = setup(tiny_data, recon_weight=0.0)
    rows = torch.arange(10)
    enc = [p.clone() for p in agent.encoder.parameters()]
    nets = [p.clone() for m in (agent.backbone.critics, agent.backbone.policy)
            for p in m.parameters()]
    agent.update(data["train"].sample(rows, 32), data["ctx"].sample(rows, 32), rows)
    assert all(torch.equal(a, b) for a, b in zip(enc, agent.encoder.parameters()))
    after = [p for m in (agent.backbone.critics, agent.backbone.policy) for p in m.parameters()]
    assert sum(not torch.equal(a, b) for a, b in zip(nets, after)) >= len(nets) // 2


def test_contrastive_objective_by_hand():
    z = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])  # tasks 0, 0, 1
    # same task: d^2(0, 1) = 1 (both orders); other task: d^2 = 4 and 5 (both orders each)
    want = 1.0 + (2 / 4.1 + 2 / 5.1) / 4
    assert gentle.contrastive_loss(z, torch.tensor([0, 0, 1])).item() == pytest.approx(want)


def test_dynamics_models_learn_each_tasks_reward_and_stop_early():
    """Two tasks with opposite rewards r = +-(a_0 + s_0) + noise: each task's ensemble learns
    its own task (row i of `predict` is task i's model) and training stops by early stopping."""
    fam = envs.get_family("point_robot")
    ds = gentle.synthetic_data("point_robot", n_per_task=600)
    a = ds.arrays
    sign = np.where(a["task"] == 1, -1.0, 1.0).astype(np.float32)
    noise = 0.1 * np.random.default_rng(1).normal(size=len(sign)).astype(np.float32)
    a["rew"] = sign * (a["act"][:, 0] + a["obs"][:, 0]) + noise   # a noise floor: MSE 0.01
    m = np.zeros(2, np.float32)
    data = gentle.TaskData(ds, [0, 1], m, m + 1, torch.device("cpu"), True)
    s = gentle.DynamicsSettings(ensemble=3, dyn_patience=3, dyn_max_epochs=300)
    model = gentle.train_dynamics(data, s, 32, fam, torch.Generator().manual_seed(0))
    assert model.epochs < 300 and max(model.holdout_mse) < 0.03
    assert max(model.task_epochs) == model.epochs and min(model.task_epochs) > s.dyn_patience
    obs, act = torch.randn(1, 50, 2).expand(2, -1, -1), torch.rand(1, 50, 2).expand(2, -1, -1)
    r, nxt = model.predict(obs, act)
    truth = act[0, :, 0] + obs[0, :, 0]
    assert nxt is None
    torch.testing.assert_close(r[0], truth, atol=0.3, rtol=0)
    torch.testing.assert_close(r[1], -truth, atol=0.3, rtol=0)


def test_dynamics_compute_only_the_tasks_still_training(monkeypatch):
    """A task that has stopped costs nothing more: each training batch goes through the members
    of the tasks still active only, E x sum of the per-task stopping epochs in all."""
    fam = envs.get_family("point_robot")
    ds = gentle.synthetic_data("point_robot", n_per_task=800)
    a = ds.arrays
    noise = np.random.default_rng(1).normal(size=len(a["task"])).astype(np.float32)
    a["rew"] = a["act"][:, 0] + a["obs"][:, 0] + (0.05 + 0.1 * (a["task"] % 3)) * noise
    m = np.zeros(2, np.float32)
    data = gentle.TaskData(ds, [0, 1, 2, 3], m, m + 1, torch.device("cpu"), True)
    members = []
    forward = collect.BatchedMLP.forward

    def recording(self, x, rows=None):
        if torch.is_grad_enabled():  # a training batch, not the holdout evaluation
            members.append(x.shape[0])
        return forward(self, x, rows)

    monkeypatch.setattr(collect.BatchedMLP, "forward", recording)
    s = gentle.DynamicsSettings(ensemble=3, dyn_patience=3, dyn_max_epochs=300)
    model = gentle.train_dynamics(data, s, 32, fam, torch.Generator().manual_seed(0))
    batches = -(-(800 - 160) // s.dyn_batch)  # training rows per task / batch size, rounded up
    assert len(set(model.task_epochs)) > 1  # the tasks did stop at different epochs
    assert len(members) == batches * model.epochs
    assert sum(members) == batches * s.ensemble * sum(model.task_epochs)


class RecordingProbe:
    """An agent for the protocols: z = 0.5, deterministic actions 0, stochastic ones random;
    records every context it is asked to encode."""

    latent = 5

    def __init__(self):
        self.contexts = []

    def infer_z(self, ctx):
        self.contexts.append(ctx.clone())
        return torch.full((ctx.shape[0], 5), 0.5)

    def act(self, obs, z, deterministic=True):
        return torch.zeros(obs.shape[0], 2) if deterministic else torch.rand(obs.shape[0], 2)


def test_given_context_grows_by_one_episode_of_offline_transitions(tiny_data):
    cfg, fam, data, _ = setup(tiny_data)
    probe, d = RecordingProbe(), data["eval_test"]
    gentle.evaluate(probe, "point_robot", d.task_ids, "given_context", data["norm"], d, 0, "cpu",
                    episodes=3)
    assert [c.shape[1] for c in probe.contexts] == [20, 40, 60]   # L, 2L, 3L transitions
    for k in (1, 2):                                             # the context accumulates
        torch.testing.assert_close(probe.contexts[k][:, :20 * k], probe.contexts[k - 1])
    own = gentle.context_of({k: d.split(d.packed)[k] for k in ("obs", "act", "rew")}, False)
    for t in (0, 9):                                             # rows of the task's own data
        rows = own[t, :d.n[t]]
        assert all((rows == x).all(-1).any() for x in probe.contexts[-1][t])


def test_one_shot_context_comes_only_from_its_online_pool(tiny_data):
    cfg, fam, data, _ = setup(tiny_data)
    probe, d = RecordingProbe(), data["eval_test"]
    gentle.evaluate(probe, "point_robot", d.task_ids, "one_shot", data["norm"], d, 0, "cpu",
                    episodes=3)
    assert [c.shape[1] for c in probe.contexts] == [20, 40, 60]
    acts = probe.contexts[-1][..., 2:4]                           # all 60 of every task
    # the pool holds the z = 0 stochastic (random, non-zero) actions, never the episodes' zeros
    assert (acts.abs().sum(-1) > 0).all()
    assert len({tuple(x.tolist()) for x in probe.contexts[-1][0]}) <= 20  # resampled from 20


def test_seed_changes_results_and_evaluation_leaves_the_training_stream(tiny_data):
    def losses(seed):
        cfg, fam, data, agent = setup(tiny_data, seed=seed)
        bk.set_seed(seed)
        agent = gentle.make_agent(cfg, fam, torch.device("cpu"))
        rows = torch.arange(10)
        return [agent.update(data["train"].sample(rows, 32), data["ctx"].sample(rows, 32),
                             rows)["critic_loss"] for _ in range(3)], agent, cfg, data

    a, agent, cfg, data = losses(0)
    assert losses(0)[0] == a and losses(1)[0] != a
    torch.manual_seed(123)
    state = torch.get_rng_state()
    gentle.evaluate_all(agent, cfg, data, seed=100)
    assert torch.equal(torch.get_rng_state(), state)


def test_fewer_training_tasks_evaluate_train_on_the_trained_tasks_only(tiny_data):
    cfg, fam, data, agent = setup(tiny_data, n_train_tasks=4)
    assert data["train"].task_ids == data["eval_train"].task_ids == fam.train_ids[:4]
    assert data["eval_test"].task_ids == fam.test_ids  # the test tasks stay all ten
    out = gentle.evaluate_all(agent, cfg, data, seed=0)
    assert len(out["one_shot_train_tasks"]) == 4 and len(out["one_shot_test_tasks"]) == 10


@pytest.mark.slow
def test_ml1_scripted_data_and_a_run_report_success(tmp_path):
    """Meta-World ML1 end to end: scripted expert data (one episode per task here), then a
    short GENTLE run whose final.json has success rates beside the returns."""
    cfg = collect.CollectConfig(env="ml1_reach", data_dir=str(tmp_path), kinds="expert",
                                n_trajectories=1)
    collect.build_datasets(cfg)
    ds = collect.load_dataset("ml1_reach", "expert", tmp_path)
    assert len(ds) == 50 * 500 and ds.arrays["truncated"].sum() == 50
    assert not ds.arrays["terminated"].any()
    np.testing.assert_array_equal(ds.arrays["obs"][:, 36:39], 0.0)   # the goal stays hidden
    assert np.mean(ds.meta["dataset_success"]) >= 0.8
    assert np.mean(ds.meta["dataset_return"]) > np.mean(ds.meta["random_return"]) + 1000
    final = gentle.train(gentle.make_config(env="ml1_reach", data_dir=str(tmp_path),
                                            out_dir=str(tmp_path / "runs"), relabel=False,
                                            **{**TINY, "iterations": 2, "eval_every": 2}))
    for k in gentle.SUCCESS:
        assert 0.0 <= final[k] <= 1.0 and len(final["per_task"][k]) == (40 if "train" in k
                                                                          else 10)
    assert all(np.isfinite(final[k]) for k in gentle.HEADLINE)


@pytest.mark.parametrize("native", [True, False])
def test_bf16_warns_only_on_a_cpu_without_native_bfloat16(tiny_data, monkeypatch, capsys, native):
    monkeypatch.setattr(gentle, "cpu_has_bf16", lambda: native)
    setup(tiny_data, bf16=True)
    assert ("warning: --bf16" in capsys.readouterr().err) is not native


def test_provenance_names_the_command_and_the_checked_out_commit():
    import subprocess
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(bk.__file__).parent,
                          capture_output=True, text=True).stdout.strip()
    p = bk.provenance()
    assert p["command"].startswith("python ") and p["commit"] == (head or None)
    assert isinstance(p["dirty"], bool)


@pytest.mark.slow
def test_provenance_names_the_code_each_part_of_a_run_started_with(tiny_data, tmp_path,
                                                                   monkeypatch):
    # HEAD moves on while a run trains, and the part before a resume may have run other code:
    # final.json names the commit each process started with, not HEAD when the run ended
    head = {"commit": "aaa"}
    monkeypatch.setattr(bk, "provenance", lambda: {"command": "python gentle.py",
                                                   "commit": head["commit"], "dirty": False})
    meta_train = gentle.meta_train

    def head_moves_on(*a, **k):
        head["commit"] = "later"  # a commit made while the process trains
        return meta_train(*a, **k)
    monkeypatch.setattr(gentle, "meta_train", head_moves_on)
    cfg = gentle.make_config(data_dir=str(tiny_data), out_dir=str(tmp_path), **TINY)
    with pytest.raises(KeyboardInterrupt):
        kill_at_step(monkeypatch, 30, lambda: gentle.train(cfg))
    head["commit"] = "bbb"
    final = gentle.train(cfg)
    assert final["provenance"]["commit"] == "bbb"
    assert final["provenance"]["parts"] == [
        {"from_iteration": 0, "commit": "aaa", "dirty": False},
        {"from_iteration": 2, "commit": "bbb", "dirty": False}]
    saved = json.loads((tmp_path / "point_robot/gentle/default/seed0/final.json").read_text())
    assert saved["provenance"] == final["provenance"]
