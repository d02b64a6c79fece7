"""Train an EquiVLA-family policy on the tabletop demonstrations.  One readable file (a little
over 500 lines by design: the whole recipe, nanoGPT-like, in reading order).

    python train.py                                   # embedded default: EquiVLA, C_8, task "place"
    python train.py --variant baseline --steps 2000 --out runs/baseline
    torchrun --nproc_per_node=2 train.py --steps 500  # DDP (gloo on CPU, nccl on CUDA)
    python train.py --encoder my-vit --backbone checkpoints/backbone-my-vit.safetensors  # your own encoder

Reading order: configuration (one validated dataclass; the command line is generated from
it) -> distributed setup -> data (collected if missing, or a LeRobotDataset v3 converted once:
``--lerobot``, sim/lerobot.py) -> frozen backbone (pretrained if missing) -> policy (or the
latest checkpoint's) -> per-frame feature cache -> the training loop -> save -> a seeded
evaluation.

A run directory ``OUT`` holds ``config.json`` (the resolved config), ``policy/`` (the trained
policy, ``models.save_pretrained``: everything needed to evaluate it, frozen backbone
included), ``checkpoint/`` (the latest training state, atomic as a whole, see
``models.training``), ``metrics.jsonl`` and ``eval.json``.  Rerunning the same command, or
``--resume``, continues from the last checkpoint; a checkpoint of another architecture is
refused.  A NaN/inf loss or gradient stops training with an error naming the step, before
the step is taken, so no checkpoint ever holds non-finite weights.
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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from cyclic import LAYOUTS
from models import Policy, PolicyConfig, validate_config
from models.loss_curve import write_loss_curve
from models.policy import config_field

# ----------------------------------------------------------------------------- config


@dataclass
class Config:
    tasks: str = config_field("place", "comma-separated task names, or 'all' (place, pick_place, stack, align)")
    data_fraction: float = config_field(1.0, "fraction of the demos of each task used (sample-efficiency runs), in (0, 1]")
    episodes: int = config_field(100, "demonstrations collected per task when missing")
    recovery_episodes: int = config_field(50, "recovery demonstrations per task (a deliberate first miss, only the "
                                          "regrasp recorded: sim.experts.run_episode), in DATA_DIR/<task>-<control>"
                                          "[-narrow]-recovery, scene seeds sim.RECOVERY_SEED_BASE+ (0 = none)")
    data_dir: str = config_field("data", "datasets live in DATA_DIR/<task>-<control>[-narrow]")
    expert_yaw_rate: float = config_field(0.0, "radians per step: the largest yaw turn of the experts that collect "
                                          "missing demos (0 = sim.env.MAX_DYAW, the env's limit; pass a --data-dir "
                                          "of its own: a dataset collected at another rate is refused)")
    lerobot: str = config_field("", "train on this LeRobotDataset v3 directory instead of collecting (converted once "
                                "into CACHE_DIR/lerobot-<digest>; needs an existing --backbone; sim/lerobot.py)")
    lerobot_keys: str = config_field("", "with --lerobot: ROLE=KEY,... for keys other than observation.images.top, "
                                     "observation.images.wrist, observation.state, action, observation.focus_xy "
                                     "(roles top, wrist, state, action, focus)")
    backbone: str = config_field("checkpoints/backbone-scenes.safetensors", "frozen backbone weights (pretrained there if missing)")
    encoder: str = config_field("", "a local Hugging Face transformers vision model folder (save_pretrained; nothing "
                                "is downloaded) as the frozen patch encoder instead of the in-project TinyViT; a "
                                "missing --backbone is pretrained over its tokens (models/encoders.py)")
    pretrain_steps: int = config_field(1000, "backbone pretraining steps (when the backbone is missing)")
    pretrain_scenes: int = config_field(3000, "extra single-frame scenes per task for pretraining (sim.collect.scene_frames)")
    pretrain_axis_weight: float = config_field(0.0, "weight of the named objects' long-axis objective in that "
                                               "pretraining (models.pretrain; 0 = positions only)")
    patch_layout: str = config_field("square", "patch layout of the in-project ViT: square (the paper's grid) or "
                                     "polar (cyclic.polar: n rings x n sectors, every C_u with u | n exact) or "
                                     "polar2 (n/2 rings x 2n sectors, u | 2n exact); an existing --backbone "
                                     "must have it")
    cache_dir: str = config_field("cache", "frozen-backbone feature cache, keyed by weights + data")
    steps: int = config_field(2000, "training steps")
    batch_size: int = config_field(64, "global batch size (divided among DDP processes)")
    noise_samples: int = config_field(2, "(noise, flow time) draws per observation; the context is shared")
    lr: float = config_field(6e-4, "peak learning rate (AdamW, warmup then cosine)")
    weight_decay: float = config_field(1e-4, "AdamW weight decay")
    ema: float = config_field(0.0, "decay of an exponential moving average of the trainable weights, updated after "
                              "every step with decay min(EMA, (1 + t) / (10 + t)) at step t; the saved policy and "
                              "the final evaluation use the average (0 = off)")
    warmup: int = config_field(100, "linear warmup steps")
    seed: int = config_field(0, "seed of the batches, noise and initialisation")
    out: str = config_field("runs/default", "run directory: config.json, policy/, checkpoint/, metrics.jsonl, eval.json")
    resume: bool = config_field(False, "require a checkpoint in OUT (rerunning resumes anyway when one exists)")
    device: str = config_field("cpu", "torch device (cpu, cuda, cuda:1, ...)")
    bf16: bool = config_field(False, "bf16 autocast (measured slower than fp32 for these small models on CPU)")
    ckpt_every: int = config_field(250, "checkpoint every N steps (and at the end)")
    log_every: int = config_field(25, "log a metrics line every N steps")
    focus_weight: float = config_field(1.0, "weight of that loss (models.policy.Policy.forward)")
    focus_near: float = config_field(0.05, "metres: down-weight focus points the gripper is at (0 = off)")
    axis_near: float = config_field(0.0, "degrees: down-weight long-axis targets (--axis-aux) the gripper's yaw "
                                    "lies on, weight min(1, angle / axis_near) (0 = off)")
    axis_near_open: bool = config_field(False, "apply --axis-near only while the gripper is open (held frames, "
                                        "where the place hint reads the held object's axis, keep weight 1)")
    # the policy's architecture: every field of models.PolicyConfig is a flag of the same name
    policy: PolicyConfig = config_field(PolicyConfig, "the policy (models.PolicyConfig)")
    # training-distribution restriction (rotation-generalisation experiment)
    narrow: bool = config_field(False, "demos from a narrow scene distribution: objects in the half disk x > 0 "
                              "(sector -90..90 deg) with yaws in -20..20 deg")
    start_radius: float = config_field(0.10, "metres: the gripper starts above a random point of this disk (0 = table centre)")
    # evaluation at the end
    eval_episodes: int = config_field(50, "seeded evaluation episodes per task at the end (0 = none)")
    eval_workers: int = config_field(2, "parallel environments of that evaluation")
    eval_seed: int = config_field(0, "seed of the evaluation's policy noise (scene seeds: sim.EVAL_SEED_BASE + i)")

    def __post_init__(self):
        validate_config(self, TRAIN_RULES)
        if self.axis_near_open and not self.axis_near:
            raise ValueError("axis_near_open restricts axis_near, which is 0 (off): set --axis-near too")
        import sim
        names = self._task_names()
        if not names:
            raise ValueError(f"tasks={self.tasks!r} names no task")
        for t in names:
            try:
                sim.task_spec(t)
            except ValueError as e:
                raise ValueError(f"tasks={self.tasks!r}: {e}") from None
        if self.pretrain_axis_weight and not any(sim.data.long_axis_rows(t) for t in names):
            raise ValueError(f"pretrain_axis_weight needs a task with a long-axis object (bar, marker: "
                             f"sim.data.long_axis_rows); tasks={self.tasks!r} has none")
        if self.expert_yaw_rate:
            from sim.experts import check_yaw_rate
            try:
                check_yaw_rate(self.expert_yaw_rate)
            except ValueError as e:
                raise ValueError(f"expert_yaw_rate={self.expert_yaw_rate!r}: {e}") from None
        if isinstance(self.policy, dict):  # from a saved config.json
            self.policy = PolicyConfig(**self.policy)
        if not isinstance(self.policy, PolicyConfig):
            raise ValueError(f"policy must be a PolicyConfig, got {type(self.policy).__name__}")

    def _task_names(self) -> list[str]:
        """``tasks`` as written: every task for ``"all"``, else the comma-separated names."""
        import sim
        return list(sim.TASK_SPECS) if self.tasks == "all" else [t.strip() for t in self.tasks.split(",") if t.strip()]

    def task_list(self) -> list[str]:
        import sim
        return [sim.task_spec(t).name for t in self._task_names()]  # short names, e.g. "pick_place"

    def scene_kwargs(self, narrow: bool | None = None) -> dict:
        """``TabletopEnv`` kwargs of the run's scenes (``sim.env.scene_kwargs``)."""
        from sim.env import scene_kwargs
        return scene_kwargs(self.narrow if narrow is None else narrow, self.start_radius)


