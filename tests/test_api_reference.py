"""tools.api_reference: the committed docs/api.md is what the docstrings generate, and every
public name and member of ``cyclic`` has a docstring."""
import inspect
import re

import cyclic
from scripts import ROOT, load_script

A = load_script("tools/api_reference.py")


def test_committed_reference_is_up_to_date(tmp_path):
    out = tmp_path / "api.md"
    assert A.main(["--out", str(out)]) == 0
    committed = (ROOT / "docs" / "api.md").read_text()
    assert out.read_text() == committed, "docs/api.md is stale: run python3 -m tools.api_reference"
    assert A.main(["--check"]) == 0


def test_output_is_deterministic_and_lists_every_public_name():
    text = A.render()
    assert text == A.render()
    assert not re.search(r"0x[0-9a-f]{6,}", text), "a memory address leaked into the reference"
    for name in cyclic.__all__:
        assert f"#### `cyclic.{name}` (" in text, name
    # names in __all__ order inside each module section; every submodule-only name in its module's __all__
    for section, modname, names in A.public_names():
        if section == "top":
            assert names == sorted(names, key=cyclic.__all__.index), modname
        else:
            module_all = list(__import__(modname, fromlist=["__all__"]).__all__)
            assert names == sorted(names, key=module_all.index) and not set(names) & set(cyclic.__all__), modname


def test_every_public_name_and_member_has_a_docstring():
    entries = list(A.entries())
    assert len(entries) > len(cyclic.__all__)
    missing = [qual for qual, _, doc in entries if not doc.strip()]
    assert not missing, f"public names without a docstring: {missing}"


def test_signatures_summaries_layouts_and_contracts_are_extracted():
    text = A.render()
    # a class: signature with its defaults, first docstring paragraph, layout and contract lines
    i = text.index("#### `cyclic.LiftingConv2d` (class)")
    entry = text[i:text.index("#### ", i + 5)]
    assert "LiftingConv2d(in_channels: int, out_fields: int, u: int, kernel_size: int = 3" in entry
    assert "Lifting convolution" in entry
    assert "- **Layout:** ``(..., C, H, W)`` -> ``(..., out_fields * u, H', W')``" in entry
    assert "- **Contract:** ``f(rotate_image(x, g)) = rotate_fields(f(x), g, out_rep)``" in entry
    assert "- `kernel() -> torch.Tensor`: The stacked" in entry
    # a function default is printed by name, not as <function ...>
    assert "NormNonlinearity(rep: Rep, fn=F.relu" in text
    # a constant is documented by its #: comment
    assert "`DEFAULT_SCHEME = 'consistent'`" in text and "the scheme every function here uses" in text


def test_summary_helpers_on_a_docstring():
    doc = inspect.cleandoc('''A map: ``(..., n)`` -> ``(..., m)`` with

        y = W x

    for all x.

    Contract: ``f(rho_in(g) x) = rho_out(g) f(x)``; exact.  Input ``(..., n)``, any leading dims.

    >>> 1 + 1
    2
    ''')
    assert A.summary(doc) == "A map: ``(..., n)`` -> ``(..., m)`` with ``y = W x`` for all x."
    layout, contract = A.layout_and_contract(doc)
    assert layout == "Input ``(..., n)``, any leading dims."
    assert contract == "``f(rho_in(g) x) = rho_out(g) f(x)``; exact."
