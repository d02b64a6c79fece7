"""Demonstration datasets: safetensors shards + a JSON index, and a training loader.

Layout of a dataset directory ``root``::

    root/index.json                 # written atomically after every shard
    root/shard_00000.safetensors    # episodes concatenated along the step axis
    root/shard_00001.safetensors ...

Each shard holds, for its N steps (observation *before* each action):
``top`` (N, H, W, 3) uint8, ``wrist`` (N, H, W, 3) uint8, ``state`` (N, 6) float32,
``actions_relative`` (N, 5) float32, ``actions_absolute`` (N, 6) float32 (both
parameterisations of the executed command, whichever mode was used to collect),
``focus_xy`` (N, 2, 2) float32, ``object_pos`` (N, K, 3) float32, ``object_yaw`` (N, K) float32,
``episode`` (N,) int64 (episode id), ``step`` (N,) int64 (step within the episode).

``index.json``: ``format``, ``version``, ``task``, ``gym_id``, ``control`` (mode executed),
``fps``, ``image_size``, ``state_rep``, ``action_reps``, ``episodes`` (list of ``{id, seed,
instruction, length, shard}``), ``shards`` (list of ``{file, sha256, bytes, episodes}``),
``failed_seeds``, ``env_kwargs``.

Rotation rules of the stored arrays: ``state`` follows ``sim.STATE_REP``, the action arrays
``sim.ACTION_REPS``; ``focus_xy`` rows and ``object_pos[..., :2]`` are rho_1; ``top`` images
rotate, ``wrist`` images are invariant.

Safety: no pickle anywhere; every shard's sha256 is checked when read; shards and the index are
written to a temporary file and moved into place with ``os.replace`` (an interrupted collection
never leaves a half-written shard; unindexed leftovers are removed on resume).

Seeds convention: demonstrations use seeds 0 .. 999_999 (``sim.TRAIN_SEED_MAX``); evaluation
uses seeds from ``sim.EVAL_SEED_BASE = 1_000_000``.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

FORMAT = "equivla-sim-demos"
VERSION = 1
STEP_KEYS = ("top", "wrist", "state", "actions_relative", "actions_absolute", "focus_xy",
             "object_pos", "object_yaw")


class DatasetError(IOError):
    """A dataset file is missing, truncated, corrupted or inconsistent (message names it)."""


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_shard(path, arrays: dict) -> str:
    """Atomically write ``arrays`` (str -> np.ndarray) as a safetensors file; returns sha256."""
    from safetensors.numpy import save
    path = Path(path)
    data = save({k: np.ascontiguousarray(v) for k, v in arrays.items()},
                metadata={"format": FORMAT, "version": str(VERSION)})
    _atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def read_shard(path, sha256: str | None = None) -> dict:
    """Read a shard, verifying its sha256 if given. Raises ``DatasetError`` naming the file."""
    from safetensors.numpy import load
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset shard missing: {path}")
    data = path.read_bytes()
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise DatasetError(f"checksum mismatch for dataset shard {path} (truncated or corrupted; "
                           f"expected sha256 {sha256[:12]}...)")
    try:
        return load(data)
    except Exception as e:  # safetensors raises its own error types
        raise DatasetError(f"cannot parse dataset shard {path}: {e}") from e


def read_index(root) -> dict:
    """Load and validate ``root/index.json``."""
    p = Path(root) / "index.json"
    if not p.is_file():
        raise DatasetError(f"dataset index missing: {p}")
    try:
        idx = json.loads(p.read_text())
    except Exception as e:
        raise DatasetError(f"cannot parse dataset index {p}: {e}") from e
    if idx.get("format") != FORMAT:
        raise DatasetError(f"{p} is not a {FORMAT} index (format={idx.get('format')!r})")
    return idx


class DemoWriter:
    """Append successful episodes (dicts from ``sim.run_episode``) to a dataset directory.

    Episodes are buffered and written ``episodes_per_shard`` at a time (shard + index, both
    atomic). Opening an existing directory resumes it: the index must match ``task`` and
    ``control``; leftover temporary or unindexed shard files are deleted.
    """

    def __init__(self, root, task: str, control: str, image_size: int, fps: int,
                 episodes_per_shard: int = 25, env_kwargs: dict | None = None):
        from .env import ACTION_REPS, STATE_REP, task_spec
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.per_shard = int(episodes_per_shard)
        spec = task_spec(task)
        if (self.root / "index.json").exists():
            self.index = read_index(self.root)
            for k, v in (("task", spec.name), ("control", control), ("image_size", image_size),
                         ("env_kwargs", env_kwargs or {})):
                if self.index.get(k, {} if k == "env_kwargs" else None) != v:
                    raise DatasetError(f"cannot resume {self.root / 'index.json'}: it has {k}="
                                       f"{self.index[k]!r}, requested {v!r}")
        else:
            self.index = {"format": FORMAT, "version": VERSION, "task": spec.name,
                          "gym_id": spec.gym_id, "control": control, "fps": fps,
                          "image_size": image_size, "state_rep": STATE_REP,
                          "action_reps": ACTION_REPS, "env_kwargs": env_kwargs or {},
                          "episodes": [], "shards": [], "failed_seeds": []}
        known = {s["file"] for s in self.index["shards"]}
        for f in self.root.iterdir():
            if f.name.endswith(".tmp") or (f.suffix == ".safetensors" and f.name not in known):
                f.unlink()
        self._buf: list[dict] = []
        self._failed: list[int] = []

    @property
    def done_seeds(self) -> set:
        return ({e["seed"] for e in self.index["episodes"]} | set(self.index["failed_seeds"]))

    def add(self, ep: dict) -> None:
        if ep["success"]:
            self._buf.append(ep)
        else:
            self._failed.append(int(ep["seed"]))
        if len(self._buf) >= self.per_shard:
            self.flush()

    def flush(self) -> None:
        """Write buffered episodes as one shard and update the index (no-op if empty)."""
        if not self._buf and not self._failed:
            return
        idx = self.index
        if self._buf:
            sid = len(idx["shards"])
            name = f"shard_{sid:05d}.safetensors"
            first = len(idx["episodes"])
            arrays = {k: np.concatenate([e[k] for e in self._buf]) for k in STEP_KEYS}
            arrays["episode"] = np.concatenate(
                [np.full(e["length"], first + i, np.int64) for i, e in enumerate(self._buf)])
            arrays["step"] = np.concatenate([np.arange(e["length"], dtype=np.int64)
                                             for e in self._buf])
            digest = write_shard(self.root / name, arrays)
            ids = []
            for i, e in enumerate(self._buf):
                idx["episodes"].append({"id": first + i, "seed": int(e["seed"]),
                                        "instruction": e["instruction"],
                                        "length": int(e["length"]), "shard": name})
                ids.append(first + i)
            idx["shards"].append({"file": name, "sha256": digest,
                                  "bytes": (self.root / name).stat().st_size, "episodes": ids})
        idx["failed_seeds"] = sorted(set(idx["failed_seeds"]) | set(self._failed))
        _atomic_write_bytes(self.root / "index.json", json.dumps(idx, indent=1).encode())
        self._buf, self._failed = [], []


class DemoDataset:
    """Training samples from one or more dataset directories.

    Args:
        root: a dataset directory or a list of them (e.g. one per task).
        horizon: H, length of the future action chunk.
        control: ``"relative"`` (A = 5) or ``"absolute"`` (A = 6) actions.
        data_fraction: keep the first ``ceil(fraction * E)`` episodes of each directory, ordered
            by seed (so 10% is a subset of 40% is a subset of 100%).
        obs_window: number of past frames in ``top``/``wrist`` (padded by repeating the first).
        verify: check shard checksums (default True).

    ``ds[i]`` (one sample per stored frame, i in [0, len(ds))) returns a dict of numpy arrays:
    ``top``/``wrist`` (obs_window, H, W, 3) uint8, ``state`` (6,) float32 (current),
    ``actions`` (H, A) float32 (the chunk starting at the current frame, padded past the
    episode end by repeating the last action), ``action_pad`` (H,) bool (True = padding),
    ``focus_xy`` (2, 2) float32, ``instruction`` str, ``task`` str, ``frame`` int, ``episode`` int.

    Whole-dataset arrays for feature caching: ``.top``, ``.wrist`` (N, H, W, 3), ``.state``
    (N, 6), ``.actions`` (N, A), ``.actions_relative``, ``.actions_absolute``, ``.focus_xy``
    (N, 2, 2), ``.frame_episode`` (N,), ``.episode_start``/``.episode_length`` (E,),
    ``.instructions``/``.tasks``/``.seeds`` (E,); ``frames()`` returns them in a dict and
    ``window_frames(i)``/``chunk_frames(i)`` give the frame indices sample i uses.
    Rotation rules: see the module docstring.
    """

    def __init__(self, root, horizon: int = 16, control: str = "relative",
                 data_fraction: float = 1.0, obs_window: int = 1, verify: bool = True):
        if control not in ("relative", "absolute"):
            raise ValueError(f"control must be 'relative' or 'absolute', got {control!r}")
        if not 0.0 < data_fraction <= 1.0:
            raise ValueError(f"data_fraction must be in (0, 1], got {data_fraction}")
        if horizon < 1 or obs_window < 1:
            raise ValueError(f"horizon and obs_window must be >= 1, got {horizon}, {obs_window}")
        roots = [root] if isinstance(root, (str, os.PathLike)) else list(root)
        self.horizon, self.control, self.obs_window = int(horizon), control, int(obs_window)
        cols = {k: [] for k in STEP_KEYS}
        starts, lengths, instr, tasks, seeds = [], [], [], [], []
        n = 0
        self.indexes = []
        for r in roots:
            idx = read_index(r)
            self.indexes.append(idx)
            eps = sorted(idx["episodes"], key=lambda e: e["seed"])
            keep = eps[:max(1, math.ceil(data_fraction * len(eps)))] if eps else []
            keep_ids = {e["id"] for e in keep}
            by_shard = {}
            for s in idx["shards"]:
                if keep_ids.intersection(s["episodes"]):
                    by_shard[s["file"]] = read_shard(Path(r) / s["file"],
                                                     s["sha256"] if verify else None)
            for e in keep:
                sh = by_shard[e["shard"]]
                sel = np.nonzero(sh["episode"] == e["id"])[0]
                if len(sel) != e["length"]:
                    raise DatasetError(f"{Path(r) / e['shard']}: episode {e['id']} has "
                                       f"{len(sel)} steps, index says {e['length']}")
                for k in STEP_KEYS:
                    cols[k].append(sh[k][sel])
                starts.append(n); lengths.append(e["length"]); n += e["length"]
                instr.append(e["instruction"]); tasks.append(idx["task"]); seeds.append(e["seed"])
        if n == 0:
            raise DatasetError(f"no episodes found in {roots}")
        kmax = max(c.shape[1] for c in cols["object_pos"])
        for k in ("object_pos", "object_yaw"):   # pad object slots across tasks with NaN
            cols[k] = [np.concatenate([c, np.full((c.shape[0], kmax - c.shape[1]) + c.shape[2:],
                                                  np.nan, c.dtype)], axis=1) for c in cols[k]]
        for k in STEP_KEYS:
            setattr(self, k, np.concatenate(cols[k]))
        self.actions = self.actions_relative if control == "relative" else self.actions_absolute
        self.episode_start = np.array(starts, np.int64)
        self.episode_length = np.array(lengths, np.int64)
        self.frame_episode = np.repeat(np.arange(len(starts)), lengths)
        self.instructions, self.tasks, self.seeds = instr, tasks, seeds

    def __len__(self) -> int:
        return len(self.frame_episode)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_start)

    def frames(self) -> dict:
        """All frames as arrays (see class docstring)."""
        return {"top": self.top, "wrist": self.wrist, "state": self.state,
                "actions": self.actions, "focus_xy": self.focus_xy,
                "frame_episode": self.frame_episode}

    def window_frames(self, i: int) -> np.ndarray:
        """(obs_window,) frame indices of sample i's observation window (oldest first)."""
        e = self.frame_episode[i]
        return np.maximum(np.arange(i - self.obs_window + 1, i + 1), self.episode_start[e])

    def chunk_frames(self, i: int):
        """((H,) frame indices of sample i's action chunk, (H,) bool padding mask)."""
        e = self.frame_episode[i]
        last = self.episode_start[e] + self.episode_length[e] - 1
        raw = np.arange(i, i + self.horizon)
        return np.minimum(raw, last), raw > last

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample index {i} out of range for {len(self)} samples")
        i %= len(self)
        w = self.window_frames(i)
        c, pad = self.chunk_frames(i)
        e = int(self.frame_episode[i])
        return {"top": self.top[w], "wrist": self.wrist[w], "state": self.state[i],
                "actions": self.actions[c], "action_pad": pad, "focus_xy": self.focus_xy[i],
                "instruction": self.instructions[e], "task": self.tasks[e],
                "frame": i, "episode": e}
