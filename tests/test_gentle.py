"""gentle.py: relabeling counts and actions, TAE, protocols, outputs and resume, CLI errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import envs
import gentle

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(iterations=4, steps_per_iter=10, eval_every=2, relabel_size=128, batch=32,
            context=32, dyn_max_epochs=3, hidden=32)


def setup(tiny_data, **kw):
    cfg = gentle.resolve(gentle.Config(data_dir=str(tiny_data), **{**TINY, **kw}))
    fam = envs.get_family(cfg.env)
    data = gentle.load_data(cfg, fam, torch.device("cpu"))
    agent = gentle.GENTLE(cfg, fam, torch.device("cpu"))
    return cfg, fam, data, agent


class MeanModel:
    """A stand-in dynamics model: r = sum(a), s' = s."""
    use_next_obs = False

    def predict(self, obs, act):
        return act.sum(-1), None


@pytest.mark.parametrize("ratio,n1,n2", [("1:3", 32, 96), ("1:0", 128, 0), ("1:1", 64, 64),
                                         ("1:15", 8, 120), ("0:1", 0, 128)])
def test_relabel_ratio_is_exact(tiny_data, ratio, n1, n2):
    cfg, fam, data, agent = setup(tiny_data, ratio=ratio)
    torch.manual_seed(0)
    out = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, cfg)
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
    with torch.no_grad():  # make the Gaussian's std vanish: samples == tanh(mu)
        agent.policy.trunk[-1].bias[fam.act_dim:] = -100.0
    seen = []
    encode = agent.tae.encode
    agent.tae.encode = lambda ctx: seen.append(encode(ctx)) or seen[-1]  # record z_i
    out = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, cfg)
    z = seen[0]
    assert z.shape == (10, 5) and not torch.allclose(z[0], z[1])  # one z per task
    want = agent.policy(out["obs"], z[:, None].expand(-1, 128, -1), deterministic=True)
    torch.testing.assert_close(out["act"], want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["rew"], want.sum(-1))  # labels come from the model
    # a changed policy changes the relabeled actions (no stale copy)
    with torch.no_grad():
        agent.policy.trunk[-1].bias[:fam.act_dim] += 1.0
    out2 = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, cfg)
    assert not torch.allclose(out2["act"], out["act"])
    # 'mean' (official code) relabels with tanh(mu) exactly; 'sample' (paper) draws from pi
    with torch.no_grad():
        agent.policy.trunk[-1].bias[fam.act_dim:] = 0.0               # std 1 again
    cfg_m = gentle.resolve(gentle.Config(data_dir=str(tiny_data), relabel_action="mean", **TINY))
    for c, is_mean in ((cfg_m, True), (cfg, False)):
        o = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, c)
        mu = agent.policy(o["obs"], seen[-1][:, None].expand(-1, 128, -1), deterministic=True)
        assert torch.allclose(o["act"], mu, atol=1e-6) == is_mean
    # 'official' (official code): the target policy's tanh(mu), conditioned on the z of the task
    # the probing state comes from (not the target task's)
    cfg_o = gentle.resolve(gentle.Config(data_dir=str(tiny_data), relabel_action="official",
                                         **TINY))
    with torch.no_grad():
        agent.policy_t.trunk[-1].bias[:fam.act_dim] -= 0.5   # target != current policy
    o = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, cfg_o, agent.policy_t)
    z_o = seen[-1]
    assert (o["src"] != torch.arange(10)[:, None]).any()
    torch.testing.assert_close(o["act"], agent.policy_t(o["obs"], z_o[o["src"]],
                                                        deterministic=True))
    assert not torch.allclose(o["act"], agent.policy(o["obs"], z_o[:, None].expand(-1, 128, -1),
                                                     deterministic=True), atol=1e-3)
    # --no-policy-relabel keeps the dataset's own actions
    cfg2 = gentle.resolve(gentle.Config(data_dir=str(tiny_data), policy_relabel=False, **TINY))
    out3 = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, cfg2)
    acts = data["ctx"].act
    for i, k in ((0, 0), (3, 100)):
        j = int(out3["src"][i, k])
        assert (acts[j] == out3["act"][i, k]).all(-1).any()


def test_context_batch_mix(tiny_data):
    cfg, fam, data, agent = setup(tiny_data)
    rel = gentle.relabel(data["ctx"], MeanModel(), agent.tae, agent.policy, cfg)
    b = gentle.sample_context(data["ctx"], rel, torch.arange(10), cfg)
    assert b["obs"].shape == (10, 32, 2)
    n_real = 32 - int(32 * 0.95)
    np.testing.assert_allclose(b["rew"][:, n_real:], b["act"][:, n_real:].sum(-1), rtol=1e-6)


class ZeroPriorProbe:
    """Records the z the protocols hand to the policy."""

    def __init__(self, latent=5):
        self.cfg = type("C", (), {"latent": latent})()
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
    r = gentle.evaluate(probe, "point_robot", d.task_ids, "one_shot", data["norm"], d, 0, "cpu",
                        episodes=2)
    assert r.shape == (10,)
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


