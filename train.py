"""Train an EquiVLA-family policy on the tabletop demonstrations.  One readable file.

    python train.py                                   # embedded default: EquiVLA, C_8, task "place"
    python train.py --variant baseline --steps 2000 --out runs/baseline
    torchrun --nproc_per_node=2 train.py --steps 500  # DDP (gloo on CPU, nccl on CUDA)

Reading order: configuration -> distributed setup -> data (collected if missing) ->
frozen backbone (pretrained if missing) -> per-frame feature cache -> model and
optimizer -> checkpoint/resume -> the training loop -> a short evaluation.

Checkpoints (``OUT/ckpt/``) are ``model.safetensors`` + ``optim.safetensors`` +
``state.json`` (config, step, RNG seeds), written atomically (temp file + rename).
Rerunning the same command, or ``--resume``, continues from the last checkpoint; a
checkpoint of another variant, group order or architecture is refused.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file

# ----------------------------------------------------------------------------- config


@dataclass
class Config:
    variant: str = "equivla"          # baseline | equiactor | equivla
    group_order: int = 8              # u of C_u
    tasks: str = "place"              # comma-separated task names, or "all" (place, pick_place, stack, align)
    control: str = "relative"         # relative | absolute
    data_fraction: float = 1.0        # fraction of demos per task (sample-efficiency runs)
    episodes: int = 100               # demonstrations collected per task when missing
    data_dir: str = "data"            # datasets live in DATA_DIR/<task>
    backbone: str = "checkpoints/backbone-scenes.safetensors"  # frozen backbone (pretrained if missing)
    pretrain_steps: int = 1000
    pretrain_scenes: int = 3000       # extra single-frame scenes per task for pretraining (sim.collect.scene_frames)
    cache_dir: str = "cache"          # frozen-backbone features, keyed by weights + data
    steps: int = 2000
    batch_size: int = 64
    noise_samples: int = 2            # (noise, flow time) draws per observation; the context is shared
    lr: float = 6e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    seed: int = 0
    out: str = "runs/default"
    resume: bool = False              # require a checkpoint in OUT (rerunning resumes anyway when one exists)
    device: str = "cpu"
    bf16: bool = False                # bf16 autocast (measured slower than fp32 for these small models on CPU)
    ckpt_every: int = 250
    log_every: int = 25
    # model
    horizon: int = 16
    n_action_steps: int = 8
    flow_steps: int = 8
    fields: int = 16
    depth: int = 4
    heads: int = 4
    keypoints: int = 8                # spatial-softmax keypoint channels (0 = none; see models.perceptor)
    focus_aux: bool = True            # auxiliary loss: keypoints -> xy of the named object and destination
    focus_weight: float = 1.0         # weight of that loss (models.policy.Policy.forward)
    focus_relative: bool = True       # the action head also gets those two points minus the gripper xy
    focus_oracle: bool = False        # diagnostic: use the TRUE points there (privileged; eval passes them too)
    focus_near: float = 0.05          # metres: down-weight focus points the gripper is at (0 = off)
    # training-distribution restriction (rotation-generalisation experiment)
    narrow: bool = False              # demos from a narrow scene distribution: objects in the half disk
                                      # x > 0 (sector -90..90 deg) with yaws in -20..20 deg
    start_radius: float = 0.10        # gripper starts above a random point of this disk (0 = table centre)
    # evaluation at the end
    eval_episodes: int = 20
    eval_workers: int = 2


NARROW_SECTOR, NARROW_YAW = (-90.0, 90.0), (-20.0, 20.0)  # degrees, see Config.narrow
ARCH_KEYS = ("variant", "group_order", "control", "horizon", "fields", "depth", "heads", "tasks")


def parse_args(argv=None) -> Config:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Config):
        name = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(name, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            typ = {"int": int, "float": float, "str": str}.get(f.type, type(f.default))
            p.add_argument(name, type=typ, default=f.default)
    cfg = Config(**vars(p.parse_args(argv)))
    if cfg.variant not in ("baseline", "equiactor", "equivla"):
        p.error(f"--variant must be baseline, equiactor or equivla, got {cfg.variant!r}")
    if cfg.control not in ("relative", "absolute"):
        p.error(f"--control must be relative or absolute, got {cfg.control!r}")
    if cfg.group_order < 1:
        p.error(f"--group-order must be >= 1, got {cfg.group_order}")
    if not 0 < cfg.data_fraction <= 1:
        p.error(f"--data-fraction must be in (0, 1], got {cfg.data_fraction}")
    if cfg.noise_samples < 1:
        p.error(f"--noise-samples must be >= 1, got {cfg.noise_samples}")
    if not 0 <= cfg.start_radius <= 0.2:
        p.error(f"--start-radius must be in [0, 0.2] (the workspace disk), got {cfg.start_radius}")
    return cfg


# ----------------------------------------------------------------------------- helpers


def is_main() -> bool:
    return not dist.is_initialized() or dist.get_rank() == 0


def log(*a):
    if is_main():
        print(*a, flush=True)


def atomic_save_safetensors(tensors: dict, path: Path, metadata: dict | None = None):
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def task_list(cfg: Config) -> list[str]:
    import sim
    names = list(sim.TASK_SPECS) if cfg.tasks == "all" else [t.strip() for t in cfg.tasks.split(",") if t.strip()]
    try:
        return [sim.task_spec(t).name for t in names]  # short names, e.g. "pick_place"
    except ValueError as e:
        raise SystemExit(str(e))


class Progress:
    """A minimal progress bar: step, loss, steps/s (stderr, main rank only)."""

    def __init__(self, total: int, start: int):
        self.total, self.start, self.t0 = total, start, time.time()

    def update(self, step: int, loss: float):
        if not is_main():
            return
        rate = (step - self.start) / max(time.time() - self.t0, 1e-9)
        frac = step / max(self.total, 1)
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        sys.stderr.write(f"\r[{bar}] {step}/{self.total} loss {loss:.4f} {rate:.2f} steps/s")
        sys.stderr.flush()

    def close(self):
        if is_main():
            sys.stderr.write("\n")


# ----------------------------------------------------------------------------- data


def scene_kwargs(cfg: Config, narrow: bool | None = None) -> dict:
    """``TabletopEnv`` kwargs of the run's scenes: the narrow sector/yaw range for ``--narrow``
    runs, and the gripper's start disk."""
    from sim.collect import narrow_kwargs
    kw = narrow_kwargs(NARROW_SECTOR, NARROW_YAW) if (cfg.narrow if narrow is None else narrow) else {}
    kw["start_radius"] = cfg.start_radius
    return kw


