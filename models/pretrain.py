"""In-project pretraining of the frozen backbone on simulator frames.

The library of backbone pretraining (no simulator import: the frames come in as arrays).
The command line is ``python3 -m experiments.pretrain_backbone``; the frames are built by
:func:`sim.collect.pretraining_frames`.

Objectives (summed), on batches of (top, wrist, instruction, focus_xy) frames:

* masked-patch reconstruction (MAE-style, pixels of the masked patches from the ViT tokens
  with a linear head) on top and wrist images, ``mask_ratio`` of the patches replaced by the
  ViT's mask token;
* grounding on the fused tokens: the clean top tokens, the wrist tokens and the instruction go
  through the fusion transformer; a head scores every top-image token for "the object to move"
  and "the destination"; the default ``ground_loss="heatmap"`` trains the per-point softmax over
  the tokens with cross-entropy against a Gaussian heatmap around ``focus_xy`` (2, 2)
  (privileged object xy, from the sim) and its soft-argmax over the patch-centre grid with MSE
  (``"mse"``: the soft-argmax through a learned affine map, MSE only);
* optionally (``axis_weight`` > 0, beyond the paper) the named objects' long axes: a second head
  gives every fused top token two rho_2 vectors ``(cos 2 phi, sin 2 phi)`` (one per point), pooled
  over the tokens with the target heatmap around the true point (with the predicted softmax for
  the held-out error), squared error against ``focus_axis`` (N, 2, 2) where it is defined
  (bars, markers; NaN or zero rows elsewhere).  The position loss alone asks the fused tokens
  where the object is, not how it lies; the policy's long-axis readout (``axis_aux``) must then
  find the axis in features that were never asked to carry it.

A patch encoder with ``frozen = True`` (:class:`models.encoders.HFVisionEncoder`: local
pretrained weights) is not trained: only the fusion side (word embedding, input projection,
fusion transformer) and the heads are, with the grounding objective alone (masked-patch
reconstruction would train only the encoder; ``rec`` is logged as 0).

The frames should include scenes where the gripper is away from the objects
(:func:`sim.collect.pretraining_frames` adds :func:`sim.collect.scene_frames` to the demonstrations): in
demonstrations the gripper sits on the object to move in most frames, and a backbone trained
on those alone learns to find the gripper (measured at the start of held-out episodes: 9.6-10.1
cm from the block; with the scenes and the heatmap loss 1.3 cm).

Top frames are rotated by a random element of C_8 (inscribed-disk mask, as the frame-averaged
perceptor sees them) and ``focus_xy`` is rotated consistently (rho_1).  The heads are discarded;
the :class:`models.backbone.Backbone` is saved as one safetensors file (config in its metadata).
"""
from __future__ import annotations

import json
import math
import sys
import time
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from cyclic import rotate_all, token_centers

from .backbone import Backbone

__all__ = ["pretrain_backbone", "PretrainHeads"]


class PretrainHeads(nn.Module):
    """Pixel decoder (token -> patch pixels), grounding head (fused token -> 2 logits) and, with
    ``axis``, the long-axis head (fused token -> 2 rho_2 vectors, :meth:`axes`)."""

    def __init__(self, bb: Backbone, patch: int, axis: bool = False):
        super().__init__()
        self.recon = nn.Linear(bb.vit_dim, 3 * patch * patch)
        self.ground = nn.Sequential(nn.Linear(bb.dim, bb.dim), nn.GELU(), nn.Linear(bb.dim, 2))
        self.affine = nn.Linear(2, 2)
        # (N, 2) token centres, x right, y up, image half-width 1 (square grid or polar layout)
        self.register_buffer("centers", token_centers(bb.grid, bb.layout))
        # created last, and only when asked for: the default pretraining draws the same initial weights
        self.axis = nn.Sequential(nn.Linear(bb.dim, bb.dim), nn.GELU(), nn.Linear(bb.dim, 4)) if axis else None

    def axes(self, fused_vision, weights):
        """``(B, N, D)`` fused top tokens and pooling ``weights`` ``(B, N, 2)`` (each column sums
        to 1 over the tokens) -> ``(B, 2, 2)``: per point the weighted mean of the tokens'
        predicted ``(cos 2 phi, sin 2 phi)`` for that point."""
        per_token = self.axis(fused_vision).unflatten(-1, (2, 2))          # (B, N, 2 points, 2)
        return torch.einsum("bnk,bnkc->bkc", weights, per_token)

    def grounding(self, fused_vision, affine: bool = True):
        """``(B, N, D)`` fused top tokens -> (xy ``(B, 2, 2)``, logits ``(B, N, 2)``): a softmax
        over the tokens per point, its soft-argmax over the patch centres (units of the image
        half-width, x right, y up), through the learned affine map when ``affine``."""
        logits = self.ground(fused_vision)  # (B, N, 2)
        xy = torch.einsum("bnk,nc->bkc", logits.softmax(dim=1), self.centers)
        return (self.affine(xy) if affine else xy), logits