def test_end_to_end_outputs_and_resume(tiny_data, tmp_path):
    kw = dict(data_dir=str(tiny_data), out_dir=str(tmp_path / "a"), **TINY)
    final = gentle.train(gentle.Config(**kw))
    run = tmp_path / "a/point_robot/gentle/default/seed0"
    for f in ("config.json", "metrics.csv", "final.json", "ckpt.pt", "z_test.npz"):
        assert (run / f).exists(), f
    assert set(gentle.HEADLINE) <= set(final) and all(np.isfinite(final[k])
                                                      for k in gentle.HEADLINE)
    assert json.loads((run / "config.json").read_text())["ratio"] == "1:3"
    # final.json names the datasets: the context fingerprint is the dynamics cache's
    assert list((tiny_data / "point_robot").glob(f"dynamics_expert_{final['data']['context']}_*"))
    assert final["data"]["train"] == final["data"]["context"]  # both the expert data here
    # a checkpoint of another configuration is refused, naming what differs
    with pytest.raises(ValueError, match=r"\(lr differ\)"):
        gentle.train(gentle.Config(**{**kw, "lr": 1e-3}))
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2  # header + evaluations at iterations 2 and 4
    z = np.load(run / "z_test.npz")
    assert z["z"].shape == (10, 400, 5) and list(np.unique(z["task"])) == list(range(10, 20))
    # a killed run resumed from its checkpoint ends with the same result
    kw_b = {**kw, "out_dir": str(tmp_path / "b")}
    with pytest.raises(KeyboardInterrupt):
        gentle.train(gentle.Config(**kw_b), _interrupt_at=30)
    assert torch.load(tmp_path / "b/point_robot/gentle/default/seed0/ckpt.pt",
                      weights_only=False)["iteration"] == 2
    # a checkpoint written before a config field existed resumes with that field's default
    ck_path = tmp_path / "b/point_robot/gentle/default/seed0/ckpt.pt"
    ck = torch.load(ck_path, weights_only=False)
    del ck["config"]["bf16"]
    torch.save(ck, ck_path)
    final_b = gentle.train(gentle.Config(**kw_b))
    assert final_b == final
    rows_b = (tmp_path / "b/point_robot/gentle/default/seed0/metrics.csv").read_text()
    strip_times = lambda lines: [r.rsplit(",", 2)[0] for r in lines]  # noqa: E731
    assert strip_times(rows_b.strip().splitlines()[1:]) == strip_times(rows[1:])


@pytest.mark.parametrize("args,msg", [
    (["--ratio", "1:-3"], "--ratio '1:-3'"), (["--ratio", "a:b"], "--ratio 'a:b'"),
    (["--ratio", "0:0"], "cannot both be 0"), (["--ratio", "1"], "--ratio '1'"),
    (["--env", "cheetah"], "unknown task family 'cheetah'"),
    (["--n-train-tasks", "3"], "allows 4-10"), (["--objective", "mse"], "--objective 'mse'"),
    (["--context-data", "random"], "--context-data 'random'"),
    (["--relabel-action", "max"], "--relabel-action 'max': choose one of sample, mean, official"),
])
def test_cli_errors(args, msg):
    p = subprocess.run([sys.executable, str(ROOT / "gentle.py"), *args], capture_output=True,
                       text=True, cwd=ROOT)
    assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_bench_reports_a_rate(capsys):
    rate = gentle.bench("point_robot", seconds=0.3)
    out = capsys.readouterr().out
    assert rate > 0 and f"point_robot: {rate:.1f} gradient steps/s (meta-batch 10 x 256" in out


def test_bf16_step_keeps_float32_state(tiny_data):
    """--bf16: the forward passes run in bfloat16; weights and optimiser state stay float32
    and every network still learns."""
    cfg, fam, data, agent = setup(tiny_data, bf16=True)
    rows = torch.arange(cfg.meta_batch)
    before = {k: [p.clone() for p in m.parameters()] for k, m in
              (("tae", agent.tae), ("policy", agent.policy), ("critics", agent.critics))}
    for _ in range(2):  # the actor steps every policy_freq = 2 steps
        info = agent.update(data["train"].sample(rows, cfg.batch),
                            data["ctx"].sample(rows, cfg.context), rows)
    assert all(np.isfinite(v) for v in info.values())
    for k, params in before.items():
        now = list(getattr(agent, k).parameters())
        assert all(p.dtype == torch.float32 for p in now), k
        assert any(not torch.equal(a, b) for a, b in zip(params, now)), f"{k} did not change"
    with agent.autocast():  # and the matmuls really run in bfloat16
        assert agent.critics(data["train"].sample(rows, 4)["obs"],
                             data["train"].sample(rows, 4)["act"],
                             torch.zeros(len(rows), 4, cfg.latent)).dtype == torch.bfloat16