TRAIN_RULES = {
    "data_fraction": ("real", (1e-6, 1.0)), "episodes": ("int", (1, 100_000)),
    "recovery_episodes": ("int", (0, 100_000)), "data_dir": ("str", None),
    "expert_yaw_rate": ("real", (0.0, None)),
    "backbone": ("str", None), "pretrain_steps": ("int", (1, None)), "pretrain_scenes": ("int", (1, None)),
    "pretrain_axis_weight": ("real", (0.0, None)), "patch_layout": ("choice", LAYOUTS),
    "encoder": ("any", None),  # '' or a folder, checked by check_encoder
    "cache_dir": ("str", None), "steps": ("int", (1, None)), "batch_size": ("int", (1, None)),
    "noise_samples": ("int", (1, 1024)), "lr": ("real", (1e-12, None)), "weight_decay": ("real", (0.0, None)),
    "ema": ("real", (0.0, 0.99999)),
    "warmup": ("int", (0, None)), "seed": ("int", (0, 2**31 - 1)), "out": ("str", None), "resume": ("bool", None),
    "device": ("str", None), "bf16": ("bool", None), "ckpt_every": ("int", (1, None)), "log_every": ("int", (1, None)),
    "focus_weight": ("real", (0.0, None)), "focus_near": ("real", (0.0, 1.0)), "axis_near": ("real", (0.0, 90.0)),
    "axis_near_open": ("bool", None), "narrow": ("bool", None),
    "start_radius": ("real", (0.0, 0.2)), "eval_episodes": ("int", (0, None)), "eval_workers": ("int", (1, 64)),
    "eval_seed": ("int", (0, 2**31 - 1)),
}
ARCH_KEYS = ("tasks",)  # run settings a checkpoint must share (beside every policy setting)


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def _flag_fields():
    """``(name, field, owner)`` of every command-line flag: the training config's fields and,
    under the same names, the policy config's (``policy.backbone`` is set when building)."""
    for f in dataclasses.fields(Config):
        if f.name != "policy":
            yield f.name, f, "run"
    for f in dataclasses.fields(PolicyConfig):
        if f.name != "backbone":
            yield f.name, f, "policy"


