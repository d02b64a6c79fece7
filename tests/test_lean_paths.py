"""The lean per-call paths of the small regular layers (issue 19, target 3):

* ``cyclic.linear._repeat_fields`` (one ``index_select`` instead of ``repeat_interleave``)
  against ``repeat_interleave``: values and gradients, gradcheck in float64;
* ``RegularLinear``'s dense path in training (``_circulant_dense``: ``circulant_expand``
  of the weight + ``_repeat_fields`` of the bias) against a loop-written reference of the
  construction it replaces (block-circulant matrix, bias repeated per field): outputs and
  gradients, gradcheck in float64, odd and even u;
* ``RegularLayerNorm`` in training (index_select-expanded affine) against the
  per-field definition, and bit-for-bit against its eval/no-grad (memoised) output;
* the memo check (``_memo_valid``): a changed dtype, a replaced ``.data``, an optimizer
  step, ``load_state_dict``, train/eval switching and a changed ``path`` all give the
  output of a freshly built module; an unchanged module reuses the memo (no rebuild).
No timing asserts (bench/bench_layers.py and bench/bench_layers_vs_old.py measure speed).
"""
import pytest
import torch
import torch.nn.functional as F

from cyclic import RegularLayerNorm, RegularLinear, RegularMLP
from cyclic.linear import _repeat_fields

ORDERS = [1, 2, 3, 4, 5, 8]


def reference_weight(w):
    """W[(o, j), (i, k)] = w[o, i, (j - k) mod u], written out with loops (differentiable)."""
    co, ci, u = w.shape
    rows = []
    for o in range(co):
        for j in range(u):
            rows.append(torch.cat([torch.stack([w[o, i, (j - k) % u] for k in range(u)]) for i in range(ci)]))
    return torch.stack(rows)


def reference_linear(x, w, b):
    """The construction the lean path replaces: block-circulant W and the bias repeated u times."""
    u = w.shape[2]
    return F.linear(x, reference_weight(w), None if b is None else b.repeat_interleave(u))


def reference_layernorm(x, w, b, u, eps):
    """LayerNorm over all fields*u entries of a token, affine per field shared over u."""
    C = x.shape[-1] // u
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    y = ((x - mu) / torch.sqrt(var + eps)).unflatten(-1, (C, u))
    return (y * w[:, None] + b[:, None]).flatten(-2)


@pytest.mark.parametrize("u", ORDERS)
def test_repeat_fields_matches_repeat_interleave(u):
    v = torch.randn(5, dtype=torch.float64, requires_grad=True)
    assert torch.equal(_repeat_fields(v, u), v.repeat_interleave(u))
    g = torch.randn(5 * u, dtype=torch.float64)
    (g1,) = torch.autograd.grad(_repeat_fields(v, u), v, g)
    (g2,) = torch.autograd.grad(v.repeat_interleave(u), v, g)
    torch.testing.assert_close(g1, g2)
    assert torch.autograd.gradcheck(lambda t: _repeat_fields(t, u), (v,))
    with torch.inference_mode():  # the cached index table stays usable for autograd afterwards
        _repeat_fields(torch.randn(5), u)
    _repeat_fields(v, u).sum().backward()


