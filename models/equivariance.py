"""Empirical equivariance error of a policy, the paper's Eq. (epsilon-eq).

``epsilon_eq = mean over observations o and g in G of || a(g.o) - rho_a(g) a(o) ||_2``
(norm over the flattened (H, A) chunk), where ``g.o`` rotates the top image and the state
and keeps the wrist image (:meth:`Policy.rotate_observation`).  The flow ODE starts from the
SAME noise sample rotated, ``rho_a(g) eps`` (Prop. flow_equivariance (ii)), so an exactly
equivariant pipeline gives float round-off.
"""
from __future__ import annotations

import math

import torch

__all__ = ["epsilon_eq"]


@torch.no_grad()
def epsilon_eq(policy, obs_batch: dict, elements=None, seed: int = 0, space: str = "normalized") -> dict:
    """Eq. (epsilon-eq) for any variant.

    Args:
        policy: a :class:`models.policy.Policy` (normaliser fitted).
        obs_batch: ``{"top", "wrist", "state", "instruction"}`` batched, B observations.
        elements: group elements to test (default all of C_u, u = ``policy.u``; identity included).
        seed: seed of the shared noise sample.
        space: ``"normalized"`` (default; the policy's normalised action units, comparable across
            action dimensions) or ``"raw"`` (sim units).  Both are always reported.
    Returns:
        dict with ``mean``, ``std`` (over observations and g), ``max``, ``per_angle`` (list over
        ``elements`` of the mean over observations), ``angles_deg``, ``elements``, ``u``,
        ``mean_raw``/``per_angle_raw``, ``scale`` (mean chunk norm ||a(o)||, for reference).
    """
    if space not in ("normalized", "raw"):
        raise ValueError(f"space must be 'normalized' or 'raw', got {space!r}")
    u = policy.u
    elements = list(range(u)) if elements is None else [int(g) for g in elements]
    B = int(torch.as_tensor(obs_batch["state"]).shape[0])
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(B, policy.config.horizon, policy.action_dim, generator=gen)
    was_training = policy.training
    policy.eval()
    try:
        a0 = policy.predict_action_chunk(obs_batch, noise=noise)
        errs, errs_raw = [], []
        for g in elements:
            ag = policy.predict_action_chunk(policy.rotate_observation(obs_batch, g), noise=policy.rotate_noise(noise, g))
            target = policy.rotate_actions(a0, g)
            d_raw = (ag - target).reshape(B, -1).norm(dim=1)
            d = (policy.action_norm.normalize(ag) - policy.action_norm.normalize(target)).reshape(B, -1).norm(dim=1)
            errs.append(d)
            errs_raw.append(d_raw)
    finally:
        policy.train(was_training)
    E, Er = torch.stack(errs), torch.stack(errs_raw)  # (|elements|, B)
    main, other = (E, Er) if space == "normalized" else (Er, E)
    scale = policy.action_norm.normalize(a0) if space == "normalized" else a0
    return {
        "mean": float(main.mean()), "std": float(main.std()) if main.numel() > 1 else 0.0, "max": float(main.max()),
        "per_angle": main.mean(1).tolist(), "angles_deg": [360.0 * g / u for g in elements], "elements": elements,
        "u": u, "space": space, "n_obs": B,
        "mean_raw" if space == "normalized" else "mean_normalized": float(other.mean()),
        "per_angle_raw" if space == "normalized" else "per_angle_normalized": other.mean(1).tolist(),
        "scale": float(scale.reshape(B, -1).norm(dim=1).mean()),
    }