def parse_args(argv=None) -> Config:
    """The command line, generated from :class:`Config` and :class:`models.PolicyConfig` (one
    flag per field, its help text and default); any invalid value exits with a message naming
    the flag before any work starts."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=_Help)
    groups = {"run": p.add_argument_group("training run"), "policy": p.add_argument_group("policy (models.PolicyConfig)")}
    for name, f, owner in _flag_fields():
        flag = "--" + name.replace("_", "-")
        help_ = f.metadata["help"].replace("%", "%%")
        if f.type in ("bool", bool):
            groups[owner].add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type]
            groups[owner].add_argument(flag, type=typ, default=f.default, help=help_)
    args = vars(p.parse_args(argv))
    policy_names = {name for name, _, owner in _flag_fields() if owner == "policy"}  # not "backbone": a run path
    try:
        pc = PolicyConfig(**{k: v for k, v in args.items() if k in policy_names})
        return Config(policy=pc, **{k: v for k, v in args.items() if k not in policy_names})
    except ValueError as e:
        msg = str(e)
        for name, _, _ in _flag_fields():  # name the flag as the user typed it
            if msg.startswith(name + "="):
                msg = msg.replace(f"{name}=", f"--{name.replace('_', '-')} ", 1)
                break
        p.error(msg)


def check_paths(cfg: Config) -> None:
    """The run's paths, checked before minutes of collection and pretraining start."""
    import safeio
    from models.training import latest_checkpoint
    for flag, p in (("--out", cfg.out), ("--data-dir", cfg.data_dir), ("--cache-dir", cfg.cache_dir),
                    ("--backbone", str(Path(cfg.backbone).parent))):
        q = Path(p)
        while not q.exists() and q != q.parent:  # the nearest existing ancestor must be a directory
            q = q.parent
        if not q.is_dir():
            raise SystemExit(f"{flag} {p}: {q} is a file, not a directory")
    if Path(cfg.backbone).is_dir():
        raise SystemExit(f"--backbone {cfg.backbone} is a directory, not a .safetensors file")
    if Path(cfg.backbone).is_file():
        try:
            meta = safeio.read_safetensors_metadata(cfg.backbone)
        except safeio.IntegrityError as e:
            raise SystemExit(f"--backbone: {e}")
        vit = json.loads(meta.get("config") or "{}").get("vit")
        have = (vit.get("layout") if isinstance(vit, dict) else None) or "square"
        if have != cfg.patch_layout:
            raise SystemExit(f"--backbone {cfg.backbone} has the {have} patch layout, this run asks for "
                             f"--patch-layout {cfg.patch_layout}: pass another --backbone path (pretrained there)")
    if cfg.patch_layout != "square" and cfg.encoder:
        raise SystemExit(f"--patch-layout {cfg.patch_layout} builds the in-project TinyViT; --encoder brings its own "
                         "(square) one")
    if cfg.encoder:
        check_encoder(cfg)
    if cfg.lerobot:
        check_lerobot(cfg)
    try:
        if cfg.resume and latest_checkpoint(cfg.out) is None:
            raise SystemExit(f"--resume given but {Path(cfg.out) / 'checkpoint'} holds no checkpoint")
    except safeio.IntegrityError as e:
        raise SystemExit(f"checkpoint of {cfg.out} is unusable: {e}")


