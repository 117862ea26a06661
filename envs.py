"""Task families of GENTLE (Zhou et al., AAAI 2024), Section 5.1 "Baselines and Benchmarks".

Paper: "Generalizable Task Representation Learning for Offline Meta-Reinforcement Learning with
Data Limitations". The paper's main text only names the families; everything below (task draws,
rewards, termination, time limits) follows the official code, LAMDA-RL/GENTLE @ ba064e9:

    family         official module                                  tasks            varies
    point_robot    rlkit/envs/point_robot.py                        20 goals in [-1,1]^2   reward
    ant_dir        rlkit/envs/ant_dir.py                            20 angles in [0,2pi)   reward
    cheetah_vel    rlkit/envs/half_cheetah_vel.py                   20 speeds in [0,6]     reward
    cheetah_dir    rlkit/envs/half_cheetah_dir.py                   2 directions {-1,+1}   reward
    hopper_params  rand_param_envs/hopper_rand_params.py            20 physics draws       dynamics
    walker_params  rand_param_envs/walker2d_rand_params.py          20 physics draws       dynamics

Beyond the paper, Meta-World ML1 (metaworld 3.1.1, imported only when used), where later offline
meta-RL work compares against GENTLE (IDAQ, CSRO, CTMRL):

    ml1_reach, ml1_push, ml1_pick_place   metaworld.ML1(<skill>-v3, seed=1337)   50 goals   reward

Conventions shared by every family (and relied on by collect.py / gentle.py / baselines.py):
  * Task parameters are drawn exactly as the official code draws them: one legacy NumPy stream
    seeded with 1337, in the official order, so task ids mean the same thing as in the paper.
    Train tasks are ids 0-9, test tasks ids 10-19 (cheetah_dir: train = test = {0, 1}; ML1: the
    benchmark's 50 training goals, ids 0-39 train and 40-49 test, IDAQ's protocol).
  * The policy always acts in [-1, 1]^act_dim; each env maps that box onto its own bounds
    (the official `NormalizedBoxEnv`), so only point_robot (+-0.1) rescales.
  * gymnasium API: reset(seed=) -> (obs, info); step -> (obs, r, terminated, truncated, info).
    A fall is a termination, the time limit is a truncation. Observations are float32 and raw
    (not normalised: the offline pipeline normalises with dataset statistics, as officially).
  * MuJoCo families are gymnasium's v5 envs with the official observation, reward, termination
    and (hopper/walker) time step put back. Deliberate differences: docs/paper_code.md.

Run `python envs.py --env NAME [--json] [--task ID]` to print a family's task table.
"""

from __future__ import annotations

import argparse
import functools
import json
import pickle
import re
import sys
from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from gymnasium.utils import seeding

TASK_SEED = 1337  # official: np.random.seed(1337) inside every env's sample_tasks / __init__


# ---------------------------------------------------------------------------------------------
# Task parameters (official seed-1337 draw order)
# ---------------------------------------------------------------------------------------------
def point_robot_tasks(n: int = 20) -> list[dict]:
    """20 goals; for each goal x is drawn before y, both U(-1, 1)."""
    rng = np.random.RandomState(TASK_SEED)
    return [{"goal": [float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-1.0, 1.0))]}
            for _ in range(n)]


def ant_dir_tasks(n: int = 20) -> list[dict]:
    """Running direction theta ~ U(0, 2 pi), one vector draw (forward_backward=False)."""
    theta = np.random.RandomState(TASK_SEED).uniform(0.0, 2.0 * np.pi, size=n)
    return [{"direction": float(t)} for t in theta]


def cheetah_vel_tasks(n: int = 20) -> list[dict]:
    """Target velocity ~ U(0, 6) (the code's 6.0, not the docstring's [0, 2])."""
    vel = np.random.RandomState(TASK_SEED).uniform(0.0, 6.0, size=n)
    return [{"velocity": float(v)} for v in vel]


def cheetah_dir_tasks(n: int = 2) -> list[dict]:
    """Fixed: task 0 runs backward, task 1 forward."""
    return [{"direction": -1.0}, {"direction": 1.0}][:n]


# (MuJoCo model field, log base) in the official draw order; log_scale_limit = 3.0.
RAND_PARAM_FIELDS = [("body_mass", 1.5), ("body_inertia", 1.5), ("dof_damping", 1.3),
                     ("geom_friction", 1.5)]


