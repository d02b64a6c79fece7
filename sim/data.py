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
``failed_seeds``, ``env_kwargs``, ``sha256`` (digest of the rest, version 2); optional:
``recovery`` (true: recovery demonstrations) and ``expert_yaw_rate`` (radians per step: the
experts' largest yaw turn, when not the env's ``MAX_DYAW``).

Rotation rules of the stored arrays: ``state`` follows ``sim.STATE_REP``, the action arrays
``sim.ACTION_REPS``; ``focus_xy`` rows and ``object_pos[..., :2]`` are rho_1; ``top`` images
rotate, ``wrist`` images are invariant.

Safety: no pickle anywhere.  Every write goes through ``safeio.atomic_write`` (a uniquely named
temporary file in the directory, ``fsync``, ``os.replace``; a failing write -- e.g. disk full --
removes only its own temporary file), so readers see the previous file or the new one, never a
mix.  The index is the commit point: a shard is written first and becomes part of the dataset
when the index naming it has been replaced.  Digests: ``index.json`` carries a ``sha256`` of its
content (``safeio.write_json``); each shard's sha256 is listed in the index and the shard's
metadata also carries a safeio content digest (``safeio.sha256``), so ``read_shard`` verifies
even without the index.  Any mismatch, truncation or malformed content raises
:class:`DatasetError` (a ``safeio.IntegrityError``) naming the file.  Version-1 datasets (from
before the digests) are still read: their index has no digest and their shards are checked
against the index's sha256 only; resuming one rewrites its index as version 2.

Nothing here ever deletes a file.  A killed collection can leave a temporary file
(``.NAME.XXXXXXXX.tmp``) or a shard the index does not name; readers ignore both, a rerun
overwrites such a shard when it writes the shard of the same name, and temporary files are
reported (``DemoWriter.leftover_files``), not removed.  A directory holding anything but our
index, shards and temporary files is refused by the writer (:func:`inspect_dir`).

Seeds convention: demonstrations use seeds 0 .. 999_999 (``sim.TRAIN_SEED_MAX``); evaluation
uses seeds from ``sim.EVAL_SEED_BASE = 1_000_000``.

Why one file of over 500 lines: the on-disk format (writer, index, shards, their
validation) and its reader must agree field by field; they are kept side by side.
"""
from __future__ import annotations

import copy
import errno
import hashlib
import json
import math
import numbers
import os
import re
from pathlib import Path

import numpy as np

import safeio

FORMAT = "equivla-sim-demos"
VERSION = 2                    # 2: index.json carries a sha256 digest, shards a safeio digest
READ_VERSIONS = (1, 2)         # 1: written before the digests existed (still readable)
INDEX = "index.json"
STEP_KEYS = ("top", "wrist", "state", "actions_relative", "actions_absolute", "focus_xy",
             "object_pos", "object_yaw")
SHARD_KEYS = STEP_KEYS + ("episode", "step")
SHARD_RE = re.compile(r"shard_\d{5}\.safetensors")
# temporary files of this module's writes: safeio.atomic_write's ``.NAME.XXXXXXXX.tmp`` and the
# ``NAME.tmp`` of version 1; a killed run can leave one behind, nothing here ever deletes one
_TEMP_RE = re.compile(r"\.(?:index\.json|shard_\d{5}\.safetensors)\.[A-Za-z0-9_]+\.tmp"
                      r"|(?:index\.json|shard_\d{5}\.safetensors)\.tmp")
DIGEST_KEY = safeio.DIGEST_KEY
sha256_file = safeio.sha256_file


class DatasetError(safeio.IntegrityError):
    """A dataset file is missing, truncated, corrupted or inconsistent, or a directory is not a
    dataset of ours (the message names the file or directory).  A ``safeio.IntegrityError``
    (hence an ``OSError``)."""


def is_own_temp(name: str) -> bool:
    """Whether ``name`` is a temporary file name this module's writes use."""
    return bool(_TEMP_RE.fullmatch(name))


# ----------------------------------------------------------------------------- writing files


