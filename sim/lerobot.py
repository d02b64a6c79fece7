"""LeRobotDataset v3 out and in: export our demonstrations, import any v3 directory for training.

    python3 -m sim.lerobot export --data data/place-absolute --out /tmp/place-lerobot [--video]
    python3 -m sim.lerobot import --src /tmp/place-lerobot --cache-dir cache [--keys top=...,wrist=...]
    python3 train.py --lerobot /tmp/place-lerobot [--lerobot-keys ...] --control absolute ...

Needs the ``lerobot`` extra (``pip install -e ".[lerobot]"`` and, beside CPU torch 2.13,
``pip install --no-deps torchvision==0.16.2``: ``ledataset`` imports torchvision without
declaring it).  Every ``ledataset`` import happens inside the functions, so ``sim`` works without it.

**Export** (:func:`export`) writes a ``sim.data`` dataset as a LeRobotDataset v3 through
``ledataset``'s own writer (``create`` / ``add_frame`` / ``save_episode`` / ``finalize``), one
LeRobot episode per demonstration, ``fps`` = the index's ``fps``, the instruction as each frame's
task string.  Features (the role names on the left are those of ``--keys``):

=========  ===========================  ==========================================================
role       LeRobot key                  layout per frame
=========  ===========================  ==========================================================
top        ``observation.images.top``   (H, W, 3) uint8 image (PNG, lossless) or video (``--video``)
wrist      ``observation.images.wrist`` (H, W, 3) uint8, as ``top``
state      ``observation.state``        (6,) float32 ``[x, y, z, cos yaw, sin yaw, width]``
                                        (``sim.env.TabletopEnv.proprio``, ``sim.STATE_REP``)
action     ``action``                   the dataset's control mode: relative (5,) ``[dx, dy, dz,
                                        dyaw, grip]`` or absolute (6,) ``[x, y, z, cos yaw, sin yaw,
                                        grip]`` (``sim.ACTION_REPS``), the command executed after
                                        the observation of the same frame
focus      ``observation.focus_xy``     (4,) float32: xy of the object to move, then xy of its
                                        destination (``focus_xy`` rows); optional on import
=========  ===========================  ==========================================================

The export is atomic as a whole: it is written into a new temporary directory beside ``--out``
and renamed into place when complete; ``--out`` must not exist.

**Import** (:func:`import_dataset`) converts a v3 directory, read with ``ledataset``'s own reader
(``LeRobotDataset``), once into a ``sim.data`` dataset in ``CACHE_DIR/lerobot-<digest>``, the
digest being a sha256 over every file of the source plus the key mapping, so any change of the
source makes a new conversion.  Its features are checked first (:func:`check_features`, from
``meta/info.json`` alone, before anything is decoded): both cameras present, image or video, RGB,
square, of one size (and of the backbone's size when given); state of 6 numbers; action of 5
(relative) or 6 (absolute) numbers matching the requested control mode.  A mismatch raises
:class:`LeRobotFormatError` (a ``ValueError``) naming the key, the shape found and the one needed.
Each episode must carry one task string (``sim.data`` stores one instruction per episode).

What a foreign dataset lacks is stored as NaN and recorded in the index: without the ``focus``
feature ``focus_xy`` is NaN and the index says ``"focus_targets": false`` (``train.py`` then leaves
the auxiliary focus loss out, see :func:`has_focus_targets`); the action mode not stored is NaN;
there are no object poses (``object_pos`` (N, 0, 3), ``object_yaw`` (N, 0)).  The conversion is
written into a temporary directory beside its target and renamed into place (files via
``sim.data.write_shard`` / ``write_index``, hence ``safeio``); a concurrent conversion of the same
source that finished first wins and this one's temporary directory is removed.  Nothing else is
ever deleted.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from . import data as D
from .env import ACTION_REPS, STATE_REP

ROLES = ("top", "wrist", "state", "action", "focus")
DEFAULT_KEYS = {"top": "observation.images.top", "wrist": "observation.images.wrist",
                "state": "observation.state", "action": "action", "focus": "observation.focus_xy"}
CAMERAS = ("top", "wrist")
# names of the entries (sim.env: TabletopEnv.proprio and the action docstring); their lengths are
# the sizes a dataset must have
STATE_NAMES = ("x", "y", "z", "cos_yaw", "sin_yaw", "width")
ACTION_NAMES = {"relative": ("dx", "dy", "dz", "dyaw", "grip"),
                "absolute": ("x", "y", "z", "cos_yaw", "sin_yaw", "grip")}
FOCUS_NAMES = ("object_x", "object_y", "destination_x", "destination_y")
IMPORTED_TASK = "lerobot"          # the ``task`` of an imported dataset's index (not a sim task)
IMPORT_VERSION = 1                 # of this conversion; part of the cache key
EPISODES_PER_SHARD = 25
assert set(ACTION_NAMES) == set(ACTION_REPS)


class LeRobotFormatError(ValueError):
    """A LeRobot dataset (or a key mapping) does not fit the policy; the message says what."""


INSTALL_HINT = "pip install -e '.[lerobot]' && pip install --no-deps torchvision==0.16.2"


def require_ledataset():
    """Import ``ledataset``: ``ImportError`` saying how to install it when it is missing,
    ``RuntimeError`` when it is there but does not import (e.g. a torchvision built for another
    torch: "operator torchvision::nms does not exist")."""
    try:
        import ledataset  # noqa: F401
        from ledataset.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401
    except ImportError as e:
        raise ImportError(f"the LeRobot dataset format needs the 'lerobot' extra: {INSTALL_HINT} ({e})") from e
    except RuntimeError as e:
        raise RuntimeError(f"ledataset is installed but does not import ({e}); beside CPU torch 2.13 it needs "
                           f"torchvision 0.16.2: pip install --no-deps torchvision==0.16.2") from e


def parse_keys(spec: str | dict | None = None) -> dict:
    """The key mapping ``role -> LeRobot key``: :data:`DEFAULT_KEYS` updated by ``spec``, a string
    ``"top=observation.images.front,wrist=observation.images.hand"`` (or a dict).  Unknown roles or
    malformed pairs raise :class:`LeRobotFormatError`."""
    keys = dict(DEFAULT_KEYS)
    if not spec:
        return keys
    pairs = spec.items() if isinstance(spec, dict) else (p.partition("=")[::2] for p in str(spec).split(",") if p.strip())
    for role, key in pairs:
        role, key = str(role).strip(), str(key).strip()
        if role not in ROLES or not key:
            raise LeRobotFormatError(f"--lerobot-keys: {role}={key!r} is not ROLE=KEY with ROLE one of "
                                     f"{list(ROLES)} and a non-empty LeRobot feature key")
        keys[role] = key
    return keys


# ----------------------------------------------------------------------------- export


def _features(image_size: int, control: str, video: bool, keys: dict) -> dict:
    img = {"dtype": "video" if video else "image", "shape": (image_size, image_size, 3),
           "names": ["height", "width", "channels"]}
    return {keys["top"]: dict(img), keys["wrist"]: dict(img),
            keys["state"]: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
            keys["action"]: {"dtype": "float32", "shape": (len(ACTION_NAMES[control]),),
                             "names": list(ACTION_NAMES[control])},
            keys["focus"]: {"dtype": "float32", "shape": (len(FOCUS_NAMES),), "names": list(FOCUS_NAMES)}}


def _new_temp_dir(target: Path) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))


def export(data, out, video: bool = False, vcodec: str = "h264", repo_id: str | None = None,
           keys: str | dict | None = None) -> dict:
    """Write the ``sim.data`` dataset ``data`` as a LeRobotDataset v3 in ``out`` (must not exist).

    Frames per episode in stored order: images (H, W, 3) uint8, state (6,), action (A,) of the
    dataset's control mode, focus (4,), task = the episode's instruction.  ``video``: video
    features encoded with ``vcodec`` (lossy) instead of PNG images.  Returns a summary dict."""
    require_ledataset()
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise FileExistsError(f"--out {out} exists; the export writes a new directory (nothing is overwritten)")
    idx = D.read_index(data)
    control = idx["control"]
    ds = D.DemoDataset(str(data), horizon=1, control=control)
    keys = parse_keys(keys)
    tmp = _new_temp_dir(out)
    try:
        root = tmp / "dataset"
        lr = LeRobotDataset.create(repo_id or f"local/{out.name}", fps=int(idx.get("fps") or 10),
                                   features=_features(int(idx["image_size"]), control, video, keys),
                                   root=root, robot_type="equivla-sim", use_videos=video, vcodec=vcodec)
        for e in range(ds.num_episodes):
            s, n = int(ds.episode_start[e]), int(ds.episode_length[e])
            for i in range(s, s + n):
                lr.add_frame({keys["top"]: ds.top[i], keys["wrist"]: ds.wrist[i], keys["state"]: ds.state[i],
                              keys["action"]: ds.actions[i],
                              keys["focus"]: ds.focus_xy[i].reshape(-1).astype(np.float32),
                              "task": ds.instructions[e]})
            lr.save_episode(parallel_encoding=False)
        lr.finalize()
        os.rename(root, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)   # our own temporary directory (empty on success)
    return {"data": str(data), "out": str(out), "episodes": ds.num_episodes, "frames": len(ds),
            "control": control, "fps": int(idx.get("fps") or 10), "video": bool(video), "keys": keys}


# ----------------------------------------------------------------------------- checks


def _image_hw(key: str, ft: dict) -> tuple[int, int]:
    """``(H, W)`` of an image/video feature (shape (H, W, 3) or (3, H, W), by its names if given)."""
    shape, names = list(ft.get("shape") or []), ft.get("names")
    if len(shape) != 3:
        raise LeRobotFormatError(f"camera {key!r} has shape {shape}; expected 3 dimensions (H, W, 3)")
    if isinstance(names, (list, tuple)) and len(names) == 3 and "channels" in names:
        dims = dict(zip(names, shape))
        c, h, w = dims.get("channels"), dims.get("height"), dims.get("width")
    elif shape[-1] == 3:
        h, w, c = shape
    else:
        c, h, w = shape
    if c != 3:
        raise LeRobotFormatError(f"camera {key!r} has shape {shape}: {c} channels, the policy needs RGB (3)")
    return int(h), int(w)


def check_features(features: dict, keys: dict | None = None, control: str | None = None,
                   image_size: int | None = None) -> dict:
    """Check a LeRobot ``features`` dict (``meta/info.json``) against the policy's inputs.

    ``keys``: the mapping of :func:`parse_keys`; ``control``: the policy's control mode (None:
    whichever the action size gives); ``image_size``: the backbone's image side (None: any).
    Returns ``{"image_size", "control", "focus"}`` (focus: whether the focus feature is there).
    Raises :class:`LeRobotFormatError` naming the first misfit and what was expected."""
    keys = parse_keys(keys) if not isinstance(keys, dict) else keys
    have = sorted(k for k in features if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index"))
    hint = f" (the dataset has {have}; map keys with ROLE=KEY: train.py --lerobot-keys, sim.lerobot --keys)"
    sizes = {}
    for cam in CAMERAS:
        k = keys[cam]
        if k not in features:
            raise LeRobotFormatError(f"camera {cam!r}: feature {k!r} is missing{hint}")
        if features[k].get("dtype") not in ("image", "video"):
            raise LeRobotFormatError(f"camera {cam!r}: feature {k!r} has dtype {features[k].get('dtype')!r}, "
                                     f"expected 'image' or 'video'")
        h, w = _image_hw(k, features[k])
        if h != w:
            raise LeRobotFormatError(f"camera {cam!r}: feature {k!r} is {h}x{w} (H x W); the policy needs "
                                     f"square images (its rotations act on square grids)")
        sizes[cam] = h
    if sizes["top"] != sizes["wrist"]:
        raise LeRobotFormatError(f"cameras of different sizes: top {sizes['top']} px, wrist {sizes['wrist']} px; "
                                 f"the policy needs one size")
    if image_size is not None and sizes["top"] != image_size:
        raise LeRobotFormatError(f"images are {sizes['top']} px, the backbone takes {image_size} px")

    def vector(role: str) -> int:
        k = keys[role]
        if k not in features:
            raise LeRobotFormatError(f"{role}: feature {k!r} is missing{hint}")
        ft = features[k]
        shape = list(ft.get("shape") or [])
        if ft.get("dtype") not in ("float32", "float64") or len(shape) != 1:
            raise LeRobotFormatError(f"{role}: feature {k!r} is {ft.get('dtype')} of shape {shape}; "
                                     f"expected a float32 vector")
        return int(shape[0])

    n = vector("state")
    if n != len(STATE_NAMES):
        raise LeRobotFormatError(f"state: feature {keys['state']!r} has {n} entries; the policy needs "
                                 f"{len(STATE_NAMES)} {list(STATE_NAMES)} (sim.STATE_REP = {STATE_REP!r})")
    a = vector("action")
    modes = [m for m, names in ACTION_NAMES.items() if len(names) == a]
    if not modes:
        raise LeRobotFormatError(f"action: feature {keys['action']!r} has {a} entries; expected "
                                 + " or ".join(f"{len(v)} ({m}: {list(v)})" for m, v in ACTION_NAMES.items()))
    if control is not None and control not in modes:
        raise LeRobotFormatError(f"action: feature {keys['action']!r} has {a} entries, control {control!r} "
                                 f"needs {len(ACTION_NAMES[control])} {list(ACTION_NAMES[control])}; pass "
                                 f"--control {modes[0]} if the dataset's actions are {modes[0]}")
    focus = keys["focus"] in features
    if focus and vector("focus") != len(FOCUS_NAMES):
        raise LeRobotFormatError(f"focus: feature {keys['focus']!r} must have {len(FOCUS_NAMES)} entries "
                                 f"{list(FOCUS_NAMES)}")
    return {"image_size": sizes["top"], "control": control or modes[0], "focus": focus}


def read_info(src) -> dict:
    """``meta/info.json`` of a v3 directory (plain JSON; nothing decoded).  Raises
    :class:`LeRobotFormatError` when it is missing, malformed or not codebase version 3."""
    p = Path(src) / "meta" / "info.json"
    if not p.is_file():
        raise LeRobotFormatError(f"--lerobot {src}: {p} is missing (not a LeRobotDataset directory)")
    try:
        info = json.loads(p.read_text())
    except (ValueError, OSError) as e:
        raise LeRobotFormatError(f"--lerobot {src}: cannot read {p}: {e}") from e
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise LeRobotFormatError(f"--lerobot {src}: {p} has no 'features'")
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise LeRobotFormatError(f"--lerobot {src}: codebase_version {info.get('codebase_version')!r}, "
                                 f"this reader takes v3.x (convert older ones with ledataset's converter)")
    return info


def check_source(src, keys=None, control: str | None = None, image_size: int | None = None) -> dict:
    """:func:`read_info` + :func:`check_features` + the data files are there (plus ``fps`` and
    the episode count)."""
    info = read_info(src)
    got = check_features(info["features"], parse_keys(keys), control, image_size)
    # ledataset's reader downloads from the Hub what is missing locally: refuse instead
    for pattern in ("meta/tasks.parquet", "meta/episodes/*/*.parquet", "data/*/*.parquet"):
        if not any(Path(src).glob(pattern)):
            raise LeRobotFormatError(f"--lerobot {src}: no {pattern} (an incomplete or unfinalised dataset)")
    return {**got, "fps": info.get("fps"), "episodes": info.get("total_episodes")}


# ----------------------------------------------------------------------------- import


def source_digest(src, keys: dict) -> str:
    """sha256 over the source's files (relative path, size, bytes; sorted) and the key mapping."""
    src, h = Path(src), hashlib.sha256()
    h.update(json.dumps({"import_version": IMPORT_VERSION, "keys": keys}, sort_keys=True).encode())
    for p in sorted(q for q in src.rglob("*") if q.is_file()):
        h.update(f"{p.relative_to(src).as_posix()}:{p.stat().st_size};".encode())
        h.update(D.sha256_file(p).encode())
    return h.hexdigest()


