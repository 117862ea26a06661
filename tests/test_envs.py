"""envs.py: task sets, dimensions, rewards, termination, determinism, vectorised stepping, errors.

Reference values come from ../shared/reference/official_gentle_code.md sections 0-1 (read off the
official code at LAMDA-RL/GENTLE@ba064e9).
"""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import envs

ROOT = Path(__file__).resolve().parents[1]
MUJOCO = ["ant_dir", "cheetah_vel", "cheetah_dir", "hopper_params", "walker_params"]


# ------------------------------------------------------------------ task sets equal the official
def test_point_robot_goals_match_official():
    train = [(-.476, -.683), (-.444, -.081), (-.358, .037), (-.476, .952), (.466, -.769),
             (-.227, .257), (-.750, .967), (-.114, .579), (.588, -.277), (-.168, .169)]
    test = [(.520, -.624), (-.424, .340), (-.001, -.643), (-.174, -.602), (.063, .665),
            (-.629, .915), (-.149, .008), (.021, -.968), (.463, .987), (-.674, -.747)]
    fam = envs.get_family("point_robot")
    assert fam.train_ids == list(range(10)) and fam.test_ids == list(range(10, 20))
    goals = np.array([t["goal"] for t in fam.tasks])
    np.testing.assert_allclose(goals[:10], train, atol=5e-4)
    np.testing.assert_allclose(goals[10:], test, atol=5e-4)


@pytest.mark.parametrize("family,key,train,test", [
    ("ant_dir", "direction",
     [1.646, 0.997, 1.748, 2.886, 2.017, 3.257, 1.646, 6.133, 4.604, 0.724],
     [2.427, 3.949, 0.786, 6.180, 2.785, 4.961, 4.990, 2.270, 2.614, 3.671]),
    ("cheetah_vel", "velocity",
     [1.572, 0.952, 1.669, 2.756, 1.926, 3.110, 1.572, 5.857, 4.397, 0.692],
     [2.318, 3.771, 0.750, 5.901, 2.659, 4.737, 4.765, 2.168, 2.497, 3.506]),
])
def test_scalar_tasks_match_official(family, key, train, test):
    fam = envs.get_family(family)
    vals = np.array([fam.tasks[i][key] for i in range(20)])
    np.testing.assert_allclose(vals[fam.train_ids], train, atol=5e-4)
    np.testing.assert_allclose(vals[fam.test_ids], test, atol=5e-4)
    # the official near-duplicate training tasks 0 and 6 are reproduced, not "fixed"
    assert abs(vals[0] - vals[6]) < 1e-3 and vals[0] != vals[6]


def test_cheetah_dir_tasks():
    fam = envs.get_family("cheetah_dir")
    assert [t["direction"] for t in fam.tasks] == [-1.0, 1.0]
    assert fam.train_ids == fam.test_ids == [0, 1]


@pytest.mark.parametrize("family,shape", [("hopper_params", (5, 6, 5)),
                                          ("walker_params", (8, 9, 8))])
def test_rand_params_draws(family, shape):
    fam = envs.get_family(family)
    nbody, nv, ngeom = shape
    sizes = {"body_mass_multiplier": nbody, "body_inertia_multiplier": nbody * 3,
             "dof_damping_multiplier": nv, "geom_friction_multiplier": ngeom * 3}
    assert len(fam.tasks) == 20
    for t in fam.tasks:
        assert {k: len(v) for k, v in t.items()} == sizes
        for k, v in t.items():
            lo, hi = (1.3 ** -3, 1.3 ** 3) if k.startswith("dof") else (1.5 ** -3, 1.5 ** 3)
            assert lo <= min(v) and max(v) <= hi
    # the draw counts equal the gymnasium models' shapes
    env = fam.make(0)
    assert (env.model.nbody, env.model.nv, env.model.ngeom) == shape
    # one seed-1337 stream over all tasks: task 1 continues where task 0 stopped
    flat = np.concatenate([np.log(np.array(fam.tasks[i][k])) / np.log(1.3 if "dof" in k else 1.5)
                           for i in range(2) for k in sizes])
    np.testing.assert_allclose(flat, np.random.RandomState(1337).uniform(-3, 3, flat.size))


def test_hopper_task0_masses_match_official():
    mult = envs.get_family("hopper_params").tasks[0]["body_mass_multiplier"]
    np.testing.assert_allclose(mult, [.560, .436, .583, .906, .647], atol=5e-4)


