"""Deploy a policy's inference as one ``torch.export`` program (issue 22 item 3).

The program is :class:`PolicyProgram` -- the policy frozen by :func:`cyclic.export` (every
cyclic module replaced by plain torch modules holding the built weights) around
``Policy.predict_action_chunk`` -- traced by ``torch.export.export``:

    program(top (B, H, W, 3) uint8, wrist (B, H, W, 3) uint8, state (B, state_dim) float32,
            lang_ids (B, L) int64, lang_mask (B, L) bool, noise (B, horizon, action_dim) float32)
        -> action chunk (B, horizon, action_dim) float32, raw action units

with the policy's ``flow_steps`` Euler steps unrolled (fixed when exported), images in the
simulator's format, the instruction already tokenised (``policy.backbone.encode_text``: the
word tokenizer is Python and stays outside the graph; L = the tokenizer's ``max_len``), and the
flow noise as an input, so the program is deterministic.  The batch size is fixed at export
time (``batch``).  Value checks the eager policy makes (finite inputs, fitted normaliser) run in
:func:`program_inputs`, outside the graph.

Files: :func:`save_program` writes ``torch.export.save``'s ``.pt2`` archive (a zip: the graph
as JSON, the weights as raw tensor bytes) atomically.  ``torch.export.load`` unpickles any
payload the archive's own metadata marks as pickled (tensor subclasses, custom / opaque
objects -- ``torch.load(weights_only=False)`` / ``pickle.loads``), so a crafted ``.pt2`` can run
code on load: :func:`load_program` first reads the archive's payload configs and refuses one
with any pickled payload (a program exported here has none), then loads it.

Command line (a leaf script, ``tools/export_policy.py``: it renders a simulator observation for
the check, and ``models`` does not import ``sim``; outputs anywhere, the run is only read)::

    python3 -m tools.export_policy --run runs/main-grounded-s0 --out /tmp/policy.pt2 [--batch 1] [--onnx /tmp/policy.onnx]
    python3 -m tools.export_policy --check /tmp/policy.pt2 --run runs/main-grounded-s0 [--onnx /tmp/policy.onnx]

``--check`` reloads the program, renders an observation of the run's task in the simulator,
and prints (JSON) the max |exported - eager| of the action chunk and the median latency of
eager vs exported (and ONNX Runtime, with ``--onnx``).  Bad arguments exit with status 2.

Not offered: ``torch.jit.script`` of the policy (its inference takes Python dict observations,
numpy arrays, the Python text tokenizer and a dataclass config, none of which TorchScript
compiles; every plain module of ``cyclic.export`` scripts on its own, tests/test_export.py), and a
dynamic batch axis (the program's batch is fixed at export time: export one per batch size).
"""
from __future__ import annotations

import dataclasses
import io
import json
import os
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

__all__ = ["PolicyProgram", "export_policy", "program_inputs", "run_program", "save_program", "load_program",
           "check_archive", "export_onnx", "compare"]

INPUT_NAMES = ("top", "wrist", "state", "lang_ids", "lang_mask", "noise")


class PolicyProgram(nn.Module):
    """``forward(top, wrist, state, lang_ids, lang_mask, noise) -> (B, horizon, action_dim)``
    (layouts in the module docstring): ``policy.predict_action_chunk`` with an encoded instruction
    and the given noise.  ``policy`` is used as given (pass the :func:`cyclic.export` copy)."""

    def __init__(self, policy):
        super().__init__()
        for name, key in (("focus_oracle", "focus_xy"), ("axis_oracle", "focus_axis")):
            if getattr(policy.config, name):
                raise ValueError(f"a {name} policy reads privileged simulator state ({key}); it is a diagnostic "
                                 f"and is not exported")
        self.policy = policy

    def forward(self, top, wrist, state, lang_ids, lang_mask, noise):
        obs = {"top": top, "wrist": wrist, "state": state, "instruction": (lang_ids, lang_mask)}
        return self.policy.predict_action_chunk(obs, noise=noise)


def example_inputs(policy, batch: int = 1, seed: int = 0) -> tuple:
    """Random inputs of the program's layout for ``policy`` (batch ``batch``)."""
    g = torch.Generator().manual_seed(seed)
    S = policy.backbone.image_size
    ids, mask = policy.backbone.encode_text(["put the red block on the blue pad"] * batch)
    H, A = policy.chunk_shape
    return (torch.randint(0, 256, (batch, S, S, 3), dtype=torch.uint8, generator=g),
            torch.randint(0, 256, (batch, S, S, 3), dtype=torch.uint8, generator=g),
            torch.randn(batch, policy.state_dim, generator=g) * 0.1, ids, mask,
            torch.randn(batch, H, A, generator=g))


