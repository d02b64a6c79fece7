"""Whole-model export (issue 18 item 3, issue 22 item 3): ``cyclic.export`` and the policy's
deployed program (``models.export``).

For every cyclic module (random representations, group orders odd and even): the exported copy
matches the eager module (max abs difference printed; bit for bit where the module runs on the
dense path), contains no cyclic module, and runs under ``torch.export.export`` and
``torch.jit.script`` with the same outputs.  For the EquiVLA policy: the frozen copy matches,
the exported inference program matches eager and survives ``torch.export.save`` / ``load``.
"""
import random

import pytest
import torch
import torch.nn.functional as F

import cyclic
from cyclic import (EquivariantBatchNorm, EquivariantBilinear, EquivariantLayerNorm, EquivariantLinear,
                    FourierNonlinearity, GatedNonlinearity, GroupConv2d, GroupPool, GroupPooling, GroupPooling2d,
                    InvariantQKAttention, LiftingConv2d, NormNonlinearity, PointwiseNonlinearity, RegularAdaLayerNorm,
                    RegularLayerNorm, RegularLinear, RegularMLP, RegularMultiheadAttention, Rep, TensorProduct,
                    is_cyclic_module, restrict_module)

ORDERS = [3, 4, 6]  # odd and even (6: sign irrep and a non-quarter-turn conv)


