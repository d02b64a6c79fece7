"""The rotation-symmetric tabletop environment (gymnasium API).

Rotation conventions (project-wide): a rotation g by angle theta is counter-clockwise seen from
above, about the world z axis through the table centre. ``R(theta)`` is the 2x2 rotation matrix.

Observation (``gymnasium.spaces.Dict``):

* ``"top"``   (H, W, 3) uint8 - top-down camera; under g the image rotates:
  for theta = 90 deg it is ``np.rot90(top, k=1, axes=(0, 1))``.
* ``"wrist"`` (H, W, 3) uint8 - camera on the gripper; invariant under g.
* ``"state"`` (6,) float32 - ``[x, y, z, cos(yaw), sin(yaw), finger_width]`` of the pinch point;
  (x, y) and (cos, sin) are rho_1 (rotate by R(theta)), z and width invariant
  (``sim.STATE_REP = "1xR1 + 1x0 + 1xR1 + 1x0"``).
* ``"instruction"`` str (``gymnasium.spaces.Text``) - invariant.

Actions (float32):

* ``control="relative"``: ``[dx, dy, dz, dyaw, grip]``; (dx, dy) rho_1, the rest invariant
  (``"1xR1 + 3x0"``). (dx, dy) is clipped to the disk of radius ``MAX_DXY``, dz to +-``MAX_DZ``,
  dyaw to +-``MAX_DYAW`` (all rotation symmetric).
* ``control="absolute"``: ``[x, y, z, cos(yaw), sin(yaw), grip]``; (x, y) and (cos, sin) rho_1,
  z and grip invariant (``"1xR1 + 1x0 + 1xR1 + 1x0"``). The target is approached with the same
  per-step rate limits as the relative mode; (cos, sin) need not be normalised (only its angle is
  used; a near-zero vector keeps the current yaw).

``grip`` in [-1, 1]: -1 fully open, +1 fully closed; the finger gap target is
``MAX_WIDTH * (1 - grip) / 2`` (position-controlled fingers with limited force, so a closed
gripper squeezes an object). The gripper position is always clipped to the disk
``|xy| <= WORKSPACE_RADIUS`` and ``Z_MIN <= z <= Z_MAX``. Out-of-range values are clipped;
actions of the wrong shape or with non-finite entries raise ``ValueError``.

``info`` (every step/reset): ``object_pos`` (K, 3) float32, ``object_yaw`` (K,) float32,
``object_names`` / ``object_kinds`` / ``object_colors`` (tuples of K str), ``focus_xy`` (2, 2)
float32 (row 0: xy of the object to move, row 1: xy of its destination; rows are rho_1),
``success`` bool, ``physics_error`` bool, ``executed_relative`` (5,) / ``executed_absolute`` (6,)
float32 (the actually executed command in both parameterisations, after clipping),
``seed``, ``rotation``.

Seeds convention: demonstration/training seeds are 0 .. 999_999; evaluation seeds start at
``EVAL_SEED_BASE = 1_000_000``.

Why one file of over 500 lines: the task specs, the scene builder calls, the action
parameterisations, the rotation operator and the gymnasium env are one contract (spaces,
rotation rules, seeds) that is read together.
"""
from __future__ import annotations

import math
import string
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from . import scene as S

STATE_REP = "1xR1 + 1x0 + 1xR1 + 1x0"
ACTION_REPS = {"relative": "1xR1 + 3x0", "absolute": "1xR1 + 1x0 + 1xR1 + 1x0"}
EVAL_SEED_BASE = 1_000_000
IMAGE_SIZE = S.IMAGE_SIZE
# first scene seed of recovery demonstrations (sim.experts.run_episode(recovery=True)); the other
# seed ranges: demonstrations 0+, backbone pretraining scenes 500,000+, held-out demonstrations
# 900,000+, evaluation 1,000,000+
RECOVERY_SEED_BASE = 700_000
START_RADIUS = 0.10   # default radius of the gripper's random start disk (TabletopEnv start_radius)
# the narrow training distribution of the rotation-generalisation experiment: objects in the
# half disk x > 0 (sector -90..90 degrees) with yaws in -20..20 degrees (TabletopEnv sector / yaw_range)
NARROW_SECTOR_DEG, NARROW_YAW_DEG = (-90.0, 90.0), (-20.0, 20.0)


def scene_kwargs(narrow: bool = False, start_radius: float = START_RADIUS) -> dict:
    """``TabletopEnv`` keyword arguments of a run's scenes: the narrow sector and yaw range
    (radians) when ``narrow``, and the gripper's start disk.  The one definition that data
    collection, training and evaluation share."""
    kw = {"sector": [math.radians(x) for x in NARROW_SECTOR_DEG],
          "yaw_range": [math.radians(x) for x in NARROW_YAW_DEG]} if narrow else {}
    kw["start_radius"] = float(start_radius)
    return kw