# ------------------------------------------------------------------------------- dimensions/API
@pytest.mark.parametrize("family,obs_dim,act_dim,steps", [
    ("point_robot", 2, 2, 20), ("ant_dir", 27, 8, 200), ("cheetah_vel", 20, 6, 200),
    ("cheetah_dir", 20, 6, 200), ("hopper_params", 11, 3, 200), ("walker_params", 17, 6, 200),
    ("ml1_reach", 39, 4, 500), ("ml1_push", 39, 4, 500), ("ml1_pick_place", 39, 4, 500)])
def test_dimensions_and_registration(family, obs_dim, act_dim, steps):
    fam = envs.get_family(family)
    assert (fam.obs_dim, fam.act_dim, fam.max_steps) == (obs_dim, act_dim, steps)
    env = gym.make(fam.gym_id, task=1)
    assert env.spec.max_episode_steps == steps
    assert env.observation_space.shape == (obs_dim,)
    assert env.action_space.shape == (act_dim,)
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (obs_dim,) and info["task"] == 1
    out = env.step(np.zeros(act_dim))
    assert len(out) == 5 and out[0].dtype == np.float32 and isinstance(out[1], float)


def test_physics_time_steps():
    assert envs.get_family("ant_dir").make().dt == pytest.approx(0.05)
    assert envs.get_family("cheetah_vel").make().dt == pytest.approx(0.05)
    for fam in ("hopper_params", "walker_params"):  # official XML timestep 0.004 x frame_skip 4
        env = envs.get_family(fam).make()
        assert env.model.opt.timestep == pytest.approx(0.004) and env.dt == pytest.approx(0.016)


def test_cheetah_model_identical_to_stock_xml(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the stock compile writes MUJOCO_LOG.TXT into the cwd
    env = envs.get_family("cheetah_vel").make()
    stock = mujoco.MjModel.from_xml_path(env.fullpath)
    for name in ("body_mass", "body_inertia", "dof_invweight0", "body_invweight0"):
        np.testing.assert_array_equal(getattr(env.model, name), getattr(stock, name))
    assert env.model.body_mass.sum() == pytest.approx(14.0)


# ------------------------------------------------------------------- rewards, hand-computed
def test_point_robot_reward_by_hand():
    env = envs.get_family("point_robot").make(task=0)
    env.reset(seed=0)
    gx, gy = envs.get_family("point_robot").tasks[0]["goal"]
    env._state = np.array([0.0, 0.0])
    obs, r, term, trunc, _ = env.step([1.0, -1.0])  # policy action +-1 -> raw +-0.1
    np.testing.assert_allclose(obs, [0.1, -0.1], atol=1e-7)
    assert r == pytest.approx(-np.hypot(0.1 - gx, -0.1 - gy))
    obs, r, *_ = env.step([5.0, 0.25])  # out-of-box actions are clipped to [-1, 1]
    np.testing.assert_allclose(obs, [0.2, -0.075], atol=1e-7)
    assert r == pytest.approx(-np.hypot(0.2 - gx, -0.075 - gy))
    assert not term and not trunc


def _run(env, seed=0, steps=5, act=0.5):
    env.reset(seed=seed)
    return [env.step(np.full(env.action_space.shape, act)) for _ in range(steps)]


@pytest.mark.parametrize("family", ["cheetah_vel", "cheetah_dir"])
def test_cheetah_reward_by_hand(family):
    env = envs.get_family(family).make(task=1)
    env.reset(seed=3)
    a = np.linspace(-1, 1, 6)
    x0 = env.data.qpos[0]
    _, r, term, _, info = env.step(a)
    v = (env.data.qpos[0] - x0) / 0.05
    forward = -abs(v - env.task_params["velocity"]) if family == "cheetah_vel" else 1.0 * v
    assert r == pytest.approx(forward - 0.05 * np.sum(a ** 2))
    assert not term
    obs = env._get_obs()
    np.testing.assert_allclose(obs[:8], env.data.qpos[1:])
    np.testing.assert_allclose(obs[17:], env.data.body("torso").xpos)


def test_ant_reward_by_hand():
    env = envs.get_family("ant_dir").make(task=2)
    env.reset(seed=1)
    a = np.linspace(-1, 1, 8)
    xy0 = env.data.body("torso").xpos[:2].copy()
    _, r, term, _, _ = env.step(a)
    v = (env.data.body("torso").xpos[:2] - xy0) / 0.05
    th = envs.get_family("ant_dir").tasks[2]["direction"]
    assert r == pytest.approx(v @ [np.cos(th), np.sin(th)] - 0.5 * np.sum(a ** 2) + 1.0)
    assert not term


@pytest.mark.parametrize("family", ["hopper_params", "walker_params"])
def test_rand_params_reward_by_hand(family):
    env = envs.get_family(family).make(task=4)
    env.reset(seed=2)
    a = np.full(env.action_space.shape, 0.3)
    x0 = env.data.qpos[0]
    obs, r, _, _, _ = env.step(a)
    assert r == pytest.approx((env.data.qpos[0] - x0) / 0.016 + 1.0 - 1e-3 * np.sum(a ** 2))
    nq = env.model.nq
    np.testing.assert_allclose(obs[:nq - 1], env.data.qpos[1:], rtol=1e-6)
    np.testing.assert_allclose(obs[nq - 1:], np.clip(env.data.qvel, -10, 10), rtol=1e-6)


# ------------------------------------------------------------------------------ termination
def _set(env, qpos_updates):
    qpos = env.data.qpos.copy()
    for i, v in qpos_updates.items():
        qpos[i] = v
    env.set_state(qpos, env.data.qvel.copy())


@pytest.mark.parametrize("family,updates,done", [
    ("hopper_params", {}, False),
    ("hopper_params", {1: 0.5}, True),        # fell: height <= 0.7
    ("hopper_params", {2: 0.5}, True),        # torso angle beyond 0.2
    ("walker_params", {}, False),
    ("walker_params", {1: 0.5}, True),        # height <= 0.8
    ("walker_params", {2: 1.5}, True),        # angle beyond 1
    ("ant_dir", {}, False),
    ("ant_dir", {2: 1.5}, True),              # torso z above 1.0
    ("cheetah_vel", {1: -5.0}, False),        # the cheetah never terminates
])
def test_termination(family, updates, done):
    env = envs.get_family(family).make(task=0)
    env.reset(seed=0)
    _set(env, updates)
    _, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape))
    assert term is done and trunc is False