def export_policy(policy, batch: int = 1, flow_steps: int | None = None):
    """``torch.export.ExportedProgram`` of :class:`PolicyProgram` for a frozen copy of ``policy``
    (``cyclic.export``; the policy itself is not modified), batch size ``batch``, ``flow_steps``
    Euler steps (default: the policy's).  Raises ``ValueError`` for an unfitted normaliser, a bad
    batch or step count."""
    import cyclic
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
    policy._check_fitted()
    plain = cyclic.export(policy).eval()
    if flow_steps is not None:
        if isinstance(flow_steps, bool) or not isinstance(flow_steps, int) or not 1 <= flow_steps <= 1000:
            raise ValueError(f"flow_steps must be an integer in [1, 1000], got {flow_steps!r}")
        plain.config = dataclasses.replace(plain.config, flow_steps=flow_steps)
    prog, inputs = PolicyProgram(plain), example_inputs(policy, batch)
    with torch.no_grad():
        _warm_caches(prog, inputs)
        return torch.export.export(prog, inputs)


def _warm_caches(prog, inputs) -> None:
    """One eager call before tracing: cyclic's cached constant tables (token reassignment, patch
    centres, ...) are built from real tensors here.  Built first inside the trace they would be
    fake tensors (and the reassignment table's consistency check, a ``torch.equal``, cannot run on
    them: a DataDependentOutputException)."""
    prog(*inputs)


def program_inputs(policy, obs: dict, noise=None) -> tuple:
    """The program's input tuple from an observation dict (``top``/``wrist`` uint8 ``(B, H, W, 3)``
    numpy or torch, ``state`` ``(B, state_dim)``, ``instruction`` text or B texts) and ``noise``
    ``(B, horizon, action_dim)`` (or ``obs["noise"]``): the instruction tokenised, every value
    checked (the checks the eager policy makes, which the graph does not)."""
    def t(x, name, dtype):
        x = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be an array or tensor, got {type(x).__name__}")
        if dtype == torch.uint8 and x.dtype != torch.uint8:
            raise ValueError(f"{name} images must be uint8 (B, H, W, 3) for the exported program, got {x.dtype}")
        x = x.to(dtype)
        if x.is_floating_point() and not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf")
        return x
    top, wrist = t(obs["top"], "top", torch.uint8), t(obs["wrist"], "wrist", torch.uint8)
    state = t(obs["state"], "state", torch.float32)
    noise = obs.get("noise") if noise is None else noise
    if noise is None:
        raise ValueError("the exported program takes the flow noise as an input: pass noise (B, horizon, action_dim)")
    noise = t(noise, "noise", torch.float32)
    B = state.shape[0] if state.ndim == 2 else -1
    instr = obs["instruction"]
    instr = [instr] * B if isinstance(instr, str) else list(instr)
    ids, mask = policy.backbone.encode_text(instr)
    S, (H, A) = policy.backbone.image_size, policy.chunk_shape
    want = {"top": (B, S, S, 3), "wrist": (B, S, S, 3), "state": (B, policy.state_dim), "noise": (B, H, A)}
    for name, x in (("top", top), ("wrist", wrist), ("state", state), ("noise", noise)):
        if tuple(x.shape) != want[name]:
            raise ValueError(f"{name} must be {want[name]}, got {tuple(x.shape)}")
    if ids.shape[0] != B:
        raise ValueError(f"got {ids.shape[0]} instructions for a batch of {B}")
    return top, wrist, state, ids, mask, noise


def run_program(program, policy, obs: dict, noise=None) -> torch.Tensor:
    """Run an ``ExportedProgram`` on an observation (see :func:`program_inputs`): ``(B, H, A)``.
    The batch must be the one the program was exported for."""
    inputs = program_inputs(policy, obs, noise)
    with torch.no_grad():
        return program.module()(*inputs)


META_FILE = "equivla.json"