def _patchify(x, p):  # (B, 3, H, W) -> (B, N, 3*ph*pw), row-major tokens of ph x pw blocks (p = (ph, pw))
    B, C, H, W = x.shape
    ph, pw = p
    return x.reshape(B, C, H // ph, ph, W // pw, pw).permute(0, 2, 4, 1, 3, 5).reshape(B, (H // ph) * (W // pw),
                                                                                       C * ph * pw)


def _frame_instructions(frames: dict, n: int) -> list:
    if "instruction" in frames:
        ins = list(frames["instruction"])
    elif "instructions" in frames and "frame_episode" in frames:
        ins = [frames["instructions"][int(e)] for e in frames["frame_episode"]]
    else:
        ins = [""] * n
    if len(ins) != n:
        raise ValueError(f"got {len(ins)} instructions for {n} frames")
    return ins


@torch.no_grad()
def grounding_error(bb: Backbone, heads: PretrainHeads, frames: dict, scale: float, affine: bool = False,
                    batch: int = 64) -> dict:
    """Mean distance (cm) between the grounding head's points and ``frames['focus_xy']`` on
    unrotated frames: ``{"eval_mover_cm", "eval_dest_cm"}``.  ``scale`` = metres per output unit.
    With an axis head and ``frames['focus_axis']``, also ``eval_mover_axis_deg`` /
    ``eval_dest_axis_deg``: the mean angle (degrees, in [0, 90]) between the predicted long axis
    (pooled with the predicted softmax) and the true one over the frames where it is defined
    (NaN when it is nowhere)."""
    bb.eval()
    top = torch.as_tensor(np.asarray(frames["top"]))
    wrist = torch.as_tensor(np.asarray(frames["wrist"]))
    focus = torch.as_tensor(np.asarray(frames["focus_xy"]), dtype=torch.float32)
    instr = _frame_instructions(frames, top.shape[0])
    axes_true = _axes_or_none(frames, top.shape[0]) if heads.axis is not None else None
    n, errs, aerrs = bb.grid, [], []
    for i in range(0, top.shape[0], batch):
        x = top[i:i + batch].permute(0, 3, 1, 2).float() / 255.0
        w = wrist[i:i + batch].permute(0, 3, 1, 2).float() / 255.0
        B = x.shape[0]
        x = rotate_all(x, 1, mask=True)[:, 0]  # the inscribed-disk mask the training frames have
        tok = bb.vit(torch.cat([x, w]))
        wt = bb.pool_wrist(tok[B:])
        ids, lm = bb.encode_text(instr[i:i + B])
        fused = bb.fuse(bb.in_proj(tok[:B]), wt, ids, lm)
        pred, logits = heads.grounding(fused[:, :n * n], affine=affine)
        errs.append((pred * scale - focus[i:i + B]).norm(dim=-1))
        if axes_true is not None:
            a = heads.axes(fused[:, :n * n], logits.softmax(dim=1))
            aerrs.append(axis_angle_error(a, axes_true[i:i + B]))
    e = torch.cat(errs) * 100
    out = {"eval_mover_cm": float(e[:, 0].mean()), "eval_dest_cm": float(e[:, 1].mean())}
    if axes_true is not None:
        ae = torch.cat(aerrs)
        out["eval_mover_axis_deg"], out["eval_dest_axis_deg"] = (float(ae[:, k].nanmean()) for k in range(2))
    return out


