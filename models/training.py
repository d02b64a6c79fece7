"""Training infrastructure that ``train.py`` reads in one line each: the training-state
checkpoint (atomic as a whole, verified on read) and the non-finite guard.

Layout of a run's checkpoint directory ``OUT/checkpoint``::

    latest.json               # {"step", "dir"} + sha256, replaced atomically: the commit point
    step-000250/              # one complete checkpoint, renamed into place when finished
        policy/               # models.policy.save_pretrained: config.json, model.safetensors, manifest.json
        optim.safetensors     # the optimizer's tensors (safeio digest)
        ema.safetensors       # only with train.py --ema: the moving average of the trainable weights
        state.json            # step, training config, optimizer scalars and param groups, data digest
        manifest.json         # sizes + sha256 of optim.safetensors and state.json, written last

A checkpoint is written into ``.step-NNNNNN.<random>.tmp`` and renamed to ``step-NNNNNN``;
only then is ``latest.json`` switched to it, and only after that are the superseded step
directories removed (only those whose manifest carries this module's format tag).  A kill at
any point leaves ``latest.json`` naming a complete, verified checkpoint.  Non-finite tensors
are refused before anything is written.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist

import safeio

from .policy import Policy, from_pretrained, save_pretrained

__all__ = ["NonFiniteError", "check_finite_step", "save_training_state", "load_training_state", "latest_checkpoint",
           "CHECKPOINT_DIR", "policy_of_run", "StageLog",
           "keep_metrics_until", "setup_distributed"]

CHECKPOINT_DIR = "checkpoint"
LATEST = "latest.json"
FORMAT = "equivla-training-checkpoint"


def _is_ours(d: Path) -> bool:
    """A step directory this module wrote (its manifest carries our format tag)."""
    try:
        return safeio.read_json(d / safeio.MANIFEST, verify=True).get("format") == FORMAT
    except (OSError, ValueError):
        return False


class NonFiniteError(FloatingPointError):
    """The loss or the gradients of a training step are NaN or inf (message names the step)."""


def check_finite_step(step: int, loss: torch.Tensor, grad_norm: torch.Tensor) -> None:
    """Raise :class:`NonFiniteError` naming ``step`` when the loss or the gradient norm (the
    value ``clip_grad_norm_`` returns: inf/NaN iff some gradient is) is not finite -- called
    before ``optimizer.step()``, so the weights and every checkpoint stay finite."""
    lv, gv = float(loss.detach()), float(grad_norm)
    if not (math.isfinite(lv) and math.isfinite(gv)):
        raise NonFiniteError(f"non-finite training step {step}: loss {lv}, gradient norm {gv}; the optimizer "
                             f"step was not taken and the last checkpoint is untouched (lower --lr, check the data)")


def _optim_tensors(opt: torch.optim.Optimizer) -> tuple[dict, dict, list]:
    sd = opt.state_dict()
    flat, scalars = {}, {}
    for pi, st in sd["state"].items():
        for k, v in st.items():
            (flat if torch.is_tensor(v) else scalars)[f"{pi}.{k}"] = v
    return flat, scalars, sd["param_groups"]


def latest_checkpoint(out) -> Path | None:
    """The step directory ``OUT/checkpoint/latest.json`` names, or None when there is none."""
    root = Path(out) / CHECKPOINT_DIR
    if not (root / LATEST).exists():
        return None
    latest = safeio.read_json(root / LATEST, verify=True)
    d = root / str(latest["dir"])
    if not d.is_dir():
        raise safeio.IntegrityError(f"{root / LATEST} names {d}, which does not exist")
    return d


def save_training_state(out, policy: Policy, opt: torch.optim.Optimizer, step: int, state: dict,
                        run_config: dict, ema: list[torch.Tensor] | None = None) -> Path:
    """Write the checkpoint of ``step`` (see the module docstring) and make it the latest.

    ``state`` (JSON-serialisable: e.g. the data digest) is stored in ``state.json`` beside the
    step and the optimizer's scalars; ``run_config`` goes into the policy directory
    (``policy.run_config`` after loading); ``ema`` (one tensor per trainable parameter, in
    ``policy.parameters()`` order) into ``ema.safetensors``."""
    root = Path(out) / CHECKPOINT_DIR
    root.mkdir(parents=True, exist_ok=True)
    flat, scalars, groups = _optim_tensors(opt)
    bad = [k for k, v in flat.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if ema is not None and not all(torch.isfinite(e).all() for e in ema):
        bad.append("ema")
    if bad:
        raise NonFiniteError(f"refusing to checkpoint step {step}: optimizer state {bad[:3]} is not finite")
    prev = latest_checkpoint(out)
    name = f"step-{step:06d}"
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{name}.", suffix=".tmp"))
    try:
        save_pretrained(policy, tmp / "policy", extra={"run": run_config})
        safeio.save_safetensors(tmp / "optim.safetensors", flat)
        files = ["optim.safetensors", "state.json"]
        if ema is not None:
            safeio.save_safetensors(tmp / "ema.safetensors", {str(i): e.detach().cpu() for i, e in enumerate(ema)})
            files.append("ema.safetensors")
        safeio.write_json(tmp / "state.json", {"step": int(step), "optim_scalars": scalars, "param_groups": groups,
                                               **state})
        safeio.write_manifest(tmp, files, {"step": int(step), "format": FORMAT})
        final = root / name
        if final.exists():  # the same step saved again (a resumed run): only if it is ours
            if final == prev:
                raise FileExistsError(f"{final} is the latest checkpoint; not overwriting it")
            if not _is_ours(final):
                raise FileExistsError(f"{final} exists and is not a checkpoint of this trainer; move it away")
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp)
        raise
    safeio.write_json(root / LATEST, {"step": int(step), "dir": name})
    # the previous checkpoint, and any step directory a killed run renamed into place but never
    # made the latest: written by this function (format tag), superseded now
    # (renamed to a ".step-NNNNNN.<random>.del" name first, so a kill inside rmtree leaves a
    # directory only this function names, removed by the next call, not a half-deleted step-*
    # without its manifest that would no longer look like ours)
    for d in sorted(root.glob("step-*")):
        if d != final and d.is_dir() and _is_ours(d):
            trash = Path(tempfile.mkdtemp(dir=root, prefix=f".{d.name}.", suffix=".del"))
            d.rename(trash / d.name)
    for t in sorted(root.glob(".step-*.del")):
        if t.is_dir():
            shutil.rmtree(t)
    return final


def load_training_state(out, device="cpu") -> tuple[Policy, dict, dict] | None:
    """``(policy, optimizer_state_dict, state)`` of the latest checkpoint of run ``out``, every
    file verified (``safeio.IntegrityError`` names a corrupted one), or None without one.
    ``state["ema"]``: the moving-average tensors (a list), or None when the run kept none."""
    d = latest_checkpoint(out)
    if d is None:
        return None
    manifest = safeio.read_manifest(d)
    policy = from_pretrained(d / "policy", device=device)
    state = safeio.read_json(d / "state.json", verify=True)
    state["ema"] = None
    if "ema.safetensors" in manifest.get("files", {}):
        e, _ = safeio.load_safetensors(d / "ema.safetensors", device=str(device))
        state["ema"] = [e[str(i)] for i in range(len(e))]
    flat, _ = safeio.load_safetensors(d / "optim.safetensors", device=str(device))
    per: dict = {}
    for key, v in list(flat.items()) + list(state.pop("optim_scalars").items()):
        pi, k = key.split(".", 1)
        per.setdefault(int(pi), {})[k] = v
    return policy, {"state": per, "param_groups": state.pop("param_groups")}, state


class StageLog:
    """Wall time per stage of a run, appended as JSON lines to ``OUT/log.jsonl``
    (``{"event": "stage", "stage", "seconds", **info}``) and printed as a table at the end.

    >>> import tempfile; log = StageLog(tempfile.mkdtemp())
    >>> with log.stage("data"):
    ...     pass
    >>> [r["stage"] for r in log.rows]
    ['data']
    """

    def __init__(self, out, enabled: bool = True):
        self.path, self.enabled, self.rows, self._time = Path(out) / "log.jsonl", enabled, [], time.perf_counter
        self.t0 = self._time()

    def event(self, **fields) -> None:
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(fields) + "\n")

    def stage(self, name: str, **info):
        @contextlib.contextmanager
        def run():
            t = self._time()
            yield info
            row = {"stage": name, "seconds": round(self._time() - t, 2), **info}
            self.rows.append(row)
            self.event(event="stage", **row)
        return run()

    def elapsed(self) -> float:
        return self._time() - self.t0

    def table(self) -> str:
        total = self.elapsed()
        lines = [f"{'stage':<12} {'seconds':>9} {'share':>6}"]
        for r in self.rows:
            lines.append(f"{r['stage']:<12} {r['seconds']:>9.1f} {100 * r['seconds'] / max(total, 1e-9):>5.0f}%")
        lines.append(f"{'total':<12} {total:>9.1f}")
        return "\n".join(lines)


def keep_metrics_until(path: Path, step: int) -> None:
    """Rewrite ``metrics.jsonl`` (atomically) without the lines logged after ``step``, so a
    resumed run's log has each step once."""
    path = Path(path)
    if not path.exists():
        return
    lines = path.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            pass  # a line cut by a kill
    if len(keep) != len(lines):
        safeio.atomic_write_text(path, "".join(x + "\n" for x in keep))