def run_scene_kwargs(run_config: dict, narrow: bool | None = None) -> dict:
    """:func:`scene_kwargs` of a trained run, from its saved training config (``policy.run_config
    ["run"]``): its ``narrow`` flag (``narrow=False`` forces the full table) and gripper start disk
    (runs from before ``start_radius`` existed started at the table centre: 0)."""
    narrow = bool(run_config.get("narrow")) if narrow is None else narrow
    return scene_kwargs(narrow, float(run_config.get("start_radius", 0.0)))


TRAIN_SEED_MAX = 999_999
RENDER_CAMERAS = ("top", "wrist")   # the model's cameras (sim.scene); render()'s choice
MAX_RENDER_SIZE = 4096              # largest image side accepted (image_size, width, height)
VIDEO_SIZE = 256                    # default side of filmed episodes (sim.rollout render_size, eval --video)


def _pos_int(name: str, v, hi: int | None) -> int:
    """``v`` as an int in ``[1, hi]`` (bools, non-integers and out-of-range values raise ValueError)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if v < 1 or (hi is not None and v > hi):
        raise ValueError(f"{name} must be an integer in [1, {hi if hi is not None else 'inf'}], got {v}")
    return int(v)

CONTROL_HZ = 10
N_SUBSTEPS = 25                 # 25 x 4 ms = 0.1 s per control step
MAX_DXY = 0.04
MAX_DZ = 0.04
MAX_DYAW = 0.5
# success criteria (TabletopEnv._success): metres between the moved object's centre and its
# destination's, by the destination's kind; align also needs the long axes parallel to this
SUCCESS_DISTANCE = {"pad": 0.03, "block": 0.02, "marker": 0.02}
ALIGN_YAW_TOLERANCE = math.radians(10)
INSTRUCTION_CHARSET = string.ascii_letters + string.digits + " .,'-"
INSTRUCTION_MAX_LEN = 120


def wrap_angle(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rot2(theta: float) -> np.ndarray:
    """2x2 CCW rotation matrix R(theta)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _quat_yaw(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


# ----------------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class TaskSpec:
    """A task: object kinds per slot, and which slots the instruction names.

    ``mover`` is the slot index of the object to move, ``dest`` the slot of its destination.
    """
    name: str
    gym_id: str
    kinds: tuple
    mover: int
    dest: int
    template: str
    max_steps: int = 120


TASK_SPECS = {
    "place": TaskSpec("place", "EquiVLA/Place-v0",
                      ("block", "pad"), 0, 1,
                      "put the {m} block on the {d} pad"),
    "pick_place": TaskSpec("pick_place", "EquiVLA/PickPlace-v0",
                           ("block", "pad", "block", "block", "pad"), 0, 1,
                           "put the {m} block on the {d} pad"),
    "stack": TaskSpec("stack", "EquiVLA/Stack-v0",
                      ("block", "block", "block", "block"), 0, 1,
                      "stack the {m} block on the {d} block"),
    "align": TaskSpec("align", "EquiVLA/AlignBar-v0",
                      ("bar", "marker", "block"), 0, 1,
                      "place the {m} bar on the {d} marker, aligned with it"),
}
TASKS = tuple(s.gym_id for s in TASK_SPECS.values())


def task_spec(task: str) -> TaskSpec:
    """Look a task up by short name (``"pick_place"``) or gymnasium id."""
    for s in TASK_SPECS.values():
        if task in (s.name, s.gym_id):
            return s
    raise ValueError(f"unknown task {task!r}; expected one of "
                     f"{sorted(TASK_SPECS)} or {list(TASKS)}")


# ----------------------------------------------------------------------------- state rotation
def rotate_state(state: dict, theta: float) -> dict:
    """Rotate a full simulator state (from ``TabletopEnv.get_state``) by ``theta`` about z.

    Every free body's position (x, y) and linear velocity (vx, vy) rotate by R(theta) and its
    orientation is pre-multiplied by the z-rotation; free-joint angular velocities are expressed
    in the body frame by MuJoCo and are therefore unchanged; heights, finger joints and
    actuator commands are invariant; the gripper (mocap) pose and the commanded target pose rotate.
    Quaternions of a composed rotation may differ in sign (same physical rotation).
    ``theta`` is reduced modulo 2*pi first, so a 2*pi rotation returns an identical state.
    Returns a new dict; the input is not modified.
    """
    theta = float(np.mod(theta, 2 * np.pi))
    out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in state.items()}
    if theta == 0.0:
        return out
    R = rot2(theta)
    qz = _yaw_quat(theta)
    qpos, qvel = out["qpos"], out["qvel"]
    for qa, va in zip(out["free_qpos_adr"], out["free_qvel_adr"]):
        qpos[qa:qa + 2] = R @ qpos[qa:qa + 2]
        q = _quat_mul(qz, qpos[qa + 3:qa + 7])
        qpos[qa + 3:qa + 7] = q / np.linalg.norm(q)
        qvel[va:va + 2] = R @ qvel[va:va + 2]
    out["mocap_pos"][:, :2] = out["mocap_pos"][:, :2] @ R.T
    for i in range(out["mocap_quat"].shape[0]):
        out["mocap_quat"][i] = _quat_mul(qz, out["mocap_quat"][i])
    tgt = out["target"]
    tgt[:2] = R @ tgt[:2]
    tgt[3] = float(wrap_angle(tgt[3] + theta))
    out["rotation"] = float(wrap_angle(out.get("rotation", 0.0) + theta))
    return out