def rand_params_tasks(nbody: int, nv: int, ngeom: int, n: int = 20) -> list[dict]:
    """rand_param_envs/base.py `sample_tasks`: per task, one independent multiplier
    base**U(-3, 3) per array element, arrays drawn mass -> inertia -> damping -> friction."""
    sizes = {"body_mass": nbody, "body_inertia": nbody * 3, "dof_damping": nv,
             "geom_friction": ngeom * 3}  # official model shapes, flattened row-major
    rng = np.random.RandomState(TASK_SEED)
    return [{f"{name}_multiplier": (base ** rng.uniform(-3.0, 3.0, size=sizes[name])).tolist()
             for name, base in RAND_PARAM_FIELDS} for _ in range(n)]


TASK_CODES = ("params", "onehot")


def task_codes(family: str, kind: str = "params") -> np.ndarray:
    """What a task-conditioned SAC expert sees of each task, [n_tasks, d] float32 in [-1, 1]:
    `params` the task's parameters (point_robot's goal, ant_dir's angle as (cos, sin),
    cheetah_vel's speed rescaled from [0, 6], cheetah_dir's direction, hopper / walker's
    log-multipliers over the log range, ML1's rand_vec over its reset box), `onehot` the id."""
    fam = get_family(family)
    if kind == "onehot":
        return np.eye(fam.n_tasks, dtype=np.float32)
    if kind != "params":
        raise ValueError(f"task code {kind!r}: choose one of {', '.join(TASK_CODES)}")
    codes = []
    for t in fam.tasks:
        if "rand_vec" in t:  # the skill's reset box -> [-1, 1] (fixed coordinates -> 0)
            low, high = _ml1_reset_box(family)
            span = np.where(high > low, high - low, 1.0)
            c = np.where(high > low, 2.0 * (np.asarray(t["rand_vec"]) - low) / span - 1.0, 0.0)
        elif "goal" in t:
            c = t["goal"]
        elif family == "ant_dir":
            c = [np.cos(t["direction"]), np.sin(t["direction"])]
        elif "velocity" in t:
            c = [t["velocity"] / 3.0 - 1.0]
        elif "direction" in t:
            c = [t["direction"]]
        else:  # base ** U(-3, 3) multipliers -> U(-1, 1)
            c = np.concatenate([np.log(t[f"{name}_multiplier"]) / (3.0 * np.log(base))
                                for name, base in RAND_PARAM_FIELDS])
        codes.append(np.asarray(c, np.float32))
    return np.stack(codes)


# ---------------------------------------------------------------------------------------------
# Shared env plumbing
# ---------------------------------------------------------------------------------------------
def check_action(action, act_dim: int, family: str) -> np.ndarray:
    """Validate a policy-space action: shape (act_dim,) and finite; clip it to [-1, 1]."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (act_dim,):
        raise ValueError(f"{family}: action shape {a.shape} is not the expected ({act_dim},); "
                         f"actions live in [-1, 1]^{act_dim}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{family}: action {a.tolist()} has non-finite entries")
    return np.clip(a, -1.0, 1.0)


def _policy_box(dim: int) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(dim,), dtype=np.float32)


def _obs_box(dim: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)


class _TaskEnvMixin:
    """Task bookkeeping common to all families: `task`, `task_params`, `set_task`."""

    family: str

    def _init_task(self, task: int):
        self.task = -1
        self.set_task(task)

    def set_task(self, task: int):
        fam = get_family(self.family)
        self.task = fam.check_task(task)
        self.task_params = fam.tasks[self.task]
        self._apply_task(self.task_params)

    def _apply_task(self, params: dict):  # overridden where the task changes the model
        pass


# ---------------------------------------------------------------------------------------------
# Point robot (rlkit/envs/point_robot.py): 2-D navigation, pure numpy
# ---------------------------------------------------------------------------------------------
class PointRobotEnv(_TaskEnvMixin, gym.Env):
    """s' = s + 0.1 * a (policy action a in [-1,1]^2, no state clipping); r = -||s' - goal||.
    The start position is U(-1, 1)^2, drawn fresh at every reset (not the goal)."""

    family = "point_robot"
    metadata = {"render_modes": []}
    ACTION_HIGH = 0.1  # raw action box of the official env

    def __init__(self, task: int = 0, render_mode=None):
        self.observation_space = _obs_box(2)
        self.action_space = _policy_box(2)
        self._state = np.zeros(2)
        self._init_task(task)

    def _apply_task(self, params):
        self.goal = np.asarray(params["goal"], dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._state = self.np_random.uniform(-1.0, 1.0, size=2)
        return self._state.astype(np.float32), {"task": self.task}

    def step(self, action):
        a = check_action(action, 2, self.family)
        self._state = self._state + self.ACTION_HIGH * a
        reward = -float(np.linalg.norm(self._state - self.goal))
        return self._state.astype(np.float32), reward, False, False, {"task": self.task}


def point_robot_oracle(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Scripted best policy: move straight to the goal at full speed, without overshooting.
    Under the per-coordinate box the closest reachable point to the goal is the per-coordinate
    clip, so this greedy step is optimal for the summed-distance return. Works on [..., 2]."""
    return np.clip((np.asarray(goal) - np.asarray(obs)) / PointRobotEnv.ACTION_HIGH, -1.0, 1.0)


