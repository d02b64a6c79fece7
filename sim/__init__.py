"""sim: a rotation-symmetric MuJoCo tabletop with the gymnasium API, scripted experts and
demonstration datasets (see ``sim.env`` for spaces and rotation rules).

Importing ``sim`` sets ``MUJOCO_GL=egl`` unless the user set ``MUJOCO_GL`` (must happen before
mujoco is imported) and registers one gymnasium id per task (``sim.TASKS``), each with the task's
``max_episode_steps`` (``TaskSpec.max_steps``) and ``sim.env.vector_entry_point`` for ``gym.make_vec``.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as _gym  # noqa: E402

from .env import (ACTION_REPS, EVAL_SEED_BASE, RECOVERY_SEED_BASE, STATE_REP, TASK_SPECS, TASKS,  # noqa: E402,F401
                  TRAIN_SEED_MAX, VIDEO_SIZE, TabletopEnv, make_vec_env, rotate_state, task_spec,
                  wrap_angle, rot2)
from .experts import Expert, make_expert, run_episode  # noqa: E402,F401
from . import collect, data  # noqa: E402,F401

for _spec in TASK_SPECS.values():
    if _spec.gym_id not in _gym.registry:
        _gym.register(id=_spec.gym_id, entry_point="sim.env:TabletopEnv",
                      vector_entry_point="sim.env:vector_entry_point",
                      kwargs={"task": _spec.name}, max_episode_steps=_spec.max_steps)

__all__ = ["TASKS", "STATE_REP", "ACTION_REPS", "EVAL_SEED_BASE", "RECOVERY_SEED_BASE", "TRAIN_SEED_MAX", "VIDEO_SIZE",
           "TabletopEnv", "make_vec_env", "rotate_state", "task_spec", "make_expert", "Expert", "run_episode"]