# ----------------------------------------------------------------------------- environment
class TabletopEnv(gym.Env):
    """Language-conditioned tabletop task on a round table (see module docstring for spaces).

    Args:
        task: short name or gymnasium id (see ``sim.TASKS``).
        control: ``"relative"`` or ``"absolute"`` (action parameterisation, see module doc).
        image_size: side of the square top and wrist images of the observation (default 64).
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns an image of ``camera``).
        width, height: size of ``render()``'s image in pixels (default ``image_size``; positive,
            at most ``MAX_RENDER_SIZE``); independent of the observation images, which stay
            ``image_size`` (gymnasium's MuJoCo convention, e.g. ``width=480, height=480``).
        camera: ``render()``'s camera, ``"top"`` or ``"wrist"`` (``RENDER_CAMERAS``; default top).
        max_steps: episode time limit in control steps (a positive int; default the task's
            ``TaskSpec.max_steps``, which is also the registered ``spec.max_episode_steps``).
            ``truncated`` is True from step ``max_steps`` on, exactly as gymnasium's ``TimeLimit``
            wrapper sets it (also on a step that terminates), so ``gym.make`` (which adds that
            wrapper with the registered limit) and a bare ``TabletopEnv`` return identical steps.
            Under ``gym.make`` change the limit with ``max_episode_steps=N`` (the wrapper's) and
            ``max_steps=N`` together; ``make_vec_env`` and ``gym.make_vec`` take either and set both.
        sector: ``(lo, hi)`` radians: object centres' polar angles are sampled uniformly in this
            sector (default the full circle); radii are uniform-in-area in ``POS_RADIUS``.
        yaw_range: ``(lo, hi)`` radians: object yaws (and the initial gripper yaw) are sampled
            uniformly in it (default ``(0, 2*pi)``).
        rotation: default whole-scene rotation (radians) applied after sampling; overridden by
            ``reset(options={"rotation": theta})``. Seed s with rotation theta is exactly
            ``rotate_state`` of seed s without rotation.
        start_radius: the gripper starts at height 0.2 above a point drawn uniformly (in area)
            from the disk of this radius, at a polar angle in ``sector`` (default
            ``START_RADIUS``; 0 = always above the table centre, the behaviour before it existed).
            A random start keeps the gripper position from telling a policy where the target
            is once the first action has been taken (the "copycat" shortcut, see RESULTS.md).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task="pick_place", control="relative", image_size=IMAGE_SIZE, render_mode=None,
                 max_steps=None, sector=None, yaw_range=None, rotation=0.0, start_radius=None,
                 width=None, height=None, camera="top"):
        if control not in ACTION_REPS:
            raise ValueError(f"control must be 'relative' or 'absolute', got {control!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if camera not in RENDER_CAMERAS:
            raise ValueError(f"camera must be one of {RENDER_CAMERAS} (render()'s camera), got {camera!r}")
        self.spec_task = task_spec(task)
        self.task = self.spec_task.name
        self.control = control
        self.image_size = _pos_int("image_size", image_size, MAX_RENDER_SIZE)
        self.render_mode = render_mode
        self.render_camera = camera
        self.width = self.image_size if width is None else _pos_int("width", width, MAX_RENDER_SIZE)
        self.height = self.image_size if height is None else _pos_int("height", height, MAX_RENDER_SIZE)
        self.max_steps = (self.spec_task.max_steps if max_steps is None
                          else _pos_int("max_steps", max_steps, None))
        self.sector = tuple(sector) if sector is not None else (0.0, 2 * np.pi)
        self.yaw_range = tuple(yaw_range) if yaw_range is not None else (0.0, 2 * np.pi)
        self.default_rotation = float(rotation)
        self.start_radius = float(START_RADIUS if start_radius is None else start_radius)
        if not 0.0 <= self.start_radius <= S.WORKSPACE_RADIUS:
            raise ValueError(f"start_radius must be in [0, {S.WORKSPACE_RADIUS}] (the workspace disk), "
                             f"got {start_radius!r}")

        self.model = mujoco.MjModel.from_xml_string(S.build_xml(list(self.spec_task.kinds)))
        self.data = mujoco.MjData(self.model)
        self._renderer = None          # observation images (image_size)
        self._view_renderer = None     # render() images (height x width), when that size differs
        self._index_model()
        self._make_spaces()
        K = len(self.spec_task.kinds)
        self._target = np.array([0.0, 0.0, 0.2, 0.0])   # x, y, z, yaw of the mocap target
        self._grip = -1.0
        self._steps = 0
        self._seed = None
        self._rotation = 0.0
        self._colors = ("",) * K
        self._instruction = ""
        self._physics_error = False
        self._last_exec = (np.zeros(5, np.float32), np.zeros(6, np.float32))

    def _index_model(self) -> None:
        """Look up the ids and qpos/qvel addresses of the objects, the gripper and its fingers."""
        K = len(self.spec_task.kinds)
        self._obj_body = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}")
                          for i in range(K)]
        self._obj_geom = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}")
                          for i in range(K)]
        self._ee_body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "ee")
        jids = [self.model.body_jntadr[b] for b in self._obj_body]
        ee_j = self.model.body_jntadr[self._ee_body]
        self._ee_qpos = int(self.model.jnt_qposadr[ee_j])
        self._all_free_qpos = np.array([self._ee_qpos] + [self.model.jnt_qposadr[j] for j in jids],
                                       dtype=np.int64)
        self._all_free_qvel = np.array([self.model.jnt_dofadr[ee_j]] +
                                       [self.model.jnt_dofadr[j] for j in jids], dtype=np.int64)
        self._free_qpos = np.array([self.model.jnt_qposadr[j] for j in jids], dtype=np.int64)
        self._free_qvel = np.array([self.model.jnt_dofadr[j] for j in jids], dtype=np.int64)
        self._finger_qpos = np.array(
            [self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, n)]
             for n in ("finger_l", "finger_r")])

    def _make_spaces(self) -> None:
        """The observation space (images, state, instruction) and the action box of ``control``."""
        n = self.image_size
        self.observation_space = spaces.Dict({
            "top": spaces.Box(0, 255, (n, n, 3), np.uint8),
            "wrist": spaces.Box(0, 255, (n, n, 3), np.uint8),
            "state": spaces.Box(
                np.array([-1, -1, 0, -1, -1, 0], np.float32),
                np.array([1, 1, 1, 1, 1, S.MAX_WIDTH + 0.01], np.float32), dtype=np.float32),
            "instruction": spaces.Text(max_length=INSTRUCTION_MAX_LEN, min_length=1,
                                       charset=INSTRUCTION_CHARSET),
        })
        if self.control == "relative":
            lim = np.array([MAX_DXY, MAX_DXY, MAX_DZ, MAX_DYAW, 1.0], np.float32)
            self.action_space = spaces.Box(-lim, lim, dtype=np.float32)
        else:
            r = S.WORKSPACE_RADIUS
            self.action_space = spaces.Box(
                np.array([-r, -r, S.Z_MIN, -1, -1, -1], np.float32),
                np.array([r, r, S.Z_MAX, 1, 1, 1], np.float32), dtype=np.float32)

    # ------------------------------------------------------------------ sampling
    def _sample_layout(self, rng: np.random.Generator):
        kinds = self.spec_task.kinds
        K = len(kinds)
        for _attempt in range(1000):
            pos = np.zeros((K, 2))
            ok = True
            for i, k in enumerate(kinds):
                for _ in range(200):
                    r = S.POS_RADIUS * math.sqrt(rng.uniform())
                    a = rng.uniform(*self.sector)
                    p = np.array([r * math.cos(a), r * math.sin(a)])
                    if all(np.linalg.norm(p - pos[j]) >= max(
                            S.KINDS[k]["radius"] + S.KINDS[kinds[j]]["radius"] + 0.02, 0.09)
                           for j in range(i)):
                        pos[i] = p
                        break
                else:
                    ok = False
                    break
            if ok:
                yaw = rng.uniform(*self.yaw_range, size=K)
                return pos, yaw
        raise ValueError(f"could not sample a collision-free layout of {K} objects in sector "
                         f"{self.sector}; use a wider sector (a half disk works for every task)")

    def _sample_colors(self, rng):
        names = list(S.COLORS)
        if self.task == "align":
            bar = names[rng.integers(0, 6)]
            rest = [c for c in names[:6] if c != bar]
            return (bar, "white", rest[rng.integers(0, len(rest))])
        perm = rng.permutation(6)  # red green blue yellow purple orange
        return tuple(names[i] for i in perm[:len(self.spec_task.kinds)])

    # ------------------------------------------------------------------ state I/O
    def get_state(self) -> dict:
        """Full simulator state as a dict of numpy arrays/scalars (input to ``rotate_state``)."""
        d = self.data
        return {
            "time": float(d.time), "qpos": d.qpos.copy(), "qvel": d.qvel.copy(),
            "act": d.act.copy(), "ctrl": d.ctrl.copy(), "qacc_warmstart": d.qacc_warmstart.copy(),
            "mocap_pos": d.mocap_pos.copy(), "mocap_quat": d.mocap_quat.copy(),
            "target": self._target.copy(), "grip": float(self._grip),
            "free_qpos_adr": self._all_free_qpos.copy(), "free_qvel_adr": self._all_free_qvel.copy(),
            "rotation": float(self._rotation),
        }

    def set_state(self, state: dict) -> None:
        """Load a state produced by ``get_state`` (possibly rotated) and recompute derived data."""
        d = self.data
        d.time = state["time"]
        d.qpos[:] = state["qpos"]
        d.qvel[:] = state["qvel"]
        d.act[:] = state["act"]
        d.ctrl[:] = state["ctrl"]
        d.qacc_warmstart[:] = state["qacc_warmstart"]
        d.mocap_pos[:] = state["mocap_pos"]
        d.mocap_quat[:] = state["mocap_quat"]
        self._target = np.array(state["target"], dtype=np.float64)
        self._grip = float(state["grip"])
        self._rotation = float(state.get("rotation", 0.0))
        mujoco.mj_forward(self.model, d)

    def rotate(self, theta: float) -> None:
        """Rotate the current scene in place by ``theta`` radians (``rotate_state`` + set)."""
        self.set_state(rotate_state(self.get_state(), theta))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed=None, options=None):
        """Reset; ``options={"rotation": theta}`` rotates the sampled scene by theta radians.

        Seeding follows gymnasium: ``reset(seed=s)`` re-seeds ``self.np_random`` (every random
        choice of a scene is drawn from it, nothing from global state), so scene s is the same
        in any env; a later ``reset()`` without a seed continues that generator (the next scene
        of the stream, not scene s again); the first reset without any seed draws entropy."""
        super().reset(seed=seed)
        options = options or {}
        self._seed = seed
        rng = self.np_random
        pos, yaw = self._sample_layout(rng)
        self._colors = self._sample_colors(rng)
        ee_yaw = float(rng.uniform(*self.yaw_range))
        d = self.data
        mujoco.mj_resetData(self.model, d)
        for i, (b, g) in enumerate(zip(self._obj_body, self._obj_geom)):
            qa = self._free_qpos[i]
            kind = self.spec_task.kinds[i]
            d.qpos[qa:qa + 3] = [pos[i, 0], pos[i, 1], S.KINDS[kind]["height"] + 1e-4]
            d.qpos[qa + 3:qa + 7] = _yaw_quat(float(yaw[i]))
            self.model.geom_rgba[g, :3] = S.COLORS[self._colors[i]]
        sx = sy = 0.0
        if self.start_radius > 0:  # drawn after everything else: start_radius=0 reproduces old seeds
            r0, a0 = self.start_radius * math.sqrt(rng.uniform()), rng.uniform(*self.sector)
            sx, sy = r0 * math.cos(a0), r0 * math.sin(a0)
        self._target = np.array([sx, sy, 0.20, float(wrap_angle(ee_yaw))])
        self._grip = -1.0
        self._apply_mocap(self._target)
        d.qpos[self._ee_qpos:self._ee_qpos + 3] = self._target[:3]
        d.qpos[self._ee_qpos + 3:self._ee_qpos + 7] = _yaw_quat(float(self._target[3]))
        d.ctrl[:] = S.FINGER_MAX
        d.qpos[self._finger_qpos] = S.FINGER_MAX
        self._rotation = 0.0
        mujoco.mj_forward(self.model, d)
        theta = float(options.get("rotation", self.default_rotation))
        if theta != 0.0:
            self.rotate(theta)
        self._instruction = self.spec_task.template.format(
            m=self._colors[self.spec_task.mover], d=self._colors[self.spec_task.dest])
        self._steps = 0
        self._physics_error = False
        self._last_exec = (np.zeros(5, np.float32), self._absolute_of_target(self._target))
        return self._obs(), self._info()

    def _absolute_of_target(self, t):
        return np.array([t[0], t[1], t[2], math.cos(t[3]), math.sin(t[3]),
                         self._grip], np.float32)

    def _apply_mocap(self, t):
        self.data.mocap_pos[0] = t[:3]
        self.data.mocap_quat[0] = _yaw_quat(float(t[3]))

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        shape = self.action_space.shape
        if a.shape != shape:
            raise ValueError(f"action for control={self.control!r} must have shape {shape} "
                             f"({'[dx, dy, dz, dyaw, grip]' if self.control == 'relative' else '[x, y, z, cos_yaw, sin_yaw, grip]'}), "
                             f"got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return a

    def step(self, action):
        """Apply one 0.1 s control step. Returns (obs, reward, terminated, truncated, info).

        reward is 1.0 on success, else 0.0; ``terminated`` on success or physics error,
        ``truncated`` at the time limit.
        """
        a = self._check_action(action)
        cur = self._target.copy()
        new, grip = self._next_target(cur, *self._command(a, cur))
        self._grip = grip
        exec_rel = np.array([new[0] - cur[0], new[1] - cur[1], new[2] - cur[2],
                             wrap_angle(new[3] - cur[3]), grip], np.float32)
        self._target = new
        self._last_exec = (exec_rel, self._absolute_of_target(new))

        d = self.data
        d.ctrl[:] = S.FINGER_MAX * (1.0 - grip) / 2.0
        if self._simulate(cur, new):
            self._physics_error = True
        self._steps += 1
        success = (not self._physics_error) and self._success()
        terminated = bool(success or self._physics_error)
        truncated = bool(self._steps >= self.max_steps)   # as gymnasium's TimeLimit (class docstring)
        if self._physics_error:
            self._sanitize_state()
        return self._obs(), float(success), terminated, truncated, self._info(success)

    def _command(self, a: np.ndarray, cur: np.ndarray):
        """The commanded change ``(dxy (2,), dz, dyaw, grip)`` of a checked action ``a`` from
        the current mocap target ``cur`` = (x, y, z, yaw), before any limit."""
        if self.control == "relative":
            dxy, dz, dyaw, grip = a[:2], a[2], a[3], a[4]
        else:
            dxy = a[:2] - cur[:2]
            dz = a[2] - cur[2]
            n = math.hypot(a[3], a[4])
            dyaw = float(wrap_angle(math.atan2(a[4], a[3]) - cur[3])) if n > 1e-6 else 0.0
            grip = a[5]
        return dxy, dz, dyaw, grip

    @staticmethod
    def _next_target(cur: np.ndarray, dxy, dz, dyaw, grip):
        """``(new target (4,), grip)``: the step clipped to ``MAX_DXY``/``MAX_DZ``/``MAX_DYAW``,
        the target kept in the workspace disk and ``[Z_MIN, Z_MAX]``, grip in [-1, 1]."""
        nrm = float(np.linalg.norm(dxy))
        if nrm > MAX_DXY:
            dxy = dxy * (MAX_DXY / nrm)
        dz = float(np.clip(dz, -MAX_DZ, MAX_DZ))
        dyaw = float(np.clip(dyaw, -MAX_DYAW, MAX_DYAW))
        grip = float(np.clip(grip, -1.0, 1.0))
        new = cur.copy()
        new[:2] = cur[:2] + dxy
        r = float(np.linalg.norm(new[:2]))
        if r > S.WORKSPACE_RADIUS:
            new[:2] *= S.WORKSPACE_RADIUS / r
        new[2] = float(np.clip(cur[2] + dz, S.Z_MIN, S.Z_MAX))
        new[3] = float(wrap_angle(cur[3] + dyaw))
        return new, grip

    def _simulate(self, cur: np.ndarray, new: np.ndarray) -> bool:
        """Run the ``N_SUBSTEPS`` physics steps, moving the mocap target linearly from ``cur`` to
        ``new``; returns whether the physics failed (an exception, a new bad-qacc/qvel/qpos
        warning, a non-finite or runaway state)."""
        d = self.data
        nwarn0 = self._n_bad_warnings()
        dyaw_full = float(wrap_angle(new[3] - cur[3]))
        err = False
        try:
            for k in range(1, N_SUBSTEPS + 1):
                f = k / N_SUBSTEPS
                interp = np.array([cur[0] + f * (new[0] - cur[0]), cur[1] + f * (new[1] - cur[1]),
                                   cur[2] + f * (new[2] - cur[2]), cur[3] + f * dyaw_full])
                self._apply_mocap(interp)
                mujoco.mj_step(self.model, d)
        except Exception:  # pragma: no cover - mujoco raises only on severe errors
            err = True
        return bool(err or self._n_bad_warnings() > nwarn0
                    or not np.all(np.isfinite(d.qpos)) or not np.all(np.isfinite(d.qvel))
                    or np.abs(d.qpos).max() > 10.0)

    def _sanitize_state(self) -> None:
        """After a physics error: leave a finite, valid state behind so that obs stays inside the space."""
        d = self.data
        d.qpos[~np.isfinite(d.qpos)] = 0.0
        d.qvel[:] = 0.0
        try:
            mujoco.mj_forward(self.model, d)
        except Exception:  # pragma: no cover
            pass

    def _n_bad_warnings(self) -> int:
        W = mujoco.mjtWarning
        return sum(int(self.data.warning[w].number)
                   for w in (W.mjWARN_BADQACC, W.mjWARN_BADQVEL, W.mjWARN_BADQPOS))

    # ------------------------------------------------------------------ poses / success
    def object_poses(self):
        """(pos (K, 3), yaw (K,)) of the objects; pos xy is rho_1, yaw shifts by theta."""
        d = self.data
        pos = np.stack([d.xpos[b] for b in self._obj_body])
        yaw = np.array([_quat_yaw(d.xquat[b]) for b in self._obj_body])
        return pos, yaw

    def finger_width(self) -> float:
        """Gap between the fingers (metres), invariant."""
        return float(self.data.qpos[self._finger_qpos].sum())

    def _success(self) -> bool:
        pos, yaw = self.object_poses()
        m, t = self.spec_task.mover, self.spec_task.dest
        dxy = float(np.linalg.norm(pos[m, :2] - pos[t, :2]))
        released = self._grip < 0.0
        dest_kind = self.spec_task.kinds[t]  # the criterion depends on what the object goes onto
        if dest_kind == "pad":  # place, pick_place
            on = pos[m, 2] < 2 * S.PAD_HALF[1] + S.BLOCK_HALF + 0.01
            return bool(dxy < SUCCESS_DISTANCE[dest_kind] and on and released)
        if dest_kind == "block":  # stack
            on = abs(pos[m, 2] - pos[t, 2] - 2 * S.BLOCK_HALF) < 0.01
            base_down = pos[t, 2] < S.BLOCK_HALF + 0.01
            return bool(dxy < SUCCESS_DISTANCE[dest_kind] and on and base_down and released)
        # align: bar centred on the marker, long axes parallel (mod pi), resting on the table
        dyaw = abs(float(wrap_angle(2 * (yaw[m] - yaw[t])))) / 2
        on = pos[m, 2] < S.BAR_HALF[2] + 0.01
        return bool(dxy < SUCCESS_DISTANCE[dest_kind] and dyaw < ALIGN_YAW_TOLERANCE and on and released)

    def focus_xy(self) -> np.ndarray:
        """(2, 2) float32: xy of the object to move and of its destination (rows rho_1)."""
        pos, _ = self.object_poses()
        return pos[[self.spec_task.mover, self.spec_task.dest], :2].astype(np.float32)

    def focus_axis(self, yaw=None) -> np.ndarray:
        """(2, 2) float32: ``(cos 2 yaw, sin 2 yaw)`` of the object to move and of its destination
        (rows rho_2) -- :func:`sim.data.focus_axis`, the training targets, of this scene -- with the
        rows of kinds without a long axis (NaN there) as the zero vector (no axis; NaN would make
        equal infos unequal).  ``yaw`` (K,) the objects' yaws (default: read them)."""
        from .data import focus_axis
        if yaw is None:
            yaw = self.object_poses()[1]
        return np.nan_to_num(focus_axis(np.asarray(yaw, np.float32)[None], [self.task], np.zeros(1, np.int64))[0])

    # ------------------------------------------------------------------ obs / info / render
    def _new_renderer(self, height: int, width: int) -> mujoco.Renderer:
        """A renderer of ``height x width`` px; the model's offscreen buffer (640 x 480 by
        default) is enlarged first when the size needs it."""
        vis = self.model.vis.global_
        vis.offwidth, vis.offheight = max(int(vis.offwidth), width), max(int(vis.offheight), height)
        return mujoco.Renderer(self.model, height, width)

    def _render_cam(self, cam: str) -> np.ndarray:
        """(image_size, image_size, 3) uint8 image of camera ``cam`` (an observation image)."""
        if self._renderer is None:
            self._renderer = self._new_renderer(self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera=cam)
        return self._renderer.render().copy()

    def render_view(self, camera: str | None = None) -> np.ndarray:
        """(height, width, 3) uint8 image of ``camera`` (default the env's ``camera``) at the
        render size, whatever the ``render_mode`` (``render()`` is this in ``"rgb_array"`` mode)."""
        camera = self.render_camera if camera is None else camera
        if camera not in RENDER_CAMERAS:
            raise ValueError(f"camera must be one of {RENDER_CAMERAS}, got {camera!r}")
        if (self.height, self.width) == (self.image_size, self.image_size):
            return self._render_cam(camera)
        if self._view_renderer is None:
            self._view_renderer = self._new_renderer(self.height, self.width)
        self._view_renderer.update_scene(self.data, camera=camera)
        return self._view_renderer.render().copy()

    def proprio(self) -> np.ndarray:
        """(6,) float32 ``[x, y, z, cos yaw, sin yaw, width]`` (see ``STATE_REP``)."""
        t = self._target
        return np.array([t[0], t[1], t[2], math.cos(t[3]), math.sin(t[3]),
                         min(max(self.finger_width(), 0.0), S.MAX_WIDTH)], np.float32)

    def _obs(self):
        return {"top": self._render_cam("top"), "wrist": self._render_cam("wrist"),
                "state": self.proprio(), "instruction": self._instruction}

    def _info(self, success=False):
        pos, yaw = self.object_poses()
        return {
            "object_pos": pos.astype(np.float32), "object_yaw": yaw.astype(np.float32),
            "object_names": tuple(f"obj{i}" for i in range(len(self._obj_body))),
            "object_kinds": tuple(self.spec_task.kinds), "object_colors": tuple(self._colors),
            "focus_xy": self.focus_xy(), "focus_axis": self.focus_axis(yaw), "success": bool(success),
            "physics_error": bool(self._physics_error),
            "executed_relative": self._last_exec[0].copy(),
            "executed_absolute": self._last_exec[1].copy(),
            "task": self.task, "seed": -1 if self._seed is None else int(self._seed),
            "rotation": float(self._rotation), "step": int(self._steps),
        }

    @property
    def instruction(self) -> str:
        return self._instruction

    def place_gripper(self, xyz, yaw: float | None = None) -> dict:
        """Teleport the gripper to ``xyz`` (metres, table frame; yaw kept unless ``yaw`` is given)
        without stepping the physics, and return the new observation.

        The mocap target and the welded gripper body are both moved, then ``mj_forward``
        recomputes the scene, so the cameras see the gripper there.  The fingers keep their
        opening.  Used by ``sim.collect.scene_frames`` to render frames with the gripper
        anywhere in the workspace; call it after ``reset``."""
        if not self._instruction:
            raise RuntimeError("place_gripper: call reset() first")
        p = np.asarray(xyz, dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"place_gripper: xyz must be 3 finite numbers (x, y, z in metres), got {xyz!r}")
        if not S.Z_MIN <= p[2] <= S.Z_MAX:
            raise ValueError(f"place_gripper: z must lie in [{S.Z_MIN}, {S.Z_MAX}] m (the gripper's range), got {p[2]}")
        if yaw is not None and not math.isfinite(float(yaw)):
            raise ValueError(f"place_gripper: yaw must be finite, got {yaw!r}")
        t = self._target.copy()
        t[:3] = p
        if yaw is not None:
            t[3] = float(wrap_angle(float(yaw)))
        self._target = t
        self._apply_mocap(t)
        d = self.data
        d.qpos[self._ee_qpos:self._ee_qpos + 3] = t[:3]
        if yaw is not None:
            d.qpos[self._ee_qpos + 3:self._ee_qpos + 7] = _yaw_quat(float(t[3]))
        mujoco.mj_forward(self.model, d)
        return self._obs()

    @property
    def target_pose(self) -> np.ndarray:
        """(4,) commanded gripper pose ``[x, y, z, yaw]`` (the mocap target)."""
        return self._target.copy()

    def render(self):
        """``(height, width, 3)`` uint8 image of the env's ``camera`` when ``render_mode="rgb_array"``
        (else None)."""
        if self.render_mode != "rgb_array":
            return None
        return self.render_view()

    def close(self):
        for name in ("_renderer", "_view_renderer"):
            r = getattr(self, name, None)
            if r is not None:
                try:
                    r.close()
                except Exception:  # pragma: no cover
                    pass
                setattr(self, name, None)


