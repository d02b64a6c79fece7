"""Frozen patch encoders from local pretrained weights ("bring your own encoder").

The frozen backbone (:class:`models.backbone.Backbone`) takes any patch encoder that follows
this interface:

* ``forward(x)`` maps images ``x`` ``(B, 3, H, W)``, float in [0, 1], ``H == W ==
  .image_size``, to patch tokens ``(B, n*n, .dim)`` with ``n = .grid``; token ``i`` is the
  patch at row ``i // n``, column ``i % n``, row 0 at the image top (the convention of
  :mod:`cyclic.grid`, which frame averaging relies on);
* attributes ``.grid`` (n), ``.dim`` (D) and ``.image_size`` (H);
* optionally ``.config()`` (a JSON-serialisable dict the backbone's config embeds) and
  ``.frozen = True`` (its weights are never trained in-project: :func:`models.pretrain.
  pretrain_backbone` then trains only the fusion side and skips masked-patch reconstruction).

:class:`HFVisionEncoder` is that interface around a Hugging Face ``transformers`` vision model
saved with ``save_pretrained`` in a local folder (ViT, DeiT, DINOv2, BEiT, CLIP / SigLIP vision
towers: any ``AutoModel`` whose config has ``image_size`` and ``patch_size`` and whose
``last_hidden_state`` ends with the ``n*n`` patch tokens in row-major order).  Nothing is
downloaded (``local_files_only=True``) and only safetensors weights are read
(``use_safetensors=True``: no pickle).  ``transformers`` is an optional dependency (the ``hf``
extra): importing :mod:`models` does not import it; building an encoder without it raises an
``ImportError`` naming the package.

Plugging it in::

    from models import Backbone, build_policy
    from models.encoders import HFVisionEncoder
    bb = Backbone(vit=HFVisionEncoder("/path/to/vit"))   # fusion width = the encoder's width
    policy = build_policy("equivla", 4, backbone=bb)

The backbone's :meth:`~models.backbone.Backbone.config` records ``vit_class="HFVisionEncoder"``
and ``vit = {"kind": "hf", "folder": <absolute path>, "fingerprint": ..., "image_size",
"patch", "dim"}``; :meth:`Backbone.load <models.backbone.Backbone.load>` and
:func:`models.policy.from_pretrained` re-create the encoder from that folder and refuse
(``ValueError``) when its fingerprint differs.  The fusion transformer, word embedding and
input projection of a new backbone are random: pretrain them over the encoder's tokens
(``train.py --encoder DIR`` does it when ``--backbone`` is missing; or
``python3 -m experiments.pretrain_backbone --encoder DIR ...``).

Language: the instruction keeps the backbone's own word tokenizer and embedding, trained with
the fusion in pretraining.  The sim's instructions come from a closed vocabulary of template
words (:data:`models.backbone.VOCAB_WORDS`), so a pretrained text encoder has nothing to add
there and is not offered; the place it would plug in is ``Backbone.encode_text`` /
``Backbone.word_embed``.
"""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import torch
from torch import nn

from .backbone import state_digest

__all__ = ["HFVisionEncoder", "ENCODER_CLASSES", "encoder_from_config", "require_transformers"]

INSTALL_HINT = "pip install -e '.[hf]' (the hf extra of pyproject.toml)"
# transformers' default image normalisation (IMAGENET_STANDARD_MEAN / _STD, ViTImageProcessor's),
# used when the folder holds no preprocessor_config.json
DEFAULT_MEAN = DEFAULT_STD = (0.5, 0.5, 0.5)
PREPROCESSOR_FILE = "preprocessor_config.json"


def require_transformers():
    """The ``transformers`` module, or an ``ImportError`` that names the package and the install
    command."""
    try:
        import transformers
    except ImportError as e:
        raise ImportError(f"a Hugging Face encoder needs the optional package 'transformers', which is not "
                          f"installed: {INSTALL_HINT}") from e
    return transformers


def _square(value, name: str, folder: Path) -> int:
    """``value`` (an int, or an ``(h, w)`` pair) as one int; ``ValueError`` unless square."""
    if isinstance(value, (list, tuple)):
        if len(value) != 2 or value[0] != value[1]:
            raise ValueError(f"{folder}: {name}={list(value)} is not square (frame averaging rotates square "
                             f"images on a square patch grid)")
        value = value[0]
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{folder}: {name}={value!r} is not a positive integer")
    return value


