"""The three policy variants of the paper behind one LeRobot-style interface.

* ``"baseline"``  -- frozen backbone (plain ViT tokens, no frame averaging) -> psi (trainable
  residual MLP) -> frozen fusion with wrist + language tokens -> GR00T-style DiT head
  (:class:`models.baseline.BaselineDiT`).
* ``"equiactor"`` -- the same backbone path, EquiActor with invariant context (Q/K trivial, V regular).
* ``"equivla"``   -- EquiPerceptor (token-level frame averaging, projectors, Equivariant Adapter)
  + EquiActor with equivariant context.  ``grounding="none"`` is the paper's perception, where
  the instruction reaches the equivariant tokens only through the adapter's gates, computed
  from *global* language and vision summaries, and the fusion sees the paper's unaligned orbit
  average z_inv.  ``grounding="fused"`` (beyond the paper) feeds the fusion the ALIGNED
  frame-averaged tokens instead (:func:`models.perceptor.aligned_invariant`: each token the
  mean of the u views of the same patch) and reads its output rows ``z_ctx[:, :N]`` (every
  row has attended to the instruction; the rows permute with the grid under a rotation):
  (i) :class:`models.perceptor.GroundedTokenGate` scales every token's
  regular fields by an invariant gate of its own fused row, so the instruction selects tokens;
  (ii) K more spatial-softmax keypoints with invariant logits from those rows,
  ``p_c = sum_i softmax_i(l_c(z_ctx_i)) pos_i`` -- K rho_1 vectors that rotate with the scene
  (weights permuted by tau(g), ``pos_{tau(g) i} = R(g theta) pos_i``), feeding the focus head
  and the action head's state token.  Both exact wherever tau is (C_4; the quarter turns of
  C_8 with ``reassignment="consistent"`` or ``"bilinear"``).

``build_policy(variant, group_order, ...) -> Policy``.  Policy interface:

* ``encode_frames(top, wrist) -> dict`` of per-frame features that depend on the frozen backbone
  only (cacheable): equivla ``{"z_eq" (B, N, D*u), "z_inv" (B, N, D), "wrist" (B, Nw, D)}``,
  baseline/equiactor ``{"tokens" (B, N, D), "wrist" (B, Nw, D)}``.
* ``forward(batch) -> (loss, info)``: flow-matching loss, Eq. (flow_loss).
* ``predict_action_chunk(obs, noise=None) -> (B, H, A)`` raw action units (Euler, K steps).
* ``select_action(obs)`` with an action queue of ``n_action_steps``; ``reset()``.
* ``fit_normalizer(states, actions)``; ``rotate_observation(obs, g)``; ``rotate_actions(a, g)``;
  ``rotate_noise(eps, g)``.

Flow matching (GR00T N1.5): ``a_k = (1 - k) eps + k a`` (normalised actions), target ``a - eps``;
flow time ``k = (s - b) / s`` with ``b ~ Beta(1.5, 1)`` and ``s = 0.999`` -- concentrated near
k = 0, the noisy end; inference integrates ``k: 0 -> 1`` with ``flow_steps`` Euler steps.

Images: ``top``/``wrist`` as uint8 ``(B, H, W, 3)`` (the sim's format) or float ``(B, 3, H, W)``
in [0, 1].  The top image is multiplied by the inscribed-disk mask (``mask_top=True``) for every
variant, so all variants see the same pixels.

Why one file of over 500 lines: the policy, its config with the validation rules, and its
directory format (save_pretrained / from_pretrained) are one contract -- what a policy is, what
rebuilds it, what is on disk -- kept side by side so they cannot drift apart.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cyclic import SCHEMES, EquivariantLinear, Rep, circular_mask, rotate_image

from .actor import ACTION_REPS, STATE_REP, EquiActor, clear_context_memos
from .backbone import Backbone
from .baseline import BaselineDiT
from .normalize import Normalizer
from .perceptor import (POSITION_REP, EquiPerceptor, GroundedTokenGate, RegularSpatialKeypoints, ResidualMLP,
                        SpatialKeypoints, frame_average, patch_position_features)

__all__ = ["PolicyConfig", "Policy", "build_policy", "yaw_hints", "VARIANTS", "save_pretrained", "from_pretrained",
           "validate_config", "config_field"]

VARIANTS = ("baseline", "equiactor", "equivla")
GROUNDINGS = ("none", "fused")  # EquiVLA perception: the paper's, or language-grounded (PolicyConfig.grounding)


AXIS_POOL_REP = "2xR1"  # axis_objects: positions of the two axis pools (object, destination), unit-grid coordinates
AXIS_REP = "2xR2"  # axis_aux: (cos 2 yaw, sin 2 yaw) of the object to move and of its destination
HINT_REP = "2xR1 + 4x0"  # axis_hint: grasp and place gripper yaws (cos, sin), then their turns' cos/sin
# yaw_relative: the absolute action [x, y, z, cos, sin, width] with its yaw as the turn from the
# gripper's yaw (invariant), as the action head predicts it (Policy.yaw_to_head)
YAW_RELATIVE_REP = "1xR1 + 1x0 + 2x0 + 1x0"
# yaw_hint_anchor: the finger width (state[5], metres; invariant) strictly between these means
# the gripper holds something (a bar ~0.02, a block ~0.045-0.05; open 0.08, closed on nothing 0;
# tests/test_yaw_relative.py checks them against sim's recorded demonstrations)
HOLD_WIDTH = (0.005, 0.07)
FOCUS_SCALE = 0.2  # metres: focus_xy targets of the auxiliary head are divided by it (the workspace radius)


def config_field(default, help: str):
    """A config field with its help text (train.py's command line is generated from these);
    a callable default (e.g. ``dict``) becomes the field's ``default_factory``."""
    if callable(default):
        return field(default_factory=default, metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy (JSON-serialisable via ``dataclasses.asdict``); the
    defaults are the main job's.  Validated in ``__post_init__``; saved in every policy directory
    and read back verbatim (nothing is re-derived when a policy is loaded)."""
    variant: str = config_field("equivla", "policy variant: baseline | equiactor | equivla")
    group_order: int = config_field(8, "u of the rotation group C_u")
    control: str = config_field("absolute", "action parameterisation: relative | absolute")
    horizon: int = config_field(16, "action chunk length H")
    fields: int = config_field(16, "regular fields (width / u) of the action head")
    depth: int = config_field(4, "action-head blocks")
    heads: int = config_field(4, "attention heads (must divide fields)")
    flow_steps: int = config_field(8, "Euler steps of the flow-matching sampler")
    n_action_steps: int = config_field(8, "actions executed per chunk before re-planning (1..horizon)")
    state_rep: str = config_field(STATE_REP, "representation of the state vector (sim.STATE_REP)")
    action_rep: str = config_field("", "representation of an action ('' = the one of --control, sim.ACTION_REPS)")
    cond_dim: int = config_field(128, "width of the flow-time conditioning")
    inv_dim: int = config_field(0, "EquiPerceptor invariant-token width (0 = the backbone's width)")
    mask_top: bool = config_field(True, "multiply the top image by the inscribed-disk mask (every variant)")
    fa_subset: int = config_field(0, "stochastic frame averaging: 0 = all of G, m = m random elements")
    beta_alpha: float = config_field(1.5, "flow-time Beta(alpha, beta) distribution: alpha")
    beta_beta: float = config_field(1.0, "flow-time Beta(alpha, beta) distribution: beta")
    beta_s: float = config_field(0.999, "flow time k = (s - b) / s: s")
    backbone: dict = config_field(dict, "the frozen backbone's config (Backbone.config(); set when the policy is built)")
    context_pos: bool = config_field(True, "add a (equivariant, for EquiVLA) position embedding to the visual context tokens")
    keypoints: int = config_field(8, "spatial-softmax keypoint channels fed to the state token (0 = none)")
    focus_aux: bool = config_field(True, "auxiliary loss: keypoints -> xy of the named object and destination (needs keypoints)")
    focus_relative: bool = config_field(True, "the action head also gets those two points minus the gripper xy (needs focus-aux)")
    focus_oracle: bool = config_field(False, "diagnostic: use the TRUE points there (privileged; eval passes them too)")
    axis_oracle: bool = config_field(False, "diagnostic, with axis_aux: the action head gets the TRUE long axes "
                                     "(focus_axis) where defined in place of the predicted ones, and the axis hints "
                                     "computed from them, in training and evaluation (privileged; eval passes them; "
                                     "eval.py --axis-oracle switches it on for any axis_aux run)")
    axis_teacher: bool = config_field(False, "with axis_aux, beyond the paper: in training only, the action head gets "
                                      "the long axes' training targets (focus_axis) where defined in place of the "
                                      "predicted ones (and the hints computed from them), so it learns to follow a "
                                      "right hint; at inference the predicted axes, as without it")
    axis_aux: bool = config_field(False, "beyond the paper: read the long-axis orientation (rho_2) of the named object and "
                                  "destination from the token features pooled by the keypoints' attention, train it "
                                  "against (cos 2 yaw, sin 2 yaw) (sim.data.focus_axis) and feed it to the action head "
                                  "(needs keypoints; EquiVLA needs grounding=fused)")
    axis_attention: int = config_field(0, "with axis_aux: pool the tokens with this many attention channels of "
                                       "their own (invariant logits) instead of the keypoints' attention (0)")
    axis_objects: bool = config_field(False, "with axis_aux, beyond the paper: one attention pool per named object "
                                      "(object to move, destination), each pool's position trained towards that "
                                      "object's focus point, and one shared equivariant map reading each pool's long "
                                      "axis (Policy.axis_readout); the pools' positions (2xR1) join the keypoints")
    axis_hint: bool = config_field(False, "with axis_aux: also feed the action head the two gripper yaws those axes "
                                   "imply (grasp: the object's axis nearest the gripper's; place: the gripper turned "
                                   "by the object-to-destination angle), as rho_1 vectors and invariant cos/sin "
                                   "(Policy.yaw_hints)")
    yaw_relative: bool = config_field(False, "absolute control, beyond the paper: the action head predicts each chunk "
                                      "step's yaw as the turn from the gripper's yaw at the observation ((cos, sin), "
                                      "invariant) and the policy turns it back (Policy.yaw_to_head)")
    yaw_hint_anchor: bool = config_field(False, "absolute control with axis_hint, beyond the paper: the action head "
                                         "predicts each chunk step's yaw as the turn from the axis hint's target yaw "
                                         "(the grasp hint while the gripper is open or closed on nothing, the place "
                                         "hint while it holds something: models.policy.HOLD_WIDTH), so following "
                                         "the hint is the head's zero (Policy.yaw_anchor)")
    grounding: str = config_field("", "EquiVLA's language grounding: none (the paper's perception) | fused (beyond "
                                  "the paper: the fusion sees the aligned frame-averaged tokens; a per-token language "
                                  "gate and keypoints of its rows; models.policy docstring) | '' = fused for equivla, "
                                  "none for the other variants")
    reassignment: str = config_field("consistent", "EquiVLA's token reassignment tau~: consistent (ties broken once per "
                                           "quarter-turn orbit: exact on quarter turns) | paper (independent argmin) | "
                                           "bilinear (bilinear resampling between patch centres, exact on quarter "
                                           "turns; cyclic.grid)")

    def __post_init__(self):
        """Validate every field (a ``ValueError`` names the field, the value and what is allowed)."""
        validate_config(self, POLICY_RULES)
        if not self.action_rep:  # the control mode's own: stored explicitly from here on
            self.action_rep = ACTION_REPS[self.control]
        if not self.grounding:  # the variant's own: stored explicitly from here on
            self.grounding = "fused" if self.variant == "equivla" else "none"
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps={self.n_action_steps} must be <= horizon={self.horizon} "
                             f"(a chunk has only horizon actions)")
        if self.fields % self.heads:
            raise ValueError(f"heads={self.heads} must divide fields={self.fields} "
                             f"(each attention head owns whole regular fields)")
        if self.grounding != "none" and self.variant != "equivla":
            raise ValueError(f"grounding={self.grounding!r} is an EquiVLA perception; variant {self.variant!r} "
                             f"needs grounding='none'")
        if self.focus_oracle and not self.focus_relative:
            raise ValueError("focus_oracle needs focus_relative (it replaces the prediction that feature uses)")
        if self.focus_relative and not self.focus_aux:
            raise ValueError("focus_relative needs focus_aux (it feeds the focus head's prediction)")
        if self.focus_aux and not self.keypoints:
            raise ValueError("focus_aux needs keypoints > 0 (it reads the keypoints); with keypoints=0 "
                             "switch it off (train.py: --no-focus-aux --no-focus-relative)")
        if self.axis_aux and not self.keypoints:
            raise ValueError("axis_aux needs keypoints > 0 (it pools the tokens with the keypoints' attention)")
        if self.axis_attention and not self.axis_aux:
            raise ValueError("axis_attention needs axis_aux (it is the axis readout's own attention)")
        for name in ("axis_oracle", "axis_teacher"):
            if getattr(self, name) and not self.axis_aux:
                raise ValueError(f"{name} needs axis_aux (it replaces the predicted axes)")
        if self.axis_objects and not self.axis_aux:
            raise ValueError("axis_objects needs axis_aux (it is a design of the axis readout)")
        if self.axis_objects and self.axis_attention:
            raise ValueError("axis_objects has its own two pools (one per named object): leave axis_attention at 0")
        if self.axis_hint and not self.axis_aux:
            raise ValueError("axis_hint needs axis_aux (it is computed from the predicted axes)")
        for name in ("yaw_relative", "yaw_hint_anchor"):
            if getattr(self, name) and (self.control != "absolute" or self.action_rep != ACTION_REPS["absolute"]):
                raise ValueError(f"{name} needs control='absolute' with its action rep {ACTION_REPS['absolute']!r} "
                                 f"(the yaw (cos, sin) at action[3:5]), got control={self.control!r}, "
                                 f"action_rep={self.action_rep!r}")
        if self.yaw_hint_anchor and self.yaw_relative:
            raise ValueError("yaw_hint_anchor and yaw_relative are two anchors of the head's yaw: choose one")
        if self.yaw_hint_anchor and not self.axis_hint:
            raise ValueError("yaw_hint_anchor needs axis_hint (its anchor is the hints' target yaw)")
        if self.axis_aux and self.variant == "equivla" and self.grounding != "fused":
            raise ValueError("axis_aux on EquiVLA needs grounding='fused' (its invariant keypoint attention)")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


def validate_config(cfg, rules: dict) -> None:
    """Check a config dataclass against ``rules``: field -> ``(kind, allowed)`` with kind one of
    ``"int"`` / ``"real"`` (``allowed`` = ``(lo, hi)``, inclusive, None = unbounded), ``"choice"``
    (``allowed`` = tuple of values), ``"bool"``, ``"str"``.  Raises ``ValueError`` naming the field,
    the value and what is allowed -- the one place every setting is validated."""
    for name, (kind, allowed) in rules.items():
        v = getattr(cfg, name)
        if kind == "any":
            continue
        if kind == "bool":
            ok, what = isinstance(v, bool), "true or false"
        elif kind == "choice":
            ok, what = v in allowed, "one of " + ", ".join(map(repr, allowed))
        elif kind == "str":
            ok, what = isinstance(v, str) and bool(v), "a non-empty string"
        else:
            lo, hi = allowed
            ok = (_is_int(v) if kind == "int" else _is_real(v)) and (lo is None or v >= lo) and (hi is None or v <= hi)
            what = ("an integer" if kind == "int" else "a finite number") + (
                f" >= {lo}" if hi is None else f" <= {hi}" if lo is None else f" in [{lo}, {hi}]")
        if not ok:
            raise ValueError(f"{name}={v!r} is not allowed: expected {what}")


POLICY_RULES = {
    "variant": ("choice", VARIANTS), "group_order": ("int", (1, 64)), "control": ("choice", ("relative", "absolute")),
    "horizon": ("int", (1, 256)), "fields": ("int", (1, None)), "depth": ("int", (1, None)), "heads": ("int", (1, None)),
    "flow_steps": ("int", (1, 1000)), "n_action_steps": ("int", (1, 256)), "state_rep": ("str", None),
    "action_rep": ("any", None), "cond_dim": ("int", (1, None)), "inv_dim": ("int", (0, None)), "mask_top": ("bool", None),
    "fa_subset": ("int", (0, None)), "beta_alpha": ("real", (1e-6, None)), "beta_beta": ("real", (1e-6, None)),
    "beta_s": ("real", (1e-6, 1.0)), "context_pos": ("bool", None), "keypoints": ("int", (0, None)),
    "focus_aux": ("bool", None), "focus_relative": ("bool", None), "focus_oracle": ("bool", None),
    "axis_oracle": ("bool", None), "axis_teacher": ("bool", None),
    "axis_aux": ("bool", None), "axis_attention": ("int", (0, 64)), "axis_hint": ("bool", None),
    "axis_objects": ("bool", None),
    "yaw_relative": ("bool", None), "yaw_hint_anchor": ("bool", None),
    "reassignment": ("choice", SCHEMES), "grounding": ("choice", ("",) + GROUNDINGS),
}


# LeRobot's observation keys -> ours (the same names sim.lerobot.DEFAULT_KEYS writes; models
# does not import sim, so tests/test_lerobot.py checks the two agree)
LEROBOT_KEYS = {"observation.images.top": "top", "observation.images.wrist": "wrist",
                "observation.state": "state", "task": "instruction"}


def from_lerobot_batch(batch: dict) -> dict:
    """A LeRobot-style batch (keys :data:`LEROBOT_KEYS`, images float ``(B, 3, H, W)`` in [0, 1]
    or uint8 ``(B, H, W, 3)``, ``task`` a string or B strings) as the policy's own observation
    dict; a batch with our keys is returned unchanged.  Mixing the two raises ``ValueError``."""
    if not any(k in batch for k in LEROBOT_KEYS if k.startswith("observation.")):
        return batch
    ours = [v for v in LEROBOT_KEYS.values() if v in batch]
    if ours:
        raise ValueError(f"observation mixes LeRobot keys with the policy's own keys {ours}")
    missing = [k for k in LEROBOT_KEYS if k not in batch]
    if missing:
        raise ValueError(f"LeRobot-style observation lacks {missing} (needs {list(LEROBOT_KEYS)})")
    return {v: batch[k] for k, v in LEROBOT_KEYS.items()}


def _to_float_images(x, size: int, name: str) -> torch.Tensor:
    """uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1] -> float32 (B, 3, H, W)."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} image must be a numpy array or torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4:
        raise ValueError(f"{name} images must be batched: uint8 (B, H, W, 3) or float (B, 3, H, W), got {tuple(x.shape)}")
    if x.dtype == torch.uint8:
        if x.shape[-1] != 3:
            raise ValueError(f"{name} uint8 images must be (B, H, W, 3), got {tuple(x.shape)}")
        x = x.permute(0, 3, 1, 2).float() / 255.0
    elif x.is_floating_point():
        if x.shape[1] != 3:
            raise ValueError(f"{name} float images must be (B, 3, H, W) in [0, 1], got {tuple(x.shape)}")
        x = x.float()
        if _eager() and not torch.isfinite(x).all():
            raise ValueError(f"{name} image contains NaN or inf")
    else:
        raise ValueError(f"{name} images must be uint8 or float, got dtype {x.dtype}")
    if x.shape[-2:] != (size, size):
        raise ValueError(f"{name} image size {tuple(x.shape[-2:])} does not match the backbone's {size}x{size}")
    return x


def _fit_array(x, name: str, dim: int, rep, ndims) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"fit_normalizer: {name} must be a numpy array or torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"fit_normalizer: {name} must be floating point, got dtype {x.dtype}")
    want = " or ".join(("(N, " + "T, " * (k - 2) + f"{dim})") for k in ndims)
    if x.ndim not in ndims or x.shape[-1] != dim:
        raise ValueError(f"fit_normalizer: {name} must be {want} for rep {rep}, got shape {tuple(x.shape)}")
    if x.numel() == 0:
        raise ValueError(f"fit_normalizer: {name} is empty")
    if not torch.isfinite(x).all():
        raise ValueError(f"fit_normalizer: {name} contains NaN or inf")
    return x


def _eager() -> bool:
    """Whether value checks (NaN/inf, fitted normaliser) run: always except while torch.export traces
    (there a Python branch on a tensor's value is a data-dependent guard it cannot resolve; the
    deployed program's caller checks its inputs, models.export; torch.compile graph-breaks on them
    and still runs them)."""
    return not torch.compiler.is_exporting()


def _encoded_instruction(instruction, B: int, max_len: int):
    """``(ids (B, L) int64, mask (B, L) bool)`` when ``instruction`` is an already-encoded
    instruction (a pair of tensors from ``Backbone.encode_text``; L <= max_len), None for text."""
    if not (isinstance(instruction, tuple) and len(instruction) == 2
            and all(isinstance(t, torch.Tensor) for t in instruction)):
        return None
    ids, mask = instruction
    if (ids.ndim != 2 or ids.shape[0] != B or mask.shape != ids.shape or ids.dtype != torch.long
            or mask.dtype != torch.bool or ids.shape[1] > max_len):
        raise ValueError(f"an encoded instruction must be (ids (B={B}, L) int64, mask (B, L) bool) with "
                         f"L <= {max_len}, got ids {tuple(ids.shape)} {ids.dtype} and mask {tuple(mask.shape)} "
                         f"{mask.dtype}")
    return ids, mask


def _all_finite(t: torch.Tensor) -> bool:
    """``bool(torch.isfinite(t).all())`` for a float tensor, from one min/max pass (NaN propagates
    through both, +-inf shows in one): many times faster on the (B, N, D*u) frame-averaged features
    checked every training step."""
    if t.numel() == 0 or not t.is_floating_point():
        return True
    lo, hi = torch.aminmax(t)
    return bool(torch.isfinite(lo) & torch.isfinite(hi))


def _tensor(x, name, dtype=torch.float32):
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.asarray(x))
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be an array or tensor, got {type(x).__name__}")
    x = x.to(dtype)
    if x.is_floating_point() and _eager() and not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def _half_turn(z: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` -> ``(..., 2)``: (cos, sin) of half the angle of ``z`` = (x, y), the angle taken
    in (-pi, pi], so the half angle lies in (-pi/2, pi/2] (cos >= 0)."""
    half = 0.5 * torch.atan2(z[..., 1], z[..., 0])
    return torch.stack([torch.cos(half), torch.sin(half)], -1)


def _cmul(a: torch.Tensor, b: torch.Tensor, conj_b: bool = False) -> torch.Tensor:
    """Complex product of ``(..., 2)`` pairs (x + iy); ``conj_b``: times the conjugate of ``b``."""
    bx, by = b[..., 0], (-b[..., 1] if conj_b else b[..., 1])
    return torch.stack([a[..., 0] * bx - a[..., 1] * by, a[..., 0] * by + a[..., 1] * bx], -1)


def _gripper_yaw(state_raw: torch.Tensor) -> torch.Tensor:
    """``(B, 2)``: the gripper's unit ``(cos, sin)`` yaw (rho_1), ``state_raw[:, 3:5]`` of a raw
    state ``(B, >= 5)`` (``sim.STATE_REP``), renormalised."""
    c = state_raw[:, 3:5]
    return c / c.norm(dim=-1, keepdim=True).clamp_min(1e-8)


def _true_axes(focus_axis, device):
    """``(values, defined)`` of true long axes ``focus_axis`` ``(B, 2, 2)`` (rho_2 rows; the
    training targets :func:`sim.data.focus_axis` mark an undefined row NaN, the env's
    ``info["focus_axis"]`` a zero vector): ``values`` ``(B, 2, 2)`` float32 on ``device`` with
    undefined rows 0, ``defined`` ``(B, 2)`` bool."""
    fa = focus_axis if isinstance(focus_axis, torch.Tensor) else torch.as_tensor(np.asarray(focus_axis, np.float32))
    fa = fa.float().to(device).reshape(-1, 2, 2)
    values = torch.nan_to_num(fa)
    return values, torch.isfinite(fa).all(-1) & (values.abs().sum(-1) > 0)


def _holding(state_raw: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: the gripper holds something, ``HOLD_WIDTH[0] < width < HOLD_WIDTH[1]`` with
    the finger width at ``state_raw[:, 5]`` (``sim.STATE_REP``; an invariant)."""
    w = state_raw[:, 5]
    return (w > HOLD_WIDTH[0]) & (w < HOLD_WIDTH[1])


def _point_loss(pred, s_raw, focus_xy, focus_near: float, device):
    """Half the squared error per point of predicted points ``pred`` ``(B, 4)`` (object,
    destination; units of ``FOCUS_SCALE`` m) against ``focus_xy`` ``(B, 2, 2)`` metres: a plain
    mean, or with ``focus_near`` > 0 weighted per point by ``min(1, |point - gripper xy| /
    focus_near)`` (gripper xy = ``s_raw[:, :2]``, the raw state (B, 6)): a readout that tracks the
    gripper is right at the points the gripper is at, so those points give it little credit."""
    B = s_raw.shape[0]
    tgt = _tensor(focus_xy, "focus_xy").to(device).reshape(B, 2, 2) / FOCUS_SCALE
    se = ((pred.reshape(B, 2, 2) - tgt) ** 2).sum(-1)                        # (B, 2)
    if focus_near > 0:
        d = (tgt - s_raw[:, None, :2] / FOCUS_SCALE).norm(dim=-1) * FOCUS_SCALE
        w = (d / focus_near).clamp(max=1.0)
        return (se * w).sum() / (2 * w.sum()).clamp_min(1e-6)
    return se.mean() / 2


def yaw_hints(axes: torch.Tensor, state_raw: torch.Tensor) -> torch.Tensor:
    """The gripper yaws two predicted long axes imply (``axis_hint``, beyond the paper).

    ``axes`` ``(B, 4)``: the object's and the destination's axes as rho_2 vectors
    ``a = (cos 2 phi, sin 2 phi)`` (``AXIS_REP``, any length); ``state_raw`` ``(B, >= 5)`` with the
    gripper's ``c = (cos gamma, sin gamma)`` (rho_1) at ``[3:5]`` (``sim.STATE_REP``).  In complex
    notation, with ``half(z)`` = e^{i arg(z) / 2}, arg in (-pi, pi]:

    * grasp: ``d_g = half(a_obj conj(c)^2)`` (the turn to the member of {phi + k pi} nearest gamma,
      as the experts choose it), target ``c d_g``;
    * place: ``d_p = half(a_dest conj(a_obj))`` (the turn that lays the held object's axis on the
      destination's), target ``c d_p``.

    Returns ``(B, 8)`` = ``[c d_g, c d_p, d_g, d_p]`` (``HINT_REP`` = "2xR1 + 4x0"): rotating the
    scene by theta multiplies ``a`` by e^{2 i theta} and ``c`` by e^{i theta}, so ``d_g``, ``d_p`` are
    invariant and the targets rotate by theta -- exactly, for every theta (away from the
    measure-zero cut arg = pi).  The hints are computed without gradient: the axes are trained
    by their own loss."""
    if axes.shape[-1] != 4 or state_raw.shape[-1] < 5:
        raise ValueError(f"yaw_hints needs axes (B, 4) and state (B, >= 5), got {tuple(axes.shape)}, "
                         f"{tuple(state_raw.shape)}")
    with torch.no_grad():
        a_obj, a_dest = axes[:, 0:2].detach(), axes[:, 2:4].detach()
        c = _gripper_yaw(state_raw.detach())
        d_g = _half_turn(_cmul(a_obj, _cmul(c, c), conj_b=True))
        d_p = _half_turn(_cmul(a_dest, a_obj, conj_b=True))
        return torch.cat([_cmul(c, d_g), _cmul(c, d_p), d_g, d_p], -1)


class Policy(nn.Module):
    """A VLA policy (one of :data:`VARIANTS`); build with :func:`build_policy`."""

    def __init__(self, config: PolicyConfig, backbone: Backbone):
        super().__init__()
        if not isinstance(config, PolicyConfig):
            raise TypeError(f"config must be a PolicyConfig, got {type(config).__name__}")
        c = self.config = config
        self.variant, self.u = c.variant, int(c.group_order)
        self.backbone = backbone.freeze()
        self.state_rep, self.action_rep = Rep(c.state_rep, self.u), Rep(c.action_rep, self.u)
        self.state_dim, self.action_dim = self.state_rep.dim, self.action_rep.dim
        self.state_norm = Normalizer(self.state_rep, self.u)
        self.action_norm = Normalizer(self.action_rep, self.u)
        # what the action head predicts: the action, or with yaw_relative / yaw_hint_anchor its
        # yaw as the (invariant) turn from an anchor yaw (yaw_anchor, yaw_to_head)
        self._anchored = bool(c.yaw_relative or c.yaw_hint_anchor)
        self.head_action_rep = Rep(YAW_RELATIVE_REP if self._anchored else c.action_rep, self.u)
        D, Dc = backbone.vit_dim, backbone.dim
        common = dict(depth=c.depth, heads=c.heads, horizon=c.horizon, cond_dim=c.cond_dim)
        K, n, lay = int(c.keypoints), backbone.grid, backbone.layout
        if lay != "square":  # every group element must be a sector shift of the polar tokens
            from cyclic import check_polar
            check_polar(n, self.u, lay)
        # spatial keypoints of the visual context tokens: 2K regular fields (EquiVLA, exact
        # equivariant readout) or K rho_1 vectors (the other variants; equivariant only as far
        # as their tokens are)
        # grounding="fused" adds K rho_1 keypoints of the fused frame-averaged tokens (invariant
        # logits, so exactly equivariant positions where tau is exact)
        kp_rep = f"{2 * K}xreg" + (f" + {K}xR1" if c.grounding == "fused" else "") if c.variant == "equivla" else f"{K}xR1"
        # axis_aux appends the predicted long-axis orientations of the object and destination
        # (two rho_2 vectors, AXIS_REP) to the keypoints
        # (axis_objects: after the two pools' positions, 2xR1)
        kp_rep += (f" + {AXIS_POOL_REP}" if c.axis_objects else "") + (f" + {AXIS_REP}" if c.axis_aux else "")
        self.keypoint_rep = Rep(kp_rep, self.u) if K else None
        # what the action head's state token receives: the keypoints, and with focus_relative the
        # two predicted focus points relative to the gripper (2 more rho_1 vectors)
        head_extra = (str(self.keypoint_rep) + (" + 2xR1" if c.focus_relative else "")
                      + (f" + {HINT_REP}" if c.axis_hint else "")) if K else None
        if c.variant == "equivla":
            self.perceptor = EquiPerceptor(backbone, self.u, c.fields, inv_dim=c.inv_dim or None,
                                           aligned_context=c.grounding == "fused")
            self.keypoint_head = RegularSpatialKeypoints(c.fields, K, self.u, n, lay) if K else None
            self.token_gate = GroundedTokenGate(Dc, c.fields, self.u) if c.grounding == "fused" else None
            self.ground_keypoints = SpatialKeypoints(Dc, K, n, lay) if (K and c.grounding == "fused") else None
            self.actor = EquiActor(u=self.u, fields=c.fields, state_rep=c.state_rep, action_rep=str(self.head_action_rep),
                                   context="equivariant", ctx_fields=c.fields, ctx_dim=self.perceptor.inv_dim,
                                   extra_rep=head_extra, **common)
        else:
            self.psi = ResidualMLP(D, Dc)
            self.keypoint_head = SpatialKeypoints(Dc, K, n, lay) if K else None
            if c.variant == "equiactor":
                self.actor = EquiActor(u=self.u, fields=c.fields, state_rep=c.state_rep, action_rep=str(self.head_action_rep),
                                       context="invariant", ctx_dim=Dc, extra_rep=head_extra, **common)
            else:
                self.actor = BaselineDiT(width=c.fields * self.u, state_dim=self.state_dim, action_dim=self.action_dim,
                                         ctx_dim=Dc, extra_dim=Rep(head_extra, self.u).dim if K else 0,
                                         **common)
        # axis_aux: K attention-pooled token features -> two rho_2 vectors; equivariant for
        # EquiVLA (pooled regular fields: invariant attention weights permute with the tokens)
        # (axis_attention > 0: its own attention channels over the same tokens instead)
        self.axis_head = self.axis_keypoints = self.axis_scale = None
        if c.axis_objects:
            # one pool per named object; ONE map (regular fields -> 1xR2, or Dc -> 2) for both pools;
            # axis_scale (an invariant scalar) maps a pool's unit-grid position to FOCUS_SCALE units
            self.axis_keypoints = SpatialKeypoints(Dc, 2, n, lay)
            self.axis_head = (EquivariantLinear(Rep.regular(self.u, c.fields), Rep("1xR2", self.u))
                              if c.variant == "equivla" else nn.Linear(Dc, 2))
            self.axis_scale = nn.Parameter(torch.ones(()))
        elif c.axis_aux:
            Ka = c.axis_attention or K
            if c.axis_attention:
                self.axis_keypoints = SpatialKeypoints(Dc, Ka, n, lay)
            if c.variant == "equivla":
                self.axis_head = EquivariantLinear(Rep.regular(self.u, Ka * c.fields), Rep(AXIS_REP, self.u))
            else:
                self.axis_head = nn.Linear(Ka * Dc, Rep(AXIS_REP, self.u).dim)
        if c.context_pos:
            # position of each top-image context token (patch_position_features): equivariant
            # (rep POSITION_REP -> regular fields) for EquiVLA, a plain linear map otherwise.
            self.register_buffer("_pos_feats", patch_position_features(backbone.grid, layout=lay), persistent=False)
            if c.variant == "equivla":
                self.ctx_pos = EquivariantLinear(Rep(POSITION_REP, self.u), Rep.regular(self.u, c.fields), bias=False)
            else:
                self.ctx_pos = nn.Linear(self._pos_feats.shape[1], Dc, bias=False)
        # Auxiliary supervision (training only, not in the paper): predict the demo's privileged
        # ``focus_xy`` (object to move, destination: two rho_1 vectors) from the keypoints, so the
        # keypoint readout learns to find the objects the instruction names.  Equivariant
        # (extra rep -> 2xR1) for the equivariant heads; a plain linear map for the baseline.
        self.focus_head = None
        if c.focus_aux:
            if c.variant == "baseline":
                self.focus_head = nn.Linear(self.keypoint_rep.dim, 4)
            else:
                self.focus_head = EquivariantLinear(self.keypoint_rep, Rep("2xR1", self.u))
        self.register_buffer("_top_mask", circular_mask(backbone.image_size), persistent=False)
        self._queue = deque()

    # ------------------------------------------------------------------ features
    @torch.no_grad()
    def encode_frames(self, top, wrist, subset=None, generator=None) -> dict:
        """Per-frame features of the frozen backbone (cacheable; see module docstring)."""
        size = self.backbone.image_size
        top = _to_float_images(top, size, "top").to(self._top_mask.device)
        wrist = _to_float_images(wrist, size, "wrist").to(self._top_mask.device)
        if top.shape[0] != wrist.shape[0]:
            raise ValueError(f"top and wrist batch sizes differ: {top.shape[0]} vs {wrist.shape[0]}")
        out = {"wrist": self.backbone.wrist_tokens(wrist)}
        if self.variant == "equivla":
            subset = subset if subset is not None else (self.config.fa_subset or None)
            out["z_eq"], out["z_inv"] = frame_average(self.backbone.vit, top, self.u, mask=self.config.mask_top,
                                                      subset=subset, generator=generator,
                                                      scheme=self.config.reassignment)
        else:
            if self.config.mask_top:
                top = top * self._top_mask
            out["tokens"] = self.backbone.vit(top)
        return out

    def _check_features(self, f: dict, B: int):
        bb = self.backbone
        N, D = bb.num_tokens, bb.vit_dim
        need = ("z_eq", "z_inv", "wrist") if self.variant == "equivla" else ("tokens", "wrist")
        for k in need:
            if k not in f:
                raise ValueError(f"features for variant {self.variant!r} need key {k!r}, got {sorted(f)}")
            t = f[k]
            if not isinstance(t, torch.Tensor) or t.ndim != 3 or t.shape[0] != B:
                raise ValueError(f"feature {k!r} must be a (B={B}, tokens, dim) tensor, got {tuple(getattr(t, 'shape', ()))}")
            if _eager() and not _all_finite(t):
                raise ValueError(f"feature {k!r} contains NaN or inf")
        if self.variant == "equivla":
            z = f["z_eq"]
            if z.shape[1] != N:
                raise ValueError(f"z_eq has {z.shape[1]} tokens, the backbone grid {bb.grid}x{bb.grid} gives {N}")
            if z.shape[-1] != D * self.u:
                uf = z.shape[-1] / D
                raise ValueError(f"group order mismatch: z_eq has width {z.shape[-1]} = {D} x {uf:g}, i.e. features for "
                                 f"C_{uf:g}, but this policy is built for C_{self.u} (width {D * self.u})")
            if f["z_inv"].shape[1:] != (N, D):
                raise ValueError(f"z_inv must be (B, {N}, {D}), got {tuple(f['z_inv'].shape)}")
        elif f["tokens"].shape[1:] != (N, D):
            raise ValueError(f"tokens must be (B, {N}, {D}) (grid {bb.grid}x{bb.grid}), got {tuple(f['tokens'].shape)}")
        nw = bb.wrist_grid ** 2
        if f["wrist"].shape[1:] != (nw, D):
            raise ValueError(f"wrist tokens must be (B, {nw}, {D}), got {tuple(f['wrist'].shape)}")

    def context(self, features: dict, instruction, B: int):
        """Context for the action head: ``(ctx, ctx_mask, inv_ctx, inv_mask, extra)`` (gradients
        flow through the frozen fusion into psi / psi_inv); ``extra`` = spatial keypoints of the
        visual tokens (or None).  ``instruction``: text (one string, or B of them) or the
        already-encoded pair ``(ids (B, L) int64, mask (B, L) bool)`` of ``backbone.encode_text``."""
        encoded = _encoded_instruction(instruction, B, self.backbone.tokenizer.max_len)
        if encoded is None:
            if isinstance(instruction, str):
                instruction = [instruction] * B
            if len(instruction) != B:
                raise ValueError(f"got {len(instruction)} instructions for a batch of {B}")
        self._check_features(features, B)
        dev = self._top_mask.device
        ids, mask = encoded if encoded is not None else self.backbone.encode_text(list(instruction))
        ids, mask = ids.to(dev), mask.to(dev)
        if self.variant == "equivla":
            eq, inv, valid, z_ctx = self.perceptor(self.backbone, features["z_eq"], features["z_inv"], features["wrist"],
                                                   ids, mask)
            grounded = z_ctx[:, :eq.shape[1]]  # fused frame-averaged visual tokens: invariant rows, permuted by tau(g)
            if self.token_gate is not None:
                eq = self.token_gate(eq, grounded)
            extra = self.keypoint_head(eq) if self.keypoint_head is not None else None
            if self.ground_keypoints is not None:
                w = self.ground_keypoints.weights(grounded)  # (B, N, K) invariant logits: permute with tau(g)
                extra = torch.cat([extra, self.ground_keypoints.points(w)], dim=-1)
                if self.axis_head is not None:
                    extra = torch.cat([extra, self.axis_readout(w, grounded, eq)], -1)
            if self.config.context_pos:
                eq = eq + self.ctx_pos(self._pos_feats)[None]
            return eq, None, inv, valid, extra
        z = self.backbone.fuse(self.psi(features["tokens"]), features["wrist"], ids, mask)
        N = features["tokens"].shape[1]
        extra = None
        if self.keypoint_head is not None:
            w = self.keypoint_head.weights(z[:, :N])  # (B, N, K)
            extra = self.keypoint_head.points(w)
            if self.axis_head is not None:
                extra = torch.cat([extra, self.axis_readout(w, z[:, :N], z[:, :N])], -1)
        if self.config.context_pos:
            z = torch.cat([z[:, :N] + self.ctx_pos(self._pos_feats)[None], z[:, N:]], dim=1)
        nv = N + features["wrist"].shape[1]
        valid = torch.cat([torch.ones(B, nv, dtype=torch.bool, device=dev), mask], 1)
        return z, valid, None, None, extra

    def axis_readout(self, w, logits_tokens, feats):
        """The long-axis readout (``axis_aux``) appended to the keypoints.

        ``w`` ``(B, N, K)`` the keypoints' attention, ``logits_tokens`` ``(B, N, Dc)`` the tokens
        the readout's own attention reads (EquiVLA: the fused rows, invariant, permuted by
        tau(g)), ``feats`` ``(B, N, F)`` the tokens it pools (EquiVLA: ``(B, N, C*u)`` regular
        fields).  Pooling with invariant weights commutes with the token permutation, so a pooled
        regular field is a regular field and an equivariant map of it is exact where tau is.

        * default: the K pools (or ``axis_attention`` pools) concatenated, one map -> 2 x rho_2
          (``AXIS_REP``, object then destination) ``(B, 4)``;
        * ``axis_objects``: two pools ``w_j`` (object, destination), their positions
          ``p_j = sum_i w_ij pos_i`` (rho_1, unit-grid coordinates) and one *shared* map
          ``a_j = L(sum_i w_ij f_i)`` (regular fields -> rho_2) per pool: ``(B, 8)`` laid out
          ``[p_obj, p_dest, a_obj, a_dest]`` (``AXIS_POOL_REP + AXIS_REP``).  The positions are
          trained towards the focus points (:meth:`_axis_pool_loss`), so each pool sits on its
          object, and the map learned on the destination (which the gripper never covers) is the
          one that reads the object to move."""
        if self.axis_keypoints is not None:
            w = self.axis_keypoints.weights(logits_tokens)
        pooled = torch.einsum("bnk,bnf->bkf", w, feats)                 # (B, K, F)
        if not self.config.axis_objects:
            return self.axis_head(pooled.flatten(1))
        return torch.cat([self.axis_keypoints.points(w), self.axis_head(pooled).flatten(1)], -1)

    def _features_from(self, batch: dict, B: int) -> dict:
        if "features" in batch and batch["features"] is not None:
            return batch["features"]
        if "top" not in batch or "wrist" not in batch:
            raise ValueError("batch needs either 'features' (from encode_frames) or raw 'top' and 'wrist' images")
        top, wrist = batch["top"], batch["wrist"]
        if isinstance(top, (np.ndarray, torch.Tensor)) and top.ndim == 5:  # (B, T=1, ...) obs windows
            top, wrist = top[:, -1], wrist[:, -1]
        return self.encode_frames(top, wrist)

    def _state(self, state, B=None):
        s = _tensor(state, "state")
        if s.ndim != 2 or s.shape[-1] != self.state_dim:
            raise ValueError(f"state must be (B, {self.state_dim}) for rep {self.state_rep}, got {tuple(s.shape)}")
        if B is not None and s.shape[0] != B:
            raise ValueError(f"state batch {s.shape[0]} != {B}")
        return s.to(self._top_mask.device)

    def head_extra(self, keypoints, state_raw, focus_xy=None, focus_axis=None):
        """The action head's extra features: ``keypoints`` ``(B, keypoint_rep.dim)``, and with
        ``focus_relative`` also ``focus_head(keypoints) - gripper xy`` (object and destination
        relative to the gripper, in ``FOCUS_SCALE`` m: two rho_1 vectors, so equivariant when
        the keypoints are).  ``state_raw`` ``(B, state_dim)`` in raw units (xy first).  With
        ``focus_oracle`` the true ``focus_xy`` ``(B, 2, 2)`` (metres, privileged: the env's
        ``info["focus_xy"]``) replaces the prediction -- an upper-bound diagnostic only.  With
        ``axis_hint`` also :func:`yaw_hints` of the predicted axes (the last ``AXIS_REP`` entries of
        the keypoints) and the gripper's yaw (``HINT_REP``).  Given ``focus_axis`` ``(B, 2, 2)`` (the
        true axes: the training targets with ``axis_teacher`` / ``axis_oracle``, the env's
        ``info["focus_axis"]`` with ``axis_oracle``), its defined rows (finite, non-zero) replace
        the predicted axes; an ``axis_oracle`` policy needs it."""
        if keypoints is None:
            return keypoints
        if self.config.axis_oracle and focus_axis is None:
            raise ValueError("an axis_oracle policy needs the true 'focus_axis' (B, 2, 2) in its batch/observation")
        if focus_axis is not None:
            true, ok = _true_axes(focus_axis, keypoints.device)
            true = torch.where(ok[..., None], true, keypoints[:, -4:].reshape(-1, 2, 2)).reshape(-1, 4)
            keypoints = torch.cat([keypoints[:, :-4], true], -1)
        B, parts = keypoints.shape[0], [keypoints]
        if self.config.focus_relative:
            if self.config.focus_oracle:
                if focus_xy is None:
                    raise ValueError("a focus_oracle policy needs the true 'focus_xy' (B, 2, 2) in its batch/observation")
                pred = _tensor(focus_xy, "focus_xy").to(keypoints.device).reshape(B, 2, 2) / FOCUS_SCALE
            else:
                pred = self.focus_head(keypoints).reshape(B, 2, 2)
            parts.append((pred - state_raw[:, None, :2] / FOCUS_SCALE).reshape(B, 4))
        if self.config.axis_hint:
            parts.append(yaw_hints(keypoints[:, -4:], state_raw))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else keypoints

    def _check_fitted(self):
        if _eager() and (not bool(self.action_norm.fitted) or not bool(self.state_norm.fitted)):
            raise ValueError("normaliser not fitted: call policy.fit_normalizer(states, actions) first")

    # ------------------------------------------------------------------ training
    def sample_flow_time(self, B, generator=None, device=None):
        c = self.config
        b = torch.distributions.Beta(torch.tensor(c.beta_alpha), torch.tensor(c.beta_beta)).sample((B,))
        return ((c.beta_s - b) / c.beta_s).clamp(0.0, 1.0).to(device)

    def forward(self, batch: dict, noise_samples: int = 1, focus_weight: float = 1.0, focus_near: float = 0.0,
                axis_near: float = 0.0, axis_near_open: bool = False):
        """Flow-matching loss, Eq. (flow_loss): ``E || v(a_k, k, z, s) - (a - eps) ||^2`` (mean
        over unpadded steps and action dims).  Returns ``(loss, {"loss": float})``.

        ``noise_samples`` = n draws n pairs (eps, k) per observation: the context (perceptor,
        fusion, keypoints) is computed once and repeated n times for the action head, so the
        loss estimate has n times lower variance for the price of the action head only
        (the design notes' working prototype used 4).

        With ``config.focus_aux`` and a ``focus_xy`` ``(B, 2, 2)`` entry in the batch, adds
        ``focus_weight`` x the mean squared error of the focus head's prediction (in units of
        ``FOCUS_SCALE`` m); ``info["loss"]`` stays the flow-matching loss alone.  ``focus_near``
        > 0 (metres) weights each point by ``min(1, |point - gripper xy| / focus_near)``: most
        demo frames have the gripper at the block, where a keypoint that tracks the gripper
        is "right", so without it the head learns to find the gripper, not the block.  ``axis_near``
        > 0 (degrees) does the same for the axis head (:meth:`_axis_loss`): most demo frames have
        the gripper's yaw on the axis of the object it is at, so without it the head learns to read
        the gripper's yaw, not the object's axis; ``axis_near_open`` restricts that to the frames
        where the gripper is open."""
        self._check_fitted()
        n = int(noise_samples)
        if n < 1:
            raise ValueError(f"noise_samples must be >= 1, got {noise_samples!r}")
        a = _tensor(batch["actions"], "actions").to(self._top_mask.device)
        if a.ndim != 3 or a.shape[1:] != (self.config.horizon, self.action_dim):
            raise ValueError(f"actions must be (B, {self.config.horizon}, {self.action_dim}) for rep {self.action_rep}, "
                             f"got {tuple(a.shape)}")
        B = a.shape[0]
        s_raw = self._state(batch["state"], B)
        s = self.state_norm.normalize(s_raw)
        feats = self._features_from(batch, B)
        ctx, cmask, inv, imask, kp = self.context(feats, batch["instruction"], B)
        true_axes = batch.get("focus_axis") if (self.config.axis_teacher or self.config.axis_oracle) else None
        extra = self.head_extra(kp, s_raw, batch.get("focus_xy"), true_axes)
        an = self.yaw_to_head(self.action_norm.normalize(a), self.yaw_anchor(s_raw, extra))
        aux = self._focus_loss(kp, s_raw, batch.get("focus_xy"), focus_near, an.device)
        axis = self._axis_loss(kp, batch.get("focus_axis"), an.device, s_raw, axis_near, axis_near_open)
        pool = self._axis_pool_loss(kp, s_raw, batch.get("focus_xy"), focus_near, an.device)
        # the EquiActor reads the B contexts once for the n samples of each (context_repeats);
        # the baseline DiT gets every context row repeated
        shared = isinstance(self.actor, EquiActor)
        if n > 1:  # sample j of observation b sits at row b * n + j
            rep = lambda t: None if t is None else t.repeat_interleave(n, dim=0)  # noqa: E731
            extra, s, an = map(rep, (extra, s, an))
            if not shared:
                ctx, cmask, inv, imask = map(rep, (ctx, cmask, inv, imask))
        eps = torch.randn_like(an)
        k = self.sample_flow_time(B * n, device=an.device)
        ak = (1 - k)[:, None, None] * eps + k[:, None, None] * an
        v = self.actor.velocity(ak, k, ctx, s, cmask, inv, imask, extra, **({"context_repeats": n} if shared else {}))
        loss = self._flow_error(v, an, eps, batch.get("action_pad"), n)
        info = {"loss": float(loss.detach())}
        if aux is not None:
            info["focus_loss"] = float(aux.detach())
            loss = loss + focus_weight * aux
        if axis is not None:
            info["axis_loss"] = float(axis.detach())
            loss = loss + focus_weight * axis
        if pool is not None:
            info["axis_pool_loss"] = float(pool.detach())
            loss = loss + focus_weight * pool
        return loss, info

    def _axis_loss(self, kp, focus_axis, device, s_raw=None, axis_near: float = 0.0, axis_near_open: bool = False):
        """The axis head's auxiliary loss (``None`` without an axis head or ``focus_axis``): half
        the mean squared error of the predicted ``(cos 2 yaw, sin 2 yaw)`` rows (the last
        ``AXIS_REP`` entries of ``kp``) against ``focus_axis`` (B, 2, 2), over the rows that are
        defined (objects with a long axis, :func:`sim.data.focus_axis`; :func:`_true_axes`).

        ``axis_near`` > 0 (degrees; needs the raw state ``s_raw`` (B, >= 5)) weights each row by
        ``min(1, e / axis_near)``, ``e`` in [0, 90] the angle between the row's axis and the
        gripper's yaw modulo 180 degrees (from ``a conj(c)^2``, both rho_2: invariant), and
        normalises by the weights' sum: a readout that reports the gripper's yaw gets no credit.
        ``axis_near_open`` keeps weight 1 on the frames where the gripper holds something (finger
        width in ``HOLD_WIDTH``, an invariant): there the held object's axis *is* the gripper's yaw
        (up to the grasp's error), and the place hint ``d_p`` (:func:`yaw_hints`) is computed from
        that row, so a readout without credit there leaves the place hint untrained."""
        if self.axis_head is None or focus_axis is None:
            return None
        B = kp.shape[0]
        tgt, ok = _true_axes(focus_axis, device)                                # (B, 2, 2), (B, 2)
        se = ((kp[:, -4:].reshape(B, 2, 2) - tgt) ** 2).sum(-1)
        if axis_near > 0:
            if s_raw is None:
                raise ValueError("axis_near needs the raw state (the gripper's yaw)")
            c = _gripper_yaw(s_raw)
            rel = _cmul(tgt, _cmul(c, c)[:, None], conj_b=True)                 # (B, 2, 2)
            e = torch.atan2(rel[..., 1], rel[..., 0]).abs() * (90.0 / math.pi)       # degrees in [0, 90]
            w = (e / axis_near).clamp(max=1.0)
            if axis_near_open:
                w = torch.where(_holding(s_raw)[:, None], torch.ones_like(w), w)
            w = w * ok
            return (se * w).sum() / (2 * w.sum()).clamp_min(1e-6)
        return (se * ok).sum() / (2 * ok.sum()).clamp_min(1)

    def _focus_loss(self, kp, s_raw, focus_xy, focus_near: float, device):
        """The focus head's auxiliary loss (``None`` without a focus head or ``focus_xy``): its
        (B, 2, 2) prediction from the keypoints ``kp`` against ``focus_xy`` (B, 2, 2) metres, in
        units of ``FOCUS_SCALE`` (:func:`_point_loss`)."""
        if self.focus_head is None or focus_xy is None:
            return None
        return _point_loss(self.focus_head(kp), s_raw, focus_xy, focus_near, device)

    def _axis_pool_loss(self, kp, s_raw, focus_xy, focus_near: float, device):
        """``axis_objects``' pool loss (``None`` without it or ``focus_xy``): the two pools'
        positions (``kp[:, -8:-4]``, unit-grid coordinates) times the learned invariant
        ``axis_scale`` against ``focus_xy``, weighted as :meth:`_focus_loss` (:func:`_point_loss`).
        A scalar times a rho_1 vector is rho_1, so the loss is invariant under every g."""
        if self.axis_scale is None or focus_xy is None:
            return None
        return _point_loss(self.axis_scale * kp[:, -8:-4], s_raw, focus_xy, focus_near, device)

    def _flow_error(self, v, an, eps, action_pad, n: int):
        """Mean squared error of the velocity ``v`` (B*n, H, A) against the flow target
        ``an - eps`` over the unpadded steps (``action_pad`` (B, H) bool, True = padding,
        repeated for the ``n`` noise samples) and all action dims."""
        err = (v - (an - eps)) ** 2
        if action_pad is not None:
            w = (~_tensor(action_pad, "action_pad", torch.bool).to(err.device))[..., None].float()
            w = w.repeat_interleave(n, dim=0)
            return (err * w).sum() / (w.sum() * self.action_dim).clamp_min(1.0)
        return err.mean()

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_action_chunk(self, obs: dict, noise=None, features=None) -> torch.Tensor:
        """Action chunk ``(B, H, A)`` in raw units; ``noise`` ``(B, H, A)`` normalised-space
        initial sample (default randn); Euler integration of k: 0 -> 1 in ``flow_steps`` steps.
        ``obs`` uses our keys (``top``, ``wrist``, ``state``, ``instruction``) or LeRobot's
        (:data:`LEROBOT_KEYS`: ``observation.images.top`` float ``(B, 3, H, W)`` in [0, 1], ...,
        ``task``)."""
        obs = from_lerobot_batch(obs)
        self._check_fitted()
        s = self._state(obs["state"])
        B = s.shape[0]
        feats = features if features is not None else self._features_from(obs, B)
        ctx, cmask, inv, imask, kp = self.context(feats, obs["instruction"], B)
        extra = self.head_extra(kp, s, obs.get("focus_xy"), obs.get("focus_axis") if self.config.axis_oracle else None)
        ctx, cmask = self.actor.prepare_context(ctx, cmask, inv, imask)
        sn = self.state_norm.normalize(s)
        H, A = self.config.horizon, self.action_dim
        if noise is None:
            x = torch.randn(B, H, A, device=s.device)
        else:
            x = _tensor(noise, "noise").to(s.device)
            if x.shape != (B, H, A):
                raise ValueError(f"noise must be (B={B}, {H}, {A}), got {tuple(x.shape)}")
        K = self.config.flow_steps
        clear_context_memos(self.actor)  # the context K/V memo lives for this chunk only
        try:
            for i in range(K):
                k = torch.full((B,), i / K, device=s.device)
                x = x + self.actor.velocity_prepared(x, k, ctx, cmask, sn, extra) / K
        finally:
            clear_context_memos(self.actor)
        return self.action_norm.unnormalize(self.yaw_from_head(x, self.yaw_anchor(s, extra)))

    def yaw_anchor(self, state_raw: torch.Tensor, extra=None):
        """``(B, 2)`` unit rho_1 anchor of the head's yaw, or ``None`` (no anchoring).

        ``state_raw`` ``(B, >= 6)`` raw state (``sim.STATE_REP``: yaw (cos, sin) at ``[3:5]``, finger
        width at ``[5]``); ``extra`` the :meth:`head_extra` output, whose last 8 entries are the
        :func:`yaw_hints` ``[c d_g, c d_p, d_g, d_p]`` (``axis_hint``).

        * ``yaw_relative``: the gripper's yaw ``c``;
        * ``yaw_hint_anchor``: the grasp hint's target ``c d_g`` unless the gripper holds something
          (``HOLD_WIDTH[0] < width < HOLD_WIDTH[1]``), then the place hint's ``c d_p``.

        Both anchors are rho_1 vectors and the choice between the two hints reads an invariant
        (the width), so the anchor rotates with the scene: exactly where the hints are."""
        c = self.config
        if c.yaw_relative:
            return _gripper_yaw(state_raw)
        if not c.yaw_hint_anchor:
            return None
        if extra is None or extra.shape[-1] < 8:
            raise ValueError("yaw_hint_anchor needs the head's extra features with the yaw hints (axis_hint)")
        h = torch.where(_holding(state_raw)[:, None], extra[:, -6:-4], extra[:, -8:-6]).detach()
        return h / h.norm(dim=-1, keepdim=True).clamp_min(1e-8)

    def yaw_to_head(self, an: torch.Tensor, anchor) -> torch.Tensor:
        """Normalised actions ``(B, H, A)`` -> what the action head predicts (identity when
        ``anchor`` is ``None``).  Each step's yaw ``y = an[..., 3:5]`` (a unit rho_1 vector, which
        the normaliser leaves as is) becomes ``r = y conj(anchor)`` (complex product), ``anchor``
        ``(B, 2)`` a unit rho_1 vector (:meth:`yaw_anchor`: the gripper's yaw with ``yaw_relative``,
        a hint's target yaw with ``yaw_hint_anchor``): the turn from the anchor.  Rotating the
        scene by theta multiplies ``y`` and the anchor by e^{i theta}, so ``r`` is invariant
        (``YAW_RELATIVE_REP``) and :meth:`yaw_from_head` (``y = r anchor``) rotates back: exactly
        equivariant wherever the anchor is."""
        if anchor is None:
            return an
        r = _cmul(an[..., 3:5], anchor[:, None], conj_b=True)
        return torch.cat([an[..., :3], r, an[..., 5:]], -1)

    def yaw_from_head(self, x: torch.Tensor, anchor) -> torch.Tensor:
        """The inverse of :meth:`yaw_to_head`: ``(B, H, A)`` head output -> normalised actions."""
        if anchor is None:
            return x
        y = _cmul(x[..., 3:5], anchor[:, None])
        return torch.cat([x[..., :3], y, x[..., 5:]], -1)

    def reset(self):
        self._queue.clear()

    @torch.no_grad()
    def select_action(self, obs: dict) -> torch.Tensor:
        """Next action ``(B, A)`` (or ``(A,)`` for an unbatched obs); re-plans every
        ``n_action_steps`` steps from :meth:`predict_action_chunk`.  Our keys or LeRobot's
        (:func:`from_lerobot_batch`); call :meth:`reset` at the start of every episode."""
        obs = from_lerobot_batch(obs)
        single = np.ndim(obs["state"]) == 1
        if single:
            obs = {"top": np.asarray(obs["top"])[None], "wrist": np.asarray(obs["wrist"])[None],
                   "state": np.asarray(obs["state"])[None], "instruction": [obs["instruction"]],
                   **({"focus_xy": np.asarray(obs["focus_xy"])[None]} if obs.get("focus_xy") is not None else {})}
        if not self._queue:
            chunk = self.predict_action_chunk(obs)
            for t in range(min(self.config.n_action_steps, chunk.shape[1])):
                self._queue.append(chunk[:, t])
        a = self._queue.popleft()
        return a[0] if single else a

    # ------------------------------------------------------------------ normalisation and symmetry
    def fit_normalizer(self, states, actions):
        """Fit the state/action normalisers (buffers) from dataset arrays: ``states``
        ``(N, state_dim)`` and ``actions`` ``(N, action_dim)`` or ``(N, T, action_dim)``, float,
        finite, N >= 1.  Any other layout raises ``ValueError`` naming the array (a wrong layout
        would otherwise be reshaped into wrong statistics silently)."""
        s = _fit_array(states, "states", self.state_dim, self.state_rep, (2,))
        a = _fit_array(actions, "actions", self.action_dim, self.action_rep, (2, 3))
        self.state_norm.fit(s.reshape(-1, self.state_dim))
        self.action_norm.fit(a.reshape(-1, self.action_dim))
        if self._anchored and (bool((self.action_norm.scale[3:5] != 1).any())
                               or bool((self.action_norm.offset[3:5] != 0).any())):
            raise ValueError("fit_normalizer: an anchored yaw (yaw_relative, yaw_hint_anchor) needs the actions' "
                             "yaw entries [3:5] to be unit (cos, sin) vectors (the normaliser then leaves them "
                             "as is); these are not")
        return self

    # ------------------------------------------------------------------ the rollout protocol (sim.rollout)
    @property
    def chunk_shape(self) -> tuple[int, int]:
        """``(horizon, action_dim)``: the shape of one predicted chunk (and of its noise)."""
        return (self.config.horizon, self.action_dim)

    @property
    def n_action_steps(self) -> int:
        return self.config.n_action_steps

    def use_true_axes(self) -> "Policy":
        """Switch on the ``axis_oracle`` diagnostic for a loaded policy (``eval.py --axis-oracle``,
        ``failure_modes --axis-oracle``): from now on the action head reads the true long axes
        (``privileged_keys`` then asks the rollout for them).  Needs an axis readout."""
        if not self.config.axis_aux:
            raise ValueError("the true-axes diagnostic needs a run trained with --axis-aux (this policy has no axis readout)")
        self.config.axis_oracle = True
        return self

    @property
    def privileged_keys(self) -> tuple[str, ...]:
        """Simulator ``info`` keys a rollout must pass in the batch (only the oracle diagnostic)."""
        return (("focus_xy",) if self.config.focus_oracle else ()) + (("focus_axis",) if self.config.axis_oracle else ())

    def rotate_observation(self, obs: dict, g: int) -> dict:
        """``g . o``: top image rotated by g (exact rot90 for multiples of 90 degrees), state by
        ``state_rep``, wrist image and instruction unchanged."""
        out = dict(obs)
        top = obs["top"]
        t = torch.from_numpy(np.ascontiguousarray(top)) if isinstance(top, np.ndarray) else top
        if t.dtype == torch.uint8:
            t = rotate_image(t.movedim(-1, -3), g, self.u).movedim(-3, -1)
        else:
            t = rotate_image(t, g, self.u)
        out["top"] = t.numpy() if isinstance(top, np.ndarray) else t
        s = _tensor(obs["state"], "state")
        out["state"] = self.state_rep.act(g, s)
        out.pop("features", None)
        return out

    def rotate_actions(self, a, g: int) -> torch.Tensor:
        """``rho_a(g) a`` per horizon step, ``(..., A)`` (commutes with the normaliser)."""
        return self.action_rep.act(g, _tensor(a, "actions"))

    def rotate_noise(self, noise, g: int) -> torch.Tensor:
        """``g`` acting on a flow sampler's initial noise ``(..., H, A)``: by the representation of
        what the action head predicts (``head_action_rep``; ``rotate_actions`` unless an anchored
        yaw, ``yaw_relative`` or ``yaw_hint_anchor``, makes the yaw entries invariant), so
        ``predict_action_chunk(g.o, rotate_noise(eps, g))`` equals
        ``rotate_actions(predict_action_chunk(o, eps), g)`` for an exactly equivariant policy
        (Prop. flow_equivariance (ii))."""
        return self.head_action_rep.act(g, _tensor(noise, "noise"))

    def num_parameters(self) -> dict:
        tr = sum(p.numel() for p in self.parameters() if p.requires_grad)
        fr = sum(p.numel() for p in self.backbone.parameters())
        return {"trainable": tr, "frozen": fr}


def build_policy(variant: str = "equivla", group_order: int = 8, backbone=None, **kw) -> Policy:
    """Build one of the three variants.  ``backbone``: a :class:`Backbone`, a path to a saved one,
    or None (a randomly initialised default Backbone -- for tests only).  Keyword arguments are
    :class:`PolicyConfig` fields (its defaults apply to the rest); ``backbone_kwargs`` configures
    the default random backbone.

    >>> p = build_policy("equiactor", 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=4,
    ...                  backbone_kwargs=dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2))
    >>> p.variant, p.u, p.config.control, p.config.action_rep, p.config.grounding
    ('equiactor', 4, 'absolute', '1xR1 + 1x0 + 1xR1 + 1x0', 'none')
    """
    bkw = kw.pop("backbone_kwargs", None) or {}
    if backbone is None:
        backbone = Backbone(**bkw)
    elif isinstance(backbone, (str, os.PathLike)):
        backbone = Backbone.load(backbone)
    cfg = PolicyConfig(variant=variant, group_order=group_order, backbone=backbone.config(), **kw)
    return Policy(cfg, backbone)


CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"
POLICY_FORMAT = "equivla-policy"


def _check_finite_state(sd: dict, where: str) -> None:
    bad = [k for k, v in sd.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{where}: non-finite values in {', '.join(bad[:5])}" + (" ..." if len(bad) > 5 else ""))


def save_pretrained(policy: Policy, directory, extra: dict | None = None) -> Path:
    """Write a policy directory (the one run format, as in Hugging Face / LeRobot):

    * ``config.json`` -- ``{"format", "policy": PolicyConfig (incl. the backbone's config), **extra}``;
    * ``model.safetensors`` -- every weight incl. the frozen backbone and the normaliser statistics;
    * ``manifest.json`` -- both files' sizes and sha256 (:func:`safeio.write_manifest`), written last.

    The directory is written as a whole: into a temporary sibling that is renamed into place
    (an existing policy directory is replaced only after the new one is complete).  Tensors
    that are not finite are refused (``ValueError``): a checkpoint is never poisoned.
    ``extra`` (JSON-serialisable, e.g. the run's training config under ``"run"``) is stored
    verbatim and comes back as ``policy.run_config`` from :func:`from_pretrained`.
    """
    import shutil

    import safeio
    directory = Path(directory)
    sd = policy.state_dict()
    _check_finite_state(sd, f"save_pretrained({directory})")
    if not policy.action_norm.fitted or not policy.state_norm.fitted:
        raise ValueError("save_pretrained: the normaliser is not fitted (call fit_normalizer first)")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.", suffix=".tmp"))
    try:
        safeio.save_safetensors(tmp / WEIGHTS_FILE, sd, {"format": POLICY_FORMAT})
        safeio.write_json(tmp / CONFIG_FILE, {"format": POLICY_FORMAT, "policy": dataclasses.asdict(policy.config),
                                             **(extra or {})})
        safeio.write_manifest(tmp, [CONFIG_FILE, WEIGHTS_FILE], {"format": POLICY_FORMAT})
        old = None
        if directory.exists():
            if not (directory / safeio.MANIFEST).is_file() or not (directory / CONFIG_FILE).is_file():
                raise FileExistsError(f"save_pretrained: {directory} exists and is not a policy directory; "
                                      f"refusing to replace it")
            old = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.", suffix=".old"))
            os.rmdir(old)
            os.rename(directory, old)
        os.rename(tmp, directory)
        if old is not None:  # the previous policy directory: files this function wrote
            for name in (CONFIG_FILE, WEIGHTS_FILE, safeio.MANIFEST):
                (old / name).unlink(missing_ok=True)
            old.rmdir()
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp)
        raise
    return directory


def from_pretrained(directory, device="cpu") -> Policy:
    """Read a :func:`save_pretrained` directory: every file verified against the manifest,
    the policy rebuilt from ``config.json`` alone (nothing else on disk is needed), weights
    loaded strictly, normaliser statistics checked (fitted, finite, non-zero scales).
    Errors name the directory and the file (``safeio.IntegrityError``, ``ValueError``)."""
    import safeio
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"policy directory not found: {directory}")
    safeio.read_manifest(directory)
    meta = safeio.read_json(directory / CONFIG_FILE, verify=True)
    if meta.get("format") != POLICY_FORMAT or "policy" not in meta:
        raise ValueError(f"{directory / CONFIG_FILE} is not a {POLICY_FORMAT} config")
    pc = dict(meta["policy"])
    known = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = sorted(set(pc) - known)
    if unknown:
        raise ValueError(f"{directory / CONFIG_FILE}: unknown policy settings {unknown} (written by a newer version?)")
    try:
        cfg = PolicyConfig(**pc)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{directory / CONFIG_FILE}: invalid policy config: {e}") from e
    tensors, _ = safeio.load_safetensors(directory / WEIGHTS_FILE)
    policy = Policy(cfg, Backbone.from_config(cfg.backbone, where=str(directory / CONFIG_FILE)))
    try:
        policy.load_state_dict(tensors)
    except RuntimeError as e:
        raise ValueError(f"{directory / WEIGHTS_FILE} does not match {directory / CONFIG_FILE}: {e}") from e
    _check_finite_state(tensors, str(directory / WEIGHTS_FILE))
    for nz in (policy.state_norm, policy.action_norm):
        if not bool(nz.fitted) or not bool((nz.scale != 0).all()):
            raise ValueError(f"{directory / WEIGHTS_FILE}: normaliser statistics are unfitted or have zero scales")
    policy.run_config = {k: v for k, v in meta.items() if k not in ("format", "policy")}
    return policy.to(device).eval()


Policy.save_pretrained = save_pretrained
Policy.from_pretrained = staticmethod(from_pretrained)