# ---------------------------------------------------------------------------------------------
# MuJoCo families (gymnasium v5 envs with the official obs / reward / termination)
# ---------------------------------------------------------------------------------------------
class _MujocoTaskMixin(_TaskEnvMixin):
    """Policy box [-1,1]^nu (all MuJoCo ctrlranges here are +-1, so no rescaling), float32 obs."""

    obs_dim: int

    def _setup(self, task: int, timestep: float | None = None):
        if timestep is not None:  # hopper/walker: the official XML's 0.004 (dt = 0.016)
            self.model.opt.timestep = timestep
            self.metadata = {**self.metadata, "render_fps": int(np.round(1.0 / self.dt))}
        self.observation_space = _obs_box(self.obs_dim)
        self.action_space = _policy_box(self.model.nu)
        self._init_task(task)

    def _sim(self, action) -> np.ndarray:
        a = check_action(action, self.model.nu, self.family)
        self.do_simulation(a, self.frame_skip)
        return a

    def step(self, action):
        obs, reward, terminated, info = self._step(action)
        info["task"] = self.task
        return obs.astype(np.float32), float(reward), bool(terminated), False, info

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return obs.astype(np.float32), {"task": self.task}


class AntDirEnv(_MujocoTaskMixin, AntEnv):
    """r = v_xy . (cos th, sin th) - 0.5 |a|^2 + 1 (contact cost: 0, as under MuJoCo 2.0).
    Terminates when the state is not finite or torso z leaves [0.2, 1]. Obs: qpos[2:], qvel."""

    family, obs_dim = "ant_dir", 27

    def __init__(self, task: int = 0, render_mode=None):
        AntEnv.__init__(self, render_mode=render_mode, include_cfrc_ext_in_observation=False)
        self._setup(task)

    def _apply_task(self, params):
        th = params["direction"]
        self.goal_direction = np.array([np.cos(th), np.sin(th)])

    def _get_obs(self):
        return np.concatenate([self.data.qpos[2:], self.data.qvel])

    def _step(self, action):
        xy0 = self.data.body("torso").xpos[:2].copy()  # mujoco-py get_body_com = body xpos
        a = self._sim(action)
        v_xy = (self.data.body("torso").xpos[:2] - xy0) / self.dt
        forward = float(v_xy @ self.goal_direction)
        ctrl = 0.5 * float(np.square(a).sum())
        reward = forward - ctrl + 1.0
        state = self.state_vector()
        terminated = not (np.isfinite(state).all() and 0.2 <= state[2] <= 1.0)
        return self._get_obs(), reward, terminated, {"reward_forward": forward,
                                                     "reward_ctrl": -ctrl}


class _CheetahEnv(_MujocoTaskMixin, HalfCheetahEnv):
    """Half-cheetah with the official 20-D obs: qpos[1:], qvel, torso position (x, y, z).
    No termination. v_x = delta qpos[0] / dt with dt = 0.05."""

    obs_dim = 20

    def __init__(self, task: int = 0, render_mode=None):
        HalfCheetahEnv.__init__(self, render_mode=render_mode)
        self._setup(task)

    def _get_obs(self):
        return np.concatenate([self.data.qpos[1:], self.data.qvel, self.data.body("torso").xpos])

    def _initialize_simulation(self):
        # gymnasium's half_cheetah.xml uses the compiler attribute settotalmass="14", which
        # MuJoCo >= 3.4 flags as deprecated (printing a warning and writing MUJOCO_LOG.TXT into
        # the working directory at every construction). Compile without it and rescale with
        # mj_setTotalmass + mj_setConst instead: the model is bit-identical (tests check this).
        xml = re.sub(r'\s*settotalmass="[^"]*"', "", open(self.fullpath).read())
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_setTotalmass(model, 14.0)
        mujoco.mj_setConst(model, data)
        return model, data

    def _step(self, action):
        x0 = float(self.data.qpos[0])
        a = self._sim(action)
        v_x = (float(self.data.qpos[0]) - x0) / self.dt
        ctrl = 0.05 * float(np.square(a).sum())
        forward = self._forward_reward(v_x)
        return self._get_obs(), forward - ctrl, False, {"x_velocity": v_x,
                                                        "reward_forward": forward,
                                                        "reward_ctrl": -ctrl}