def _normalisation(folder: Path) -> tuple[float, list[float], list[float]]:
    """``(scale, mean, std)``: the model's input is ``(x * scale - mean) / std`` for ``x`` in
    [0, 1], from the folder's ``preprocessor_config.json`` (``do_rescale`` / ``rescale_factor``,
    ``do_normalize`` / ``image_mean`` / ``image_std``), else transformers' default 0.5 / 0.5."""
    path = folder / PREPROCESSOR_FILE
    if not path.is_file():
        return 1.0, list(DEFAULT_MEAN), list(DEFAULT_STD)
    try:
        pp = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e
    scale = 255.0 * float(pp.get("rescale_factor", 1 / 255)) if pp.get("do_rescale", True) else 255.0
    if not pp.get("do_normalize", True):
        return scale, [0.0] * 3, [1.0] * 3
    mean, std = pp.get("image_mean", DEFAULT_MEAN), pp.get("image_std", DEFAULT_STD)
    mean = [float(mean)] * 3 if isinstance(mean, (int, float)) else [float(m) for m in mean]
    std = [float(std)] * 3 if isinstance(std, (int, float)) else [float(s) for s in std]
    if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
        raise ValueError(f"{path}: image_mean / image_std must be 3 values (std > 0), got {mean} / {std}")
    return scale, mean, std