@pytest.mark.parametrize("family", ["point_robot", "cheetah_dir", "ml1_reach"])
def test_time_limit_is_truncation(family):
    fam = envs.get_family(family)
    env = gym.make(fam.gym_id, task=0)
    env.reset(seed=0)
    for t in range(fam.max_steps):
        _, _, term, trunc, _ = env.step(np.zeros(fam.act_dim))
        assert not term
        assert trunc == (t == fam.max_steps - 1)


def test_random_hopper_falls():
    env = gym.make("gentle/HopperParams-v0", task=0)
    env.reset(seed=0)
    for t in range(200):
        _, _, term, trunc, _ = env.step(np.ones(3))
        if term:
            break
    assert term and not trunc and t < 199


# ----------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("family", list(envs.FAMILIES))
def test_determinism_under_seed(family):
    fam = envs.get_family(family)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (30, fam.act_dim))

    def roll(seed):
        env = gym.make(fam.gym_id, task=1)
        obs = [env.reset(seed=seed)[0]]
        for a in acts:
            o, r, term, trunc, _ = env.step(a)
            obs.append(np.append(o, r))
            if term or trunc:
                obs.append(env.reset()[0])
        return np.concatenate(obs)

    a, b, c = roll(7), roll(7), roll(8)
    np.testing.assert_array_equal(a, b)
    if family in envs.ML1_FAMILIES:  # Meta-World resets draw nothing once the task is set
        np.testing.assert_array_equal(a, c)
    else:
        assert a.shape != c.shape or not np.array_equal(a, c)


# ------------------------------------------------------------ hopper/walker parameters matter
@pytest.mark.parametrize("family", ["hopper_params", "walker_params"])
def test_params_applied_and_change_dynamics(family):
    fam = envs.get_family(family)
    env = fam.make(task=3)
    for name, _ in envs.RAND_PARAM_FIELDS:
        mult = np.array(fam.tasks[3][f"{name}_multiplier"]).reshape(env._base[name].shape)
        np.testing.assert_allclose(getattr(env.model, name), env._base[name] * mult)
    other = fam.make(task=5)
    a, b = _run(env, steps=15), _run(other, steps=15)
    # same seed and actions: identical starts up to the task (reset noise is task independent)
    assert not np.allclose(a[-1][0], b[-1][0], atol=1e-3)
    # set_task switches the model in place and survives reset
    other.set_task(3)
    c = _run(other, steps=15)
    np.testing.assert_allclose(c[-1][0], a[-1][0])


# ---------------------------------------------------------- vectorised equals single-env stepping
@pytest.mark.parametrize("family,steps", [("point_robot", 45), ("cheetah_vel", 210),
                                          ("hopper_params", 120), ("ml1_push", 505)])