class CheetahVelEnv(_CheetahEnv):
    """r = -|v_x - v_goal| - 0.05 |a|^2."""

    family = "cheetah_vel"

    def _forward_reward(self, v_x):
        return -abs(v_x - self.task_params["velocity"])


class CheetahDirEnv(_CheetahEnv):
    """r = dir * v_x - 0.05 |a|^2."""

    family = "cheetah_dir"

    def _forward_reward(self, v_x):
        return self.task_params["direction"] * v_x


class _RandParamsMixin(_MujocoTaskMixin):
    """Hopper/walker with per-element physics multipliers applied to the live MuJoCo model.
    r = (x' - x)/dt + 1 - 1e-3 |a|^2 (the alive bonus is paid on every step, falls included).
    Obs: qpos[1:], clip(qvel, -10, 10). Time step 0.004 x frame_skip 4 = dt 0.016 (official)."""

    def _setup_params(self, task):
        self._base = {name: getattr(self.model, name).copy() for name, _ in RAND_PARAM_FIELDS}
        self._setup(task, timestep=0.004)

    def _apply_task(self, params):
        for name, base in self._base.items():
            mult = np.asarray(params[f"{name}_multiplier"]).reshape(base.shape)
            getattr(self.model, name)[:] = base * mult

    def _get_obs(self):
        return np.concatenate([self.data.qpos[1:], np.clip(self.data.qvel, -10.0, 10.0)])

    def _step(self, action):
        x0 = float(self.data.qpos[0])
        a = self._sim(action)
        forward = (float(self.data.qpos[0]) - x0) / self.dt
        ctrl = 1e-3 * float(np.square(a).sum())
        reward = forward + 1.0 - ctrl
        return self._get_obs(), reward, not self._alive(), {"reward_forward": forward,
                                                            "reward_ctrl": -ctrl}


class HopperParamsEnv(_RandParamsMixin, HopperEnv):
    """Alive while the state is finite, |state[2:]| < 100, height > 0.7 and |angle| < 0.2."""

    family, obs_dim = "hopper_params", 11

    def __init__(self, task: int = 0, render_mode=None):
        HopperEnv.__init__(self, render_mode=render_mode)
        self._setup_params(task)

    def _alive(self):
        s = self.state_vector()
        height, angle = s[1], s[2]
        return bool(np.isfinite(s).all() and (np.abs(s[2:]) < 100).all()
                    and height > 0.7 and abs(angle) < 0.2)


class WalkerParamsEnv(_RandParamsMixin, Walker2dEnv):
    """Alive while 0.8 < height < 2 and -1 < angle < 1. Uses gymnasium's legacy walker2d.xml
    (feet friction 0.9 / 1.9, as gym's original model that rand_param_envs copied)."""

    family, obs_dim = "walker_params", 17

    def __init__(self, task: int = 0, render_mode=None):
        Walker2dEnv.__init__(self, xml_file="walker2d.xml", render_mode=render_mode)
        self._setup_params(task)

    def _alive(self):
        height, angle = self.data.qpos[1:3]
        return bool(0.8 < height < 2.0 and -1.0 < angle < 1.0)


# ---------------------------------------------------------------------------------------------
# Meta-World ML1 (metaworld 3.1.1, imported lazily): one manipulation skill, the goal varies
# ---------------------------------------------------------------------------------------------
ML1_SKILLS = {"ml1_reach": "reach-v3", "ml1_push": "push-v3", "ml1_pick_place": "pick-place-v3"}
ML1_INSTALL = "pip install metaworld==3.1.1 (with mujoco==3.3.0, as in requirements.txt)"


def metaworld():
    """The metaworld module, imported on first use (the other families never import it)."""
    try:
        import metaworld
        import metaworld.policies  # noqa: F401 (the scripted experts, collect.py)
    except ImportError:
        raise ImportError(f"the ML1 families need Meta-World: {ML1_INSTALL}") from None
    return metaworld


@functools.cache
def _ml1(family: str):
    """The benchmark object `metaworld.ML1(skill, seed=1337)`, once per process. Its goals
    come from the global NumPy stream seeded with 1337 (state restored afterwards).
    gymnasium.make("Meta-World/ML1-train") cannot build it (a vector env only, metaworld #541)."""
    return metaworld().ML1(ML1_SKILLS[family], seed=TASK_SEED)


def ml1_tasks(family: str) -> list[dict]:
    """The benchmark's 50 training goals in its order; a task's parameters are its `rand_vec`
    (reset positions: object then goal, for reach the unused puck then the goal). Meta-World's
    own ML1 test goals (`test_tasks`, drawn with seed 1338) are another set, not used here."""
    return [{"rand_vec": pickle.loads(t.data)["rand_vec"].tolist()}
            for t in _ml1(family).train_tasks]