def camera_size() -> int:
    """Side of the simulator's camera images this script trains on (``sim.env.IMAGE_SIZE``)."""
    from sim.env import IMAGE_SIZE
    return int(IMAGE_SIZE)


def check_encoder(cfg: Config) -> None:
    """``--encoder DIR``: a transformers vision model that loads from DIR alone, takes square
    images of the camera's size (of the backbone's with ``--lerobot``, checked there), and an
    existing ``--backbone`` that was pretrained over it (same weight fingerprint)."""
    import safeio
    from models.encoders import HFVisionEncoder
    try:
        with torch.random.fork_rng():  # loading may draw from the seeded RNG: leave it untouched
            enc = HFVisionEncoder(cfg.encoder)
    except (ImportError, OSError, ValueError) as e:
        raise SystemExit(f"--encoder {cfg.encoder}: {e}")
    if not cfg.lerobot and enc.image_size != camera_size():
        raise SystemExit(f"--encoder {cfg.encoder}: the model takes {enc.image_size}x{enc.image_size} images, the "
                         f"simulator's camera gives {camera_size()}x{camera_size()} (save it with "
                         f"image_size={camera_size()})")
    if Path(cfg.backbone).is_file():
        bcfg = json.loads(safeio.read_safetensors_metadata(cfg.backbone).get("config") or "{}")
        vit = bcfg.get("vit") if isinstance(bcfg.get("vit"), dict) else {}
        if vit.get("fingerprint") != enc.fingerprint:
            built = f"the encoder in {vit['folder']}" if vit.get("folder") else f"a {bcfg.get('vit_class')}"
            raise SystemExit(f"--backbone {cfg.backbone} was pretrained over {built}, not over --encoder "
                             f"{cfg.encoder}: pass a new --backbone path (pretrained there over its tokens), e.g. "
                             f"--backbone checkpoints/backbone-{enc.fingerprint[:12]}.safetensors")


def check_lerobot(cfg: Config) -> None:
    """A ``--lerobot`` dataset's features against the policy (cameras, square images of the
    backbone's size, 6 state entries, the action size of ``--control``), from its metadata alone."""
    from models.backbone import Backbone
    from sim.lerobot import check_source, require_ledataset
    if not Path(cfg.backbone).is_file():
        raise SystemExit(f"--lerobot needs an existing --backbone ({cfg.backbone} is missing): pretraining one "
                         f"needs the simulator's scenes and focus targets (train once without --lerobot)")
    try:
        require_ledataset()
        with torch.random.fork_rng():  # building the modules draws from the seeded RNG: leave it untouched
            size = Backbone.load(cfg.backbone).image_size
        check_source(cfg.lerobot, cfg.lerobot_keys or None, cfg.policy.control, size)
    except (ImportError, RuntimeError, OSError, ValueError) as e:  # LeRobotFormatError is a ValueError
        raise SystemExit(f"--lerobot {cfg.lerobot}: {e}")


# ----------------------------------------------------------------------------- helpers


def is_main() -> bool:
    return not dist.is_initialized() or dist.get_rank() == 0


def log(*a):
    if is_main():
        print(*a, flush=True)


# ----------------------------------------------------------------------------- data


def dataset_parts(cfg: Config, task: str) -> list[tuple[Path, int, bool, int]]:
    """``(directory, episodes, recovery, first seed)`` of the datasets of one task: the
    demonstrations in DATA_DIR/<task>-<control>[-narrow], and with ``recovery_episodes`` the
    recovery demonstrations in the same name + ``-recovery``."""
    import sim
    base = Path(cfg.data_dir) / f"{task}-{cfg.policy.control}{'-narrow' if cfg.narrow else ''}"
    parts = [(base, cfg.episodes, False, 0)]
    if cfg.recovery_episodes:
        parts.append((Path(f"{base}-recovery"), cfg.recovery_episodes, True, sim.RECOVERY_SEED_BASE))
    return parts


