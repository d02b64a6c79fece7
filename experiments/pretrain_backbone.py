"""Pretrain the frozen backbone on simulator frames (the command line of :mod:`models.pretrain`).

    python3 -m experiments.pretrain_backbone --data DIR [DIR ...] --steps 1000 --batch 32 \\
        --out checkpoints/backbone.safetensors [--scenes 3000] [--eval-data HELDOUT_DIR] [--encoder DIR]

A leaf: it joins the simulator's frames (:func:`sim.collect.pretraining_frames`) and the
model's pretraining (:func:`models.pretrain.pretrain_backbone`); nothing imports it.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from models.pretrain import pretrain_backbone


def _at_least(lo: int):
    def f(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {v}")
        return v
    return f


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m experiments.pretrain_backbone", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="sim dataset directories (sim.data.DemoDataset)")
    ap.add_argument("--steps", type=_at_least(1), default=1000, help="pretraining steps")
    ap.add_argument("--batch", type=_at_least(1), default=32, help="batch size")
    ap.add_argument("--lr", type=float, default=1e-3, help="learning rate")
    ap.add_argument("--seed", type=_at_least(0), default=0, help="seed")
    ap.add_argument("--out", required=True, help="output .safetensors path (config and digest in its metadata)")
    ap.add_argument("--threads", type=_at_least(0), default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--scenes", type=int, default=3000,
                    help="extra single-frame scenes per task with the gripper anywhere (0 = demo frames only)")
    ap.add_argument("--ground-loss", default="heatmap", choices=["heatmap", "mse"])
    ap.add_argument("--eval-data", nargs="+", default=None,
                    help="held-out dataset dirs: log the grounding head's error at step 0 of their episodes")
    ap.add_argument("--ground-near", type=float, default=0.05,
                    help="metres: down-weight grounding points within this distance of the gripper (0 = off, "
                         "the behaviour before the option existed)")
    ap.add_argument("--encoder", default=None,
                    help="a local transformers vision model folder (save_pretrained) as the frozen patch encoder: "
                         "only the fusion side is pretrained over its tokens (models/encoders.py)")
    ap.add_argument("--axis-weight", type=float, default=0.0,
                    help="weight of the long-axis objective on the fused tokens (0 = off; models.pretrain)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.axis_weight) and args.axis_weight >= 0):
        ap.error(f"--axis-weight must be a finite number >= 0, got {args.axis_weight}")
    if args.axis_weight > 0 and args.ground_loss != "heatmap":
        ap.error("--axis-weight needs --ground-loss heatmap")
    if not (math.isfinite(args.lr) and args.lr > 0):
        ap.error(f"--lr must be a finite number > 0, got {args.lr}")
    if args.scenes < 0:
        ap.error(f"--scenes must be >= 0, got {args.scenes}")
    if args.threads:
        torch.set_num_threads(args.threads)
    from sim.collect import pretraining_frames
    from sim.data import DatasetError, DemoDataset
    try:
        ds = DemoDataset(args.data)
        ho = DemoDataset(args.eval_data) if args.eval_data else None
    except (DatasetError, ValueError) as e:
        ap.error(f"--data / --eval-data: {e}")
    if args.axis_weight > 0 and np.isnan(ds.focus_axis).all():
        ap.error("--axis-weight needs --data with a long-axis object (bar, marker: sim.data.long_axis_rows); "
                 "its frames have no defined focus_axis")
    encoder = {}
    if args.encoder:  # checked before the scenes are rendered
        from models.encoders import HFVisionEncoder
        try:
            encoder["vit"] = HFVisionEncoder(args.encoder)
        except (ImportError, OSError, ValueError) as e:
            ap.error(f"--encoder {args.encoder}: {e}")
        if encoder["vit"].image_size != ds.top.shape[1]:
            ap.error(f"--encoder {args.encoder} takes {encoder['vit'].image_size}x{encoder['vit'].image_size} images, "
                     f"the --data frames are {ds.top.shape[1]}x{ds.top.shape[2]}")
    t0 = time.time()
    frames = pretraining_frames(ds, args.scenes, seed=args.seed)
    print(f"pretraining on {len(frames['top'])} frames ({len(ds)} from {ds.num_episodes} episodes; "
          f"the scenes took {time.time() - t0:.1f} s)")
    ev = None
    if args.eval_data:  # the first frame of every held-out episode: the gripper is away from the block
        fe = np.asarray(ho.frame_episode)
        first = np.r_[True, fe[1:] != fe[:-1]]
        ev = dict(top=ho.top[first], wrist=ho.wrist[first], focus_xy=ho.focus_xy[first],
                  focus_axis=ho.focus_axis[first], instruction=[ho.instructions[int(e)] for e in fe[first]])
    bb = pretrain_backbone(frames, steps=args.steps, seed=args.seed, batch=args.batch, lr=args.lr,
                           ground_near=args.ground_near, ground_loss=args.ground_loss, eval_frames=ev,
                           axis_weight=args.axis_weight,
                           image_size=int(ds.top.shape[1]), **encoder)
    bb.save(args.out)
    import safeio
    safeio.write_json(args.out + ".log.json", {"log": bb.pretrain_log})
    print(f"saved {args.out} (fingerprint {bb.fingerprint()[:16]})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