@functools.cache
def _ml1_reset_box(family: str) -> tuple[np.ndarray, np.ndarray]:
    env = metaworld().env_dict.ALL_V3_ENVIRONMENTS[ML1_SKILLS[family]]()
    box = env._random_reset_space
    env.close()
    return np.asarray(box.low, np.float64), np.asarray(box.high, np.float64)


@functools.cache
def _ml1_goals(family: str) -> np.ndarray:
    goals = []
    for t in range(get_family(family).n_tasks):
        env = get_family(family).make(t)
        env.reset()
        goals.append(env.goal())
        env.close()
    return np.stack(goals)


def ml1_goals(family: str, task_ids) -> np.ndarray:
    """[len(task_ids), 3] the tasks' goal positions (where the observation has zeros)."""
    return _ml1_goals(family)[list(task_ids)]


class MetaWorldEnv(_TaskEnvMixin, gym.Env):
    """One ML1 task: Meta-World's Sawyer env of the skill with the task's goal set
    (`set_task`). Obs 39-D with the goal hidden (obs[36:39] = 0, ML1's partially_observable);
    actions [-1, 1]^4 (xyz hand displacement, gripper); reward Meta-World's (0-10 per step);
    `info["success"]` is 1.0 at a step where the skill's goal is reached. No termination: the
    500-step time limit ends every episode. Resets draw nothing once the task is set (the
    object and goal sit at the task's rand_vec), so episodes do not depend on the seed."""

    family: str
    metadata = {"render_modes": []}

    def __init__(self, task: int = 0, render_mode=None):
        cls = metaworld().env_dict.ALL_V3_ENVIRONMENTS[ML1_SKILLS[self.family]]
        self.mw = cls()
        self.observation_space = _obs_box(39)
        self.action_space = _policy_box(4)
        self._init_task(task)

    def _apply_task(self, params):
        self.mw.set_task(_ml1(self.family).train_tasks[self.task])

    # the simulator, for TaskVecEnv's exact snapshots
    model = property(lambda self: self.mw.model)
    data = property(lambda self: self.mw.data)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        obs, _ = self.mw.reset()
        return obs.astype(np.float32), {"task": self.task}

    def step(self, action):
        a = check_action(action, 4, self.family)
        obs, reward, _, _, info = self.mw.step(a.astype(np.float32))
        info = {**info, "success": float(info["success"]), "task": self.task}
        return obs.astype(np.float32), float(reward), False, False, info

    def goal(self) -> np.ndarray:
        """The task's goal position, which the observation hides (for the scripted experts)."""
        return np.asarray(self.mw._target_pos, np.float64).copy()

    # Meta-World state outside the simulator that the next step reads
    def extra_state(self) -> dict:
        return {"t": self.mw.curr_path_length, "prev_obs": self.mw._prev_obs.copy()}

    def load_extra_state(self, state: dict):
        self.mw.curr_path_length = int(state["t"])
        self.mw._prev_obs = np.array(state["prev_obs"])

    def close(self):
        self.mw.close()


class ML1ReachEnv(MetaWorldEnv):
    family = "ml1_reach"


class ML1PushEnv(MetaWorldEnv):
    family = "ml1_push"


class ML1PickPlaceEnv(MetaWorldEnv):
    family = "ml1_pick_place"


# ---------------------------------------------------------------------------------------------
# Family registry (one place for ids, splits, sizes and the official per-family settings)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FamilyDefaults:
    """Per-family defaults of every script, typed, in one place (official configs/<env>.json
    over configs/default.py, official_gentle_code.md section 9; the baselines' from
    shared/reference/baselines.md). A config field set to 0 or "" takes its family's value here;
    `--help` shows the values through `describe`."""
    n_trajectories: int = 50        # dataset episodes per task (collect.py)
    net_size: int = 256             # width of every network (gentle.py, baselines.py: --hidden)
    latent_dim: int = 5             # task representation size (--latent)
    use_next_obs: bool = False      # s' in the context and reconstructed (dynamics vary)
    discount: float = 0.99          # TD3+BC discount (--discount)
    meta_batch: int = 10            # tasks per gradient step (--meta-batch)
    n_aug_neg_tasks: int = 3        # other-task share of the probing data: K1:K2 = 1:n (--ratio)
    online_context: int = 200       # one-shot protocol: online transitions per task
    pool_init: int = 2000           # --real-context pool: transitions per task at first
    pool_refill_tasks: int = 5      # --real-context pool: tasks refilled per iteration
    corro_hidden: int = 64          # CORRO transition encoder width (--corro-hidden)
    cvae_hidden: int = 64           # CORRO's CVAE width (--cvae-hidden)
    cvae_latent: int = 5            # CORRO's CVAE latent size (--cvae-latent)