def _to_uint8_hwc(x, key: str) -> np.ndarray:
    """A frame from ``ledataset``'s reader, (3, H, W) float in [0, 1], as (H, W, 3) uint8."""
    a = np.asarray(x.numpy() if hasattr(x, "numpy") else x, dtype=np.float32)
    if a.ndim != 3 or a.shape[0] != 3:
        raise LeRobotFormatError(f"{key}: the reader gave an image of shape {a.shape}, expected (3, H, W)")
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8).transpose(1, 2, 0)


def _frames(reader, src):
    """The frames of ``src`` in stored order (dicts of ``ledataset``'s reader); an error of the
    reader (a corrupted parquet or video file, ...) becomes a :class:`LeRobotFormatError`."""
    try:
        lr = reader(f"local/{Path(src).name}", root=src, video_backend="pyav")
        n = len(lr)
    except Exception as e:
        raise LeRobotFormatError(f"--lerobot {src}: ledataset cannot read it: {type(e).__name__}: {e}") from e
    for i in range(n):
        try:
            it = lr[i]
        except Exception as e:
            raise LeRobotFormatError(f"--lerobot {src}: ledataset cannot read frame {i}: "
                                     f"{type(e).__name__}: {e}") from e
        yield it


def _read_episodes(src, keys: dict, focus: bool) -> dict:
    """Every frame of ``src`` through ``LeRobotDataset``, grouped by episode: ``{episode index:
    {"top"/"wrist": [(H, W, 3) uint8], "state": [(6,)], "action": [(A,)], "focus": [(4,)],
    "task": set of str, "frame": [int]}}``."""
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
    eps: dict = {}
    for it in _frames(LeRobotDataset, src):
        e = eps.setdefault(int(it["episode_index"]), {"top": [], "wrist": [], "state": [], "action": [],
                                                       "focus": [], "task": set(), "frame": []})
        for cam in CAMERAS:
            e[cam].append(_to_uint8_hwc(it[keys[cam]], keys[cam]))
        for role in ("state", "action") + (("focus",) if focus else ()):
            e[role].append(np.asarray(it[keys[role]], dtype=np.float32).reshape(-1))
        e["task"].add(str(it["task"]))
        e["frame"].append(int(it["frame_index"]))
    if not eps:
        raise LeRobotFormatError(f"--lerobot {src}: the dataset holds no frames")
    return eps