def ensure_data(cfg: Config, tasks: list[str]) -> list[Path]:
    """Dataset directories, one per task; collected with the scripted expert if missing.
    An existing dataset drawn from other scenes (sector, yaws, gripper start) is refused."""
    import sim
    from sim.collect import collect

    kw = cfg.scene_kwargs()
    yaw_rate = float(cfg.expert_yaw_rate) if cfg.expert_yaw_rate else None
    dirs = []
    for t in tasks:
        for d, n, recovery, seed_start in dataset_parts(cfg, t):
            dirs.append(d)
            if not is_main():
                continue
            have = 0
            if (d / "index.json").exists():
                index = sim.data.read_index(d)
                have = len(index["episodes"]) + len(index["failed_seeds"])
                old = dict(index.get("env_kwargs") or {})
                old.setdefault("start_radius", 0.0)  # datasets from before the option started at the centre
                if old != kw:
                    raise SystemExit(f"dataset {d} was collected with scene settings {old}, this run asks for "
                                     f"{kw}: pass --data-dir elsewhere to collect a matching one")
                if index.get("expert_yaw_rate") != yaw_rate:
                    raise SystemExit(f"dataset {d} was collected with expert_yaw_rate="
                                     f"{index.get('expert_yaw_rate') or 0.0}, this run asks for "
                                     f"{yaw_rate or 0.0}: pass --data-dir elsewhere to collect a matching one")
            if have < n:
                log(f"collecting {n} {'recovery ' if recovery else ''}demos of {t} into {d} ...")
                with torch.random.fork_rng(devices=[]):  # collecting here leaves the policy's init alone
                    summary = collect(t, n, d, control=cfg.policy.control, env_kwargs=kw, recovery=recovery,
                                      seed_start=seed_start, yaw_rate=yaw_rate)
                log(json.dumps(summary))
    if dist.is_initialized():
        dist.barrier()
    return dirs


def data_digest(dirs) -> str:
    """sha256 over the datasets' shard digests (recorded in checkpoints, keys the feature cache)."""
    import sim
    h = hashlib.sha256()
    for d in dirs:
        for s in sim.data.read_index(d)["shards"]:
            h.update(s["sha256"].encode())
    return h.hexdigest()


def ensure_backbone(cfg: Config):
    """Load the frozen backbone (digest verified), pretraining it the first time on the frames
    of the (ordinary, not recovery) demonstrations plus ``pretrain_scenes`` single-frame
    full-circle scenes per task with the gripper anywhere (``sim.collect.scene_frames``, seeds
    500000+), so that grounding finds the objects rather than the gripper (the demos' gripper
    sits on the object in most frames).  With ``--encoder`` the patch encoder is that frozen
    model and only the fusion side is pretrained (:mod:`models.pretrain`)."""
    from models.backbone import Backbone
    from models.encoders import HFVisionEncoder

    path = Path(cfg.backbone)
    # forked global RNG: pretraining here must not change the policy's initialisation, which
    # then equals a rerun's that finds the backbone on disk (the same command, the same policy)
    with torch.random.fork_rng(devices=[]):
        if is_main() and not path.exists():
            _pretrain_backbone_here(cfg, path)
    if dist.is_initialized():
        dist.barrier()
    try:  # with --encoder, the backbone's encoder is DIR's (its fingerprint checked), wherever it was built
        return Backbone.load(path, vit=HFVisionEncoder(cfg.encoder) if cfg.encoder else None).freeze()
    except (OSError, ValueError) as e:
        raise SystemExit(f"cannot use the backbone {path}: {e}")


def _pretrain_backbone_here(cfg: Config, path: Path) -> None:
    """:func:`ensure_backbone`'s pretraining of a missing backbone, saved to ``path``."""
    import sim
    from models.encoders import HFVisionEncoder
    from models.pretrain import pretrain_backbone
    from sim.collect import pretraining_frames
    log(f"pretraining the frozen backbone ({cfg.pretrain_steps} steps) -> {path}")
    t0 = time.time()
    demos = [str(d) for t in cfg.task_list() for d, _, recovery, _ in dataset_parts(cfg, t) if not recovery]
    dataset = sim.data.DemoDataset(demos, horizon=cfg.policy.horizon, control=cfg.policy.control,
                                   data_fraction=cfg.data_fraction)
    frames = pretraining_frames(dataset, cfg.pretrain_scenes, seed=cfg.seed)
    log(f"  {len(frames['top'])} frames ({len(dataset.top)} from demos; the scenes took {time.time() - t0:.1f} s)")
    encoder = {"vit": HFVisionEncoder(cfg.encoder)} if cfg.encoder else {}  # frozen: only the fusion trains
    if cfg.patch_layout != "square":
        encoder["layout"] = cfg.patch_layout
    bb = pretrain_backbone(frames, steps=cfg.pretrain_steps, seed=cfg.seed, log=log,
                           axis_weight=cfg.pretrain_axis_weight, **encoder)
    bb.save(path)