@dataclass(frozen=True)
class Family:
    name: str
    gym_id: str
    env_cls: Callable[..., gym.Env]
    sample_tasks: Callable[[], list]
    obs_dim: int
    act_dim: int
    max_steps: int
    n_tasks: int = 20
    n_train: int = 10               # train ids 0..n_train-1, test ids the rest (none: = train)
    defaults: FamilyDefaults = FamilyDefaults()

    @property
    def tasks(self) -> list[dict]:
        return _task_cache(self.name)

    @property
    def train_ids(self) -> list[int]:  # official: tasks[:n_train]
        return list(range(self.n_train))

    @property
    def test_ids(self) -> list[int]:  # official: tasks[-n_eval:]; cheetah_dir: the train tasks
        return list(range(self.n_train, self.n_tasks)) or self.train_ids

    @property
    def has_success(self) -> bool:  # info["success"] at every step (Meta-World)
        return self.name in ML1_SKILLS

    def check_task(self, task) -> int:
        if isinstance(task, (bool, np.bool_)) or not isinstance(task, (int, np.integer)) \
                or not 0 <= task < self.n_tasks:
            raise ValueError(f"{self.name}: task id {task!r} is out of range; "
                             f"allowed ids are 0-{self.n_tasks - 1}")
        return int(task)

    def make(self, task: int = 0, **kwargs) -> gym.Env:
        """The bare env (no time limit); `gymnasium.make(self.gym_id)` adds the time limit."""
        return self.env_cls(task=task, **kwargs)


_D = FamilyDefaults
# dynamics vary: s' in the context, latent 10, CORRO's wider encoder and CVAE
_DYNAMICS = dict(latent_dim=10, use_next_obs=True, corro_hidden=128, cvae_hidden=128,
                 cvae_latent=64)

FAMILIES: dict[str, Family] = {f.name: f for f in [
    Family("point_robot", "gentle/PointRobot-v0", PointRobotEnv, point_robot_tasks, 2, 2, 20,
           defaults=_D(n_trajectories=100, net_size=64, discount=0.9, online_context=20,
                       pool_init=200)),
    Family("ant_dir", "gentle/AntDir-v0", AntDirEnv, ant_dir_tasks, 27, 8, 200,
           defaults=_D(cvae_hidden=128, cvae_latent=64)),
    Family("cheetah_vel", "gentle/CheetahVel-v0", CheetahVelEnv, cheetah_vel_tasks, 20, 6, 200),
    Family("cheetah_dir", "gentle/CheetahDir-v0", CheetahDirEnv, cheetah_dir_tasks, 20, 6, 200,
           n_tasks=2, n_train=2, defaults=_D(n_trajectories=100, meta_batch=4, n_aug_neg_tasks=1,
                                   pool_refill_tasks=2)),
    Family("hopper_params", "gentle/HopperParams-v0", HopperParamsEnv,
           lambda: rand_params_tasks(nbody=5, nv=6, ngeom=5), 11, 3, 200,
           defaults=_D(**_DYNAMICS)),
    Family("walker_params", "gentle/WalkerParams-v0", WalkerParamsEnv,
           lambda: rand_params_tasks(nbody=8, nv=9, ngeom=8), 17, 6, 200,
           defaults=_D(**_DYNAMICS)),
    # ML1: 45 scripted trajectories per task (CTMRL's ML1 config); one-shot context one episode
    *[Family(name, gym_id, cls, functools.partial(ml1_tasks, name), 39, 4, 500, n_tasks=50,
             n_train=40, defaults=_D(n_trajectories=45, online_context=500))
      for name, gym_id, cls in (("ml1_reach", "gentle/ML1Reach-v0", ML1ReachEnv),
                                ("ml1_push", "gentle/ML1Push-v0", ML1PushEnv),
                                ("ml1_pick_place", "gentle/ML1PickPlace-v0", ML1PickPlaceEnv))],
]}
ML1_FAMILIES = tuple(ML1_SKILLS)


def describe(name: str, fmt=str) -> str:
    """A FamilyDefaults field over the families, for --help: e.g. describe("discount") ->
    "0.99; 0.9 for point_robot"."""
    vals = {f: getattr(fam.defaults, name) for f, fam in FAMILIES.items()}
    common = max(vals.values(), key=list(vals.values()).count)  # ties: the first family's
    other: dict = {}
    for f, v in vals.items():
        if v != common:
            other.setdefault(v, []).append(f)
    return "; ".join([fmt(common)] + [f"{fmt(v)} for {', '.join(fs)}" for v, fs in other.items()])