def ensure_data(cfg: Config, tasks: list[str]) -> list[Path]:
    """Dataset directories, one per task; collected with the scripted expert if missing.
    An existing dataset drawn from other scenes (sector, yaws, gripper start) is refused."""
    import sim
    from sim.collect import collect

    kw = scene_kwargs(cfg)
    dirs = []
    for t in tasks:
        d = Path(cfg.data_dir) / f"{t}-{cfg.control}{'-narrow' if cfg.narrow else ''}"
        dirs.append(d)
        if is_main():
            have = 0
            if (d / "index.json").exists():
                index = sim.data.read_index(d)
                have = len(index["episodes"])
                old = dict(index.get("env_kwargs") or {})
                old.setdefault("start_radius", 0.0)  # datasets from before the option started at the centre
                if old != kw:
                    raise SystemExit(f"dataset {d} was collected with scene settings {old}, this run asks for "
                                     f"{kw}: delete the directory (or pass --data-dir elsewhere) to recollect")
            if have < cfg.episodes:
                log(f"collecting {cfg.episodes} demos of {t} into {d} ...")
                summary = collect(t, cfg.episodes, d, control=cfg.control, env_kwargs=kw)
                log(json.dumps(summary))
    if dist.is_initialized():
        dist.barrier()
    return dirs