def _episode_arrays(src, ep_id: int, e: dict, control: str, focus: bool) -> dict:
    """The ``sim.data.STEP_KEYS`` arrays of one episode (frames sorted by frame index)."""
    if len(e["task"]) != 1:
        raise LeRobotFormatError(f"--lerobot {src}: episode {ep_id} has {len(e['task'])} task strings "
                                 f"{sorted(e['task'])[:3]}; sim.data stores one instruction per episode")
    order = np.argsort(e["frame"], kind="stable")
    if not np.array_equal(np.asarray(e["frame"])[order], np.arange(len(order))):
        raise LeRobotFormatError(f"--lerobot {src}: episode {ep_id}'s frame indices are not 0..{len(order) - 1}")
    n = len(order)
    act = np.stack(e["action"])[order]
    nan = {m: np.full((n, len(v)), np.nan, np.float32) for m, v in ACTION_NAMES.items()}
    nan[control] = act
    return {"top": np.stack(e["top"])[order], "wrist": np.stack(e["wrist"])[order],
            "state": np.stack(e["state"])[order], "actions_relative": nan["relative"],
            "actions_absolute": nan["absolute"],
            "focus_xy": (np.stack(e["focus"])[order].reshape(n, 2, 2) if focus
                         else np.full((n, 2, 2), np.nan, np.float32)),
            "object_pos": np.zeros((n, 0, 3), np.float32), "object_yaw": np.zeros((n, 0), np.float32)}