_TASKS: dict[str, list] = {}


def _task_cache(name: str) -> list[dict]:
    if name not in _TASKS:
        _TASKS[name] = FAMILIES[name].sample_tasks()
    return _TASKS[name]


def get_family(name: str) -> Family:
    if name not in FAMILIES:
        raise ValueError(f"unknown task family {name!r}; choose one of: {', '.join(FAMILIES)}")
    return FAMILIES[name]


def make_env(family: str, task: int = 0, **kwargs) -> gym.Env:
    """gymnasium.make of a family's registered id: the env wrapped in its time limit."""
    fam = get_family(family)
    fam.check_task(task)
    return gym.make(fam.gym_id, task=task, **kwargs)


for _f in FAMILIES.values():
    if _f.gym_id not in gym.registry:
        # a string entry point: gymnasium can then serialise the spec (Minari stores it);
        # gymnasium.make imports `envs` for it, so the repository must be on the path
        gym.register(id=_f.gym_id, entry_point=f"envs:{_f.env_cls.__name__}",
                     max_episode_steps=_f.max_steps)


# ---------------------------------------------------------------------------------------------
# One env per task, stepped in lock-step (collection and evaluation)
# ---------------------------------------------------------------------------------------------
class TaskVecEnv(gym.vector.VectorEnv):
    """Env k runs task `task_ids[k]`; all step together. Batched arrays are [n_envs, dim].
    Families that report success (ML1) also return `info["success"]` [n_envs] (1.0 or 0.0).

    Same-step auto-reset: when env k terminates or hits the time limit, the returned obs[k] is
    already the first obs of its next episode and `info["final_obs"][k]` is the true next
    observation of the transition (for rows that did not end, final_obs equals obs). Env k is
    seeded with `seed + k` on the first reset, so it reproduces `make_env(family, task_ids[k])`
    reset with that seed and fed the same actions. point_robot is vectorised in numpy; the
    MuJoCo families keep one simulator per task and step them in a loop (physics is sequential).
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, family: str, task_ids=None, seed: int | None = None):
        self.fam = get_family(family)
        ids = self.fam.train_ids + [t for t in self.fam.test_ids if t not in self.fam.train_ids] \
            if task_ids is None else list(task_ids)
        if len(ids) == 0:
            raise ValueError(f"{family}: task_ids is empty")
        self.task_ids = [self.fam.check_task(t) for t in ids]
        self.num_envs = n = len(self.task_ids)
        self.single_observation_space = _obs_box(self.fam.obs_dim)
        self.single_action_space = _policy_box(self.fam.act_dim)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, n)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)
        self._seed = seed
        self.t = np.zeros(n, dtype=np.int64)  # steps into the current episode
        if self.fam.name == "point_robot":
            self.envs = None
            self._goal = np.array([self.fam.tasks[t]["goal"] for t in self.task_ids])
            self._state = np.zeros((n, 2))
            self._rngs = [seeding.np_random(None)[0] for _ in range(n)]
        else:
            self.envs = [self.fam.make(t) for t in self.task_ids]

    # point_robot: per-env generators for resets (so each row matches a single env), batched
    # dynamics. Mirrors PointRobotEnv exactly.
    def _point_reset(self, k):
        self._state[k] = self._rngs[k].uniform(-1.0, 1.0, size=2)
        return self._state[k].astype(np.float32)

    def _point_step(self, actions):
        self._state = self._state + PointRobotEnv.ACTION_HIGH * actions
        rew = -np.linalg.norm(self._state - self._goal, axis=-1)
        return self._state.astype(np.float32), rew, np.zeros(self.num_envs, dtype=bool)

    def _reset_one(self, k, seed=None):
        if self.envs is None:
            if seed is not None:
                self._rngs[k] = seeding.np_random(seed)[0]
            return self._point_reset(k)
        return self.envs[k].reset(seed=seed)[0]

    def reset(self, *, seed=None, options=None):
        seed = self._seed if seed is None else seed
        self._seed = None  # later resets continue each env's generator
        obs = np.stack([self._reset_one(k, None if seed is None else seed + k)
                        for k in range(self.num_envs)])
        self.t[:] = 0
        return obs, {"task": np.array(self.task_ids)}

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64)
        want = (self.num_envs, self.fam.act_dim)
        if actions.shape != want:
            raise ValueError(f"{self.fam.name}: batched action shape {actions.shape} is not the "
                             f"expected {want} (n_envs, act_dim); actions live in [-1, 1]")
        if not np.all(np.isfinite(actions)):
            raise ValueError(f"{self.fam.name}: actions have non-finite entries")
        actions = np.clip(actions, -1.0, 1.0)
        info = {"task": np.array(self.task_ids)}
        if self.envs is None:
            obs, rew, term = self._point_step(actions)
        else:
            out = [env.step(a) for env, a in zip(self.envs, actions)]
            obs = np.stack([o[0] for o in out])
            rew = np.array([o[1] for o in out])
            term = np.array([o[2] for o in out])
            if self.fam.has_success:
                info["success"] = np.array([o[4]["success"] for o in out])
        self.t += 1
        trunc = (self.t >= self.fam.max_steps) & ~term
        info["final_obs"] = obs.copy()
        for k in np.flatnonzero(term | trunc):
            obs[k] = self._reset_one(k)
            self.t[k] = 0
        return obs, rew.astype(np.float64), term, trunc, info

    # Exact snapshots (for resumable data collection): simulator state incl. MuJoCo's warm start,
    # every env's RNG and step counter. `set_state(get_state())` continues bit-identically.
    def get_state(self) -> dict:
        if self.envs is None:
            sims = self._state.copy()
            rngs = [r.bit_generator.state for r in self._rngs]
        else:
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            sims = []
            for env in self.envs:
                buf = np.empty(mujoco.mj_stateSize(env.model, spec))
                mujoco.mj_getState(env.model, env.data, buf, spec)
                sims.append(buf)
            rngs = [env.np_random.bit_generator.state for env in self.envs]
        extra = [env.extra_state() for env in self.envs or [] if hasattr(env, "extra_state")]
        return {"task_ids": list(self.task_ids), "t": self.t.copy(), "sim": sims, "rng": rngs,
                "extra": extra}

    def set_state(self, state: dict):
        if list(state["task_ids"]) != self.task_ids:
            raise ValueError(f"state is for tasks {state['task_ids']}, this env runs "
                             f"{self.task_ids}")
        self.t = np.array(state["t"], dtype=np.int64)
        self._seed = None
        if self.envs is None:
            self._state = np.array(state["sim"], dtype=np.float64)
            for r, s in zip(self._rngs, state["rng"]):
                r.bit_generator.state = s
            return
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        for env, sim, s in zip(self.envs, state["sim"], state["rng"]):
            mujoco.mj_setState(env.model, env.data, np.asarray(sim), spec)
            mujoco.mj_forward(env.model, env.data)  # derived quantities (what rewards read)
            # mj_forward also rewrites the solver's warm start: put the saved one back
            mujoco.mj_setState(env.model, env.data, np.asarray(sim), spec)
            env.np_random.bit_generator.state = s
        for env, extra in zip(self.envs, state.get("extra", [])):
            env.load_extra_state(extra)

    def close_extras(self, **kwargs):
        for env in self.envs or []:
            env.close()


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def task_table(family: str) -> dict:
    fam = get_family(family)
    rows = lambda ids: [{"id": i, "params": fam.tasks[i]} for i in ids]  # noqa: E731
    return {"env": fam.name, "gym_id": fam.gym_id, "obs_dim": fam.obs_dim,
            "act_dim": fam.act_dim, "max_steps": fam.max_steps,
            "train": rows(fam.train_ids), "test": rows(fam.test_ids)}


def _fmt(params: dict) -> str:
    out = []
    for k, v in params.items():
        if isinstance(v, list):
            v = "[" + ", ".join(f"{x:.3f}" for x in v) + "]"
        else:
            v = f"{v:.4f}"
        out.append(f"{k}={v}")
    return "  ".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Print a GENTLE task family's task table.")
    p.add_argument("--env", required=True, help=f"family: {', '.join(FAMILIES)}")
    p.add_argument("--task", type=int, default=None, help="print only this task id")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    args = p.parse_args(argv)
    if argv is None:
        import bookkeeping as bk  # here, not at the top: the task families need no torch
        bk.quiet_on_closed_pipe()
    try:
        fam = get_family(args.env)
        if args.task is not None:
            fam.check_task(args.task)
    except ValueError as e:
        p.error(str(e))  # prints usage + message, exits 2
    table = task_table(fam.name)
    if args.task is not None:
        for split in ("train", "test"):
            table[split] = [r for r in table[split] if r["id"] == args.task]
    if args.json:
        print(json.dumps(table))
        return 0
    print(f"{fam.name} ({fam.gym_id}): obs_dim={fam.obs_dim} act_dim={fam.act_dim} "
          f"max_steps={fam.max_steps} tasks={fam.n_tasks}")
    for split in ("train", "test"):
        for r in table[split]:
            print(f"  {r['id']:>2}  {split:<5}  {_fmt(r['params'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