def _make_env(gym_id: str, kwargs: dict):
    import sim  # noqa: F401  (registers the ids inside spawned worker processes)
    return gym.make(gym_id, **kwargs)


def time_limit_kwargs(task: str, kwargs: dict) -> dict:
    """``kwargs`` for ``gym.make(task's id, **out)`` with one time limit: ``max_steps`` (the
    env's own) and ``max_episode_steps`` (gymnasium's ``TimeLimit``) both set to whichever was
    given (the task's ``max_steps`` if neither); both given and different raises ValueError."""
    kw = dict(kwargs)
    a, b = kw.pop("max_steps", None), kw.pop("max_episode_steps", None)
    if a is not None and b is not None and a != b:
        raise ValueError(f"max_steps={a!r} and max_episode_steps={b!r} disagree (one time limit: give one)")
    limit = task_spec(task).max_steps if a is None and b is None else (a if a is not None else b)
    kw["max_steps"] = kw["max_episode_steps"] = _pos_int("max_steps", limit, None)
    return kw


def make_vec_env(task: str, num_envs: int, context: str = "spawn", **kwargs):
    """``gymnasium.vector.AsyncVectorEnv`` of ``num_envs`` copies of ``task`` (kwargs go to the
    env; ``max_steps``/``max_episode_steps``: :func:`time_limit_kwargs`). Uses the ``spawn``
    start method (safe with EGL contexts); observations are batched:
    ``top`` (N, H, W, 3), ``state`` (N, 6), ``instruction`` a tuple of N str.  No autoreset:
    call ``reset`` after episodes end (an ended env keeps stepping its final scene).  Each env is
    ``gym.make(id)`` (so with gymnasium's ``TimeLimit`` at the env's own limit).  It is also the
    registered ids' ``vector_entry_point``: ``gym.make_vec("EquiVLA/Place-v0", num_envs=N)`` returns it."""
    import functools
    gid = task_spec(task).gym_id
    _pos_int("num_envs", num_envs, None)
    kwargs = time_limit_kwargs(gid, kwargs)
    fns = [functools.partial(_make_env, gid, dict(kwargs)) for _ in range(num_envs)]
    # shared_memory=False: gymnasium 1.4's shared-memory path returns every Text observation as
    # "aaaa..." (max_length times the first character), so the instructions would be lost;
    # without it the observations are pickled through the worker pipes (two 64 px images: cheap).
    # autoreset DISABLED: in gymnasium 1.4 an explicit reset() clears a worker's pending
    # next-step autoreset only on the shared-memory path, so with shared_memory=False the first
    # step() after reset(seed=...) of a worker whose previous episode had ended silently reset it
    # again, unseeded (another scene, and the action dropped).  Callers reset explicitly (every
    # evaluation round does); stepping an env past its end is harmless here (masked by callers).
    return gym.vector.AsyncVectorEnv(fns, context=context, shared_memory=False,
                                     autoreset_mode=gym.vector.AutoresetMode.DISABLED)


def vector_entry_point(num_envs: int = 1, task: str = "pick_place", **kwargs):
    """The registered ids' ``vector_entry_point`` (``gym.make_vec(id, num_envs=N, **env kwargs)``
    with the default vectorization mode): :func:`make_vec_env`.  ``gym.make_vec(...,
    vectorization_mode="sync")`` also works; gymnasium's own ``"async"`` mode uses shared memory,
    which turns the instruction strings into ``"aaaa..."`` (see ``make_vec_env``)."""
    if kwargs.get("max_steps") is not None and kwargs.get("max_episode_steps") == task_spec(task).max_steps:
        kwargs.pop("max_episode_steps")   # make_vec injected the registered default: max_steps decides
    return make_vec_env(task, num_envs, **kwargs)