def _write_native(tmp: Path, src, eps: dict, control: str, image_size: int, fps, focus: bool,
                  keys: dict, digest: str) -> None:
    """``eps`` (of :func:`_read_episodes`) as a ``sim.data`` dataset in the directory ``tmp``."""
    index = {"format": D.FORMAT, "version": D.VERSION, "task": IMPORTED_TASK, "gym_id": None,
             "control": control, "fps": fps, "image_size": image_size, "state_rep": STATE_REP,
             "action_reps": ACTION_REPS, "env_kwargs": {}, "episodes": [], "shards": [], "failed_seeds": [],
             "focus_targets": bool(focus),
             "source": {"lerobot": str(Path(src).resolve()), "sha256": digest, "keys": keys}}
    ids = sorted(eps)
    for s in range(0, len(ids), EPISODES_PER_SHARD):
        name = f"shard_{s // EPISODES_PER_SHARD:05d}.safetensors"
        part = [(i, _episode_arrays(src, i, eps[i], control, focus)) for i in ids[s:s + EPISODES_PER_SHARD]]
        arrays = {k: np.concatenate([a[k] for _, a in part]) for k in D.STEP_KEYS}
        arrays["episode"] = np.concatenate([np.full(len(a["state"]), i, np.int64) for i, a in part])
        arrays["step"] = np.concatenate([np.arange(len(a["state"]), dtype=np.int64) for _, a in part])
        sha = D.write_shard(tmp / name, arrays)
        for i, a in part:
            index["episodes"].append({"id": i, "seed": i, "instruction": next(iter(eps[i]["task"])),
                                      "length": len(a["state"]), "shard": name})
        index["shards"].append({"file": name, "sha256": sha, "bytes": (tmp / name).stat().st_size,
                                "episodes": [i for i, _ in part]})
    D.write_index(tmp, index)