def setup_distributed(device: str, batch_size: int) -> tuple[bool, int, int]:
    """DDP when torchrun's environment is set (gloo on CPU, nccl on CUDA, one device per local
    rank): ``(ddp, rank, world)``; the global batch must split evenly across the processes."""
    if not ("RANK" in os.environ and "WORLD_SIZE" in os.environ):
        return False, 0, 1
    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    if device.startswith("cuda"):
        torch.cuda.set_device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    torch.set_num_threads(max(1, (os.cpu_count() or 2) // world))
    if batch_size % world:
        raise SystemExit(f"--batch-size {batch_size} must be divisible by the number of processes {world}")
    return True, rank, world


def policy_of_run(run, device="cpu") -> Policy:
    """The policy of a run directory -- ``RUN/policy``, or the latest checkpoint's policy of a
    run stopped before its end -- or of a policy directory itself; always through
    :func:`models.from_pretrained` (every file verified, nothing outside the directory read).
    ``policy.run_config["run"]`` is the run's training config."""
    run = Path(run)
    if (run / "policy").is_dir():
        d = run / "policy"
    elif (run / CHECKPOINT_DIR).is_dir():
        d = latest_checkpoint(run)
        if d is None:
            raise FileNotFoundError(f"{run / CHECKPOINT_DIR} holds no finished checkpoint")
        d = d / "policy"
    elif (run / "config.json").is_file() and (run / safeio.MANIFEST).is_file():
        d = run
    else:
        raise FileNotFoundError(f"{run} is not a training run directory (no policy/ or checkpoint/) "
                                f"nor a policy directory")
    return from_pretrained(d, device=device)