def test_vec_equals_single(family, steps):
    fam = envs.get_family(family)
    ids = [0, 13, 7] if fam.n_tasks == 20 else [0, 1]
    venv = envs.TaskVecEnv(family, ids, seed=11)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, (steps, len(ids), fam.act_dim))
    vobs, _ = venv.reset()
    singles = [gym.make(fam.gym_id, task=t) for t in ids]
    sobs = np.stack([e.reset(seed=11 + k)[0] for k, e in enumerate(singles)])
    np.testing.assert_array_equal(vobs, sobs)
    n_done = 0
    for a in acts:
        vobs, vr, vterm, vtrunc, info = venv.step(a)
        for k, e in enumerate(singles):
            o, r, term, trunc, _ = e.step(a[k])
            np.testing.assert_allclose(info["final_obs"][k], o, rtol=1e-6, atol=1e-6)
            assert vr[k] == pytest.approx(r) and vterm[k] == term and vtrunc[k] == trunc
            if term or trunc:
                n_done += 1
                o, _ = e.reset()
            np.testing.assert_allclose(vobs[k], o, rtol=1e-6, atol=1e-6)
    assert n_done > 0  # the auto-reset path was exercised


def test_vec_default_tasks_cover_train_and_test():
    assert envs.TaskVecEnv("point_robot").task_ids == list(range(20))
    assert envs.TaskVecEnv("cheetah_dir").task_ids == [0, 1]


# ------------------------------------------------------------------------------------ oracle
def test_point_robot_oracle_is_best():
    fam = envs.get_family("point_robot")
    venv = envs.TaskVecEnv("point_robot", seed=0)
    goals = np.array([t["goal"] for t in fam.tasks])

    def episode(policy):
        obs, _ = venv.reset(seed=0)
        ret = np.zeros(venv.num_envs)
        for _ in range(fam.max_steps):
            obs, r, term, trunc, info = venv.step(policy(obs))
            ret += r
        assert trunc.all() and not term.any()
        return ret, info["final_obs"]  # obs is already the next episode's start

    oracle, last = episode(lambda o: envs.point_robot_oracle(o, goals))
    still, _ = episode(lambda o: np.zeros_like(o))
    rng = np.random.default_rng(0)  # one stream: a fresh random action every step
    seen = []
    rnd, _ = episode(lambda o: seen.append(rng.uniform(-1, 1, o.shape)) or seen[-1])
    assert len({a.tobytes() for a in seen}) == fam.max_steps  # not one constant action
    assert np.all(oracle > still) and np.all(oracle > rnd)
    # after 20 steps it sits on the goal (the farthest start is < 2.9 away, 20 * 0.1 * sqrt 2)
    np.testing.assert_allclose(last, goals, atol=1e-6)
    assert -25 < still.mean() < -15 and -6 < oracle.mean() < -3  # standing still: about -20


# ------------------------------------------------------------------------------------ errors
def test_error_messages():
    with pytest.raises(ValueError, match=r"unknown task family 'cheetah'.*point_robot"):
        envs.get_family("cheetah")
    for bad in (20, -1, 1.5, True):
        with pytest.raises(ValueError, match=r"task id .* out of range; allowed ids are 0-19"):
            envs.make_env("cheetah_vel", task=bad)
    with pytest.raises(ValueError, match=r"allowed ids are 0-1"):
        envs.get_family("cheetah_dir").make(task=2)
    env = envs.make_env("hopper_params", task=0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action shape \(6,\) is not the expected \(3,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([0.0, np.nan, 0.0]))
    venv = envs.TaskVecEnv("point_robot", [0, 1], seed=0)
    venv.reset()
    with pytest.raises(ValueError, match=r"\(3, 2\) is not the expected \(2, 2\)"):
        venv.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="out of range"):
        envs.TaskVecEnv("point_robot", [0, 99])