def ensure_backbone(cfg: Config, dataset):
    """Load the frozen backbone, pretraining it the first time on the demo frames plus
    ``pretrain_scenes`` single-frame full-circle scenes per task with the gripper anywhere
    (``sim.collect.scene_frames``, seeds 500000+), so that grounding finds the objects rather
    than the gripper (the demos' gripper sits on the object in most frames)."""
    from models.backbone import Backbone
    from models.pretrain import pretrain_backbone, pretrain_frames

    path = Path(cfg.backbone)
    if is_main() and not path.exists():
        log(f"pretraining the frozen backbone ({cfg.pretrain_steps} steps) -> {path}")
        path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.time()
        frames = pretrain_frames(dataset, cfg.pretrain_scenes, seed=cfg.seed)
        log(f"  {len(frames['top'])} frames ({len(dataset.top)} from demos; the scenes took {time.time() - t0:.1f} s)")
        bb = pretrain_backbone(frames, steps=cfg.pretrain_steps, seed=cfg.seed, log=log)
        bb.save(path)
    if dist.is_initialized():
        dist.barrier()
    bb = Backbone.load(path)
    bb.freeze()
    return bb


def feature_cache(cfg: Config, policy, dataset, dirs) -> dict[str, torch.Tensor]:
    """Per-frame frozen-backbone features (policy.encode_frames), computed once.

    The cache file is keyed by the backbone's weight fingerprint, the datasets' shard
    checksums, the variant's feature kind and the group order, so it is recomputed
    whenever any of them changes.
    """
    import sim

    h = hashlib.sha256()
    h.update(policy.backbone.fingerprint().encode())
    for d in dirs:
        for s in sim.data.read_index(d)["shards"]:
            h.update(s["sha256"].encode())
    kind = "fa" if cfg.variant == "equivla" else "plain"
    h.update(f"{kind}:{cfg.group_order if kind == 'fa' else 0}:{cfg.data_fraction}:{policy.config.mask_top}".encode())
    path = Path(cfg.cache_dir) / f"features-{h.hexdigest()[:20]}.safetensors"
    if is_main() and not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.time()
        out: dict[str, list] = {}
        n, bs = len(dataset.top), 128
        for i in range(0, n, bs):
            feats = policy.encode_frames(torch.from_numpy(dataset.top[i:i + bs]), torch.from_numpy(dataset.wrist[i:i + bs]))
            for k, v in feats.items():
                out.setdefault(k, []).append(v.float().cpu())
            if i // bs % 10 == 0:
                sys.stderr.write(f"\rcaching backbone features {min(i + bs, n)}/{n}")
        sys.stderr.write("\n")
        atomic_save_safetensors({k: torch.cat(v) for k, v in out.items()}, path)
        log(f"cached features of {n} frames in {time.time() - t0:.1f}s -> {path}")
    if dist.is_initialized():
        dist.barrier()
    feats = load_file(str(path))
    if len(next(iter(feats.values()))) != len(dataset.top):
        raise SystemExit(f"feature cache {path} does not match the dataset ({len(dataset.top)} frames); delete it")
    return feats


def make_batch(dataset, feats, idx: np.ndarray, device) -> dict:
    """Gather a training batch of samples ``idx`` (frames) from the cache."""
    frames, pads = zip(*(dataset.chunk_frames(int(i)) for i in idx))
    chunk, pad = np.stack(frames), np.stack(pads)
    t = torch.from_numpy
    return {
        "features": {k: v[t(idx)].to(device) for k, v in feats.items()},
        "state": t(dataset.state[idx]).to(device),
        "actions": t(dataset.actions[chunk]).to(device),
        "action_pad": t(pad).to(device),
        "instruction": [dataset.instructions[dataset.frame_episode[i]] for i in idx],
        "focus_xy": t(dataset.focus_xy[idx]).to(device),
    }


# ----------------------------------------------------------------------------- checkpoints


def checkpoint_dir(cfg: Config) -> Path:
    return Path(cfg.out) / "ckpt"


