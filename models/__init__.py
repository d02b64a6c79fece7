"""EquiVLA policy architectures on top of :mod:`cyclic` (paper Sec. 3, Apps. B-E).

Public API::

    from models import build_policy, Policy, PolicyConfig, epsilon_eq, Backbone, pretrain_backbone
    policy = build_policy("equivla" | "equiactor" | "baseline", group_order=8, control="relative",
                          backbone=Backbone.load("runs/backbone.safetensors"))
"""
from .actor import ACTION_REPS, STATE_REP, EquiActor
from .backbone import Backbone, FusionTransformer, TinyViT, Tokenizer
from .baseline import BaselineDiT
from .encoders import HFVisionEncoder  # transformers is imported only when one is built
from .equivariance import epsilon_eq
from .normalize import Normalizer
from .perceptor import EquiPerceptor, EquivariantAdapter, act_tokens, frame_average
from .policy import VARIANTS, Policy, PolicyConfig, build_policy, from_pretrained, save_pretrained, validate_config


def pretrain_backbone(*args, **kwargs):
    """See :func:`models.pretrain.pretrain_backbone` (imported lazily)."""
    from .pretrain import pretrain_backbone as f
    return f(*args, **kwargs)


__all__ = ["ACTION_REPS", "STATE_REP", "EquiActor", "Backbone", "FusionTransformer", "TinyViT", "Tokenizer",
           "BaselineDiT", "epsilon_eq", "Normalizer", "EquiPerceptor", "EquivariantAdapter", "act_tokens",
           "frame_average", "VARIANTS", "Policy", "PolicyConfig", "build_policy", "from_pretrained", "save_pretrained",
           "validate_config", "HFVisionEncoder",
           "pretrain_backbone"]