def save_program(program, path, meta: dict | None = None) -> Path:
    """``torch.export.save`` to ``path`` (a ``.pt2`` archive), atomically (temporary file + rename);
    ``meta`` (JSON) is stored as the archive's extra file ``equivla.json`` (:func:`program_meta`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.pt2")
    os.close(fd)
    try:
        torch.export.save(program, tmp, extra_files={META_FILE: json.dumps(meta or {})})
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 -> the permissions of an ordinary new file
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def check_archive(path) -> None:
    """Refuse a ``.pt2`` archive that would unpickle arbitrary objects on ``torch.export.load``:
    every payload config (``*.json`` under the archive's ``data/weights`` / ``data/constants``) must
    describe raw tensor bytes only (no ``use_pickle``, no custom / opaque object), and every
    ``.pt`` entry (the sample inputs, which torch loads with ``weights_only=True`` and, when that
    fails, retries with ``weights_only=False``) must load with the restricted unpickler.  Raises
    ``ValueError`` naming the file and the entry."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise ValueError(f"{path} is not a torch.export .pt2 archive: {e}") from e
    with zf:
        names = zf.namelist()
        if not any(n.endswith(".json") and "/models/" in n for n in names):
            raise ValueError(f"{path} is not a torch.export .pt2 archive (no serialized program)")
        for n in names:
            low = n.lower()
            if low.endswith((".pkl", ".pickle")) or "/custom_obj" in low or "/opaque_obj" in low:
                raise ValueError(f"{path}: archive entry {n} is a pickle; refusing to load")
            if low.endswith(".pt"):  # e.g. the sample inputs: torch.load falls back to weights_only=False
                try:
                    torch.load(io.BytesIO(zf.read(n)), weights_only=True)
                except Exception as e:  # noqa: BLE001 - any failure of the safe unpickler refuses the file
                    raise ValueError(f"{path}: archive entry {n} is not loadable with weights_only=True (it "
                                     f"would be unpickled unrestricted); refusing to load: {e}") from e
            if n.endswith(".json") and ("/weights/" in n or "/constants/" in n):
                cfg = json.loads(zf.read(n))
                for fqn, meta in (cfg.get("config") or {}).items():
                    if meta.get("use_pickle"):
                        raise ValueError(f"{path}: payload {fqn} in {n} is pickled; refusing to load")


def program_meta(path) -> dict:
    """The ``meta`` dict :func:`save_program` stored ({} when there is none)."""
    with zipfile.ZipFile(path) as zf:
        hits = [n for n in zf.namelist() if n.endswith("/" + META_FILE)]
        return json.loads(zf.read(hits[0])) if hits else {}


def load_program(path):
    """:func:`check_archive`, then ``torch.export.load``."""
    check_archive(path)
    return torch.export.load(str(path))


# ------------------------------------------------------------------------------------------- ONNX
def export_onnx(policy, path, batch: int = 1):
    """ONNX export of :class:`PolicyProgram` (frozen copy, ``torch.onnx.export(dynamo=True)``, needs
    the ``onnx`` and ``onnxscript`` packages) to ``path``.  Returns the path."""
    import cyclic
    policy._check_fitted()
    prog = PolicyProgram(cyclic.export(policy).eval())
    with torch.no_grad():
        _warm_caches(prog, example_inputs(policy, batch))
        onnx_program = torch.onnx.export(prog, example_inputs(policy, batch), dynamo=True,
                                         input_names=list(INPUT_NAMES), output_names=["actions"])
    onnx_program.save(str(path))
    return Path(path)


def onnx_session(path):
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = torch.get_num_threads()
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def run_onnx(session, inputs: tuple) -> torch.Tensor:
    feed = {n: x.numpy() for n, x in zip(INPUT_NAMES, inputs)}
    names = {i.name for i in session.get_inputs()}
    return torch.from_numpy(session.run(None, {k: v for k, v in feed.items() if k in names})[0])


# ------------------------------------------------------------------------------------------- command
def median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def compare(policy, program, obs: dict, repeats: int = 20, onnx_path=None) -> dict:
    """Max |exported - eager| of the action chunk on ``obs`` and median latencies (ms) of eager,
    the frozen copy in eager mode, and the exported program (and ONNX Runtime)."""
    import cyclic
    inputs = program_inputs(policy, obs)
    eager_obs = {k: v for k, v in obs.items() if k != "noise"}
    noise = inputs[-1]
    fwd = program.module()
    frozen = PolicyProgram(cyclic.export(policy).eval())
    with torch.no_grad():
        ref = policy.predict_action_chunk(eager_obs, noise=noise)
        got = fwd(*inputs)
        out = {"batch": int(noise.shape[0]), "max_abs_diff_exported": float((got - ref).abs().max()),
               "max_abs_diff_frozen": float((frozen(*inputs) - ref).abs().max())}
        t_eager = median_ms(lambda: policy.predict_action_chunk(eager_obs, noise=noise), repeats)
        t_frozen = median_ms(lambda: frozen(*inputs), repeats)
        t_exp = median_ms(lambda: fwd(*inputs), repeats)
    out.update(eager_ms=round(t_eager, 3), frozen_ms=round(t_frozen, 3), exported_ms=round(t_exp, 3),
               exported_over_eager=round(t_exp / t_eager, 3), frozen_over_eager=round(t_frozen / t_eager, 3))
    if onnx_path is not None:
        sess = onnx_session(onnx_path)
        got = run_onnx(sess, inputs)
        out["max_abs_diff_onnx"] = float((got - ref).abs().max())
        t_onnx = median_ms(lambda: run_onnx(sess, inputs), repeats)
        out.update(onnx_ms=round(t_onnx, 3), onnx_over_eager=round(t_onnx / t_eager, 3))
    return out