def save_checkpoint(cfg: Config, model, opt, step: int):
    if not is_main():
        return
    d = checkpoint_dir(cfg)
    d.mkdir(parents=True, exist_ok=True)
    atomic_save_safetensors(model.state_dict(), d / "model.safetensors")
    flat, layout = {}, {}
    for pi, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                flat[f"{pi}.{k}"] = v
            else:
                layout[f"{pi}.{k}"] = v
    atomic_save_safetensors(flat, d / "optim.safetensors")
    state = {"step": step, "config": dataclasses.asdict(cfg), "policy_config": dataclasses.asdict(model.config),
             "optim_scalars": layout, "param_groups": opt.state_dict()["param_groups"]}
    atomic_write_text(json.dumps(state, indent=1), d / "state.json")  # written last: marks completeness


def load_checkpoint(cfg: Config, model, opt) -> int:
    d = checkpoint_dir(cfg)
    if not (d / "state.json").exists():
        return 0
    try:
        state = json.loads((d / "state.json").read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"checkpoint {d / 'state.json'} is corrupted ({e}); remove it or pick another --out")
    old = state["config"]
    bad = [f"{k}: checkpoint has {old.get(k)!r}, this run asks for {getattr(cfg, k)!r}"
           for k in ARCH_KEYS if old.get(k) != getattr(cfg, k)]
    now = json.loads(json.dumps(dataclasses.asdict(model.config)))  # compare in JSON form
    saved = state.get("policy_config", {})
    # both directions: a checkpoint from before an architecture option existed has no entry for it
    bad += [f"policy {k}: checkpoint has {saved.get(k, '(absent)')!r}, this run builds {now.get(k, '(absent)')!r}"
            for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
    if bad:
        raise SystemExit(f"refusing to resume from {d}: incompatible configuration\n  " + "\n  ".join(bad))
    for name in ("model.safetensors", "optim.safetensors"):
        if not (d / name).exists():
            raise SystemExit(f"checkpoint {d} is incomplete: {name} is missing")
    try:
        model.load_state_dict(load_file(str(d / "model.safetensors")))
        flat = load_file(str(d / "optim.safetensors"))
    except Exception as e:  # safetensors raises on truncation/corruption
        raise SystemExit(f"checkpoint {d} could not be read ({type(e).__name__}: {e})")
    per: dict = {}
    for key, v in list(flat.items()) + list(state["optim_scalars"].items()):
        pi, k = key.split(".", 1)
        per.setdefault(int(pi), {})[k] = v
    opt.load_state_dict({"state": per, "param_groups": state["param_groups"]})
    return int(state["step"])


# ----------------------------------------------------------------------------- main


def main(argv=None):
    cfg = parse_args(argv)
    t_start = time.time()
    ddp = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    if ddp:
        dist.init_process_group("nccl" if cfg.device.startswith("cuda") else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if cfg.device.startswith("cuda"):
            cfg.device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
            torch.cuda.set_device(cfg.device)
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // world))
    else:
        rank, world = 0, 1
    if cfg.batch_size % world:
        raise SystemExit(f"--batch-size {cfg.batch_size} must be divisible by the number of processes {world}")
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    if is_main():
        out.mkdir(parents=True, exist_ok=True)

    # --- data
    import sim
    tasks = task_list(cfg)
    dirs = ensure_data(cfg, tasks)
    dataset = sim.data.DemoDataset([str(d) for d in dirs], horizon=cfg.horizon, control=cfg.control,
                                   data_fraction=cfg.data_fraction)
    log(f"data: {dataset.num_episodes} episodes, {len(dataset)} samples from {', '.join(tasks)}")

    # --- frozen backbone and the policy
    from models import build_policy
    backbone = ensure_backbone(cfg, dataset)
    policy = build_policy(cfg.variant, group_order=cfg.group_order, control=cfg.control, backbone=backbone,
                          horizon=cfg.horizon, fields=cfg.fields, depth=cfg.depth, heads=cfg.heads,
                          flow_steps=cfg.flow_steps, n_action_steps=cfg.n_action_steps, keypoints=cfg.keypoints,
                          focus_aux=cfg.focus_aux and cfg.keypoints > 0,
                          focus_relative=cfg.focus_relative and cfg.focus_aux and cfg.keypoints > 0,
                          focus_oracle=cfg.focus_oracle)
    policy.fit_normalizer(dataset.state, dataset.actions)
    feats = feature_cache(cfg, policy, dataset, dirs)
    policy.to(device)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    log(f"policy {cfg.variant} C_{cfg.group_order}: {sum(p.numel() for p in trainable):,} trainable parameters")
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)

    # --- resume
    start = load_checkpoint(cfg, policy, opt)
    if cfg.resume and start == 0:
        raise SystemExit(f"--resume given but {checkpoint_dir(cfg)} holds no checkpoint")
    if start:
        log(f"resumed from {checkpoint_dir(cfg)} at step {start}")
    model = torch.nn.parallel.DistributedDataParallel(policy) if ddp else policy

    def lr_at(step):
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))

    # --- loop
    per_rank = cfg.batch_size // world
    bar = Progress(cfg.steps, start)
    metrics = open(out / "metrics.jsonl", "a") if is_main() else None
    t0 = time.time()
    policy.train()
    for step in range(start, cfg.steps):
        # every rank draws the same global batch from (seed, step), then takes its slice:
        # identical semantics for any number of processes, and exact resumption.
        rng = np.random.default_rng([cfg.seed, step])
        idx = rng.integers(0, len(dataset), size=cfg.batch_size)[rank * per_rank:(rank + 1) * per_rank]
        batch = make_batch(dataset, feats, idx, device)
        for gr in opt.param_groups:
            gr["lr"] = lr_at(step)
        torch.manual_seed(cfg.seed * 1_000_003 + step * 101 + rank)  # noise / flow-time draws
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            loss, info = model(batch, noise_samples=cfg.noise_samples, focus_weight=cfg.focus_weight,
                               focus_near=cfg.focus_near)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(trainable, 1.0)
        opt.step()
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            lval = loss.detach()
            if ddp:
                dist.all_reduce(lval, op=dist.ReduceOp.AVG)
            bar.update(done, float(lval))
            if metrics:
                extra = {k: v for k, v in info.items() if k != "loss"}  # e.g. focus_loss (this rank)
                metrics.write(json.dumps({"step": done, "loss": float(lval), "grad_norm": float(gnorm),
                                          "lr": lr_at(step), "time": round(time.time() - t0, 2), **extra}) + "\n")
                metrics.flush()
        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            save_checkpoint(cfg, policy, opt, done)
    bar.close()
    train_seconds = time.time() - t0
    if metrics:
        metrics.close()
    if is_main():
        atomic_save_safetensors(policy.state_dict(), out / "model.safetensors")
        atomic_write_text(json.dumps({"config": dataclasses.asdict(cfg), "policy_config": dataclasses.asdict(policy.config)}, indent=1),
                          out / "config.json")
        log(f"trained {cfg.steps - start} steps in {train_seconds:.0f}s -> {out}")

    # --- short evaluation
    if is_main() and cfg.eval_episodes > 0:
        from eval import evaluate_success
        policy.eval()
        res = evaluate_success(policy, tasks, episodes=cfg.eval_episodes, workers=cfg.eval_workers,
                               device=device, env_kwargs=scene_kwargs(cfg, narrow=False))
        atomic_write_text(json.dumps(res, indent=1), out / "eval.json")
        for t, r in res["tasks"].items():
            log(f"success {t}: {r['successes']}/{r['episodes']} = {r['success_rate']:.2f} "
                f"(95% CI {r['ci95'][0]:.2f}-{r['ci95'][1]:.2f})")
        log(f"overall success rate: {res['success_rate']:.3f}")
    log(f"total wall time {time.time() - t_start:.0f}s")
    if ddp:
        # every rank waits here for the writer (rank 0 saves and evaluates alone): a rank that tears
        # its gloo group down while its peer is still busy can abort at exit ("terminate called
        # without an active exception", seen once in CI on a loaded machine)
        dist.barrier()
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