class HFVisionEncoder(nn.Module):
    """A frozen ``transformers`` vision model from a local folder as a patch encoder.

    ``HFVisionEncoder(folder)``: ``folder`` holds ``config.json`` and ``*.safetensors`` weights
    (``model.save_pretrained(folder)``).  ``forward(x)``: ``x`` ``(B, 3, S, S)`` float in [0, 1]
    with ``S = .image_size`` (the model's ``image_size``: images are not resized) -> patch
    tokens ``(B, n*n, D)``, ``n = .grid = image_size // patch_size``, ``D = .dim`` (the model's
    output width): ``last_hidden_state`` with its leading non-patch tokens dropped (the CLS,
    distillation or register tokens: ``.prefix_tokens`` of them, counted by one forward pass at
    construction), token ``i`` = patch row ``i // n``, column ``i % n``, row 0 at the image top.
    The model gets ``pixel_values = (x * scale - mean) / std`` per channel (from the folder's
    ``preprocessor_config.json`` when present, else mean = std = 0.5).

    Always frozen and in eval mode (``.frozen = True``: no gradients into its weights, dropout
    off even inside a module in train mode); gradients still flow *through* it.  A ``pooler``
    submodule (unused here: only ``last_hidden_state`` is read) is removed, so no weight of the
    encoder is ever randomly initialised; any other weight the folder lacks is an error.

    ``.fingerprint``: sha256 over the loaded weights (names, shapes, dtypes, bytes), the input
    normalisation and the token layout (``image_size``, ``patch``, ``prefix_tokens``).  It does
    not cover settings of ``config.json`` that change no weight (e.g. the activation).

    Errors (before anything is built): ``FileNotFoundError`` (no such folder), ``ValueError``
    (not a transformers model folder, no safetensors weights, no square patch grid, missing
    weights, token count or width not the grid's), ``ImportError`` (transformers missing).
    """

    frozen = True
    kind = "hf"

    def __init__(self, folder):
        super().__init__()
        folder = Path(folder).expanduser()
        if not folder.is_dir():
            raise FileNotFoundError(f"encoder folder not found: {folder}")
        folder = folder.resolve()
        if not (folder / "config.json").is_file():
            raise ValueError(f"{folder} is not a Hugging Face transformers model folder (no config.json; save one "
                             f"with model.save_pretrained(folder))")
        if not any(folder.glob("*.safetensors")):
            raise ValueError(f"{folder} holds no *.safetensors weights (only safetensors are read, never pickle: "
                             f"re-save with model.save_pretrained(folder, safe_serialization=True))")
        transformers = require_transformers()
        try:
            hf_config = transformers.AutoConfig.from_pretrained(str(folder), local_files_only=True)
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"{folder} is not a transformers model folder transformers can read: {e}") from e
        if getattr(hf_config, "vision_config", None) is not None:
            raise ValueError(f"{folder} holds a composite model ({hf_config.model_type!r}); save its vision tower "
                             f"alone (e.g. CLIPVisionModel.save_pretrained(folder))")
        for key in ("image_size", "patch_size"):
            if getattr(hf_config, key, None) is None:
                raise ValueError(f"{folder}: model type {hf_config.model_type!r} has no {key} in its config: not a "
                                 f"vision model with a patch grid")
        size = _square(hf_config.image_size, "image_size", folder)
        patch = _square(hf_config.patch_size, "patch_size", folder)
        if size % patch:
            raise ValueError(f"{folder}: image_size={size} is not a multiple of patch_size={patch}")
        if getattr(hf_config, "num_channels", 3) != 3:
            raise ValueError(f"{folder}: num_channels={hf_config.num_channels}, the cameras give RGB (3)")
        scale, mean, std = _normalisation(folder)
        hf_logger = transformers.utils.logging.get_logger("transformers.modeling_utils")
        level = hf_logger.level
        hf_logger.setLevel(logging.ERROR)  # its "newly initialized" warning: the missing keys are checked below
        try:
            model, info = transformers.AutoModel.from_pretrained(str(folder), local_files_only=True,
                                                                 use_safetensors=True, output_loading_info=True)
        except (OSError, ValueError, KeyError, RuntimeError) as e:
            raise ValueError(f"{folder}: transformers cannot load the model: {e}") from e
        finally:
            hf_logger.setLevel(level)
        if getattr(model, "pooler", None) is not None:
            model.pooler = None
        missing = [k for k in info.get("missing_keys", []) if not k.startswith("pooler.")]
        if missing:
            raise ValueError(f"{folder}: the weights lack {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                             f"(they would be random): save the model whose weights you mean")
        self.model = model.float().eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.folder, self.image_size, self.patch, self.grid = str(folder), size, patch, size // patch
        self.model_type = str(getattr(hf_config, "model_type", type(model).__name__))
        self.scale = scale
        self.register_buffer("mean", torch.tensor(mean).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).reshape(1, 3, 1, 1), persistent=False)
        N = self.grid ** 2
        with torch.no_grad():
            out = self._hidden(torch.zeros(1, 3, size, size))
        if out.ndim != 3 or out.shape[1] < N:
            raise ValueError(f"{folder}: the model returned last_hidden_state {tuple(out.shape)}, expected "
                             f"(1, >= {N}, D) for a {self.grid}x{self.grid} patch grid")
        self.prefix_tokens, self.dim = int(out.shape[1] - N), int(out.shape[2])
        h = hashlib.sha256()
        h.update(json.dumps(dict(image_size=size, patch=patch, prefix_tokens=self.prefix_tokens, scale=scale,
                                 mean=mean, std=std), sort_keys=True).encode())
        self.fingerprint = state_digest(self.model.state_dict(), h)

    def _hidden(self, x: torch.Tensor) -> torch.Tensor:
        pixels = (x * self.scale - self.mean) / self.std
        return self.model(pixel_values=pixels).last_hidden_state

    def forward(self, x: torch.Tensor, patch_mask: torch.Tensor | None = None) -> torch.Tensor:
        if patch_mask is not None:
            raise ValueError("HFVisionEncoder is frozen: masked-patch pretraining (patch_mask) does not apply to it")
        S = self.image_size
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[-2:] != (S, S):
            raise ValueError(f"HFVisionEncoder ({self.folder}) expects images (B, 3, {S}, {S}), got {tuple(x.shape)}")
        return self._hidden(x)[:, self.prefix_tokens:]

    def train(self, mode: bool = True):
        super().train(mode)
        self.model.eval()  # frozen: never dropout
        return self

    def config(self) -> dict:
        """What the backbone's config records: ``kind``, the absolute ``folder``, ``fingerprint``,
        and (for reading) ``image_size``, ``patch``, ``dim``, ``model_type``."""
        return dict(kind=self.kind, folder=self.folder, fingerprint=self.fingerprint, image_size=self.image_size,
                    patch=self.patch, dim=self.dim, model_type=self.model_type)


# vit_class names (Backbone.config()["vit_class"]) that encoder_from_config re-creates
ENCODER_CLASSES = {"HFVisionEncoder": HFVisionEncoder}


def encoder_from_config(vit_class: str, cfg: dict, where: str) -> nn.Module:
    """Re-create the patch encoder a backbone config records (``vit_class``, ``cfg`` = its
    ``vit`` entry) from its folder; errors name ``where`` (the file the config came from).  The
    caller compares the fingerprints (:meth:`models.backbone.Backbone.from_config`)."""
    cls = ENCODER_CLASSES.get(vit_class)
    if cls is None or not isinstance(cfg, dict) or "folder" not in cfg:
        raise ValueError(f"{where} records an unknown patch encoder {vit_class!r} ({cfg!r})")
    try:
        return cls(cfg["folder"])
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{where} was built on the {vit_class} in {cfg['folder']}, which is missing ({e}); "
                                f"restore that folder (or load the backbone with "
                                f"Backbone.load(path, vit={vit_class}(new_folder)))") from e
    except ImportError as e:
        raise ImportError(f"{where} was built on a Hugging Face encoder: {e}") from e
    except ValueError as e:
        raise ValueError(f"{where}: cannot re-create its patch encoder: {e}") from e