def _write_error(path, e: OSError) -> OSError:
    what = {errno.ENOSPC: "disk full (no space left on device)",
            errno.EDQUOT: "disk quota exceeded"}.get(e.errno, e.strerror or str(e))
    return OSError(e.errno, f"{what} while writing dataset file {path}; the files committed "
                            f"before it (index.json as it was and the shards it names) are intact: "
                            f"free space and rerun the same command to resume")


def _write_file(path: Path, data: bytes) -> None:
    """``safeio.atomic_write`` (unique temp name, removes only its own temp file), with an
    error message naming the file."""
    try:
        safeio.atomic_write(path, data)
    except OSError as e:
        raise _write_error(path, e) from e


def _parse_header(raw: bytes, path) -> tuple[dict, bytes]:
    if len(raw) < 8:
        raise DatasetError(f"dataset shard {path} is truncated ({len(raw)} bytes)")
    n = int.from_bytes(raw[:8], "little")
    if n > len(raw) - 8:
        raise DatasetError(f"dataset shard {path} is truncated or corrupted (header of {n} bytes, "
                           f"file of {len(raw)})")
    try:
        header = json.loads(raw[8:8 + n])
    except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
        raise DatasetError(f"dataset shard {path} has a corrupted header ({e})") from e
    if not isinstance(header, dict) or not isinstance(header.get("__metadata__", {}), dict):
        raise DatasetError(f"dataset shard {path} has a corrupted header")
    return header, raw[8 + n:]


def write_shard(path, arrays: dict) -> str:
    """Atomically write ``arrays`` (str -> np.ndarray) as a safetensors file whose metadata
    carries a content digest; returns the sha256 of the whole file."""
    from safetensors.numpy import save
    path = Path(path)
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    meta = {"format": FORMAT, "version": str(VERSION)}
    header, data = _parse_header(save(arrays, metadata=meta), path)
    header["__metadata__"] = {**meta, DIGEST_KEY: safeio.content_digest(header, data)}
    # safetensors writes the metadata in hash-map order (it differs from call to call); a
    # header with sorted keys makes a shard's bytes, hence its sha256, a function of its content
    hj = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    hj += b" " * (-len(hj) % 8)
    raw = len(hj).to_bytes(8, "little") + hj + data
    _write_file(path, raw)
    return hashlib.sha256(raw).hexdigest()


# ----------------------------------------------------------------------------- reading files


def _check_shard_arrays(path, sh: dict, image_size: int | None = None) -> None:
    missing = [k for k in SHARD_KEYS if k not in sh]
    if missing:
        raise DatasetError(f"dataset shard {path} lacks the arrays {missing}")
    n = len(sh["episode"])
    want = {"top": (n, None, None, 3), "wrist": (n, None, None, 3), "state": (n, 6),
            "actions_relative": (n, 5), "actions_absolute": (n, 6), "focus_xy": (n, 2, 2),
            "object_pos": (n, None, 3), "object_yaw": (n, None), "episode": (n,), "step": (n,)}
    if image_size is not None:
        want["top"] = want["wrist"] = (n, image_size, image_size, 3)
    for k, shape in want.items():
        got = sh[k].shape
        if len(got) != len(shape) or any(w is not None and g != w for g, w in zip(got, shape)):
            raise DatasetError(f"dataset shard {path}: array {k} has shape {got}, expected "
                               f"{tuple('*' if w is None else w for w in shape)}")
    if sh["object_pos"].shape[1] != sh["object_yaw"].shape[1] or sh["top"].shape != sh["wrist"].shape:
        raise DatasetError(f"dataset shard {path}: inconsistent shapes of object_pos/object_yaw "
                           f"or top/wrist")


