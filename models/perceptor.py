"""EquiPerceptor (paper Sec. 3.2, App. E): token-level frame averaging, projectors, adapter.

Layouts: tokens are ``(B, N, D)`` with ``N = n*n`` row-major patch tokens (row 0 at the image
top, :mod:`cyclic.grid`); regular features ``(B, N, C*u)`` flattened from ``(B, N, C, u)``
(group index fastest).  The group acts on the equivariant stream by
``A(g) = tau(g) (x) rho_reg(g)``: ``cyclic.rotate_tokens`` on the token axis and
``Rep.regular(u, C).act`` on the features.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cyclic import (EquivariantLinear, GroupPool, Rep, RegularLayerNorm, RegularLinear, align_all_tokens,
                    rotate_all, rotate_image, token_centers)

__all__ = ["frame_average", "EquiPerceptor", "EquivariantAdapter", "ResidualMLP", "act_tokens",
           "patch_position_features", "POSITION_REP", "SpatialKeypoints", "RegularSpatialKeypoints",
           "GroundedTokenGate", "aligned_invariant"]

#: representation of :func:`patch_position_features` (per token, in vector order)
POSITION_REP = "1xR1 + 1xR2 + 1xR3 + 4x0"


def unit_patch_centers(n: int, dtype=torch.float32, layout: str = "square") -> torch.Tensor:
    """``cyclic.token_centers``: ``(N, 2)`` token centres (x right, y up) in units of the image
    half-width -- ``cyclic.patch_centers(n) / (n/2)`` on the square grid (spanning [-1, 1]^2),
    the ring/sector centres on the polar layout; rotating the grid by tau(g) rotates them by
    R(g theta) (exactly for u | 4 on the square grid, for u | n on the polar one)."""
    return token_centers(n, layout, dtype)


def patch_position_features(n: int, dtype=torch.float32, layout: str = "square") -> torch.Tensor:
    """Polar Fourier features of the n x n patch centres, ``(N, 10)``, rep :data:`POSITION_REP`.

    With p_i the centre of token i (``cyclic.patch_centers``, x right, y up) scaled by 2/n,
    r = |p| and phi = atan2(y, x): ``[r cos phi, r sin phi, r cos 2phi, r sin 2phi, r cos 3phi,
    r sin 3phi, r, r^2, cos(pi r), sin(pi r)]``.  Rotating the grid by theta maps the block at
    frequency k to R(k theta) of itself (an ``Rk`` block) and leaves the radial features
    unchanged, so an equivariant linear map from this rep to regular fields is an
    *equivariant position embedding*: the embedding of the token at tau(g)(i) equals
    rho_reg(g) times the embedding of token i -- exactly when tau is exact (C_4), up to the
    grid's discretisation otherwise.  The actor's cross-attention is permutation-invariant
    over context tokens, so without it a token's position is only as recoverable as the frozen
    ViT keeps it in the features.
    """
    p = unit_patch_centers(n, torch.float64, layout)
    r = p.norm(dim=1)
    phi = torch.atan2(p[:, 1], p[:, 0])
    cols = [r * torch.cos(phi), r * torch.sin(phi), r * torch.cos(2 * phi), r * torch.sin(2 * phi),
            r * torch.cos(3 * phi), r * torch.sin(3 * phi), r, r ** 2, torch.cos(torch.pi * r), torch.sin(torch.pi * r)]
    return torch.stack(cols, dim=1).to(dtype)


def act_tokens(z: torch.Tensor, g: int, u: int, n: int, scheme: str = "consistent",
               layout: str = "square") -> torch.Tensor:
    """``A(g) z = [tau~(g) (x) rho_reg(g)] z`` for regular tokens ``(..., N, C*u)``; ``scheme``:
    the scheme of tau~ (:data:`cyclic.grid.SCHEMES`; all agree on the quarter turns; with
    ``"bilinear"`` the token part is the resampling ``T(-g)`` of :func:`cyclic.token_resampling`);
    a polar ``layout`` (``"polar"``, ``"polar2"``): tau is the exact sector shift
    (:func:`cyclic.rotate_polar_tokens`, no scheme)."""
    from cyclic import rotate_polar_tokens, rotate_tokens
    C = z.shape[-1] // u
    z = Rep.regular(u, C).act(g, z)
    if layout != "square":
        return rotate_polar_tokens(z, n, u, g, layout=layout)
    return rotate_tokens(z, n, u, g, scheme=scheme)


def frame_average(vit, top: torch.Tensor, u: int, mask: bool = True, subset=None, generator=None,
                  scheme: str = "consistent"):
    """Token-level frame averaging, Eqs. (fa_equi) and (fa_inv).

    Args:
        vit: patch encoder ``(B, 3, H, W) -> (B, n*n, D)`` with ``.grid`` = n (frozen ViT f_theta).
        top: ``(B, 3, H, W)`` float images.
        u: group order |G|.
        mask: apply the inscribed-disk mask before/after rotating (removes the corners that
            45-degree rotations leave empty; rot90-invariant, so C_4 stays exact).
        subset: stochastic frame averaging (future work in the paper): None = all of G;
            an int m = m random elements (always including the identity is NOT enforced);
            or an explicit list of elements.  Missing slots of z_eq are filled with the mean of
            the sampled aligned tokens (an estimate), z_inv averages the sampled copies only.
        scheme: tie-breaking of the token reassignment tau~ (:data:`cyclic.grid.SCHEMES`).
            ``"consistent"`` (default): ties broken once per quarter-turn orbit and carried by the
            exact quarter turns, so ``tau~(h + u/4) = tau~(h) o tau(u/4)`` and z_eq is exactly
            equivariant (to float round-off) on every quarter turn, for any u divisible by 4.
            ``"paper"``: the paper's independent argmin per element; its tie winners are not
            rotation-consistent, so C_8 / C_16 are inexact even on quarter turns (policies
            trained before the option existed used it).  ``"bilinear"`` (issue 21): the aligned copy
            h is ``T(h) f(h.x)``, every token the bilinear interpolation of the 4 tokens around
            R_h p_i (:func:`cyclic.token_resampling`) instead of the nearest one; it reduces to the
            exact permutations on the quarter turns and commutes with them, so z_eq is exactly
            equivariant there too, and it is closer to a rotation of a smooth token map at 45
            degrees (what it buys end to end: RESULTS.md, "The representation defect").
    Returns:
        ``z_eq`` ``(B, N, D*u)``: D regular fields per token,
        ``z_eq[b, i, d, k] = (1/u) f(h.x)[tau~(h)(i), d]`` with ``h = -k mod u`` -- the ViT
        tokens of the image rotated by h, re-indexed by tau~(h^-1) (cyclic.align_all_tokens;
        bilinear: ``sum_j T(h)[i, j] f(h.x)[j, d]``)
        and lifted to the regular representation at slot h^-1 (rho_reg(h^-1) applied to the
        token placed at slot 0).  ``z_eq(g.x) = A(g) z_eq(x)`` exactly when tau~ is a
        homomorphism (u | 4), approximately for C_8 (the defect of App. "Equivariance Analysis");
        with ``scheme="consistent"`` also exactly (to round-off) for g in the quarter-turn subgroup.
        ``z_inv`` ``(B, N, D)`` = mean_h f(h.x) (token-wise, unaligned, Eq. fa_inv): exactly invariant.
    All |S| rotated copies go through the ViT in ONE batched call of B*|S| images.  A polar patch
    encoder (``vit.layout`` polar, issue 21) rolls one polar image instead, exactly
    equivariant on all of C_u (``mask`` and ``scheme`` do not apply; :func:`_polar_frame_average`).
    """
    if top.ndim != 4:
        raise ValueError(f"frame_average expects top images (B, 3, H, W), got {tuple(top.shape)}")
    n = int(vit.grid)
    B = top.shape[0]
    if getattr(vit, "layout", "square") != "square":
        return _polar_frame_average(vit, top, u, n, subset, generator)
    elems = _elements(u, subset, generator)
    if len(elems) == u:
        xs = rotate_all(top, u, mask=mask)  # (B, u, 3, H, W)
    else:  # rotate only the sampled elements (== rotate_all(top, u, mask=mask)[:, elems], bit exact)
        xs = torch.stack([rotate_image(top, h, u, mask=mask) for h in elems], 1)
    f = vit(xs.flatten(0, 1))  # ONE batched call: (B*|S|, N, D)
    if f.shape[-2] != n * n:
        raise ValueError(f"patch encoder returned {f.shape[-2]} tokens, expected grid {n}x{n} = {n * n}")
    f = f.unflatten(0, (B, len(elems)))  # (B, |S|, N, D)
    if len(elems) == u:  # all of C_u in one batched gather: aligned[:, h, i] = f_h[tau~(h)(i)]
        return _lift(align_all_tokens(f, n, u, scheme=scheme), f, elems, u)
    from cyclic import align_tokens
    al = torch.stack([align_tokens(f[:, j], n, u, h, scheme=scheme) for j, h in enumerate(elems)], 1)
    return _lift(al, f, elems, u)


def _elements(u: int, subset, generator) -> list[int]:
    """The group elements frame averaging visits (``subset`` as in :func:`frame_average`)."""
    if subset is None:
        return list(range(u))
    if isinstance(subset, int):
        if not 1 <= subset <= u:
            raise ValueError(f"stochastic frame averaging subset size must be in [1, {u}], got {subset}")
        return sorted(torch.randperm(u, generator=generator)[:subset].tolist())
    return sorted({int(h) % u for h in subset})


def _lift(al: torch.Tensor, f: torch.Tensor, elems: list[int], u: int):
    """``(z_eq, z_inv)`` of Eqs. fa_equi / fa_inv from the encoder's tokens ``f`` ``(B, |S|, N, D)``
    of the rotated copies ``elems`` and the same copies aligned, ``al[:, j, i] = f[:, j,
    tau~(h_j)(i)]``; missing slots of a subset get the mean of the aligned copies."""
    B, _, N, D = f.shape
    z_inv = f.mean(1)
    if len(elems) == u:
        aligned = al
    else:
        aligned = al.mean(1, keepdim=True).expand(B, u, N, D).clone()
        aligned[:, elems] = al
    k = torch.arange(u, device=f.device)
    z_eq = aligned[:, (-k) % u]  # slot k holds h = -k  -> (B, u, N, D)
    return z_eq.permute(0, 2, 3, 1).reshape(B, N, D * u) / u, z_inv


def _polar_frame_average(vit, top: torch.Tensor, u: int, n: int, subset, generator):
    """:func:`frame_average` for a polar patch encoder (``vit.layout`` ``"polar"`` or ``"polar2"``,
    e.g. ``TinyViT(layout="polar")``): the image is resampled ONCE to its polar image P
    (``vit.patch_pixels``), the rotated copies are the exact column rolls
    ``cyclic.rotate_polar_image(P, h)`` (no interpolation, no mask: P covers the inscribed disk
    only) and copy h is aligned by the exact sector shift ``cyclic.align_all_polar_tokens``.  The
    same Eqs. fa_equi / fa_inv; ``z_eq(roll_g P) = A(g) z_eq(P)`` holds exactly for EVERY g in
    C_u (u must divide the layout's sectors), with ``A(g) = tau(g) (x) rho_reg(g)`` and tau the
    polar permutation."""
    from cyclic import check_polar, polar_permutation, rotate_polar_image
    lay = vit.layout
    check_polar(n, u, lay)
    elems = _elements(u, subset, generator)
    P = vit.patch_pixels(top)  # (B, 3, H, W) polar
    xs = torch.stack([rotate_polar_image(P, n, u, h, lay) for h in elems], 1)
    f = vit.encode(xs.flatten(0, 1))  # ONE batched call: (B*|S|, N, D)
    if f.shape[-2] != n * n:
        raise ValueError(f"patch encoder returned {f.shape[-2]} tokens, expected {lay} {n * n}")
    f = f.unflatten(0, (top.shape[0], len(elems)))
    tau = polar_permutation(n, u, lay).to(f.device)[elems]  # (|S|, N)
    al = torch.gather(f, 2, tau[None, :, :, None].expand_as(f))
    return _lift(al, f, elems, u)


def aligned_invariant(z_eq: torch.Tensor, u: int) -> torch.Tensor:
    """The group-pooled aligned tokens of :func:`frame_average`: ``(B, N, D*u) -> (B, N, D)``,
    ``u * mean_k z_eq[b, i, d, k] = mean_h f(h.x)[tau~(h)(i), d]`` -- for every token the mean of
    the ViT features of the same patch of the table seen in the u rotated images.  Invariant
    per token and permuted by the grid, ``aligned_invariant(A(g) z_eq) = tau(g) aligned_invariant(z_eq)``
    (a regular field's slot mean is invariant), exactly where z_eq is equivariant."""
    if z_eq.shape[-1] % u:
        raise ValueError(f"aligned_invariant: width {z_eq.shape[-1]} is not a multiple of u={u}")
    return z_eq.unflatten(-1, (-1, u)).mean(-1) * u


class ResidualMLP(nn.Module):
    """``x + W2 gelu(W1 x)`` (W2 zero-initialised: starts as the identity, so the frozen fusion
    first sees the frame-averaged tokens it was pretrained on).  ``(..., d_in) -> (..., d_out)``
    with a linear skip when the widths differ.  Used as psi_inv."""

    def __init__(self, d_in: int, d_out: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or 2 * d_out
        self.fc1, self.fc2 = nn.Linear(d_in, hidden), nn.Linear(hidden, d_out)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)
        self.skip = nn.Identity() if d_in == d_out else nn.Linear(d_in, d_out)

    def forward(self, x):
        return self.skip(x) + self.fc2(F.gelu(self.fc1(x)))


class EquivariantAdapter(nn.Module):
    """Equivariant Adapter, Eqs. (adapter_out), (adapter_inv_out), (adapter_full_out).

    Inputs: ``z_eq`` ``(B, N, C*u)`` regular (psi_eq output), ``z_ctx`` ``(B, M, Dc)`` invariant
    fused tokens with ``lang`` ``(B, M)`` bool marking the language tokens and ``valid``
    ``(B, M)`` bool the non-padding ones.

    * ``s_lang``, ``s_vis``: masked means of the language / visual (vision + wrist) tokens of
      z_ctx (``(B, Dc)``); ``zbar_eq = mean_G(z_eq)`` ``(B, N, C)``;
      ``alpha = sigmoid(W_gate [s_lang; s_vis; zbar_eq])`` ``(B, N, C)``, tiled over G;
    * ``z_eq_out = alpha_reg * W_s(s_inv (x) 1_G) + (1 - alpha_reg) * W_g(z_eq)`` with
      ``s_inv = (s_lang + s_vis)/2``, W_s trivial -> regular (the same function space as a
      regular -> regular map applied to the constant field s_inv (x) 1_G) and W_g regular ->
      regular: equivariant (Prop. adapter_equivariance);
    * ``s_eq = mean_{N,G}(z_eq_out)`` ``(B, C)``; for every context token
      ``z_out_i = beta_i * W_tok(z_ctx_i) + (1 - beta_i) * W_ctx(s_eq)``,
      ``beta_i = sigmoid(W_gate_inv [z_ctx_i; s_eq])``: invariant (Eq. adapter_inv_out).

    Returns ``(z_eq_out (B, N, C*u), z_inv_out (B, M, inv_dim))``: the concatenation
    ``[z_eq_out; z_inv_out; z_lang_out]`` of Eq. adapter_full_out, with the invariant and
    language tokens kept together (in z_ctx order) because they share a representation.
    """

    def __init__(self, fields: int, u: int, ctx_dim: int, inv_dim: int):
        super().__init__()
        self.fields, self.u, self.ctx_dim, self.inv_dim = fields, u, ctx_dim, inv_dim
        self.pool = GroupPool(u)
        self.W_gate = nn.Linear(2 * ctx_dim + fields, fields)
        self.W_s = EquivariantLinear(Rep.trivial(u, ctx_dim), Rep.regular(u, fields))
        self.W_g = RegularLinear(fields, fields, u)
        self.W_tok = nn.Linear(ctx_dim, inv_dim)
        self.W_ctx = nn.Linear(fields, inv_dim)
        self.W_gate_inv = nn.Linear(ctx_dim + fields, inv_dim)

    @staticmethod
    def _masked_mean(x, m):
        m = m.to(x.dtype)[..., None]
        return (x * m).sum(1) / m.sum(1).clamp_min(1.0)

    def forward(self, z_eq, z_ctx, lang, valid):
        # The gates' linear maps of a concatenation [per-observation summary; per-token input] are
        # split into the two column blocks of their weights, the summary's part computed once per
        # observation (B rows) and broadcast over the tokens; alpha (x) 1_G is a broadcast over
        # the group axis of (B, N, C, u) views.  The same function as the Eqs. in the docstring.
        B, N, _ = z_eq.shape
        C, u, Dc = self.fields, self.u, self.ctx_dim
        s_lang = self._masked_mean(z_ctx, lang & valid)
        s_vis = self._masked_mean(z_ctx, ~lang & valid)
        zbar = self.pool(z_eq)  # (B, N, C)
        Wa = self.W_gate.weight  # (C, 2 Dc + C): columns [s_lang | s_vis | zbar]
        g_obs = F.linear(torch.cat([s_lang, s_vis], -1), Wa[:, :2 * Dc], self.W_gate.bias)  # (B, C)
        alpha = torch.sigmoid(F.linear(zbar, Wa[:, 2 * Dc:]) + g_obs[:, None])[..., None]  # (B, N, C, 1)
        s_inv = (s_lang + s_vis) / 2
        sem = self.W_s(s_inv).view(B, 1, C, u)  # constant over G
        z_eq_out = (alpha * sem + (1 - alpha) * self.W_g(z_eq).unflatten(-1, (C, u))).flatten(-2)  # (B, N, C*u)
        s_eq = self.pool(z_eq_out).mean(1)  # mean over N and G: (B, C)
        Wb = self.W_gate_inv.weight  # (inv_dim, Dc + C): columns [z_ctx_i | s_eq]
        beta = torch.sigmoid(F.linear(z_ctx, Wb[:, :Dc], self.W_gate_inv.bias) + F.linear(s_eq, Wb[:, Dc:])[:, None])
        z_inv_out = beta * self.W_tok(z_ctx) + (1 - beta) * self.W_ctx(s_eq)[:, None]
        return z_eq_out, z_inv_out


class EquiPerceptor(nn.Module):
    """EquiPerceptor: frame-averaged ViT streams -> projectors -> frozen fusion -> adapter.

    ``forward(z_eq (B, N, D*u), z_inv (B, N, D), wrist (B, Nw, Dv), lang_ids (B, L), lang_mask
    (B, L)) -> (eq (B, N, C*u), inv (B, M, inv_dim), inv_valid (B, M), z_ctx (B, M, Dc))`` with
    ``M = N + Nw + L``; ``z_ctx`` is the frozen fusion's output before the adapter.  z_eq / z_inv
    come from :func:`frame_average` (cacheable: they depend on the frozen ViT only).  psi_inv:
    :class:`ResidualMLP` D -> fusion width (trainable; its output goes through the frozen fusion
    transformer with the wrist and language tokens to give z_ctx); psi_eq: ``EquivariantLinear(D
    x reg -> C x reg)`` (trainable).

    The fusion's visual input is psi_inv of ``z_inv`` (the paper's Eq. fa_inv: token i averages
    the tokens at grid position i of the u rotated images -- u different places of the table, so
    it is invariant but localises nothing), or with ``aligned_context=True`` (beyond the paper)
    psi_inv of :func:`aligned_invariant`: token i averages the u views of the SAME patch.  The
    fusion has no positions of its own, so its output rows then permute with the grid,
    ``z_ctx(g.x)[:N] = tau(g) z_ctx(x)[:N]``, and every row has attended to the instruction:
    a language-grounded invariant token field that localises (what :class:`models.policy.Policy`'s
    ``grounding="fused"`` reads).  The actor reads the invariant context as a set, so either
    choice keeps its equivariance.
    """

    def __init__(self, backbone, u: int, fields: int, inv_dim: int | None = None, aligned_context: bool = False):
        super().__init__()
        self.u, self.fields, self.D, self.n = u, fields, backbone.vit_dim, backbone.grid
        self.aligned_context = bool(aligned_context)
        self.inv_dim = inv_dim or backbone.dim
        self.psi_inv = ResidualMLP(self.D, backbone.dim)
        self.psi_eq = EquivariantLinear(Rep.regular(u, self.D), Rep.regular(u, fields))
        self.adapter = EquivariantAdapter(fields, u, backbone.dim, self.inv_dim)

    def forward(self, backbone, z_eq, z_inv, wrist, lang_ids, lang_mask):
        vis = aligned_invariant(z_eq, self.u) if self.aligned_context else z_inv
        z_ctx = backbone.fuse(self.psi_inv(vis), wrist, lang_ids, lang_mask)
        B, M, _ = z_ctx.shape
        nv = z_inv.shape[1] + wrist.shape[1]
        dev = z_ctx.device
        lang = torch.zeros(B, M, dtype=torch.bool, device=dev)
        lang[:, nv:] = True
        valid = torch.cat([torch.ones(B, nv, dtype=torch.bool, device=dev), lang_mask.bool()], 1)
        eq, inv = self.adapter(self.psi_eq(z_eq), z_ctx, lang, valid)
        return eq, inv, valid, z_ctx


class SpatialKeypoints(nn.Module):
    """Spatial-softmax keypoints (Levine et al. 2016; robomimic / Diffusion Policy's visual readout).

    ``(B, N, D)`` patch tokens of an n x n grid -> ``(B, 2K)``: for every keypoint channel c,
    ``w_c = softmax_i(l_c(LN(z_i)))`` over the N tokens and ``p_c = sum_i w_ci pos_i`` with
    ``pos_i`` = :func:`unit_patch_centers` (x right, y up, image half-width = 1).  Layout
    ``[x_1, y_1, x_2, y_2, ...]``: K blocks of the rho_1 representation ``"K x R1"`` -- a
    rotation of the token grid rotates every keypoint (exactly when the logits rotate with
    the grid).  Attention over context tokens must *learn* to locate an object; this readout
    hands the actor positions directly, a linear function away from "object minus gripper".
    """

    def __init__(self, dim: int, keypoints: int, n: int, layout: str = "square"):
        super().__init__()
        self.keypoints, self.n = keypoints, n
        self.norm = nn.LayerNorm(dim)
        self.logits = nn.Linear(dim, keypoints)
        self.register_buffer("pos", unit_patch_centers(n, layout=layout), persistent=False)

    def weights(self, z):
        """``(B, N, K)``: the softmax over the N tokens ``z`` ``(B, N, D)`` of every keypoint channel."""
        if z.ndim != 3 or z.shape[1] != self.n * self.n:
            raise ValueError(f"SpatialKeypoints expects tokens (B, {self.n * self.n}, D), got {tuple(z.shape)}")
        return self.logits(self.norm(z)).softmax(dim=1)

    def points(self, w):
        """``(B, 2K)`` keypoints ``p_c = sum_i w_ci pos_i`` of the weights ``w`` ``(B, N, K)``."""
        return torch.einsum("bnk,nc->bkc", w, self.pos).flatten(1)

    def forward(self, z):
        return self.points(self.weights(z))  # (B, 2K)


class RegularSpatialKeypoints(nn.Module):
    """Equivariant spatial-softmax keypoints of regular tokens: ``(B, N, C*u)`` -> ``(B, 2K*u)``.

    Logits ``l = RegularLinear(C -> K)(RegularLayerNorm(z))`` are K regular fields per token;
    for every field c and group slot k a softmax over the tokens gives a keypoint
    ``p_ck = sum_i softmax_i(l_ick) pos_i`` (pos as in :class:`SpatialKeypoints`).  Under
    ``A(g) = tau(g) (x) rho_reg(g)`` (slot shift ``k -> k + g``, tokens permuted by tau(g)):
    ``p'_ck = R(g theta) p_{c,k-g}`` with theta = 2 pi / u (tau(g) moves token centres by
    R(g theta), exactly for u | 4 and up to the grid defect otherwise).  Rotating every slot
    back, ``q_ck = R(-k theta) p_ck``, gives ``q'_ck = R(-(k) theta) R(g theta) p_{c,k-g} =
    q_{c,k-g}``: each coordinate of q is a regular field.  Output layout ``(K, 2, u)``
    flattened (keypoint, coordinate, group slot): 2K regular fields.
    """

    def __init__(self, fields: int, keypoints: int, u: int, n: int, layout: str = "square"):
        super().__init__()
        self.fields, self.keypoints, self.u, self.n = fields, keypoints, u, n
        self.norm = RegularLayerNorm(fields, u)
        self.logits = RegularLinear(fields, keypoints, u)
        self.register_buffer("pos", unit_patch_centers(n, layout=layout), persistent=False)
        th = -2 * torch.pi * torch.arange(u, dtype=torch.float64) / u
        rot = torch.stack([torch.stack([th.cos(), -th.sin()], -1), torch.stack([th.sin(), th.cos()], -1)], -2)
        self.register_buffer("rot", rot.float(), persistent=False)  # (u, 2, 2): R(-k theta)

    def forward(self, z):
        if z.ndim != 3 or z.shape[1] != self.n * self.n or z.shape[-1] != self.fields * self.u:
            raise ValueError(f"RegularSpatialKeypoints expects regular tokens (B, {self.n * self.n}, "
                             f"{self.fields}x{self.u}), got {tuple(z.shape)}")
        l = self.logits(self.norm(z)).unflatten(-1, (self.keypoints, self.u))  # (B, N, K, u)
        p = torch.einsum("bnku,nc->bkuc", l.softmax(dim=1), self.pos)  # (B, K, u, 2)
        q = torch.einsum("udc,bkuc->bkdu", self.rot, p)  # (B, K, 2, u)
        return q.flatten(1)


class GroundedTokenGate(nn.Module):
    """Per-token, language-conditioned gate on the equivariant tokens (beyond the paper).

    ``forward(eq (B, N, C*u) regular, grounded (B, N, Dc) invariant) -> (B, N, C*u)``:
    ``eq_i * (2 sigmoid(W grounded_i + b) (x) 1_G)``, one scalar per token and field, tiled over
    the u group slots (field-major layout, as the adapter's alpha).  ``grounded`` is the frozen
    fusion's output for the frame-averaged visual tokens (:class:`EquiPerceptor`'s ``z_ctx[:,
    :N]``): every row has attended to the instruction, so the gate can open on the tokens of the
    object the instruction names and close elsewhere -- token by token, where the paper's
    adapter has only global language summaries.

    Equivariance: under ``A(g) = tau(g) (x) rho_reg(g)`` the invariant rows permute,
    ``grounded' = tau(g) grounded`` (the fusion has no positions of its own, so it commutes with a
    permutation of the visual tokens), so the gate of token tau(g)(i) is the gate of token i, a
    scalar per field; a scalar times a regular field commutes with rho_reg(g).  Exact wherever
    tau is (C_4; every quarter turn with ``reassignment="consistent"`` or ``"bilinear"``).  W and b start at zero:
    the gate starts as the identity (2 sigmoid(0) = 1).
    """

    def __init__(self, ctx_dim: int, fields: int, u: int):
        super().__init__()
        self.fields, self.u = fields, u
        self.W = nn.Linear(ctx_dim, fields)
        nn.init.zeros_(self.W.weight)
        nn.init.zeros_(self.W.bias)

    def forward(self, eq, grounded):
        if eq.shape[:-1] != grounded.shape[:-1] or eq.shape[-1] != self.fields * self.u:
            raise ValueError(f"GroundedTokenGate expects eq (B, N, {self.fields}x{self.u}) and grounded (B, N, Dc) "
                             f"with the same (B, N), got {tuple(eq.shape)} and {tuple(grounded.shape)}")
        gate = 2 * torch.sigmoid(self.W(grounded))  # (B, N, C)
        return (eq.unflatten(-1, (self.fields, self.u)) * gate[..., None]).flatten(-2)  # gate (x) 1_G, broadcast