def import_dataset(src, cache_dir, keys=None, control: str | None = None, image_size: int | None = None,
                   log=print) -> Path:
    """The ``sim.data`` dataset directory converted from the v3 directory ``src`` (converted now
    unless ``CACHE_DIR/lerobot-<digest>`` already holds it).  Features are checked first
    (:func:`check_source`; same arguments); raises :class:`LeRobotFormatError` on a misfit."""
    keys = parse_keys(keys)
    got = check_source(src, keys, control, image_size)
    require_ledataset()
    digest = source_digest(src, keys)
    target = Path(cache_dir) / f"lerobot-{digest[:20]}"
    if (target / D.INDEX).is_file():
        D.read_index(target)  # verified
        log(f"lerobot: {src} already converted -> {target}")
        return target
    log(f"lerobot: converting {src} ({got['episodes']} episodes, {got['image_size']} px, {got['control']} "
        f"actions{'' if got['focus'] else ', no focus targets'}) -> {target}")
    eps = _read_episodes(src, keys, got["focus"])
    tmp = _new_temp_dir(target)
    try:
        _write_native(tmp, src, eps, got["control"], got["image_size"], got["fps"], got["focus"], keys, digest)
        try:
            os.rename(tmp, target)
        except OSError:
            if not (target / D.INDEX).is_file():  # not a concurrent conversion that finished first
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)   # our own temporary directory
    return target