def read_shard(path, sha256: str | None = None, verify: bool = True) -> dict:
    """Read a shard. With ``verify`` the content digest in its metadata is checked (required for
    version-2 shards; version-1 shards have none) and, if given, the file's ``sha256``.
    Raises ``DatasetError`` naming the file."""
    from safetensors.numpy import load
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset shard missing: {path}")
    raw = path.read_bytes()
    if verify and sha256 is not None and hashlib.sha256(raw).hexdigest() != sha256:
        raise DatasetError(f"checksum mismatch for dataset shard {path} (truncated or corrupted; "
                           f"expected sha256 {sha256[:12]}...)")
    header, data = _parse_header(raw, path)
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a {FORMAT} shard (format={meta.get('format')!r})")
    if verify:
        want = meta.get(DIGEST_KEY)
        if want is None:
            if meta.get("version") != "1":
                raise DatasetError(f"dataset shard {path} (version {meta.get('version')!r}) has no "
                                   f"content digest ({DIGEST_KEY}): corrupted")
        elif safeio.content_digest(header, data) != want:
            raise DatasetError(f"checksum mismatch for dataset shard {path}: the file is corrupted "
                               f"or truncated")
    try:
        sh = load(raw)
    except Exception as e:  # safetensors raises its own error types
        raise DatasetError(f"cannot parse dataset shard {path}: {e}") from e
    _check_shard_arrays(path, sh)
    return sh


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _check_index(idx: dict, p: Path) -> None:
    """Structure of an index (a digest shows integrity, not that the content makes sense)."""
    def bad(msg):
        raise DatasetError(f"dataset index {p}: {msg}")

    if idx.get("format") != FORMAT:
        bad(f"not a {FORMAT} index (format={idx.get('format')!r})")
    if idx.get("version") not in READ_VERSIONS:
        bad(f"unknown version {idx.get('version')!r} (this code reads versions {list(READ_VERSIONS)}; "
            f"a newer one needs newer code)")
    for k, typ in (("task", str), ("control", str), ("image_size", numbers.Integral),
                   ("episodes", list), ("shards", list), ("failed_seeds", list)):
        if not isinstance(idx.get(k), typ) or isinstance(idx.get(k), bool):
            bad(f"missing or malformed {k!r}")
    if idx["control"] not in ("relative", "absolute"):
        bad(f"control {idx['control']!r} is not 'relative' or 'absolute'")
    if idx["image_size"] < 1:
        bad(f"image_size {idx['image_size']!r} < 1")
    shards = {}
    for s in idx["shards"]:
        if not isinstance(s, dict) or not isinstance(s.get("file"), str):
            bad(f"malformed shard entry {s!r}")
        if not SHARD_RE.fullmatch(s["file"]):
            bad(f"shard file {s['file']!r} is not a shard_NNNNN.safetensors name in the dataset directory")
        if s["file"] in shards:
            bad(f"shard {s['file']} listed twice")
        if not (isinstance(s.get("sha256"), str) and len(s["sha256"]) == 64):
            bad(f"shard {s['file']} has no sha256")
        if not (isinstance(s.get("episodes"), list) and all(_is_int(i) for i in s["episodes"])):
            bad(f"shard {s['file']} has a malformed episode list")
        shards[s["file"]] = set(s["episodes"])
    ids = set()
    for e in idx["episodes"]:
        if not isinstance(e, dict):
            bad(f"malformed episode entry {e!r}")
        for k, ok in (("id", _is_int), ("seed", _is_int), ("instruction", lambda v: isinstance(v, str)),
                      ("length", lambda v: _is_int(v) and v >= 1), ("shard", lambda v: isinstance(v, str))):
            if not ok(e.get(k)):
                bad(f"episode entry {e!r} has a missing or malformed {k!r}")
        if e["id"] in ids:
            bad(f"episode id {e['id']} listed twice")
        ids.add(e["id"])
        if e["shard"] not in shards:
            bad(f"episode {e['id']} names shard {e['shard']!r}, which the index does not list")
        if e["id"] not in shards[e["shard"]]:
            bad(f"episode {e['id']} is not among the episodes of its shard {e['shard']}")


