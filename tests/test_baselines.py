"""baselines.py: FOCAL, CORRO and BOReL losses on hand-made inputs, end-to-end runs with GENTLE's
outputs, resume, CLI errors."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import baselines
import bookkeeping as bk
import envs
import gentle
from conftest import outcome, run_main
from test_gentle import kill_at_step

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(iterations=4, steps_per_iter=10, eval_every=2, batch=32, context=32, hidden=32,
            cvae_epochs=2)


def setup(tiny_data, algo, **kw):
    cfg = baselines.resolve(baselines.make_config(algo=algo, data_dir=str(tiny_data),
                                                     **{**TINY, **kw}))
    fam = envs.get_family(cfg.run.env)
    data = gentle.load_data(cfg, fam, torch.device("cpu"))
    agent = baselines.make_agent(cfg, fam, torch.device("cpu"))
    return cfg, fam, data, agent


# ---------------------------------------------------------------------------------------------
# FOCAL
# ---------------------------------------------------------------------------------------------
def test_focal_loss_matches_definition():
    z = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    labels = torch.tensor([0, 0, 1])
    # one same-task pair at D = 0, two cross-task pairs at D = mean((1, 1)^2) = 1
    want = 10 * (math.sqrt(1e-3) / (1 + 1e-3) + 2 * (1 / 1.1) / (2 + 1e-3))
    assert baselines.focal_loss(z, labels).item() == pytest.approx(want, rel=1e-6)


def test_focal_loss_lower_for_clustered_embeddings():
    torch.manual_seed(0)
    centers = torch.rand(5, 4) * 1.6 - 0.8                        # 5 tasks, far apart
    labels = torch.arange(5).repeat(2)                            # two embeddings per task
    clustered = centers[labels] + 0.01 * torch.randn(10, 4)
    mixed = clustered[torch.randperm(10)]                         # same points, labels broken
    assert baselines.focal_loss(clustered, labels) < baselines.focal_loss(mixed, labels)
    # repulsion: pulling two tasks' clusters together raises the loss
    closer = clustered.clone()
    closer[labels == 1] = clustered[labels == 0] + 0.05
    assert baselines.focal_loss(closer, labels) > baselines.focal_loss(clustered, labels)


def test_focal_meta_batch_has_positive_pairs(tiny_data, monkeypatch):
    cfg, fam, data, agent = setup(tiny_data, "focal")
    seen = []
    loss_fn = baselines.focal_loss
    monkeypatch.setattr(baselines, "focal_loss",
                        lambda z, labels, w: seen.append((z, labels)) or loss_fn(z, labels, w))
    rows = torch.randperm(10)                              # the harness: each task once
    ctx = data["ctx"].sample(rows, cfg.schedule.context)
    loss, z, _ = agent.encoder.loss(ctx, rows)
    zs, labels = seen[0]
    assert zs.shape == (20, 5) and (torch.bincount(labels, minlength=10) == 2).all()
    i, j, same = baselines.focal_pairs(labels)
    assert int(same.sum()) == 10 and int((~same).sum()) == 4 * 45
    assert (labels[i[same]] == labels[j[same]]).all()
    assert not torch.allclose(zs[:10], zs[10:])            # the halves are different data
    # the policy's z is the encoding of the whole context batch
    torch.testing.assert_close(z, agent.infer_z(gentle.context_of(ctx, False)))


# ---------------------------------------------------------------------------------------------
# CORRO
# ---------------------------------------------------------------------------------------------
def anchors(n=8, o=3, a=2):
    return {"obs": torch.randn(n, o), "act": torch.rand(n, a) * 2 - 1, "rew": torch.randn(n),
            "next_obs": torch.randn(n, o)}


@pytest.mark.parametrize("use_next_obs", [True, False])
def test_corro_generative_negatives_keep_state_action(use_next_obs):
    torch.manual_seed(0)
    anc = anchors()
    cvae = baselines.CVAE(3, 2, 1 + (3 if use_next_obs else 0), hidden=16, latent=4)
    neg = baselines.corro_negatives(anc, 16, "generative", use_next_obs, cvae)
    assert neg["obs"].shape == (8, 16, 3) and neg["rew"].shape == (8, 16)
    assert torch.equal(neg["obs"], anc["obs"][:, None].expand(-1, 16, -1))
    assert torch.equal(neg["act"], anc["act"][:, None].expand(-1, 16, -1))
    assert (neg["rew"] != anc["rew"][:, None]).all()
    assert (neg["rew"].std(1) > 0).all()                   # u ~ N(0, I): distinct negatives
    same_next = neg["next_obs"] == anc["next_obs"][:, None]
    assert (~same_next).all() if use_next_obs else same_next.all()
    # the generated outcome is the decoder's, for the anchor's own (s, a)
    torch.manual_seed(1)
    neg2 = baselines.corro_negatives(anc, 16, "generative", use_next_obs, cvae)
    torch.manual_seed(1)
    y = cvae.sample(torch.cat([anc["obs"], anc["act"]], -1), 16)
    torch.testing.assert_close(neg2["rew"], y[..., 0])


def test_corro_reward_randomize_negatives():
    torch.manual_seed(0)
    anc = anchors(n=64)
    neg = baselines.corro_negatives(anc, 100, "reward_randomize", True, reward_std=0.5)
    for k in ("obs", "act", "next_obs"):
        assert torch.equal(neg[k], anc[k][:, None].expand(-1, 100, -1))
    noise = neg["rew"] - anc["rew"][:, None]
    assert (noise != 0).all() and 0.47 < noise.std().item() < 0.53


def test_infonce_matches_definition_and_prefers_the_positive():
    torch.manual_seed(0)
    # hand-made: positive = anchor, negatives at cosine 0, 0, -1 -> logits [1, 0, 0, -1] / tau
    q = torch.tensor([[1.0, 0.0, 0.0]])
    neg = torch.tensor([[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]])
    want = -math.log(math.exp(2) / (math.exp(2) + 2 + math.exp(-2)))
    assert baselines.infonce(q, q, neg, 0.5).item() == pytest.approx(want, rel=1e-5)
    unit = lambda x: torch.nn.functional.normalize(x, dim=-1)  # noqa: E731
    q, neg, other = unit(torch.randn(32, 5)), unit(torch.randn(32, 16, 5)), unit(torch.randn(32, 5))
    matched = baselines.infonce(q, unit(q + 0.05 * torch.randn(32, 5)), neg, 0.1)
    assert matched < baselines.infonce(q, other, neg, 0.1)
    assert matched < baselines.infonce(q, neg[:, 0], neg, 0.1)   # the positive is a negative


def test_corro_cvae_fits_on_training_tasks_only_and_is_cached(tiny_data, tmp_path, monkeypatch):
    cfg, fam, data, agent = setup(tiny_data, "corro", n_train_tasks=6)
    seen = []
    fit = baselines.fit_cvae
    monkeypatch.setattr(baselines, "fit_cvae",
                        lambda d, *a: seen.append(d.task_ids) or fit(d, *a))
    enc = agent.encoder
    monkeypatch.setattr(enc, "cvae_path", lambda d: tmp_path / f"cvae{len(d.task_ids)}.pt")
    enc.prepare(data, agent.encoder_opt)
    assert seen == [[0, 1, 2, 3, 4, 5]] and (tmp_path / "cvae6.pt").exists()
    trained = {k: v.clone() for k, v in enc.cvae.state_dict().items()}
    # a fresh agent loads the cached model instead of fitting again
    agent2 = baselines.make_agent(cfg, fam, torch.device("cpu"))
    monkeypatch.setattr(agent2.encoder, "cvae_path",
                        lambda d: tmp_path / f"cvae{len(d.task_ids)}.pt")
    agent2.encoder.prepare(data, agent2.encoder_opt)
    assert len(seen) == 1
    for k, v in agent2.encoder.cvae.state_dict().items():
        torch.testing.assert_close(v, trained[k])
    assert any(k.startswith("cvae.") for k in agent2.state_dict()["encoder"])


@pytest.mark.slow
def test_cvae_fit_lowers_its_loss(sac_data):
    cfg, fam, data, agent = setup(sac_data, "corro", cvae_epochs=10)
    d = data["ctx"]
    torch.manual_seed(0)
    model = baselines.fit_cvae(d, False, cfg.corro, cfg.nets.lr)
    torch.manual_seed(0)
    fresh = baselines.CVAE(2, 2, 1, cfg.corro.cvae_hidden, cfg.corro.cvae_latent)
    b = d.sample(torch.arange(10), 200)
    x, y = torch.cat([b["obs"], b["act"]], -1), b["rew"][..., None]
    with torch.no_grad():
        assert model.loss(x, y, 0.2) < 0.5 * fresh.loss(x, y, 0.2)


# ---------------------------------------------------------------------------------------------
# BOReL
# ---------------------------------------------------------------------------------------------
def test_gauss_kl():
    mu, lv = torch.randn(4, 3), torch.randn(4, 3)
    assert baselines.gauss_kl(mu, lv, mu, lv).abs().max() < 1e-6
    assert (baselines.gauss_kl(mu, lv, mu + 1, lv) > 0).all()
    one, zero = torch.ones(1), torch.zeros(1)
    assert baselines.gauss_kl(one, zero, zero, zero).item() == pytest.approx(0.5)  # N(1,1)||N(0,1)
    # KL(N(0, e^2) || N(0, 1)) = 0.5 (e^2 - 1 - 2)
    assert baselines.gauss_kl(zero, 2 * one, zero, zero).item() == pytest.approx(
        0.5 * (math.exp(2) - 3), rel=1e-6)


def toy_batch(T=2, C=16, use_next_obs=False):
    """Tasks differ in reward (r = +-a0) and, with use_next_obs, in dynamics (s' = s +- a)."""
    sign = torch.tensor([1.0, -1.0]).repeat(T // 2)[:, None]
    obs, act = torch.randn(T, C, 2), torch.rand(T, C, 2) * 2 - 1
    nxt = obs + sign[..., None] * act if use_next_obs else obs + act
    return {"obs": obs, "act": act, "rew": sign * act[..., 0], "next_obs": nxt}


def small_vae(use_next_obs=False):
    return torch.nn.ModuleDict({"enc": baselines.BeliefEncoder(2, 2, 5, 32, use_next_obs),
                                "dec": baselines.BeliefDecoder(2, 2, 5, 32, use_next_obs)})


@pytest.mark.parametrize("use_next_obs", [False, True])
def test_borel_kl_zero_when_posterior_equals_prior(use_next_obs):
    torch.manual_seed(0)
    vae = small_vae(use_next_obs)
    with torch.no_grad():                       # every q_t = N(0, I) = the prior of q_0
        vae.enc.head.weight.zero_()
        vae.enc.head.bias.zero_()
    b = toy_batch(use_next_obs=use_next_obs)
    loss, z, parts = baselines.borel_elbo(vae.enc, vae.dec, b, use_next_obs, 0.05, 0)
    assert parts["kl"].item() == 0 and (z == 0).all()
    assert parts["reward"] > 0 and (parts["state"] > 0) == use_next_obs
    with torch.no_grad():
        vae.enc.head.bias[0] = 1.0              # q_t = N(e_1, I) for all t: only KL_0 is > 0
    parts = baselines.borel_elbo(vae.enc, vae.dec, b, use_next_obs, 0.05, 0)[2]
    assert parts["kl"].item() == pytest.approx(0.5 / 17)   # KL_0 = 0.5, mean over t = 0..16


def test_borel_posteriors_and_elbo_terms():
    torch.manual_seed(0)
    vae = small_vae()
    b = toy_batch(C=16)
    mu, logvar = vae.enc(gentle.context_of(b, False))
    assert mu.shape == logvar.shape == (2, 17, 5)
    torch.testing.assert_close(mu[0, 0], mu[1, 0])          # t = 0: the same prior for all
    # q_t depends on the first t transitions only
    b2 = {k: v.clone() for k, v in b.items()}
    b2["rew"][:, 10:] += 1.0
    mu2 = vae.enc(gentle.context_of(b2, False))[0]
    torch.testing.assert_close(mu2[:, :11], mu[:, :11])
    assert not torch.allclose(mu2[:, 11:], mu[:, 11:])
    # pairwise decoding equals decoding the concatenation
    f, z = torch.randn(2, 1, 16, 80), torch.randn(2, 3, 1, 5)
    cat = torch.cat([f.expand(-1, 3, -1, -1), z.expand(-1, -1, 16, -1)], -1)
    torch.testing.assert_close(baselines.pairwise_mlp(vae.dec.rew, f, z), vae.dec.rew(cat))


@pytest.mark.parametrize("use_next_obs", [False, True])
def test_borel_reconstruction_falls_on_toy(use_next_obs):
    torch.manual_seed(0)
    vae = small_vae(use_next_obs)
    opt = torch.optim.Adam(vae.parameters(), lr=1e-2)
    errs = []
    for _ in range(300):
        loss, z, parts = baselines.borel_elbo(vae.enc, vae.dec, toy_batch(4, 16, use_next_obs),
                                              use_next_obs, 0.05, 8)
        opt.zero_grad()
        loss.backward()
        opt.step()
        errs.append((parts["reward"] + parts["state"]).item())
    assert np.mean(errs[-15:]) < 0.3 * np.mean(errs[:15])
    with torch.no_grad():                                   # the final belief tells tasks apart
        zs = torch.stack([vae.enc(gentle.context_of(toy_batch(4, 16, use_next_obs),
                                                    use_next_obs))[0][:, -1]
                          for _ in range(10)])              # [10, 4, m]
    between = (zs[:, 0::2].mean((0, 1)) - zs[:, 1::2].mean((0, 1))).norm()
    within = zs[:, 0::2].std((0, 1)).norm()
    assert between > 2 * within


# ---------------------------------------------------------------------------------------------
# End to end, resume, CLI
# ---------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["focal", "corro", "borel"])
def test_end_to_end_outputs(tiny_data, tmp_path, monkeypatch, algo):
    def no_dynamics(*a):
        raise AssertionError("a baseline must not train or load dynamics models")
    monkeypatch.setattr(gentle, "get_dynamics", no_dynamics)
    small = {"borel": dict(borel_gru=32)}.get(algo, {})  # the GRU dominates evaluation time
    final = baselines.train(baselines.make_config(algo=algo, data_dir=str(tiny_data),
                                                  out_dir=str(tmp_path), **TINY, **small))
    run = tmp_path / f"point_robot/{algo}/default/seed0"
    for f in ("config.json", "metrics.csv", "final.json", "ckpt.pt", "z_test.npz"):
        assert (run / f).exists(), f
    assert final["algo"] == algo and all(np.isfinite(final[k]) for k in gentle.HEADLINE)
    assert json.loads((run / "final.json").read_text()) == final
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == algo and "relabel" not in cfg and "recon_weight" not in cfg
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 and "context_loss" in rows[0]
    z = np.load(run / "z_test.npz")
    assert z["z"].shape == (10, 400, 5) and list(np.unique(z["task"])) == list(range(10, 20))
    ck = torch.load(run / "ckpt.pt", weights_only=False)
    assert "encoder" in ck["agent"] and "tae" not in ck["agent"]
    assert not baselines.AGENTS[algo].relabels


@pytest.mark.slow
@pytest.mark.parametrize("algo,extra", [("corro", {}), ("corro", {"encoder_pretrain": 20}),
                                        ("borel", {"encoder_pretrain": 20})])
def test_resume_equals_uninterrupted(tiny_data, tmp_path, algo, extra, monkeypatch):
    kw = dict(algo=algo, data_dir=str(tiny_data), **TINY, **extra)
    final = baselines.train(baselines.make_config(out_dir=str(tmp_path / "a"), **kw))
    cfg_b = baselines.make_config(out_dir=str(tmp_path / "b"), **kw)
    with pytest.raises(KeyboardInterrupt):
        kill_at_step(monkeypatch, 30, lambda: baselines.train(cfg_b))
    run_b = tmp_path / f"b/point_robot/{algo}/default/seed0"
    assert torch.load(run_b / "ckpt.pt", weights_only=False)["iteration"] == 2
    assert outcome(baselines.train(cfg_b)) == outcome(final)
    strip_times = lambda p: [r.rsplit(",", 2)[0] for r in p.read_text().splitlines()]  # noqa
    assert strip_times(run_b / "metrics.csv") == strip_times(
        tmp_path / f"a/point_robot/{algo}/default/seed0/metrics.csv")


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["focal", "corro"])
def test_encoder_pretrain_lowers_its_loss_then_freezes(sac_data, algo):
    cfg, fam, data, agent = setup(sac_data, algo, encoder_pretrain=60)
    rows = torch.arange(10)
    torch.manual_seed(1)
    ctx = data["ctx"].sample(rows, cfg.schedule.context)

    def enc_loss(encoder):
        torch.manual_seed(2)  # the same CORRO anchors and negatives before and after
        with torch.no_grad():
            return encoder.objective(ctx, rows)[0].item()

    fresh = baselines.make_agent(cfg, fam, torch.device("cpu")).encoder
    fresh.load_state_dict(agent.encoder.state_dict())
    kw = {"cache": False} if algo == "corro" else {}
    agent.encoder.prepare(data, agent.encoder_opt, **kw)
    if algo == "corro":
        fresh.cvae.load_state_dict(agent.encoder.cvae.state_dict())
    assert enc_loss(agent.encoder) < enc_loss(fresh)
    enc = [p.clone() for p in agent.encoder.parameters()]
    pol = [p.clone() for p in agent.backbone.policy.parameters()]
    for _ in range(2):
        info = agent.update(data["train"].sample(rows, cfg.schedule.batch), ctx, rows)
    assert info["context_loss"] == 0.0
    assert all(torch.equal(a, b) for a, b in zip(enc, agent.encoder.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(pol, agent.backbone.policy.parameters()))
    torch.testing.assert_close(agent.encoder.loss(ctx, rows)[1],
                               agent.infer_z(gentle.context_of(ctx, False)))


@pytest.mark.parametrize("args,msg", [
    (["--algo", "sac"], "--algo 'sac': choose one of focal, corro, borel"),
    ([], "--algo is required: choose one of focal, corro, borel"),
    (["--algo", "corro", "--corro-negatives", "gan"], "--corro-negatives 'gan'"),
    (["--algo", "focal", "--relabel"], "Unrecognized options: --relabel"),
    (["--algo", "focal", "--recon-weight", "1"], "Unrecognized options: --recon-weight"),
    (["--algo", "borel", "--encoder-pretrain", "-5"], "--encoder-pretrain -5: must be >= 0"),
    (["--algo", "corro", "--corro-negs", "0"], "--corro-negs 0: must be positive"),
    (["--algo", "focal", "--lr", "-1"], "--lr -1.0: must be positive"),
    (["--algo", "focal", "--quick", "--iterations", "5"], "--quick sets iterations=30"),
    (["--algo", "corro", "--budget", "cpu", "--iterations", "5"], "--budget cpu sets iterations"),
])
def test_cli_errors(args, msg, tmp_path, capsys):
    code, err = run_main(baselines.main, ["--data-dir", str(tmp_path / "d"), *args], capsys)
    assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


def test_budget_is_shared_with_gentle():
    cfg = baselines.resolve(baselines.make_config(algo="focal", env="ant_dir", budget="cpu"))
    assert cfg.schedule.iterations == bk.budget_iterations("cpu", "ant_dir") == 130


def test_cli_smoke_subprocess():
    """--help names every option of the baselines (and none of GENTLE's own)."""
    p = subprocess.run([sys.executable, str(ROOT / "baselines.py"), "--algo", "focal", "--help"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0
    for name in bk.field_names(baselines.BaselineConfig):
        assert "--" + name.replace("_", "-") in p.stdout, name
    assert "--recon-weight" not in p.stdout and "--ratio" not in p.stdout


def test_negative_gap_measures_how_far_negatives_fall_from_the_anchor(tiny_data):
    cfg, fam, data, agent = setup(tiny_data, "corro")
    d = data["ctx"]

    class Fixed:  # negatives r~ = 0 at every (s, a): the gap is the mean |r|, no spread
        def sample(self, x, k):
            return torch.zeros(*x.shape[:-1], k, 1)

    class Noise:  # r~ ~ N(0, 2^2) independent of (s, a)
        def sample(self, x, k):
            return 2.0 * torch.randn(*x.shape[:-1], k, 1)

    torch.manual_seed(0)
    gap = baselines.negative_gap(Fixed(), d, n=2000)
    valid = torch.arange(d.N)[None] < d.n[:, None]
    assert gap["std_at_sa"] == 0.0
    assert gap["mean_abs_gap"] == pytest.approx(d.rew[valid].abs().mean().item(), rel=0.05)
    assert baselines.negative_gap(Noise(), d, n=2000)["std_at_sa"] == pytest.approx(2.0, rel=0.05)


def test_corro_anchor_positive_and_negatives(tiny_data, monkeypatch):
    """Each anchor is a transition of one task's context batch, its positive another
    transition of the same batch (j != i), its negatives built from the anchor itself."""
    cfg, fam, data, agent = setup(tiny_data, "corro", corro_negatives="reward_randomize")
    enc, rows, d = agent.encoder, torch.arange(10), data["ctx"]
    idx = torch.stack([torch.randperm(int(n))[:cfg.schedule.context] for n in d.n])
    ctx = d.gather(rows, idx)                                # distinct transitions per task
    seen = {}
    nce, negs = baselines.infonce, baselines.corro_negatives
    monkeypatch.setattr(baselines, "infonce",
                        lambda q, key, neg, t: seen.update(q=q, key=key) or nce(q, key, neg, t))
    monkeypatch.setattr(baselines, "corro_negatives",
                        lambda anchor, *a: seen.update(anchor=anchor) or negs(anchor, *a))
    with torch.no_grad():
        enc.objective(ctx, rows)
        emb = enc.embed(gentle.context_of(ctx, False))                   # [T, C, m]
    assert seen["q"].shape[0] == cfg.corro.corro_anchors
    for n in range(cfg.corro.corro_anchors):
        hit = (ctx["rew"] == seen["anchor"]["rew"][n]) & \
            (ctx["obs"] == seen["anchor"]["obs"][n]).all(-1)
        (t, i), = hit.nonzero().tolist()                                 # the anchor's place
        torch.testing.assert_close(seen["q"][n], emb[t, i])
        j = ((emb[t] - seen["key"][n]).abs().max(-1).values < 1e-6).nonzero().flatten().tolist()
        assert j and i not in j                                          # same task, not itself


def test_borel_task_embedding_is_the_last_posterior_mean(tiny_data):
    cfg, fam, data, agent = setup(tiny_data, "borel", borel_gru=32)
    rows = torch.arange(10)
    ctx = data["ctx"].sample(rows, cfg.schedule.context)
    c = gentle.context_of(ctx, False)
    mu, logvar = agent.encoder.enc(c)                                    # [T, C+1, m]
    z = agent.infer_z(c)
    torch.testing.assert_close(z, mu[:, -1].detach())                    # the mean, no sample
    torch.testing.assert_close(agent.infer_z(c), z)                     # deterministic
    torch.testing.assert_close(agent.encoder.loss(ctx, rows)[1].detach(), z)
    assert not torch.allclose(mu[:, -1], mu[:, -2])                      # after all C