def _rep(u: int, rng: random.Random, regular: bool = True) -> Rep:
    """A random mixed representation of C_u: trivial, irreps (incl. the sign irrep for even u),
    rotation blocks and (optionally) regular fields."""
    tokens = ["0", "1", "R1", "R2"] + ([str(u // 2)] if u % 2 == 0 else []) + (["reg"] if regular else [])
    terms = rng.sample(tokens, k=min(len(tokens), 4))
    return Rep(" + ".join(f"{rng.randint(1, 2)}x{t}" for t in terms), u)


def _randomize(m, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # un-zeroes the zero-initialised adaLN projections, biases, ...
        for p in m.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return m


def _cases(u: int):
    """(name, module, inputs) for every cyclic module at group order u."""
    rng = random.Random(u)
    g = torch.Generator().manual_seed(u)
    rn = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    r1, r2 = _rep(u, rng), _rep(u, rng)
    out = []

    def add(name, m, *inputs):
        out.append((name, _randomize(m, seed=len(out)).eval(), inputs))

    add("EquivariantLinear", EquivariantLinear(r1, r2), rn(5, r1.dim))
    add("RegularLinear", RegularLinear(2, 3, u), rn(2, 5, 2 * u))
    add("RegularLinear-fourier", RegularLinear(2, 3, u, path="fourier"), rn(5, 2 * u))
    add("RegularLayerNorm", RegularLayerNorm(3, u), rn(4, 3 * u))
    add("RegularLayerNorm-noaffine", RegularLayerNorm(3, u, affine=False), rn(4, 3 * u))
    add("RegularAdaLayerNorm-seq", RegularAdaLayerNorm(3, u, 5), rn(2, 4, 3 * u), rn(2, 5))
    add("RegularAdaLayerNorm-token", RegularAdaLayerNorm(3, u, 5), rn(2, 4, 3 * u), rn(2, 4, 5))
    add("PointwiseNonlinearity", PointwiseNonlinearity(F.silu), rn(4, 2 * u))
    add("RegularMLP", RegularMLP(2, 4, 2, u), rn(3, 2 * u))
    add("RegularMultiheadAttention-self", RegularMultiheadAttention(4, 2, u), rn(2, 5, 4 * u))
    add("RegularMultiheadAttention-cross", RegularMultiheadAttention(4, 2, u, kv_fields=3), rn(2, 5, 4 * u),
        rn(2, 6, 3 * u), torch.rand(2, 1, 5, 6, generator=g) > 0.3)
    add("InvariantQKAttention", InvariantQKAttention(4, 2, u, ctx_dim=6), rn(2, 5, 4 * u), rn(2, 3, 6))
    add("GroupPool-mean", GroupPool(u, "mean"), rn(3, 2 * u))
    add("GroupPool-max", GroupPool(u, "max"), rn(3, 2 * u))
    add("NormNonlinearity", NormNonlinearity(r1, trivial="norm"), rn(4, r1.dim))
    add("NormNonlinearity-pointwise", NormNonlinearity(r2, fn=F.gelu), rn(4, r2.dim))
    gn = GatedNonlinearity(r1)
    add("GatedNonlinearity", gn, rn(4, gn.in_rep.dim))
    fr = Rep(" + ".join(f"2x{w}" for w in range(u // 2 + 1)), u)
    add("FourierNonlinearity", FourierNonlinearity(fr, N=2 * u), rn(4, fr.dim))
    add("EquivariantLayerNorm", EquivariantLayerNorm(r1), rn(4, r1.dim))
    bn = EquivariantBatchNorm(r2)
    bn.train()
    for _ in range(3):  # non-trivial running statistics
        bn(rn(16, r2.dim) * 2 + 0.5)
    add("EquivariantBatchNorm", bn, rn(4, r2.dim))
    add("GroupPooling", GroupPooling(r1, "max"), rn(4, r1.dim))
    d = 1 if u == 3 else 2
    add("RestrictedModule", restrict_module(EquivariantLinear(r1, r2), d), rn(3, r1.dim))
    rx, ry = _rep(u, rng, regular=False), _rep(u, rng)
    add("TensorProduct", TensorProduct(rx, ry), rn(3, rx.dim), rn(3, ry.dim))
    add("EquivariantBilinear", EquivariantBilinear(rx, ry, r2, bias=True), rn(3, rx.dim), rn(3, ry.dim))
    add("LiftingConv2d", LiftingConv2d(3, 2, u), rn(2, 3, 9, 9))
    add("GroupConv2d", GroupConv2d(2, 2, u), rn(2, 2 * u, 9, 9))
    add("GroupConv2d-lead", GroupConv2d(1, 1, u, kernel_size=5, padding=1), rn(2, 3, u, 7, 7))
    add("GroupPooling2d", GroupPooling2d(2, u, "max"), rn(2, 2 * u, 5, 5))
    return out


def _max_diff(a, b) -> float:
    return float((a - b).abs().max()) if a.numel() else 0.0


def _report(what, diff):
    print(f"export max|diff| {what}: {diff:.3g}")  # the measured table (pytest -s)


@pytest.mark.parametrize("u", ORDERS)
def test_export_every_cyclic_module(u):
    """Exported copy == eager module (bit for bit on the dense path, round-off on the Fourier path),
    no cyclic module left, torch.jit.script gives the same outputs."""
    for name, m, inputs in _cases(u):
        plain = cyclic.export(m)
        assert not any(is_cyclic_module(x) for x in plain.modules()), name
        # nothing of the source class hierarchy is left (only torch.nn and cyclic.export's plain classes)
        assert all(type(x).__module__.startswith("torch.") or type(x).__module__ == "cyclic.export"
                   for x in plain.modules()), (name, [type(x) for x in plain.modules()])
        with torch.no_grad():
            ref, got = m(*inputs), plain(*inputs)
        diff = _max_diff(ref, got)
        _report(f"u={u} {name}", diff)
        assert ref.shape == got.shape, name
        if "fourier" in name:
            assert diff < 1e-5, (name, diff)
        else:
            assert diff == 0.0, (name, diff)
        scripted = torch.jit.script(plain)
        with torch.no_grad():
            assert _max_diff(scripted(*inputs), ref) < 1e-5, name


@pytest.mark.parametrize("u", ORDERS)
def test_torch_export_every_cyclic_module(u):
    """torch.export.export of each exported module succeeds and its program matches eager."""
    for name, m, inputs in _cases(u):
        plain = cyclic.export(m)
        ep = torch.export.export(plain, inputs)
        with torch.no_grad():
            diff = _max_diff(ep.module()(*inputs), m(*inputs))
        assert diff < 1e-5, (name, diff)


def test_export_does_not_touch_source_and_keeps_modes():
    m = _randomize(RegularMultiheadAttention(4, 2, 4, dropout=0.1)).train()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    plain = cyclic.export(m)
    from cyclic.export import PlainMultiheadAttention
    assert plain.training and isinstance(plain, PlainMultiheadAttention)
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())
    assert all(p.requires_grad for p in plain.parameters())


def test_export_bad_input_and_unscriptable_function():
    with pytest.raises(ValueError, match="torch.nn.Module"):
        cyclic.export("not a module")
    plain = cyclic.export(PointwiseNonlinearity(lambda t: t * torch.sigmoid(t)))
    x = torch.randn(3, 8)
    torch.testing.assert_close(plain(x), x * torch.sigmoid(x))
    with pytest.raises(RuntimeError, match="torch.jit.script cannot compile"):
        torch.jit.script(plain)
    torch.export.export(plain, (x,))  # torch.export traces through the Python callable
    bn = cyclic.export(EquivariantBatchNorm(Rep("2x0 + 1xreg", 4))).train()
    with pytest.raises(RuntimeError, match="running statistics"):
        bn(torch.randn(3, 6))
    with pytest.raises(ValueError, match=r"expected input of shape \(\.\.\., 6\)"):
        bn.eval()(torch.randn(3, 5))


# ------------------------------------------------------------------------------------ the policy
BK = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def _policy(u=4, variant="equivla"):
    from models.policy import build_policy
    torch.manual_seed(0)
    p = build_policy(variant, u, control="absolute", fields=4, depth=1, heads=2, horizon=4, n_action_steps=4,
                     keypoints=2, backbone_kwargs=BK)
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # un-zero the zero-initialised gates / adaLN / psi_inv
        for mod in (p.actor, getattr(p, "perceptor", None), getattr(p, "token_gate", None),
                    getattr(p, "ground_keypoints", None), getattr(p, "psi", None)):
            for prm in (mod.parameters() if mod is not None else ()):
                prm.add_(torch.randn(prm.shape, generator=g) * 0.1)
    return p.eval()


def _obs(p, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    texts = ["put the red block on the blue pad", "stack the green block on the cyan block"][:B]
    return dict(top=torch.randint(0, 256, (B, 32, 32, 3), dtype=torch.uint8, generator=g),
                wrist=torch.randint(0, 256, (B, 32, 32, 3), dtype=torch.uint8, generator=g),
                state=torch.randn(B, 6, generator=g) * 0.3, instruction=texts,
                noise=torch.randn(B, p.config.horizon, p.action_dim, generator=g))


@pytest.mark.parametrize("variant,u", [("equivla", 4), ("equivla", 8), ("equiactor", 4), ("baseline", 4)])
def test_policy_frozen_copy_matches_eager(variant, u):
    """cyclic.export of the whole policy (EquiVLA grounded, C_4 and C_8; the other variants): no
    cyclic module left, the same action chunk."""
    p = _policy(u, variant)
    plain = cyclic.export(p)
    assert not any(is_cyclic_module(x) for x in plain.modules())
    o = _obs(p)
    noise = o.pop("noise")
    ref, got = p.predict_action_chunk(o, noise=noise), plain.predict_action_chunk(o, noise=noise)
    _report(f"policy {variant} C_{u} frozen copy", _max_diff(ref, got))
    assert _max_diff(ref, got) < 1e-5


def test_command_bad_arguments(tmp_path, capsys):
    from scripts import load_script
    main = load_script("tools/export_policy.py").main
    for argv in (["--run", str(tmp_path)], ["--run", str(tmp_path), "--out", "a.pt2", "--check", "b.pt2"],
                 ["--run", str(tmp_path / "missing"), "--out", str(tmp_path / "a.pt2")]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
    assert "not a training run directory" in capsys.readouterr().err


def test_encoded_instruction_is_the_text_path():
    """predict_action_chunk with the instruction already encoded (ids, mask) == with the text."""
    p = _policy()
    o = _obs(p)
    noise = o.pop("noise")
    enc = dict(o, instruction=p.backbone.encode_text(o["instruction"]))
    assert torch.equal(p.predict_action_chunk(o, noise=noise), p.predict_action_chunk(enc, noise=noise))
    with pytest.raises(ValueError, match="encoded instruction"):
        p.predict_action_chunk(dict(o, instruction=(enc["instruction"][0][:1], enc["instruction"][1][:1])),
                               noise=noise)


def test_policy_exported_program_matches_and_survives_save_load(tmp_path):
    """torch.export of the grounded EquiVLA policy's inference (C_8: the 45-degree grid_sample path
    too) matches eager, and the .pt2 file reloads (through the pickle check) to the same outputs."""
    from models.export import export_policy, load_program, run_program
    p = _policy(8)
    o = _obs(p)
    ep = export_policy(p, batch=2)
    eager = p.predict_action_chunk({k: v for k, v in o.items() if k != "noise"}, noise=o["noise"])
    got = run_program(ep, p, o)
    assert _max_diff(eager, got) < 1e-5
    from models.export import check_archive, program_inputs, program_meta, save_program
    path = save_program(ep, tmp_path / "policy.pt2", {"flow_steps": p.config.flow_steps})
    assert program_meta(path) == {"flow_steps": p.config.flow_steps}
    again = run_program(load_program(path), p, o)
    assert torch.equal(again, got)
    # the program is self-contained: it loads and runs with cyclic and models unimportable
    import subprocess
    import sys
    from safetensors.torch import load_file, save_file  # tensors in and out, nothing unpickled
    inputs = program_inputs(p, o)
    save_file({f"x{i}": t.contiguous() for i, t in enumerate(inputs)}, str(tmp_path / "inputs.safetensors"))
    code = ("import sys; sys.modules['cyclic'] = sys.modules['models'] = None; import torch; "
            "from safetensors.torch import load_file, save_file; "
            f"ep = torch.export.load({str(path)!r}); d = load_file({str(tmp_path / 'inputs.safetensors')!r}); "
            f"x = [d[f'x{{i}}'] for i in range({len(inputs)})]; "
            f"save_file({{'y': ep.module()(*x).detach().contiguous()}}, {str(tmp_path / 'out.safetensors')!r})")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    # another process may split reductions over another number of threads: equal to round-off
    torch.testing.assert_close(load_file(str(tmp_path / "out.safetensors"))["y"], got, rtol=0, atol=1e-5)
    bad = tmp_path / "bad.pt2"  # an archive with an unrestricted pickle is refused before torch.export.load
    import zipfile
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(bad, "w") as zout:
        for n in zin.namelist():
            data = zin.read(n)
            if n.endswith("sample_inputs/model.pt"):
                import pickle
                data = pickle.dumps(zipfile.ZipFile)  # a global the restricted unpickler refuses
            zout.writestr(n, data)
    with pytest.raises(ValueError, match="weights_only"):
        check_archive(bad)
    with pytest.raises(ValueError, match="not a torch.export"):
        check_archive(tmp_path / "policy.pt2.missing")
    _report("policy torch.export program", _max_diff(eager, got))