def feature_cache(cfg: Config, policy, dataset, digest: str) -> dict[str, torch.Tensor]:
    """Per-frame frozen-backbone features (policy.encode_frames), computed once.

    The cache file is keyed by the backbone's weight fingerprint, the datasets' shard
    checksums, the variant's feature kind and the group order, so it is recomputed
    whenever any of them changes; it carries a content digest, verified on every read.
    """
    import safeio

    h = hashlib.sha256()
    h.update(policy.backbone.fingerprint().encode())
    h.update(digest.encode())
    kind = "fa" if cfg.policy.variant == "equivla" else "plain"
    h.update(f"{kind}:{cfg.policy.group_order if kind == 'fa' else 0}:{cfg.data_fraction}:{policy.config.mask_top}"
             f"{':' + policy.config.reassignment if kind == 'fa' else ''}".encode())
    path = Path(cfg.cache_dir) / f"features-{h.hexdigest()[:20]}.safetensors"
    if is_main() and not path.exists():
        from tqdm import tqdm
        t0 = time.time()
        out: dict[str, torch.Tensor] = {}  # filled in place: one copy of the features in memory
        n, bs = len(dataset.top), 128
        for i in tqdm(range(0, n, bs), desc="caching backbone features", unit="batch", file=sys.stderr):
            feats = policy.encode_frames(torch.from_numpy(dataset.top[i:i + bs]), torch.from_numpy(dataset.wrist[i:i + bs]))
            for k, v in feats.items():
                if k not in out:
                    out[k] = torch.empty((n, *v.shape[1:]), dtype=torch.float32)
                out[k][i:i + len(v)] = v.float().cpu()
        safeio.save_safetensors(path, out)
        del out
        log(f"cached features of {n} frames in {time.time() - t0:.1f}s -> {path}")
    if dist.is_initialized():
        dist.barrier()
    try:
        feats, _ = safeio.load_safetensors(path)
    except safeio.IntegrityError as e:
        raise SystemExit(f"feature cache unusable: {e} (it is a cache: delete {path} to recompute it)")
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
        **({} if dataset.focus_xy is None else {"focus_xy": t(dataset.focus_xy[idx]).to(device)}),
        "focus_axis": t(dataset.focus_axis[idx]).to(device),  # NaN rows: no long axis (sim.data.focus_axis)
    }


# ----------------------------------------------------------------------------- resume


def resume_or_build(cfg: Config, dataset, digest: str, device):
    """``(policy, optimizer state or None, step, moving average or None)``: the latest checkpoint of ``cfg.out`` when
    there is one (its policy directory holds the frozen backbone, so a copied run directory
    resumes with nothing else at hand), else a new policy on the run's backbone.  A checkpoint
    of another architecture is refused, naming each difference."""
    import safeio
    from models.training import load_training_state

    try:
        got = load_training_state(cfg.out, device="cpu")
    except (safeio.IntegrityError, ValueError) as e:
        raise SystemExit(f"checkpoint of {cfg.out} is unusable: {e}")
    if got is None:
        if cfg.resume:
            raise SystemExit(f"--resume given but {Path(cfg.out) / 'checkpoint'} holds no checkpoint")
        backbone = ensure_backbone(cfg)
        policy = Policy(dataclasses.replace(cfg.policy, backbone=backbone.config()), backbone)
        policy.fit_normalizer(dataset.state, dataset.actions)
        return policy, None, 0, None
    policy, optim_state, state = got
    old = policy.run_config.get("run", {})
    bad = [f"{k}: checkpoint has {old.get(k)!r}, this run asks for {getattr(cfg, k)!r}"
           for k in ARCH_KEYS if old.get(k) != getattr(cfg, k)]
    now = dataclasses.asdict(dataclasses.replace(cfg.policy, backbone=policy.config.backbone))
    saved = dataclasses.asdict(policy.config)
    bad += [f"policy {k}: checkpoint has {saved[k]!r}, this run builds {now[k]!r}" for k in now if saved[k] != now[k]]
    if bad:
        raise SystemExit(f"refusing to resume from {Path(cfg.out) / 'checkpoint'}: incompatible configuration\n  "
                         + "\n  ".join(bad))
    if bool(cfg.ema) != (state.get("ema") is not None):
        raise SystemExit(f"refusing to resume from {Path(cfg.out) / 'checkpoint'}: "
                         + ("it keeps no moving average, and this run asks for --ema " + str(cfg.ema) if cfg.ema else
                            f"it keeps a moving average (--ema {old.get('ema')}), and this run asks for none"))
    if state.get("data_digest") not in (None, digest):
        log("warning: the datasets differ from those this checkpoint was trained on (recollected?); "
            "continuing on the current ones")
    return policy, optim_state, int(state["step"]), state.get("ema")


# ----------------------------------------------------------------------------- main