def axis_angle_error(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` angles in degrees in [0, 90] between the long axes that the rho_2 vectors
    ``pred`` and ``true`` ``(..., 2, 2)`` (any length) stand for, NaN where ``true`` is undefined
    (a NaN or zero row): ``|arg(pred conj(true))| / 2``."""
    re = (pred * true).sum(-1)
    im = pred[..., 1] * true[..., 0] - pred[..., 0] * true[..., 1]
    return torch.atan2(im, re).abs() * (90.0 / math.pi)


def _axes_or_none(frames: dict, n: int):
    """``frames['focus_axis']`` as float32 ``(n, 2, 2)`` with undefined rows (NaN or all zero) as
    NaN, or ``None`` when the frames have none; wrong shapes raise."""
    if frames.get("focus_axis") is None:
        return None
    from .policy import _true_axes  # the one rule of which rows are defined
    a = torch.as_tensor(np.asarray(frames["focus_axis"]), dtype=torch.float32)
    if a.shape != (n, 2, 2):
        raise ValueError(f"frames['focus_axis'] must be (N, 2, 2) = ({n}, 2, 2), got {tuple(a.shape)}")
    if torch.isinf(a).any():
        raise ValueError("frames['focus_axis'] contains inf")
    values, defined = _true_axes(a, "cpu")
    return values.masked_fill(~defined[..., None], float("nan"))


class _Frames(NamedTuple):
    """The checked training frames: ``top``/``wrist`` (N, H, W, 3) uint8, ``focus`` (N, 2, 2)
    float32 metres, ``grip`` (N, 2) float32 gripper xy or ``None``, ``instr`` N strings, ``axes``
    (N, 2, 2) float32 long axes (rho_2 rows, NaN where undefined) or ``None``."""
    top: torch.Tensor
    wrist: torch.Tensor
    focus: torch.Tensor
    grip: torch.Tensor | None
    instr: list
    axes: torch.Tensor | None = None


def _check_frames(frames: dict, ground_near: float, axes: bool = False) -> _Frames:
    """The training arrays of ``frames``, checked; ``grip`` is ``None`` unless
    ``ground_near > 0`` and ``frames`` has ``state`` (gripper xy first); with ``axes`` the frames
    must carry ``focus_axis`` with at least one defined row."""
    top = torch.as_tensor(np.asarray(frames["top"]))
    wrist = torch.as_tensor(np.asarray(frames["wrist"]))
    focus = torch.as_tensor(np.asarray(frames["focus_xy"]), dtype=torch.float32)
    N = top.shape[0]
    grip = None
    if ground_near > 0 and frames.get("state") is not None:
        grip = torch.as_tensor(np.asarray(frames["state"]), dtype=torch.float32)[:, :2]
        if grip.shape[0] != N:
            raise ValueError(f"frames['state'] has {grip.shape[0]} rows for {N} frames")
    if top.ndim != 4 or top.shape[-1] != 3 or top.dtype != torch.uint8:
        raise ValueError(f"frames['top'] must be uint8 (N, H, W, 3), got {tuple(top.shape)} {top.dtype}")
    if wrist.shape != top.shape or focus.shape != (N, 2, 2):
        raise ValueError(f"frames: wrist {tuple(wrist.shape)} must match top {tuple(top.shape)}, focus_xy must be (N, 2, 2)")
    if not torch.isfinite(focus).all():
        raise ValueError("frames['focus_xy'] contains NaN or inf")
    ax = None
    if axes:
        ax = _axes_or_none(frames, N)
        if ax is None or ax.isnan().all():
            raise ValueError("axis_weight > 0 needs frames['focus_axis'] (N, 2, 2) with some defined rows "
                             "(sim.collect.pretraining_frames supplies it; a task with a bar or marker)")
    return _Frames(top, wrist, focus, grip, _frame_instructions(frames, N), ax)


def _check_ground_loss(ground_loss: str, half_width, frames: dict):
    """Check ``ground_loss``; returns the top image's half-width in metres (the argument, else
    ``frames["half_width"]``; required by the heatmap loss)."""
    if ground_loss not in ("heatmap", "mse"):
        raise ValueError(f"ground_loss must be 'heatmap' or 'mse', got {ground_loss!r}")
    if half_width is None:  # the camera's geometry comes with the frames (sim.collect.pretraining_frames)
        half_width = frames.get("half_width")
    if ground_loss == "heatmap" and not (isinstance(half_width, (int, float)) and half_width > 0):
        raise ValueError("the heatmap grounding loss needs the top image's half-width in metres at table height: "
                         "pass half_width= or frames['half_width'] (sim.scene.TOP_HALF_WIDTH for the sim's camera)")
    return half_width


def _training_backbone(backbone: Backbone | None, frame_hw: tuple, backbone_kwargs: dict) -> Backbone:
    """``backbone`` (default ``Backbone(**backbone_kwargs)`` at the frames' height) in train
    mode, checked against the frames' ``(H, W)``."""
    if backbone is None:
        backbone_kwargs.setdefault("image_size", frame_hw[0])
        backbone = Backbone(**backbone_kwargs)
    bb = backbone.train()
    if frame_hw[0] != bb.image_size:
        raise ValueError(f"frames are {frame_hw[0]}x{frame_hw[1]}, the backbone expects {bb.image_size}x{bb.image_size}")
    return bb


def _optimizer(bb: Backbone, heads: PretrainHeads, lr: float, steps: int):
    """``(params, opt, sched)``: the backbone's and the heads' parameters, AdamW (weight decay
    0.05) on them and its schedule: 50 linear warm-up steps times a cosine decay over ``steps``."""
    params = [p for p in bb.parameters() if p.requires_grad] + list(heads.parameters())  # not a frozen encoder's
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 50) * 0.5 * (1 + math.cos(math.pi * min(s, steps) / max(steps, 1))))
    return params, opt, sched


def _focus_scale(focus) -> float:
    """The largest |focus point| (metres, at least 1e-6) of ``focus`` (N, 2, 2): the output
    unit of the ``"mse"`` grounding loss."""
    return float(focus.reshape(-1, 2).norm(dim=1).max().clamp_min(1e-6))


def _sample_batch(top, wrist, focus, batch: int, u: int, n: int, mask_ratio: float, g: torch.Generator):
    """One random batch (draws from ``g`` in this order: frame indices, rotations, patch mask).

    Returns ``idx`` (B,), the top images ``x`` (B, 3, H, W) in [0, 1] rotated by a random
    element of C_u (inscribed-disk mask), the wrist images ``w`` (B, 3, H, W), ``fxy`` (B, 2, 2)
    the focus points in metres rotated with them (rho_1), the reconstruction count ``r`` and
    ``pm`` (2r, n*n) bool, the masked patches of the first ``r`` top and wrist images, and ``th``
    (B,) the rotation angles (radians) of the top images."""
    idx = torch.randint(0, top.shape[0], (batch,), generator=g)
    x = top[idx].permute(0, 3, 1, 2).float() / 255.0
    w = wrist[idx].permute(0, 3, 1, 2).float() / 255.0
    h = torch.randint(0, u, (batch,), generator=g)
    x = rotate_all(x, u, mask=True)[torch.arange(batch), h]  # random C_u rotation, disk-masked
    th = 2 * math.pi * h.float() / u
    R = torch.stack([torch.stack([th.cos(), -th.sin()], -1), torch.stack([th.sin(), th.cos()], -1)], -2)
    fxy = torch.einsum("bij,bkj->bki", R, focus[idx])  # (B, 2, 2) metres, rotated
    r = max(1, batch // 2)  # reconstruction on half of the batch (top and wrist), grounding on all
    pm = torch.rand(2 * r, n * n, generator=g) < mask_ratio
    return idx, x, w, fxy, r, pm, th


def _rotate_axes(axes: torch.Tensor, th: torch.Tensor) -> torch.Tensor:
    """``(B, 2, 2)`` rho_2 rows rotated by the angles ``th`` (B,): ``e^{2 i th} a`` (NaN stays NaN)."""
    c, s = torch.cos(2 * th)[:, None], torch.sin(2 * th)[:, None]
    return torch.stack([c * axes[..., 0] - s * axes[..., 1], s * axes[..., 0] + c * axes[..., 1]], -1)


def _forward(bb: Backbone, heads: PretrainHeads, x, w, instr: list, r: int, pm, bf16: bool, affine: bool):
    """Both objectives' outputs on one batch of ``B`` frames.

    The ViT sees ``[x[:r], w[:r]]`` with the patches of ``pm`` (2r, N) masked, then the clean
    ``x`` and ``w`` (B, 3, H, W).  Returns ``rec`` (2r, N, 3*p*p) reconstructed patch pixels
    (``None`` for ``r = 0``: a frozen encoder, clean images only) and the grounding head's
    ``pred`` (B, 2, 2) and ``logits`` (B, N, 2) on the fused top tokens, and those fused top
    tokens (B, N, D)."""
    batch, n = x.shape[0], bb.grid
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        if r:
            tok = bb.vit(torch.cat([x[:r], w[:r], x, w]),
                         patch_mask=torch.cat([pm, torch.zeros(2 * batch, n * n, dtype=torch.bool)]))
            rec = heads.recon(tok[:2 * r]).float()
        else:
            tok, rec = bb.vit(torch.cat([x, w])), None
        clean_top, clean_w = tok[2 * r:2 * r + batch], tok[2 * r + batch:]
        wt = bb.pool_wrist(clean_w)
        ids, lm = bb.encode_text(instr)
        fused = bb.fuse(bb.in_proj(clean_top), wt, ids, lm)
        pred, logits = heads.grounding(fused[:, :n * n], affine=affine)
        pred, logits = pred.float(), logits.float()
    return rec, pred, logits, fused[:, :n * n]


def _point_weights(focus_b, grip_b, ground_near: float):
    """(B, 2) weights of the grounding points, ``min(1, |point - gripper xy| / ground_near)``,
    from the unrotated ``focus_b`` (B, 2, 2) and ``grip_b`` (B, 2); ``None`` (unweighted) when
    there is no gripper xy."""
    if grip_b is None:
        return None
    return ((focus_b - grip_b[:, None]).norm(dim=-1) / ground_near).clamp(max=1.0)  # (B, 2)


def _target_heatmap(fxy, centers, n: int):
    """``(B, N, 2)``: per point a softmax over the patch ``centers`` (N, 2) of a Gaussian
    (sigma = half a patch) around ``fxy`` (B, 2, 2, units of the image half-width)."""
    d2 = ((centers[None, :, None] - fxy[:, None]) ** 2).sum(-1)  # (B, N, 2)
    return torch.softmax(-d2 / (2 * (1.0 / n) ** 2), dim=1)


def _axis_loss(pred_axes, axes, wts):
    """Half the weighted squared error of the pooled ``pred_axes`` (B, 2, 2) against the rotated
    true ``axes`` (B, 2, 2, NaN rows undefined), over the defined rows; ``wts`` (B, 2) or ``None``."""
    ok = ~axes.isnan().any(-1)
    se = ((pred_axes - torch.nan_to_num(axes)) ** 2).sum(-1)
    w = ok.float() * (wts if wts is not None else 1.0)
    return (se * w).sum() / (2 * w.sum()).clamp_min(1e-6)


def _grounding_losses(pred, logits, fxy, centers, n: int, wts, heatmap: bool):
    """``(g_loss, g_total)``: the weighted squared error of ``pred`` (B, 2, 2) against ``fxy``
    (B, 2, 2, output units) and, with ``heatmap``, that plus the weighted cross-entropy of the
    per-point softmax of ``logits`` (B, N, 2) against :func:`_target_heatmap` around ``fxy``
    over the patch ``centers`` (N, 2)."""
    per_point = ((pred - fxy) ** 2).mean(-1)  # (B, 2)
    if heatmap:  # soft targets over the patch centres, sigma = half a patch
        target = _target_heatmap(fxy, centers, n)
        ce = -(target * logits.log_softmax(dim=1)).sum(1)  # (B, 2)
    wts = wts if wts is not None else torch.ones_like(per_point)
    wsum = wts.sum().clamp_min(1e-6)
    g_loss = (per_point * wts).sum() / wsum
    return g_loss, g_loss + ((ce * wts).sum() / wsum if heatmap else 0.0)


def _batch_losses(bb: Backbone, heads: PretrainHeads, data: _Frames, batch: int, group_order: int,
                  mask_ratio: float, scale: float, ground_near: float, heatmap: bool, bf16: bool,
                  g: torch.Generator):
    """Draw one batch from ``data`` (with ``g``) and return ``(rec_loss, g_loss, g_total,
    axis_loss)``: the masked-patch reconstruction MSE, the grounding squared error (output units:
    ``scale`` metres), that plus the heatmap cross-entropy when ``heatmap``, and the long-axis
    loss (:func:`_axis_loss`, pooled with the target heatmap; ``None`` without an axis head)."""
    n, p = bb.grid, bb.image_size // bb.grid
    idx, x, w, fxy, r, pm, th = _sample_batch(data.top, data.wrist, data.focus, batch, group_order, n, mask_ratio, g)
    fxy = fxy / scale
    r = 0 if getattr(bb.vit, "frozen", False) else r  # a frozen encoder: no reconstruction
    rec, pred, logits, fused = _forward(bb, heads, x, w, [data.instr[i] for i in idx.tolist()], r, pm, bf16,
                                        not heatmap)
    if r:  # the pixels the encoder cut into patches (a polar encoder's: the polar images)
        seen = getattr(bb.vit, "patch_pixels", None)
        imgs = torch.cat([x[:r], w[:r]])
        target = _patchify(seen(imgs) if seen is not None else imgs, getattr(bb.vit, "patch_shape", (p, p)))
        rec_loss = ((rec - target) ** 2).mean(-1)[pm].mean()
    else:
        rec_loss = x.new_zeros(())
    wts = _point_weights(data.focus[idx], None if data.grip is None else data.grip[idx], ground_near)
    g_loss, g_total = _grounding_losses(pred, logits, fxy, heads.centers, n, wts, heatmap)
    a_loss = None
    if heads.axis is not None:
        pool = _target_heatmap(fxy, heads.centers, n)   # heatmap loss only: fxy in half-width units
        a_loss = _axis_loss(heads.axes(fused, pool).float(), _rotate_axes(data.axes[idx], th), wts)
    return rec_loss, g_loss, g_total, a_loss


def _step(opt, sched, params: list, loss) -> None:
    """One optimiser step on ``loss`` (gradient norm clipped at 1) and one schedule step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()
    sched.step()


def _log_row(step: int, run: dict, scale: float, t0: float, bb: Backbone, heads: PretrainHeads,
             eval_frames: dict | None, affine: bool) -> dict:
    """The log row after ``step`` steps: the mean losses since the last row (``run``), the
    grounding RMSE in metres (``scale`` metres per output unit), the elapsed time and, with
    ``eval_frames``, the held-out grounding error (the backbone is left in train mode)."""
    row = {"step": step, "rec": run["rec"] / run["n"], "ground": run["ground"] / run["n"],
           "ground_rmse_m": math.sqrt(run["ground"] / run["n"]) * scale, "time_s": time.time() - t0}
    if "axis" in run:
        row["axis"] = run["axis"] / run["n"]
    if eval_frames is not None:
        row.update(grounding_error(bb, heads, eval_frames, scale, affine=affine))
        bb.train()
    return row


def _report(row: dict, log, bar) -> None:
    """Send a log row to ``log`` (one JSON line, floats rounded) and the bar's postfix."""
    if log:
        log(json.dumps({k: round(v, 5) if isinstance(v, float) else v for k, v in row.items()}))
    bar.set_postfix(rec=f"{row['rec']:.4f}", ground=f"{row['ground']:.4f}")


class _NoBar:
    """Stands in for the progress bar when there is none: every call does nothing."""

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, **kw) -> None:
        pass


def _progress_bar(total: int, enabled: bool, desc: str):
    """A tqdm bar on stderr (a :class:`_NoBar` when disabled or tqdm is not installed)."""
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm comes with the app extra
        return _NoBar()
    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr)


def _close_bar(bar, summary: str) -> None:
    """Close a real ``bar`` and print the one-line ``summary`` under it."""
    if not isinstance(bar, _NoBar):
        bar.close()
        print(summary, file=sys.stderr)


def pretrain_backbone(frames: dict, steps: int = 1000, seed: int = 0, batch: int = 32, lr: float = 1e-3,
                      mask_ratio: float = 0.5, group_order: int = 8, backbone: Backbone | None = None,
                      log_every: int = 50, log=print, ground_weight: float = 1.0, bf16: bool = False,
                      ground_near: float = 0.05, ground_loss: str = "heatmap", half_width: float | None = None,
                      eval_frames: dict | None = None, progress: bool = True, axis_weight: float = 0.0,
                      **backbone_kwargs):
    """Pretrain a :class:`Backbone` on simulator frames and return it (unfrozen; the caller saves).

    Args:
        frames: ``top`` (N, H, W, 3) uint8, ``wrist`` (N, H, W, 3) uint8, ``focus_xy`` (N, 2, 2),
            and ``instruction`` (N strings) or ``instructions`` (E) + ``frame_episode`` (N)
            (the layout of ``sim.data.DemoDataset.frames()`` plus its ``.instructions``).
        steps, seed, batch, lr: optimisation (AdamW, cosine decay, 50 warm-up steps).
        mask_ratio: fraction of masked patches for reconstruction.
        bf16: bfloat16 autocast on CPU (measured slower than fp32 for this small model here).
        group_order: rotation augmentation of the top frames over C_u (default C_8).
        backbone: start from this backbone (default: ``Backbone(**backbone_kwargs)``; e.g.
            ``vit=HFVisionEncoder(folder)`` there: a frozen encoder, module docstring).
        ground_near: metres; when ``frames`` has ``state`` (gripper xy first), each grounding
            point is weighted by ``min(1, |point - gripper xy| / ground_near)`` (0 = unweighted).
            In demonstrations the gripper sits on the block in most frames, so an unweighted
            grounding loss is lowest for features that locate the *gripper*; measured: such a
            backbone's object estimate at the start of an episode lies 4 cm from the gripper
            and 10 cm from the block.  (:func:`sim.collect.scene_frames` supplies frames where
            the gripper is elsewhere.)
        ground_loss: ``"heatmap"`` (default): cross-entropy between the per-point softmax over
            the top tokens and a Gaussian heatmap (sigma = half a patch) around the true point,
            plus the squared error of the soft-argmax, both in units of the image half-width
            (``half_width`` metres at table height: the argument, else ``frames["half_width"]``); or
            ``"mse"``: the squared error of the affine-mapped soft-argmax in units of the largest
            |focus_xy| (the objective before the option existed).  The heatmap's gradient does
            not vanish when the softmax is spread over the whole image, where the soft-argmax
            sits at the centre whatever the logits favour.
        eval_frames: optional held-out frames (same layout); at every log row the grounding head
            is evaluated on them (unrotated) and ``eval_mover_cm`` / ``eval_dest_cm`` (mean
            distance of the predicted points from the true ones) are logged.
        progress: a tqdm bar over the steps on stderr, and a one-line summary there at the end.
        axis_weight: > 0 adds that times the long-axis loss (module docstring; needs
            ``frames["focus_axis"]`` and the heatmap loss); the log rows then have ``axis`` and,
            with ``eval_frames`` carrying ``focus_axis``, ``eval_mover_axis_deg`` / ``eval_dest_axis_deg``.
    Returns:
        the trained Backbone; ``backbone.pretrain_log`` holds the loss curve (list of dicts).
    """
    if not (isinstance(axis_weight, (int, float)) and math.isfinite(axis_weight) and axis_weight >= 0):
        raise ValueError(f"axis_weight must be a finite number >= 0, got {axis_weight!r}")
    if axis_weight > 0 and ground_loss != "heatmap":
        raise ValueError("axis_weight > 0 pools the axis head with the heatmap: it needs ground_loss='heatmap'")
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    data = _check_frames(frames, ground_near, axes=axis_weight > 0)
    half_width, heatmap = _check_ground_loss(ground_loss, half_width, frames), ground_loss == "heatmap"
    bb = _training_backbone(backbone, (data.top.shape[1], data.top.shape[2]), backbone_kwargs)
    heads = PretrainHeads(bb, bb.image_size // bb.grid, axis=axis_weight > 0)
    scale = half_width if heatmap else _focus_scale(data.focus)  # metres per grounding output unit
    params, opt, sched = _optimizer(bb, heads, lr, steps)
    fresh = lambda: {"rec": 0.0, "ground": 0.0, "n": 0, **({"axis": 0.0} if heads.axis is not None else {})}  # noqa: E731
    curve, t0, run, bar = [], time.time(), fresh(), _progress_bar(steps, progress, "pretrain")
    for step in range(steps):
        rec_loss, g_loss, g_total, a_loss = _batch_losses(bb, heads, data, batch, group_order, mask_ratio, scale,
                                                          ground_near, heatmap, bf16, g)
        loss = rec_loss + ground_weight * g_total
        if a_loss is not None:
            loss = loss + axis_weight * a_loss
            run["axis"] += float(a_loss.detach())
        _step(opt, sched, params, loss)
        run["rec"] += float(rec_loss.detach()); run["ground"] += float(g_loss.detach()); run["n"] += 1
        if (step + 1) % log_every == 0 or step == steps - 1:
            curve.append(_log_row(step + 1, run, scale, t0, bb, heads, eval_frames, not heatmap))
            _report(curve[-1], log, bar)
            run = fresh()
        bar.update(1)
    _close_bar(bar, f"pretrained {steps} steps in {time.time() - t0:.1f} s")
    bb.pretrain_log = curve
    return bb.eval()