@pytest.mark.parametrize("u", ORDERS)
@pytest.mark.parametrize("bias", [True, False])
def test_training_path_matches_reference_construction(u, bias):
    torch.manual_seed(u)
    lin = RegularLinear(3, 2, u, bias=bias, path="dense").double()
    with torch.no_grad():
        for p in lin.parameters():
            p.normal_()
    x = torch.randn(4, 7, 3 * u, dtype=torch.float64, requires_grad=True)
    y = lin(x)
    w = lin.weight.detach().clone().requires_grad_(True)
    b = lin.bias.detach().clone().requires_grad_(True) if bias else None
    xr = x.detach().clone().requires_grad_(True)
    y_ref = reference_linear(xr, w, b)
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(y)
    y.backward(g)
    y_ref.backward(g)
    torch.testing.assert_close(lin.weight.grad, w.grad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(x.grad, xr.grad, rtol=1e-12, atol=1e-12)
    if bias:
        torch.testing.assert_close(lin.bias.grad, b.grad, rtol=1e-12, atol=1e-12)
    names = [n for n, _ in lin.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_(True) for p in lin.parameters())
    assert torch.autograd.gradcheck(
        lambda t, *ps: torch.func.functional_call(lin, dict(zip(names, ps)), (t,)), (x.detach()[:2, :2].clone()
                                                                                    .requires_grad_(True), *params))


@pytest.mark.parametrize("u", ORDERS)
def test_training_and_inference_agree_bit_for_bit(u):
    torch.manual_seed(0)
    lin = RegularLinear(3, 4, u, path="dense")
    ln = RegularLayerNorm(4, u)
    with torch.no_grad():
        for p in (*lin.parameters(), *ln.parameters()):
            p.normal_()
    x = torch.randn(6, 3 * u)
    y_train = ln(lin(x))  # grad enabled, parameters need grad: the training path
    lin.eval(), ln.eval()
    with torch.no_grad():
        y_eval = ln(lin(x))  # the memo
        y_eval2 = ln(lin(x))  # the memo, reused
    assert torch.equal(y_train.detach(), y_eval) and torch.equal(y_eval, y_eval2)


@pytest.mark.parametrize("u", ORDERS)
def test_layernorm_training_path_matches_definition(u):
    torch.manual_seed(u)
    ln = RegularLayerNorm(3, u, eps=1e-5).double()
    with torch.no_grad():
        ln.weight.normal_()
        ln.bias.normal_()
    x = torch.randn(5, 3 * u, dtype=torch.float64, requires_grad=True)
    y = ln(x)
    w = ln.weight.detach().clone().requires_grad_(True)
    b = ln.bias.detach().clone().requires_grad_(True)
    xr = x.detach().clone().requires_grad_(True)
    y_ref = reference_layernorm(xr, w, b, u, 1e-5)
    torch.testing.assert_close(y, y_ref, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(y)
    y.backward(g)
    y_ref.backward(g)
    for got, ref in ((x.grad, xr.grad), (ln.weight.grad, w.grad), (ln.bias.grad, b.grad)):
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)
    names = [n for n, _ in ln.named_parameters()]
    params = tuple(p.detach().clone().requires_grad_(True) for p in ln.parameters())
    assert torch.autograd.gradcheck(lambda t, *ps: torch.func.functional_call(ln, dict(zip(names, ps)), (t,)),
                                    (x.detach()[:2].clone().requires_grad_(True), *params))


def _fresh(m):
    """The same module rebuilt from its state (no memo)."""
    import copy
    new = copy.deepcopy(m)
    for sub in new.modules():
        sub.__dict__.pop("_cache", None)
    return new


def test_memo_reused_while_unchanged():
    lin = RegularLinear(4, 4, 8, path="dense").eval()
    x = torch.randn(3, 32)
    with torch.no_grad():
        lin(x)
        W1 = lin.__dict__["_cache"]["dense"][1][0]
        lin(x)
        W2 = lin.__dict__["_cache"]["dense"][1][0]
    assert W1 is W2  # no rebuild


def test_memo_invalidation_cases():
    torch.manual_seed(0)
    u = 5
    lin = RegularLinear(3, 2, u, path="dense")
    x = torch.randn(4, 3 * u)
    opt = torch.optim.SGD(lin.parameters(), lr=0.1)

    def check(m, xi):
        with torch.no_grad():
            y = m(xi)
            assert torch.equal(y, _fresh(m)(xi))
        return y

    lin.eval()
    y0 = check(lin, x)
    lin.train()  # a training step: grad path, then the memo must not serve the old weights
    lin(x).square().sum().backward()
    opt.step()
    lin.eval()
    y1 = check(lin, x)
    assert not torch.equal(y0, y1)
    other = RegularLinear(3, 2, u, path="dense")
    lin.load_state_dict(other.state_dict())  # load_state_dict into a live eval module
    y2 = check(lin, x)
    assert torch.equal(y2, other.eval()(x).detach())
    lin.weight.data = torch.randn(2, 3, u)  # replaced .data: same Parameter object, new tensor
    check(lin, x)
    lin.double()  # dtype change: equal values in float64 must not reuse the float32 memo
    with torch.no_grad():
        y = lin(x.double())
    assert y.dtype == torch.float64
    lin.float()
    lin.path = "fourier"  # a changed path is followed (the dense-only flag is re-derived)
    with torch.no_grad():
        yf = lin(x)
    lin.path = "dense"
    with torch.no_grad():
        yd = lin(x)
    torch.testing.assert_close(yf, yd, rtol=1e-5, atol=1e-5)
    assert set(lin.__dict__["_cache"]) == {"dense", "fourier"}  # both paths ran


def test_frozen_and_mlp_paths():
    """Parameters that do not need grad (frozen) use the memo with grad enabled; the MLP
    built on the lean layers matches its own eval output."""
    mlp = RegularMLP(2, 4, 2, 4)
    x = torch.randn(3, 8, requires_grad=True)
    y_train = mlp(x)
    mlp.requires_grad_(False)
    y_frozen = mlp(x)
    assert y_frozen.requires_grad and "_cache" in mlp.fc1.__dict__ and mlp.fc1.__dict__["_cache"]
    assert torch.equal(y_train.detach(), y_frozen.detach())
    y_frozen.sum().backward()
    assert x.grad is not None