def _cli(capsys, *args):
    """envs.main in-process -> (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        code = envs.main(list(args))
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_errors_exit_2(capsys):
    code, _, err = _cli(capsys, "--env", "nope")
    assert code == 2 and "unknown task family 'nope'" in err and "Traceback" not in err
    code, _, err = _cli(capsys, "--env", "cheetah_dir", "--task", "5")
    assert code == 2 and "task id 5 is out of range" in err


def test_cli_smoke_subprocess():
    p = subprocess.run([sys.executable, str(ROOT / "envs.py"), "--env", "point_robot"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0 and "obs_dim=2" in p.stdout and p.stdout.count("\n") == 21


@pytest.mark.parametrize("script, argv", [("envs.py", ["--env", "point_robot"]),
                                          ("plots.py", ["--commands", "table1"])])
def test_cli_listing_into_a_closed_pipe_ends_quietly(script, argv):
    """As `python envs.py ... | head`, with the reader gone before anything is written."""
    p = subprocess.Popen([sys.executable, str(ROOT / script), *argv], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()
    err = p.stderr.read()
    p.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_cli_json_hopper(capsys):
    code, out, err = _cli(capsys, "--env", "hopper_params", "--json")
    assert code == 0, err
    t = json.loads(out)
    assert (t["env"], t["obs_dim"], t["act_dim"], t["max_steps"]) == ("hopper_params", 11, 3, 200)
    assert [r["id"] for r in t["train"]] == list(range(10))
    assert [r["id"] for r in t["test"]] == list(range(10, 20))
    params = t["test"][0]["params"]
    assert len(params["body_inertia_multiplier"]) == 15
    assert all(isinstance(x, float) for v in params.values() for x in v)
    assert t["train"][0]["params"] == envs.get_family("hopper_params").tasks[0]


def test_cli_table_rows_are_the_split(capsys):
    code, out, _ = _cli(capsys, "--env", "point_robot", "--task", "12")
    rows = out.splitlines()[1:]
    assert code == 0 and len(rows) == 1 and rows[0].split()[:2] == ["12", "test"]
    goal = envs.get_family("point_robot").tasks[12]["goal"]
    assert f"goal=[{goal[0]:.3f}, {goal[1]:.3f}]" in rows[0]


@pytest.mark.parametrize("family", ["point_robot", "hopper_params", "ml1_pick_place"])
def test_vec_state_snapshot_continues_identically(family):
    fam = envs.get_family(family)
    acts = np.random.default_rng(0).uniform(-1, 1, (60, 3, fam.act_dim))
    a = envs.TaskVecEnv(family, [0, 4, 9], seed=5)
    a.reset()
    for x in acts[:25]:
        a.step(x)
    snap = a.get_state()
    rest_a = [a.step(x)[:4] for x in acts[25:]]
    b = envs.TaskVecEnv(family, [0, 4, 9], seed=123)  # different seed: all of it is restored
    b.reset()
    b.set_state(snap)
    rest_b = [b.step(x)[:4] for x in acts[25:]]
    for u, v in zip(rest_a, rest_b):
        for p, q in zip(u, v):
            np.testing.assert_array_equal(p, q)


# ------------------------------------------------------------------------- Meta-World ML1
ML1 = list(envs.ML1_FAMILIES)


def test_ml1_goals_are_reproducible_distinct_and_split_40_10():
    # a fresh process draws the same 50 goals (ML1's seed-1337 draw, not this process' state)
    code = f"import envs, json; print(json.dumps([envs.get_family(f).tasks for f in {ML1}]))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.splitlines()[-1]
    assert json.loads(out) == [envs.get_family(f).tasks for f in ML1]
    for f in ML1:
        fam = envs.get_family(f)
        assert fam.n_tasks == 50 and fam.train_ids == list(range(40))
        assert fam.test_ids == list(range(40, 50))
        vecs = np.array([t["rand_vec"] for t in fam.tasks])
        assert len(np.unique(vecs, axis=0)) == 50
        goals = envs.ml1_goals(f, range(50))
        # no test goal repeats a training goal
        dist = np.linalg.norm(goals[40:, None] - goals[None, :40], axis=-1)
        assert dist.min() > 1e-3, f
    assert envs.task_codes("ml1_push").shape == (50, 6)


@pytest.mark.parametrize("family", ML1)
def test_ml1_goal_is_hidden_and_success_reported(family):
    venv = envs.TaskVecEnv(family, [3, 44], seed=0)
    obs, _ = venv.reset()
    np.testing.assert_array_equal(obs[:, 36:39], 0.0)
    obs, r, term, trunc, info = venv.step(np.zeros((2, 4)))
    np.testing.assert_array_equal(obs[:, 36:39], 0.0)
    assert info["success"].shape == (2,) and set(info["success"]) <= {0.0, 1.0}
    assert not term.any() and not trunc.any()
    # the goal the observation hides is each task's own
    assert not np.allclose(*envs.ml1_goals(family, [3, 44]))


@pytest.mark.parametrize("family", ML1)
def test_ml1_scripted_experts_succeed_without_noise(family):
    import collect
    tasks = [0, 7, 19, 33, 41, 48]
    res = collect.rollout(family, tasks, collect.scripted_policy(family, tasks, 0.0, 0), 1, 0)
    assert res.success.shape == (6, 1) and res.success.mean() >= 5 / 6, res.success.ravel()
    rand = collect.rollout(family, tasks, collect.random_policy(4, 0), 1, 0)
    assert res.returns.mean() > rand.returns.mean() + 1000
