"""Safe file I/O for everything the project writes: one atomic-write helper, digests
recorded on write and verified on every read, and multi-file directories committed by a
manifest written last.

It sits below ``sim`` and ``models`` (it imports neither, nor ``cyclic``), so every layer
uses the same rules:

* :func:`atomic_write` -- write to a uniquely named temporary file in the target's
  directory, ``fsync``, ``os.replace`` into place, ``fsync`` the directory.  A kill or a
  failing write (``OSError(ENOSPC)``: disk full) leaves the previous file intact and removes
  only the temporary file this call created.
* :func:`save_safetensors` / :func:`load_safetensors` -- a safetensors file whose metadata
  carries ``safeio.sha256``, a digest of its whole content (tensors and the rest of the
  header); a flipped byte anywhere, a truncation or a missing digest raises
  :class:`IntegrityError` naming the file.  Nothing is unpickled, ever.
* :func:`write_json` / :func:`read_json` -- JSON with an embedded ``"sha256"`` of its
  canonical form (checked on read when present, required with ``verify=True``).
* :func:`write_manifest` / :func:`read_manifest` -- a directory of files is complete and
  consistent exactly when its ``manifest.json`` (written last, atomically) names each file
  with its size and sha256 and every file matches.

>>> import tempfile, torch, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> _ = save_safetensors(d / "w.safetensors", {"a": torch.arange(3.0)}, {"note": "hi"})
>>> t, meta = load_safetensors(d / "w.safetensors")
>>> t["a"].tolist(), meta["note"]
([0.0, 1.0, 2.0], 'hi')
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Callable

__all__ = ["IntegrityError", "atomic_write", "atomic_write_text", "sha256_file", "sha256_bytes",
           "save_safetensors", "load_safetensors", "read_safetensors_metadata", "write_json", "read_json",
           "write_manifest", "read_manifest", "content_digest", "DIGEST_KEY", "MANIFEST"]

DIGEST_KEY = "safeio.sha256"   # safetensors metadata key of the content digest
MANIFEST = "manifest.json"


class IntegrityError(IOError):
    """A file is missing, truncated, corrupted or has no digest; the message names it."""


# ----------------------------------------------------------------------------- hashing


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------- atomic writes


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(str(d), os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path, data: bytes | Callable[[str], None]) -> Path:
    """Write ``data`` (bytes, or a function that writes the file at the path it is given)
    to ``path`` atomically: readers see the old file or the new one, never a mix.

    The temporary file ``.<name>.<random>.tmp`` lives in the target's directory (so the
    rename stays on one file system) and is the only file this function ever removes.
    Errors of the write (e.g. ``OSError(ENOSPC)``) propagate after that cleanup.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        if callable(data):
            os.close(fd)
            fd = -1
            data(tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        else:
            with os.fdopen(fd, "wb") as f:
                fd = -1
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; the result gets the usual mode
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def atomic_write_text(path, text: str) -> Path:
    return atomic_write(path, text.encode())


# ----------------------------------------------------------------------------- safetensors


def _canonical_header(header: dict) -> bytes:
    return json.dumps(header, sort_keys=True, separators=(",", ":")).encode()


def _split(raw: bytes, path) -> tuple[dict, memoryview]:
    """Parse a safetensors byte string into (header dict, data section); the data section is a
    view of ``raw``, not a copy (the feature caches are gigabytes)."""
    if len(raw) < 8:
        raise IntegrityError(f"{path}: truncated ({len(raw)} bytes), not a safetensors file")
    (n,) = struct.unpack("<Q", raw[:8])
    if n > len(raw) - 8:
        raise IntegrityError(f"{path}: truncated or corrupted (header of {n} bytes, file of {len(raw)})")
    try:
        header = json.loads(raw[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise IntegrityError(f"{path}: corrupted safetensors header ({e})") from e
    if not isinstance(header, dict):
        raise IntegrityError(f"{path}: corrupted safetensors header (not an object)")
    return header, memoryview(raw)[8 + n:]


def content_digest(header: dict, data: bytes) -> str:
    """The digest :func:`save_safetensors` records under ``DIGEST_KEY``: sha256 of the canonical
    header JSON without the digest entry, then the data section.  For writers of their own
    safetensors bytes (e.g. ``sim.data``'s numpy shards) that must verify the same way."""
    h = dict(header)
    meta = dict(h.get("__metadata__") or {})
    meta.pop(DIGEST_KEY, None)
    if meta:
        h["__metadata__"] = meta
    else:
        h.pop("__metadata__", None)
    d = hashlib.sha256(_canonical_header(h))
    d.update(data)
    return d.hexdigest()


def save_safetensors(path, tensors: dict, metadata: dict | None = None) -> str:
    """Write ``tensors`` (name -> torch.Tensor) atomically with a content digest in the
    metadata; returns the sha256 of the written file.  ``metadata`` values must be str."""
    import torch
    from safetensors.torch import save

    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    if DIGEST_KEY in meta:
        raise ValueError(f"metadata key {DIGEST_KEY!r} is reserved")
    clean = {}
    for k, v in tensors.items():
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"tensor {k!r} is a {type(v).__name__}, not a torch.Tensor")
        clean[k] = v.detach().contiguous().cpu()
    raw = save(clean, metadata=meta or None)
    header, data = _split(raw, path)
    meta[DIGEST_KEY] = content_digest(header, data)
    del raw, data  # one serialised copy alive at a time
    raw = save(clean, metadata=meta)
    atomic_write(path, raw)
    return sha256_bytes(raw)


def _read_verified(path) -> tuple[bytes, dict]:
    path = Path(path)
    if not path.is_file():
        raise IntegrityError(f"file missing: {path}")
    raw = path.read_bytes()
    header, data = _split(raw, path)
    meta = header.get("__metadata__") or {}
    want = meta.get(DIGEST_KEY)
    if want is None:
        raise IntegrityError(f"{path} has no content digest ({DIGEST_KEY}): it was not written by this "
                             f"project's safeio (or by an older version); rewrite it")
    if content_digest(header, data) != want:
        raise IntegrityError(f"checksum mismatch in {path}: the file is corrupted or truncated")
    return raw, {k: v for k, v in meta.items() if k != DIGEST_KEY}


def load_safetensors(path, device: str = "cpu") -> tuple[dict, dict]:
    """Read a :func:`save_safetensors` file after verifying its digest: ``(tensors, metadata)``."""
    from safetensors.torch import load

    raw, meta = _read_verified(path)
    try:
        tensors = load(raw)
    except Exception as e:  # safetensors raises its own error types
        raise IntegrityError(f"{path}: cannot parse safetensors data ({e})") from e
    if device != "cpu":
        tensors = {k: v.to(device) for k, v in tensors.items()}
    return tensors, meta


def read_safetensors_metadata(path) -> dict:
    """The (verified) metadata of a safetensors file, without building its tensors."""
    return _read_verified(path)[1]


# ----------------------------------------------------------------------------- JSON


def write_json(path, obj: dict, digest: bool = True) -> Path:
    """Write ``obj`` (a dict) as indented JSON atomically; with ``digest`` a ``"sha256"`` key
    holds the digest of the canonical JSON of the other keys."""
    if not isinstance(obj, dict):
        raise TypeError(f"write_json writes dicts, got {type(obj).__name__}")
    body = {k: v for k, v in obj.items() if k != "sha256"}
    if digest:
        body["sha256"] = sha256_bytes(_canonical_header(body))
    return atomic_write_text(path, json.dumps(body, indent=1) + "\n")


def read_json(path, verify: bool = False) -> dict:
    """Read a JSON object; its ``"sha256"`` (if any) is checked; ``verify=True`` requires one."""
    path = Path(path)
    if not path.is_file():
        raise IntegrityError(f"file missing: {path}")
    try:
        obj = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise IntegrityError(f"{path} is not valid JSON (truncated or corrupted): {e}") from e
    if not isinstance(obj, dict):
        raise IntegrityError(f"{path} does not hold a JSON object")
    want = obj.pop("sha256", None)
    if want is None:
        if verify:
            raise IntegrityError(f"{path} has no sha256 digest")
        return obj
    if sha256_bytes(_canonical_header(obj)) != want:
        raise IntegrityError(f"checksum mismatch in {path}: the file was edited or corrupted")
    return obj


# ----------------------------------------------------------------------------- manifests


def write_manifest(directory, files: list[str], extra: dict | None = None) -> dict:
    """Write ``directory/manifest.json`` naming ``files`` (relative names) with size and
    sha256 -- the commit point of a multi-file directory, so write it last."""
    d = Path(directory)
    entries = {}
    for name in files:
        p = d / name
        entries[name] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
    man = {"files": entries, **(extra or {})}
    write_json(d / MANIFEST, man)
    return man


def read_manifest(directory) -> dict:
    """Read and verify ``directory/manifest.json`` and every file it names (size + sha256);
    raises :class:`IntegrityError` naming the first missing or mismatching file."""
    d = Path(directory)
    man = read_json(d / MANIFEST, verify=True)
    files = man.get("files")
    if not isinstance(files, dict):
        raise IntegrityError(f"{d / MANIFEST} names no files")
    for name, e in files.items():
        p = d / name
        if not p.is_file():
            raise IntegrityError(f"{p} is missing (named by {d / MANIFEST})")
        if p.stat().st_size != e["bytes"]:
            raise IntegrityError(f"checksum mismatch in {p}: {p.stat().st_size} bytes, {d / MANIFEST} says "
                                 f"{e['bytes']} (truncated or edited)")
        if sha256_file(p) != e["sha256"]:
            raise IntegrityError(f"checksum mismatch in {p} (against {d / MANIFEST}): the file is corrupted")
    return man