def has_focus_targets(dataset) -> bool:
    """Whether every index of a ``sim.data.DemoDataset`` has focus targets (an imported dataset
    without the focus feature says ``"focus_targets": false``)."""
    return all(idx.get("focus_targets", True) for idx in dataset.indexes)


# ----------------------------------------------------------------------------- command line


def main(argv=None):
    p = argparse.ArgumentParser(prog="python3 -m sim.lerobot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="a sim.data dataset -> a LeRobotDataset v3 directory")
    e.add_argument("--data", required=True, help="sim.data dataset directory (from python3 -m sim.collect)")
    e.add_argument("--out", required=True, help="new LeRobotDataset directory (must not exist)")
    e.add_argument("--video", action="store_true", help="video features (lossy) instead of PNG images")
    e.add_argument("--vcodec", default="h264", help="video codec with --video (h264, hevc, libsvtav1)")
    e.add_argument("--repo-id", default=None, help="repo id recorded in the dataset (default: local/<out name>)")
    e.add_argument("--keys", default=None, help="ROLE=KEY,... to write other keys (roles: %s)" % ", ".join(ROLES))
    i = sub.add_parser("import", help="a LeRobotDataset v3 directory -> a cached sim.data dataset")
    i.add_argument("--src", required=True, help="LeRobotDataset v3 directory")
    i.add_argument("--cache-dir", default="cache", help="where the converted dataset is kept (default: cache)")
    i.add_argument("--keys", default=None, help="ROLE=KEY,... (roles: %s; defaults: %s)"
                   % (", ".join(ROLES), ", ".join(f"{r}={k}" for r, k in DEFAULT_KEYS.items())))
    i.add_argument("--control", default=None, choices=list(ACTION_REPS), help="required action mode")
    a = p.parse_args(argv)
    try:
        if a.cmd == "export":
            print(json.dumps(export(a.data, a.out, a.video, a.vcodec, a.repo_id, a.keys)))
        else:
            print(import_dataset(a.src, a.cache_dir, a.keys, a.control, log=lambda m: print(m, file=sys.stderr)))
    except (LeRobotFormatError, D.DatasetError, FileExistsError, ImportError, RuntimeError) as err:
        p.exit(2, f"{p.prog}: error: {err}\n")


if __name__ == "__main__":
    main()
