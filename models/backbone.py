"""The frozen "VLM" of this reproduction: a small ViT, a word tokenizer and a fusion transformer.

The paper freezes a large pretrained VLM (GR00T N1.5's Eagle).  Here the embedded default is

* :class:`TinyViT` -- patch encoder ``f_theta``: images ``(B, 3, H, W)`` float in [0, 1] ->
  patch tokens ``(B, N, D)`` with ``N = n*n`` on a square grid, token ``i = row*n + col``
  (row 0 at the image top, the convention of :mod:`cyclic.grid`).
* :class:`Tokenizer` -- word-level, fixed vocabulary (the sim's instruction words).
* :class:`FusionTransformer` -- a transformer over ``[vision tokens; wrist tokens;
  instruction tokens]`` with learned type embeddings (the "LLM" that turns the projected
  invariant visual tokens into language-grounded context tokens z_ctx, Sec. 3.2).
* :class:`Backbone` -- holds the three, with ``save``/``load`` (safetensors + JSON config),
  ``fingerprint`` (a cache key) and ``freeze``.

It is pretrained in-project by :mod:`models.pretrain` and frozen for policy training.

Plugging another patch encoder
------------------------------
``Backbone(vit=...)`` takes any patch encoder with the interface of :mod:`models.encoders`
(images ``(B, 3, H, W)`` in [0, 1] -> ``(B, n*n, D)`` row-major patch tokens, attributes
``.grid``, ``.dim``, ``.image_size``); frame averaging (:func:`models.perceptor.frame_average`)
needs nothing more.  :class:`models.encoders.HFVisionEncoder` wraps a local Hugging Face
``transformers`` vision model (tested in ``tests/test_encoders.py``); its kind, folder and
weight fingerprint go into :meth:`Backbone.config`, so :meth:`Backbone.load` and a policy's
``from_pretrained`` re-create it and refuse different weights.  Any other encoder is saved with
the full state dict but must be re-created by the caller: ``Backbone.load(path, vit=...)``.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TinyViT", "Tokenizer", "FusionTransformer", "Backbone", "VOCAB_WORDS", "Block"]


def state_digest(state: dict, h=None) -> str:
    """sha256 (hex) over a state dict's names, shapes, dtypes and bytes, in name order;
    continues the hashlib object ``h`` when given (a fingerprint of weights)."""
    h = hashlib.sha256() if h is None else h
    for k, v in sorted(state.items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


class Block(nn.Module):
    """Pre-LN transformer block: ``x + MHA(LN x)``, ``x + MLP(LN x)``; ``(B, L, D)``.

    ``key_padding`` (B, L) bool, True = a valid token (others are not attended to)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} must be divisible by heads={heads}")
        self.heads = heads
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim))

    def forward(self, x: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(self.ln1(x)).unflatten(-1, (3, self.heads, D // self.heads)).permute(2, 0, 3, 1, 4)
        mask = None if key_padding is None else key_padding[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + self.proj(y.transpose(1, 2).reshape(B, L, D))
        return x + self.mlp(self.ln2(x))


class TinyViT(nn.Module):
    """A small ViT patch encoder f_theta: ``(B, 3, H, W)`` float in [0, 1] -> ``(B, n*n, dim)``.

    Patchify with a ``patch x patch`` stride conv, add learned absolute position embeddings,
    ``depth`` pre-LN blocks, final LayerNorm.  ``n = image_size // patch`` (``.grid``); token
    ``i = row*n + col``, row 0 at the image top.  ``forward(x, patch_mask=None)``: the optional
    ``patch_mask`` (B, N) bool replaces the embeddings of masked patches (True) by a learned
    mask token before the blocks (masked-patch pretraining, :mod:`models.pretrain`).

    ``layout="polar"`` (issue 21, beyond the paper): the patches are those of the polar image
    :func:`cyclic.polar_image` ``(B, 3, H, W)`` of the input (n rings x n sectors, the same N and
    H), token ``i = ring * n + sector``, so every C_u with u | n acts on the tokens of the rolled
    polar image by an exact permutation; :meth:`encode` runs the ViT on polar images directly
    (frame averaging rolls one polar image, :func:`models.perceptor.frame_average`).
    ``layout="polar2"``: n/2 rings x 2n sectors, ``(2 patch) x (patch / 2)`` blocks (exact for
    u | 2n).  ``.token_grid`` is the ``(rows, cols)`` of the token sequence: ``(n, n)``, or
    ``(n/2, 2n)`` for ``"polar2"``; ``.patch_shape`` the ``(rows, cols)`` of one token's block of
    :meth:`patch_pixels` output.

    >>> vit = TinyViT(image_size=32, patch=4, dim=16, depth=1, heads=2)
    >>> vit(torch.rand(2, 3, 32, 32)).shape, vit.grid
    (torch.Size([2, 64, 16]), 8)
    """

    def __init__(self, image_size: int = 64, patch: int = 8, dim: int = 64, depth: int = 4, heads: int = 4,
                 layout: str = "square"):
        super().__init__()
        from cyclic import check_layout, check_polar, is_polar, polar_patch, polar_shape
        if image_size % patch:
            raise ValueError(f"image_size={image_size} is not a multiple of patch={patch}")
        self.image_size, self.patch, self.dim, self.depth, self.heads = image_size, patch, dim, depth, heads
        self.layout = check_layout(layout)
        self.grid = image_size // patch
        N = self.grid ** 2
        # the (rows, cols) of the token sequence (row-major) and of one token's block of pixels
        if is_polar(layout):
            check_polar(self.grid, layout=layout)
            self.token_grid, self.patch_shape = polar_shape(self.grid, layout), polar_patch(patch, layout)
        else:
            self.token_grid, self.patch_shape = (self.grid, self.grid), (patch, patch)
        self.embed = nn.Conv2d(3, dim, self.patch_shape, stride=self.patch_shape)
        self.pos = nn.Parameter(torch.randn(1, N, dim) * 0.02)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.blocks = nn.ModuleList([Block(dim, heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)

    def config(self) -> dict:
        cfg = dict(image_size=self.image_size, patch=self.patch, dim=self.dim, depth=self.depth, heads=self.heads)
        if self.layout != "square":  # square backbones keep the metadata they had before the option
            cfg["layout"] = self.layout
        return cfg

    def patch_pixels(self, x: torch.Tensor) -> torch.Tensor:
        """What the patch embedding cuts into patches: the images ``x`` ``(B, 3, H, W)`` themselves
        (square layout) or their polar images (polar layout); ``(B, 3, H, W)`` either way."""
        self._check(x)
        if self.layout != "square":
            from cyclic import polar_image
            return polar_image(x, self.grid, self.patch)
        return x

    def _check(self, x):
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            raise ValueError(f"TinyViT expects images (B, 3, {self.image_size}, {self.image_size}), got {tuple(x.shape)}")

    def forward(self, x: torch.Tensor, patch_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.encode(self.patch_pixels(x), patch_mask)

    def encode(self, x: torch.Tensor, patch_mask: torch.Tensor | None = None) -> torch.Tensor:
        """The ViT on :meth:`patch_pixels` output (for the polar layout: polar images, e.g. rolled
        by :func:`cyclic.rotate_polar_image`) -> ``(B, N, dim)``."""
        self._check(x)
        t = self.embed((x - 0.5) / 0.25).flatten(2).transpose(1, 2)  # (B, N, D), row-major
        if patch_mask is not None:
            t = torch.where(patch_mask[..., None], self.mask_token.to(t.dtype), t)
        t = t + self.pos
        for b in self.blocks:
            t = b(t)
        return self.norm(t)


# The words of the sim's instruction templates (sim.env.TASK_SPECS) and colours (sim.scene.COLORS),
# plus a few generic verbs/prepositions; everything else maps to <unk>.
VOCAB_WORDS = (
    "<pad>", "<unk>",
    "red", "green", "blue", "yellow", "purple", "orange", "cyan", "white", "black", "gray", "grey", "pink", "brown",
    "block", "pad", "bar", "marker", "cube", "box", "plate", "object",
    "put", "place", "stack", "pick", "move", "push", "align", "aligned", "lift", "grasp", "drop", "set",
    "the", "a", "an", "on", "onto", "in", "into", "to", "of", "with", "it", "and", "up", "top", "next", "left",
    "right", "near", "at", "then",
)


class Tokenizer:
    """Word-level tokenizer with a fixed vocabulary (:data:`VOCAB_WORDS`).

    Lower-cases, strips punctuation, splits on whitespace; unknown words -> ``<unk>`` (never
    raises on text).  ``encode(texts) -> (ids (B, L) int64, mask (B, L) bool)`` with
    ``L = max_len`` fixed (so the context length never depends on the batch), True = a real
    token; longer instructions are truncated; an empty instruction becomes one ``<unk>``.

    >>> ids, mask = Tokenizer(max_len=6).encode(["Put the RED block on the blue pad!", "zorp"])
    >>> ids.tolist()[1][:2], mask.sum(1).tolist()
    ([1, 0], [6, 1])
    """

    def __init__(self, max_len: int = 16, words=VOCAB_WORDS):
        self.words = tuple(words)
        self.index = {w: i for i, w in enumerate(self.words)}
        self.max_len, self.pad_id, self.unk_id = int(max_len), self.index["<pad>"], self.index["<unk>"]

    @property
    def vocab_size(self) -> int:
        return len(self.words)

    def split(self, text: str) -> list[str]:
        return re.sub(r"[^a-z0-9\s]", " ", str(text).lower()).split()

    def encode(self, texts) -> tuple[torch.Tensor, torch.Tensor]:
        if isinstance(texts, str):
            texts = [texts]
        B, L = len(texts), self.max_len
        ids = torch.full((B, L), self.pad_id, dtype=torch.long)
        mask = torch.zeros(B, L, dtype=torch.bool)
        for b, t in enumerate(texts):
            toks = [self.index.get(w, self.unk_id) for w in self.split(t)][:L] or [self.unk_id]
            ids[b, :len(toks)] = torch.tensor(toks)
            mask[b, :len(toks)] = True
        return ids, mask


class FusionTransformer(nn.Module):
    """Transformer over ``[vision (B, Nv, D); wrist (B, Nw, D); language (B, L, D)]``.

    Adds a learned type embedding per stream (and learned positions to the language tokens;
    the visual tokens carry the ViT's), runs ``depth`` pre-LN blocks with the language padding
    masked out of the keys, final LayerNorm.  Output ``(B, Nv + Nw + L, D)``.
    """

    def __init__(self, dim: int = 64, depth: int = 2, heads: int = 4, max_len: int = 16):
        super().__init__()
        self.dim, self.depth, self.heads, self.max_len = dim, depth, heads, max_len
        self.type_embed = nn.Parameter(torch.randn(3, dim) * 0.02)
        self.lang_pos = nn.Parameter(torch.randn(1, max_len, dim) * 0.02)
        self.blocks = nn.ModuleList([Block(dim, heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)

    def forward(self, vision, wrist, lang, lang_mask):
        L = lang.shape[1]
        if L > self.max_len:
            raise ValueError(f"FusionTransformer: {L} language tokens > max_len={self.max_len}")
        x = torch.cat([vision + self.type_embed[0], wrist + self.type_embed[1],
                       lang + self.type_embed[2] + self.lang_pos[:, :L]], dim=1)
        valid = torch.cat([torch.ones(vision.shape[:2], dtype=torch.bool, device=x.device),
                           torch.ones(wrist.shape[:2], dtype=torch.bool, device=x.device), lang_mask.bool()], 1)
        for b in self.blocks:
            x = b(x, valid)
        return self.norm(x)


class Backbone(nn.Module):
    """The frozen VLM: patch encoder + word embedding + fusion transformer.

    Args:
        vit: a patch encoder (default :class:`TinyViT` built from ``image_size, patch, vit_dim,
            vit_depth, heads``); see the module docstring for plugging another one.
        dim: fusion width (default: ``vit.dim``; a linear map is added when they differ).
        fusion_depth, heads, max_len: of the :class:`FusionTransformer` / :class:`Tokenizer`.
        wrist_grid: side of the pooled wrist-token grid (default 4 -> 16 tokens).
        layout: patch layout of the default TinyViT (one of ``cyclic.LAYOUTS``, :class:`TinyViT`);
            ``.layout`` is the encoder's.

    Methods (shapes): ``vit(images (B,3,H,W)) -> (B, N, Dv)``; ``wrist_tokens(images) -> (B,
    wrist_grid**2, Dv)`` (ViT then average pooling, to keep the context short);
    ``fuse(vision (B, Nv, dim), wrist (B, Nw, Dv), lang_ids (B, L), lang_mask (B, L)) -> (B, Nv + Nw
    + L, dim)``; ``encode_text(list[str]) -> (ids, mask)``.
    """

    def __init__(self, vit: nn.Module | None = None, dim: int | None = None, fusion_depth: int = 2,
                 heads: int = 4, max_len: int = 16, wrist_grid: int = 4, image_size: int = 64, patch: int = 8,
                 vit_dim: int = 64, vit_depth: int = 4, layout: str = "square"):
        super().__init__()
        if vit is None:
            vit = TinyViT(image_size=image_size, patch=patch, dim=vit_dim, depth=vit_depth, heads=heads, layout=layout)
        elif layout != "square":
            raise ValueError("layout= builds the default TinyViT; a given patch encoder brings its own .layout")
        for a in ("grid", "dim", "image_size"):
            if not hasattr(vit, a):
                raise ValueError(f"the patch encoder must have a .{a} attribute (see models.backbone docstring)")
        self.vit = vit
        self.dim = int(vit.dim if dim is None else dim)
        self.grid, self.image_size, self.vit_dim = int(vit.grid), int(vit.image_size), int(vit.dim)
        #: the patch layout of the encoder's tokens (cyclic.LAYOUTS; encoders without one are square)
        self.layout = getattr(vit, "layout", "square")
        #: (rows, cols) of the encoder's row-major token sequence (TinyViT.token_grid; else n x n)
        self.token_grid = tuple(int(v) for v in getattr(vit, "token_grid", (self.grid, self.grid)))
        self.wrist_grid = int(wrist_grid)
        self.tokenizer = Tokenizer(max_len)
        self.in_proj = nn.Identity() if self.dim == self.vit_dim else nn.Linear(self.vit_dim, self.dim)
        self.word_embed = nn.Embedding(self.tokenizer.vocab_size, self.dim)
        self.fusion = FusionTransformer(self.dim, fusion_depth, heads, max_len)
        self._config = dict(dim=self.dim, fusion_depth=fusion_depth, heads=heads, max_len=max_len,
                            wrist_grid=wrist_grid, vit=vit.config() if hasattr(vit, "config") else None,
                            vit_class=type(vit).__name__)

    @property
    def num_tokens(self) -> int:
        return self.grid ** 2

    def config(self) -> dict:
        return dict(self._config)

    def encode_text(self, texts):
        return self.tokenizer.encode(texts)

    def wrist_tokens(self, wrist: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> ``(B, wrist_grid**2, Dv)`` pooled ViT tokens."""
        return self.pool_wrist(self.vit(wrist))

    def pool_wrist(self, t: torch.Tensor) -> torch.Tensor:
        """Wrist ViT tokens ``(B, N, Dv)`` -> ``(B, wrist_grid**2, Dv)``: average pooling over the
        token grid (``.token_grid`` rows x cols, row-major)."""
        B, N, D = t.shape
        t = t.transpose(1, 2).reshape(B, D, *self.token_grid)
        return F.adaptive_avg_pool2d(t, self.wrist_grid).flatten(2).transpose(1, 2)

    def fuse(self, vision, wrist, lang_ids, lang_mask) -> torch.Tensor:
        """Fused tokens ``(B, Nv + Nw + L, dim)``; ``vision`` already in fusion width ``dim``,
        ``wrist`` in ViT width (projected here), language from ids."""
        return self.fusion(vision, self.in_proj(wrist), self.word_embed(lang_ids), lang_mask)

    def freeze(self) -> "Backbone":
        """No gradients into the weights (gradients still flow *through* it), eval mode."""
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()
        self._frozen = True
        return self

    def train(self, mode: bool = True):
        # a frozen backbone stays in eval mode when the policy around it is put in train mode
        return super().train(False if getattr(self, "_frozen", False) else mode)

    def fingerprint(self) -> str:
        """sha256 over parameter names, shapes, dtypes and bytes (a feature-cache key)."""
        return state_digest(self.state_dict())

    def save(self, path) -> None:
        """Write ``path``: one safetensors file (weights, with the config in its metadata and a
        content digest, :func:`safeio.save_safetensors`), written atomically."""
        import safeio
        cfg = self.config()
        from .encoders import ENCODER_CLASSES
        if cfg["vit_class"] != "TinyViT" and cfg["vit_class"] not in ENCODER_CLASSES:
            cfg["note"] = "custom patch encoder: re-create it and pass Backbone(vit=...) before load_state_dict"
        safeio.save_safetensors(path, self.state_dict(), {"config": json.dumps(cfg)})

    @classmethod
    def load(cls, path, vit: nn.Module | None = None) -> "Backbone":
        """Load a :meth:`save`-d backbone, verifying its digest.  ``FileNotFoundError`` (missing),
        ``safeio.IntegrityError`` (corrupted, truncated, no digest) or ``ValueError`` (config)
        name the file."""
        import safeio
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"backbone weights not found: {path} (pretrain with `python3 -m experiments.pretrain_backbone`)")
        tensors, meta = safeio.load_safetensors(path)
        return cls.from_state(tensors, meta.get("config"), str(path), vit=vit)

    @classmethod
    def from_config(cls, cfg: dict, vit: nn.Module | None = None, where: str = "config") -> "Backbone":
        """An (untrained) backbone of the architecture :meth:`config` describes.  A patch encoder
        of :data:`models.encoders.ENCODER_CLASSES` is re-created from the folder the config
        records, unless ``vit`` is given; either way its fingerprint must be the recorded one
        (``ValueError`` otherwise)."""
        want = cfg["vit"].get("fingerprint") if isinstance(cfg.get("vit"), dict) else None
        if vit is None:
            from .encoders import ENCODER_CLASSES, encoder_from_config
            if cfg.get("vit_class") in ENCODER_CLASSES:
                vit = encoder_from_config(cfg["vit_class"], cfg.get("vit"), where)
            elif cfg.get("vit_class") != "TinyViT" or not cfg.get("vit"):
                raise ValueError(f"{where} holds a custom patch encoder ({cfg.get('vit_class')}); pass vit=...")
            else:
                vit = TinyViT(**cfg["vit"])
        got = getattr(vit, "fingerprint", None)
        if want is not None and got != want:
            raise ValueError(f"{where}: the patch encoder's weights are not the ones it was built with: "
                             f"{getattr(vit, 'folder', type(vit).__name__)} has fingerprint {str(got)[:16]}, the "
                             f"config records {want[:16]} (restore those weights, or pretrain a new backbone over "
                             f"these)")
        try:
            return cls(vit=vit, dim=cfg["dim"], fusion_depth=cfg["fusion_depth"], heads=cfg["heads"],
                       max_len=cfg["max_len"], wrist_grid=cfg["wrist_grid"])
        except KeyError as e:
            raise ValueError(f"backbone config of {where} lacks {e}") from e

    @classmethod
    def from_state(cls, tensors: dict, cfg, where: str, vit: nn.Module | None = None) -> "Backbone":
        """Build a backbone from its config (dict or JSON text) and load ``tensors`` into it;
        errors name ``where`` (the file they came from)."""
        if cfg is None:
            raise ValueError(f"backbone file {where} has no config in its metadata")
        if isinstance(cfg, str):
            try:
                cfg = json.loads(cfg)
            except json.JSONDecodeError as e:
                raise ValueError(f"backbone config of {where} is not valid JSON: {e}") from e
        bb = cls.from_config(cfg, vit=vit, where=where)
        try:
            bb.load_state_dict(tensors)
        except RuntimeError as e:
            raise ValueError(f"backbone file {where} does not match its config: {e}") from e
        return bb