def read_index(root) -> dict:
    """Load, verify and validate ``root/index.json``.

    A version-2 index must carry its ``sha256`` digest (``safeio.write_json``) and it must match;
    a version-1 index (written before the digest existed) is accepted without one -- its shards
    are still checked against the sha256 it lists -- and is rewritten with a digest when a
    collection resumes it.  Raises ``DatasetError`` naming the file."""
    p = Path(root) / INDEX
    if not p.is_file():
        raise DatasetError(f"dataset index missing: {p}")
    try:
        idx = safeio.read_json(p, verify=True)
    except safeio.IntegrityError as e:
        try:  # succeeds only when the file parses and has no digest at all
            idx = safeio.read_json(p)
        except safeio.IntegrityError:
            raise DatasetError(f"cannot read dataset index {p}: {e}") from e
        if idx.get("format") == FORMAT and idx.get("version") != 1:
            raise DatasetError(f"dataset index {p} (version {idx.get('version')!r}) has no sha256 "
                               f"digest: it was edited or corrupted") from e
    _check_index(idx, p)
    return idx


def write_index(root, idx: dict) -> None:
    """Write ``root/index.json`` atomically with its digest (``safeio.write_json``)."""
    p = Path(root) / INDEX
    try:
        safeio.write_json(p, idx)
    except OSError as e:
        raise _write_error(p, e) from e


# ----------------------------------------------------------------------------- writing datasets


def inspect_dir(root) -> tuple[dict | None, list[str]]:
    """``(index or None, leftovers)`` of a directory a collection may write to.

    Fine: a missing or empty directory, or one holding only our ``index.json``, our shards
    ``shard_NNNNN.safetensors`` and our temporary files.  Anything else (other files,
    subdirectories, links, an index of another format or a corrupted one) raises
    ``DatasetError`` naming the directory and the entries: nothing is ever deleted to make room.
    ``leftovers`` are temporary files and unindexed shards of an interrupted earlier run (shards
    are overwritten when the same shard is written again; temporary files are left alone)."""
    root = Path(root)
    if not root.exists():
        return None, []
    if not root.is_dir():
        raise DatasetError(f"refusing to write a dataset to {root}: it exists and is not a directory")
    names = sorted(os.listdir(root))
    foreign = [n for n in names
               if (root / n).is_symlink() or not (root / n).is_file()
               or not (n == INDEX or SHARD_RE.fullmatch(n) or is_own_temp(n))]
    if foreign:
        shown = ", ".join(foreign[:20]) + (f" (and {len(foreign) - 20} more)" if len(foreign) > 20 else "")
        raise DatasetError(f"refusing to write a dataset to {root}: it holds {shown}, which "
                           f"sim.collect did not write (a dataset directory holds only {INDEX}, "
                           f"shard_NNNNN.safetensors and their temporary files); use an empty or "
                           f"new directory")
    index = None
    if INDEX in names:
        try:
            index = read_index(root)
        except DatasetError as e:
            raise DatasetError(f"refusing to write a dataset to {root}: {e}") from e
    known = {s["file"] for s in index["shards"]} if index else set()
    leftovers = [n for n in names if is_own_temp(n) or (SHARD_RE.fullmatch(n) and n not in known)]
    return index, leftovers


def check_resumable(root, index: dict, task: str, control: str, image_size: int,
                    env_kwargs: dict | None, recovery: bool = False, yaw_rate: float | None = None) -> None:
    """Raise ``DatasetError`` unless ``index`` was collected with these settings (an index
    without ``recovery`` holds ordinary demonstrations, one without ``expert_yaw_rate`` the
    experts' default turn rate)."""
    defaults = {"env_kwargs": {}, "recovery": False, "expert_yaw_rate": None}
    for k, v in (("task", task), ("control", control), ("image_size", image_size),
                 ("env_kwargs", env_kwargs or {}), ("recovery", bool(recovery)),
                 ("expert_yaw_rate", None if yaw_rate is None else float(yaw_rate))):
        have = index.get(k, defaults.get(k))
        if have != v:
            raise DatasetError(f"cannot resume {Path(root) / INDEX}: it has {k}={have!r}, "
                               f"requested {v!r}")