def lr_at(cfg: Config, step: int) -> float:
    """Linear warmup for ``warmup`` steps, then cosine decay to 0 at ``steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))))


def ema_decay(cfg: Config, done: int) -> float:
    """The moving average's decay after ``done`` steps: ``min(ema, (1 + done) / (10 + done))``
    (short memory early, while the weights move fast)."""
    return min(cfg.ema, (1 + done) / (10 + done))


def train_loop(cfg: Config, model, policy, opt, dataset, feats, start: int, digest: str, run_cfg: dict,
               rank: int, world: int, device, ema: list | None = None) -> None:
    """Steps ``start .. steps``: seeded batches, flow-matching loss, clipped AdamW step (never a
    non-finite one), a metrics line every ``log_every`` steps, a checkpoint every ``ckpt_every``.
    With ``ema`` (one tensor per trainable parameter) the moving average is updated after every
    step, ``ema <- d ema + (1 - d) w`` with d = :func:`ema_decay`, and checkpointed with the rest."""
    from tqdm import tqdm

    from models.training import NonFiniteError, check_finite_step, keep_metrics_until, save_training_state
    out, per_rank, trainable = Path(cfg.out), cfg.batch_size // world, [p for p in policy.parameters() if p.requires_grad]
    if is_main():  # a killed run logged steps past its last checkpoint: drop them, they are redone
        keep_metrics_until(out / "metrics.jsonl", start)
    metrics = open(out / "metrics.jsonl", "a") if is_main() else None
    bar = tqdm(total=cfg.steps, initial=start, desc="train", unit="step", file=sys.stderr, disable=not is_main())
    t0 = time.time()
    policy.train()
    try:
        for step in range(start, cfg.steps):
            # every rank draws the same global batch from (seed, step), then takes its slice:
            # identical semantics for any number of processes, and exact resumption.
            rng = np.random.default_rng([cfg.seed, step])
            idx = rng.integers(0, len(dataset), size=cfg.batch_size)[rank * per_rank:(rank + 1) * per_rank]
            batch = make_batch(dataset, feats, idx, device)
            for gr in opt.param_groups:
                gr["lr"] = lr_at(cfg, step)
            torch.manual_seed(cfg.seed * 1_000_003 + step * 101 + rank)  # noise / flow-time draws
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                loss, info = model(batch, noise_samples=cfg.noise_samples, focus_weight=cfg.focus_weight,
                                   focus_near=cfg.focus_near, axis_near=cfg.axis_near,
                                   axis_near_open=cfg.axis_near_open)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            try:  # a NaN/inf step is never taken and never checkpointed (every rank sees the same gnorm)
                check_finite_step(step + 1, loss, gnorm)
            except NonFiniteError as e:
                raise SystemExit(str(e))
            opt.step()
            done = step + 1
            if ema is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(ema, [p.detach() for p in trainable], 1.0 - ema_decay(cfg, done))
            bar.update(1)
            if done % cfg.log_every == 0 or done == cfg.steps:
                lval = loss.detach()
                if dist.is_initialized():
                    dist.all_reduce(lval, op=dist.ReduceOp.AVG)
                bar.set_postfix(loss=f"{float(lval):.4f}")
                if metrics:
                    extra = {k: v for k, v in info.items() if k != "loss"}  # e.g. focus_loss (this rank)
                    metrics.write(json.dumps({"step": done, "loss": float(lval), "grad_norm": float(gnorm),
                                              "lr": lr_at(cfg, step), "time": round(time.time() - t0, 2), **extra})
                                  + "\n")
                    metrics.flush()
            if (done % cfg.ckpt_every == 0 or done == cfg.steps) and is_main():
                try:  # refuses non-finite weights: the previous checkpoint stays the latest
                    save_training_state(out, policy, opt, done, {"data_digest": digest}, run_cfg, ema=ema)
                except (NonFiniteError, ValueError) as e:
                    raise SystemExit(f"checkpoint of step {done} not written: {e}")
    finally:
        bar.close()
        if metrics:
            metrics.close()


def final_evaluation(cfg: Config, policy, tasks: list[str], device) -> dict:
    """Seeded episodes on evaluation scenes no demonstration used (``sim.rollout``), printed
    and saved as ``OUT/eval.json``."""
    import safeio
    from sim.rollout import evaluate
    policy.eval()
    res = evaluate(policy, tasks, cfg.eval_episodes, seed=cfg.eval_seed, workers=cfg.eval_workers,
                   device=device, env_kwargs=cfg.scene_kwargs(narrow=False), progress=True)
    safeio.write_json(Path(cfg.out) / "eval.json", res, digest=False)
    for t, r in res["tasks"].items():
        log(f"success {t}: {r['successes']}/{r['episodes']} = {r['success_rate']:.2f} "
            f"(95% CI {r['ci95'][0]:.2f}-{r['ci95'][1]:.2f}; scene seeds {r['seed_base']}.., noise seed {r['seed']})")
    log(f"overall success rate: {res['success_rate']:.3f} ({res['successes']}/{res['episodes']}, "
        f"95% CI {res['ci95'][0]:.3f}-{res['ci95'][1]:.3f})")
    return res


def main(argv=None):
    cfg = parse_args(argv)
    import safeio
    import sim
    from models.training import StageLog, setup_distributed

    ddp, rank, world = setup_distributed(cfg.device, cfg.batch_size)
    if ddp and cfg.device.startswith("cuda"):
        cfg.device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    try:
        device = torch.device(cfg.device)
    except RuntimeError as e:
        raise SystemExit(f"--device {cfg.device!r}: {e}")
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    check_paths(cfg)
    run_cfg = dataclasses.asdict(cfg)
    if is_main():
        out.mkdir(parents=True, exist_ok=True)
        safeio.write_json(out / "config.json", {"config": run_cfg})
        log("config: " + json.dumps(run_cfg))
    stages = StageLog(out, enabled=is_main())

    with stages.stage("data"):
        tasks = cfg.task_list()
        from sim.lerobot import LeRobotFormatError, has_focus_targets, import_dataset
        if cfg.lerobot:  # a LeRobotDataset v3, converted once into the native format (sim/lerobot.py)
            try:
                dirs = [import_dataset(cfg.lerobot, cfg.cache_dir, cfg.lerobot_keys or None, cfg.policy.control, log=log)]
            except (LeRobotFormatError, sim.data.DatasetError) as e:
                raise SystemExit(f"--lerobot {cfg.lerobot}: {e}")
        else:
            dirs = ensure_data(cfg, tasks)
        dataset = sim.data.DemoDataset([str(d) for d in dirs], horizon=cfg.policy.horizon,
                                       control=cfg.policy.control, data_fraction=cfg.data_fraction)
        if not has_focus_targets(dataset):  # a foreign dataset: no focus loss, no oracle
            if cfg.policy.focus_oracle:
                raise SystemExit("--focus-oracle needs focus targets, which this dataset lacks")
            dataset.focus_xy = None
            log("data: no focus targets (focus_xy) in this dataset: the auxiliary focus loss is off")
        digest = data_digest(dirs)
        log(f"data: {dataset.num_episodes} episodes, {len(dataset)} samples from {cfg.lerobot or ', '.join(tasks)}")
    with stages.stage("backbone"):  # new on the frozen backbone, or resumed with the checkpoint's backbone
        policy, optim_state, start, resumed_ema = resume_or_build(cfg, dataset, digest, device)
    with stages.stage("cache"):
        feats = feature_cache(cfg, policy, dataset, digest)
    policy.to(device)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    log(f"policy {cfg.policy.variant} C_{cfg.policy.group_order}: {sum(p.numel() for p in trainable):,} "
        f"trainable parameters")
    opt = torch.optim.AdamW(trainable, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if optim_state is not None:
        opt.load_state_dict(optim_state)
        log(f"resumed from {out / 'checkpoint'} at step {start}")
    model = torch.nn.parallel.DistributedDataParallel(policy) if ddp else policy
    ema = None
    if cfg.ema:  # the checkpoint's average when resumed, else the initial weights
        ema = ([e.to(device) for e in resumed_ema] if resumed_ema is not None
               else [p.detach().clone() for p in trainable])
        if [e.shape for e in ema] != [p.shape for p in trainable]:
            raise SystemExit(f"the checkpoint's moving average has {len(ema)} tensors that do not match the "
                             f"{len(trainable)} trainable parameters")

    with stages.stage("train", steps=cfg.steps - start):
        train_loop(cfg, model, policy, opt, dataset, feats, start, digest, run_cfg, rank, world, device, ema=ema)
    if ema is not None:  # the saved policy and the final evaluation use the average
        with torch.no_grad():
            torch._foreach_copy_([p.data for p in trainable], ema)
    if is_main():
        with stages.stage("save"):
            policy.save_pretrained(out / "policy", extra={"run": run_cfg})
        log(f"trained {cfg.steps - start} steps in {stages.rows[-2]['seconds']:.0f}s -> {out / 'policy'}")
        log(write_loss_curve(out)[1])  # OUT/loss.png from the whole metrics.jsonl (skipped without matplotlib)
        if cfg.eval_episodes > 0:
            with stages.stage("evaluate", episodes=cfg.eval_episodes * len(tasks)) as info:
                res = final_evaluation(cfg, policy, tasks, device)
                info["success_rate"] = res["success_rate"]
        log(stages.table())
        stages.event(event="total", seconds=round(stages.elapsed(), 2))
        log(f"total wall time {stages.elapsed():.0f}s")
    if ddp:
        # every rank waits here for the writer (rank 0 saves and evaluates alone): a rank that tears
        # its gloo group down while its peer is still busy can abort at exit
        dist.barrier()
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