class DemoWriter:
    """Append successful episodes (dicts from ``sim.run_episode``) to a dataset directory.

    Episodes are buffered and written ``episodes_per_shard`` at a time (shard, then index, both
    atomic: the index is the commit point).  A new directory gets an empty index at once.
    Opening an existing dataset resumes it: the index must match ``task``, ``control``,
    ``image_size`` and ``env_kwargs``.  A directory holding anything but our files is refused
    (:func:`inspect_dir`); nothing is deleted.  The directory is locked (``flock``) while the
    writer is open, so two collections cannot interleave; call :meth:`close` (or use ``with``).
    """

    _lock_fd = None

    def __init__(self, root, task: str, control: str, image_size: int, fps: int,
                 episodes_per_shard: int = 25, env_kwargs: dict | None = None, recovery: bool = False,
                 yaw_rate: float | None = None):
        from .env import ACTION_REPS, STATE_REP, task_spec
        if not _is_int(episodes_per_shard) or episodes_per_shard < 1:
            raise ValueError(f"episodes_per_shard must be an integer >= 1, got {episodes_per_shard!r}")
        if control not in ACTION_REPS:
            raise ValueError(f"control must be 'relative' or 'absolute', got {control!r}")
        if not _is_int(image_size) or image_size < 1:
            raise ValueError(f"image_size must be an integer >= 1, got {image_size!r}")
        spec = task_spec(task)
        self.root = Path(root)
        self.per_shard = int(episodes_per_shard)
        self.write_failed = False
        self._lock_fd = None
        inspect_dir(self.root)  # refuse a foreign directory before creating anything
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock()
        try:
            index, _ = inspect_dir(self.root)  # again, now that we hold the lock
            if index is not None:
                check_resumable(self.root, index, spec.name, control, image_size, env_kwargs, recovery, yaw_rate)
                self.index = index
            else:
                self.index = {"format": FORMAT, "version": VERSION, "task": spec.name,
                              "gym_id": spec.gym_id, "control": control, "fps": fps,
                              "image_size": image_size, "state_rep": STATE_REP,
                              "action_reps": ACTION_REPS, "env_kwargs": env_kwargs or {},
                              "episodes": [], "shards": [], "failed_seeds": []}
                if recovery:  # recovery demonstrations (sim.experts.run_episode(recovery=True))
                    self.index["recovery"] = True
                if yaw_rate is not None:  # the experts' largest yaw turn per step (sim.experts.Expert)
                    self.index["expert_yaw_rate"] = float(yaw_rate)
                write_index(self.root, self.index)
        except BaseException:
            self.close()
            raise
        self._buf: list[dict] = []
        self._failed: list[int] = []

    def _lock(self) -> None:
        import fcntl
        fd = os.open(self.root, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatasetError(f"{self.root} is being written by another collection (it holds the "
                               f"directory's lock); wait for it to finish or use another directory")
        except OSError:  # pragma: no cover - file systems without flock: go on unlocked
            pass
        self._lock_fd = fd

    def close(self) -> None:
        """Release the directory lock (buffered episodes are not written: call flush first)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        self.close()

    def leftover_files(self) -> list[str]:
        """Our temporary files and the shards the index does not name, in the directory now:
        left by an interrupted run (or a shard whose index update failed); readers ignore them,
        a later shard of the same name overwrites such a shard, and they may be deleted by hand
        when no collection is running.  Nothing here deletes them."""
        known = {s["file"] for s in self.index["shards"]}
        return [n for n in sorted(os.listdir(self.root))
                if is_own_temp(n) or (SHARD_RE.fullmatch(n) and n not in known)]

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
        """Write buffered episodes as one shard and update the index (no-op if empty).  On an
        error nothing in memory changes and ``write_failed`` is set; what was committed
        before stays intact (a shard written but not yet indexed is overwritten next time)."""
        if not self._buf and not self._failed:
            return
        idx = copy.deepcopy(self.index)
        try:
            if self._buf:
                known = {s["file"] for s in idx["shards"]}
                sid = len(idx["shards"])
                while f"shard_{sid:05d}.safetensors" in known:
                    sid += 1
                name = f"shard_{sid:05d}.safetensors"
                first = max([e["id"] for e in idx["episodes"]], default=-1) + 1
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
            idx["version"] = VERSION
            write_index(self.root, idx)
        except BaseException:
            self.write_failed = True
            raise
        self.index = idx
        self._buf, self._failed = [], []


def _check_dataset_args(root, horizon, control, data_fraction, obs_window) -> list:
    """Check the arguments of :class:`DemoDataset`; returns the list of dataset directories."""
    if control not in ("relative", "absolute"):
        raise ValueError(f"control must be 'relative' or 'absolute', got {control!r}")
    if not (isinstance(data_fraction, numbers.Real) and not isinstance(data_fraction, bool)
            and 0.0 < data_fraction <= 1.0):
        raise ValueError(f"data_fraction must be a number in (0, 1], got {data_fraction!r}")
    for name, v in (("horizon", horizon), ("obs_window", obs_window)):
        if not _is_int(v) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    roots = [root] if isinstance(root, (str, os.PathLike)) else list(root)
    if not roots:
        raise ValueError("root: give at least one dataset directory")
    return roots


def _check_image_size(first, idx: dict, r):
    """``first`` = (image_size, directory) of the first dataset read (``None`` before it);
    refuses a directory ``r`` (index ``idx``) of another image size.  Returns the new ``first``."""
    if first is None:
        return (idx["image_size"], r)
    if idx["image_size"] != first[0]:
        raise DatasetError(f"datasets of different image sizes cannot be read together: "
                           f"{Path(first[1]) / INDEX} has image_size={first[0]}, "
                           f"{Path(r) / INDEX} has image_size={idx['image_size']}")
    return first


def _read_kept_episodes(r, idx: dict, data_fraction: float, verify: bool):
    """The first ``ceil(data_fraction * E)`` episodes of directory ``r`` by seed (index
    entries) and ``{shard file: checked shard arrays}`` of the shards holding them."""
    eps = sorted(idx["episodes"], key=lambda e: e["seed"])
    keep = eps[:max(1, math.ceil(data_fraction * len(eps)))] if eps else []
    keep_ids = {e["id"] for e in keep}
    by_shard = {}
    for s in idx["shards"]:
        if keep_ids.intersection(s["episodes"]):
            p = Path(r) / s["file"]
            sh = read_shard(p, s["sha256"], verify=verify)
            _check_shard_arrays(p, sh, idx["image_size"])
            by_shard[s["file"]] = sh
    return keep, by_shard


def _episode_rows(r, e: dict, sh: dict) -> np.ndarray:
    """The row indices of episode ``e`` (index entry) in its shard arrays ``sh``, checked
    against the index's length and for steps stored in order."""
    sel = np.nonzero(sh["episode"] == e["id"])[0]
    if len(sel) != e["length"]:
        raise DatasetError(f"{Path(r) / e['shard']}: episode {e['id']} has "
                           f"{len(sel)} steps, index says {e['length']}")
    if not np.array_equal(sh["step"][sel], np.arange(len(sel))):
        raise DatasetError(f"{Path(r) / e['shard']}: the steps of episode {e['id']} are "
                           f"not stored in order 0..{len(sel) - 1}")
    return sel


def _pad_object_slots(cols: dict) -> None:
    """Pad the per-episode ``object_pos`` (T, K, 3) / ``object_yaw`` (T, K) arrays in ``cols``
    to the largest object count K across tasks with NaN, in place."""
    kmax = max(c.shape[1] for c in cols["object_pos"])
    for k in ("object_pos", "object_yaw"):   # pad object slots across tasks with NaN
        cols[k] = [np.concatenate([c, np.full((c.shape[0], kmax - c.shape[1]) + c.shape[2:],
                                              np.nan, c.dtype)], axis=1) for c in cols[k]]


def long_axis_rows(task: str) -> list[int]:
    """The rows of :func:`focus_axis` that are defined for ``task`` (a simulator task name): 0 when
    its object to move has a long axis (``scene.KINDS[kind]["yaw_period"] == pi``: bar, marker), 1
    when its destination has one."""
    from . import scene as S
    from .env import task_spec
    spec = task_spec(task)
    return [row for row, slot in enumerate((spec.mover, spec.dest))
            if S.KINDS[spec.kinds[slot]]["yaw_period"] == math.pi]


def focus_axis(object_yaw: np.ndarray, episode_tasks: list, frame_episode: np.ndarray) -> np.ndarray:
    """``(N, 2, 2)`` float32 orientation targets of the object to move and its destination (rows,
    as ``focus_xy``): ``(cos 2 yaw, sin 2 yaw)`` -- a rho_2 vector, defined for objects with a
    long axis (``scene.KINDS[kind]["yaw_period"] == pi``: bar, marker) -- and NaN for every other
    kind (a square block's axis is ambiguous by pi/2, a pad has none).

    ``object_yaw`` (N, K) radians; ``episode_tasks`` the task name of each episode;
    ``frame_episode`` (N,) the episode of each frame.  Rotating a scene by theta adds theta to
    every yaw, so the rows rotate by 2 theta (rho_2)."""
    from .env import task_spec
    out = np.full((len(frame_episode), 2, 2), np.nan, np.float32)
    for name in sorted(set(episode_tasks)):
        try:
            spec, rows = task_spec(name), long_axis_rows(name)
        except ValueError:  # not one of the simulator's tasks (an imported dataset): no targets
            continue
        frames = np.isin(frame_episode, [e for e, t in enumerate(episode_tasks) if t == name])
        for row in rows:
            y = 2 * object_yaw[frames, (spec.mover, spec.dest)[row]].astype(np.float64)
            out[frames, row] = np.stack([np.cos(y), np.sin(y)], -1)
    return out


class DemoDataset:
    """Training samples from one or more dataset directories.

    Args:
        root: a dataset directory or a list of them (e.g. one per task).
        horizon: H, length of the future action chunk.
        control: ``"relative"`` (A = 5) or ``"absolute"`` (A = 6) actions.
        data_fraction: keep the first ``ceil(fraction * E)`` episodes of each directory, ordered
            by seed (so 10% is a subset of 40% is a subset of 100%).
        obs_window: number of past frames in ``top``/``wrist`` (padded by repeating the first).
        verify: check the shards' sha256 (from the index) and content digests (default True).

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
        roots = _check_dataset_args(root, horizon, control, data_fraction, obs_window)
        self.horizon, self.control, self.obs_window = int(horizon), control, int(obs_window)
        cols = {k: [] for k in STEP_KEYS}
        starts, lengths, instr, tasks, seeds = [], [], [], [], []
        n = 0
        self.indexes = []
        image_size = None
        for r in roots:
            idx = read_index(r)
            self.indexes.append(idx)
            image_size = _check_image_size(image_size, idx, r)
            keep, by_shard = _read_kept_episodes(r, idx, data_fraction, verify)
            for e in keep:
                sh = by_shard[e["shard"]]
                sel = _episode_rows(r, e, sh)
                for k in STEP_KEYS:
                    cols[k].append(sh[k][sel])
                starts.append(n); lengths.append(e["length"]); n += e["length"]
                instr.append(e["instruction"]); tasks.append(idx["task"]); seeds.append(e["seed"])
        if n == 0:
            raise DatasetError(f"no episodes found in {roots}")
        _pad_object_slots(cols)
        for k in STEP_KEYS:
            setattr(self, k, np.concatenate(cols[k]))
        self.actions = self.actions_relative if control == "relative" else self.actions_absolute
        self.episode_start = np.array(starts, np.int64)
        self.episode_length = np.array(lengths, np.int64)
        self.frame_episode = np.repeat(np.arange(len(starts)), lengths)
        self.instructions, self.tasks, self.seeds = instr, tasks, seeds
        self.focus_axis = focus_axis(self.object_yaw, tasks, self.frame_episode)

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
