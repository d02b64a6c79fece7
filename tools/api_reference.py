"""The API reference of :mod:`cyclic`, generated from its docstrings, as a markdown file.

    python3 -m tools.api_reference [--out docs/api.md] [--check]

Lists every name of ``cyclic.__all__``, grouped by the submodule that defines it (submodules in
the order their first name appears in ``__all__``, names in ``__all__`` order), then the public
names that only a submodule exports (its own ``__all__``, submodules sorted by name).  Each entry
gives the signature, the first paragraph of the docstring, and the tensor layout and the
equivariance contract where the docstring states them outside that paragraph (layout: the first
sentence with a shape mapping ``(...) -> (...)`` or starting "Input" / ``forward(...)``, else one
naming a ``shape ``(...)``` that is not a weight's; contract: the first sentence starting
"Contract:", stating ``f(rho(g) x) = ...`` or naming the contract).  A class also lists its public
methods and properties (its own and those inherited from a ``cyclic`` base class) with their
signatures and the first sentence of their docstrings; ``extra_repr``, the printing hook of
``nn.Module``, is left out.  A constant is documented by the ``#:`` comment above its assignment;
a second name for an object already listed (an alias) points to the first.

The output depends only on the code (no dates, no memory addresses).
``tests/test_api_reference.py`` regenerates it and compares it with the committed ``docs/api.md``
(run this command after changing a public docstring or signature), and checks that every listed
name and member has a docstring.  ``--check`` does the comparison (exit status 1 when the file is
stale) without writing.  Sphinx roles (``:class:`X```) are printed as code spans.
"""
from __future__ import annotations

import argparse
import ast
import importlib
import inspect
import re
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "docs" / "api.md"
SKIP_MEMBERS = {"extra_repr"}

_ROLE = re.compile(r":(?:class|func|meth|mod|data|attr|obj):`~?([^`]+)`")
_SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z(`*])")
_SHAPE_MAP = re.compile(r"``\(.*?\)``[^.]*?->|->\s*``\(|\bshape\s+``\(")
_CONTRACT = re.compile(r"^Contract:|f\(rho|``f\(g \. x\)|``B\(rho|\b[Cc]ontract\b")


# ------------------------------------------------------------------------------- docstrings
def clean(text: str) -> str:
    """Sphinx roles to code spans, whitespace collapsed."""
    return " ".join(_ROLE.sub(r"``\1``", text).split())


def blocks(doc: str) -> list[tuple[str, str]]:
    """The docstring as ("prose", text) paragraphs and ("display", text) indented blocks
    (formulas); doctest blocks are dropped."""
    out = []
    for block in re.split(r"\n\s*\n", inspect.cleandoc(doc or "")):
        lines = [ln for ln in block.splitlines() if not ln.lstrip().startswith(">>>")]
        if not lines or block.lstrip().startswith(">>>"):
            continue
        prose = [ln for ln in lines if not ln.startswith("    ")]
        if prose:
            out.append(("prose", clean(" ".join(prose))))
        else:
            out.append(("display", "; ".join(ln.strip() for ln in lines if ln.strip())))
    return out


def paragraphs(doc: str) -> list[str]:
    """The prose paragraphs of a docstring: no doctest, no indented display block."""
    return [t for k, t in blocks(doc) if k == "prose"]


def sentences(paragraph: str) -> list[str]:
    """Split at a full stop followed by a capital, a bracket or a code span ("i.e. the" stays)."""
    return [s for s in _SENTENCE_END.split(paragraph) if s]


def summary(doc: str) -> str:
    """The first paragraph of a docstring (empty string when there is none); a paragraph that
    runs on into a displayed formula ("... a matrix Q with") takes the formula as a code span
    and the paragraph after it."""
    b = blocks(doc)
    if not b or b[0][0] != "prose":
        return ""
    text = b[0][1]
    if not text.endswith((".", ")", "``")) and len(b) > 1 and b[1][0] == "display":
        text += f" ``{b[1][1]}``"
        if len(b) > 2 and b[2][0] == "prose":
            text += " " + b[2][1]
    return text


def first_sentence(doc: str) -> str:
    """The first sentence of :func:`summary`."""
    s = sentences(summary(doc))
    return s[0] if s else ""


def layout_and_contract(doc: str) -> tuple[str, str]:
    """The sentence stating the tensor layout and the first stating the contract, each only
    when not already part of the summary paragraph (rules in the module docstring)."""
    paras = paragraphs(doc or "")
    head = summary(doc or "")
    strong = weak = contract = ""
    for p in paras:
        for s in sentences(p):
            s = s.lstrip("*- ").strip()
            if s in head:
                continue
            if not strong and (_SHAPE_MAP.search(s) and "->" in s or re.match(r"Input\b|``forward\(", s)):
                strong = s
            if not weak and _SHAPE_MAP.search(s) and not re.search(r"weight|bias|buffer|[Pp]arameter|mask", s):
                weak = s
            if not contract and _CONTRACT.search(s):
                contract = s[len("Contract:"):].strip() if s.startswith("Contract:") else s
    layout = strong or weak
    return (layout[:-1] + "." if layout.endswith(":") else layout), contract


# ------------------------------------------------------------------------------- signatures
def _default(value) -> str:
    name = getattr(value, "__name__", "")
    if callable(value) and name and getattr(F, name, None) is value:
        return f"F.{name}"
    if callable(value) and name and getattr(torch, name, None) is value:
        return f"torch.{name}"
    if inspect.isfunction(value) or inspect.isbuiltin(value) or inspect.isclass(value):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)


def signature(obj, drop_self: bool = False) -> str:
    """``(a: int, b=2)``: annotations as written in the source, defaults without addresses."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return "(...)"
    parts, seen_kwonly = [], False
    params = list(sig.parameters.values())
    if drop_self and params and params[0].name in ("self", "cls"):
        params = params[1:]
    for i, p in enumerate(params):
        if p.kind is p.KEYWORD_ONLY and not seen_kwonly:
            parts.append("*")
            seen_kwonly = True
        name = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "") + p.name
        if p.kind is p.VAR_POSITIONAL:
            seen_kwonly = True
        if p.annotation is not p.empty:
            ann = p.annotation if isinstance(p.annotation, str) else inspect.formatannotation(p.annotation)
            name += f": {ann}"
        if p.default is not p.empty:
            name += (" = " if p.annotation is not p.empty else "=") + _default(p.default)
        parts.append(name)
        if p.kind is p.POSITIONAL_ONLY and (i + 1 == len(params) or params[i + 1].kind is not p.POSITIONAL_ONLY):
            parts.append("/")
    ret = ""
    if sig.return_annotation is not sig.empty:
        r = sig.return_annotation
        ret = f" -> {r if isinstance(r, str) else inspect.formatannotation(r)}"
    return f"({', '.join(parts)}){ret}"


# ------------------------------------------------------------------------------- members, constants
def members(cls) -> list[tuple[str, str, str]]:
    """(name, kind, signature) of the public methods/properties a class defines or inherits
    from a class of ``cyclic`` (not from ``nn.Module``), in definition order."""
    out, seen = [], set()
    for base in cls.__mro__:
        if not getattr(base, "__module__", "").startswith("cyclic"):
            continue
        for name, v in vars(base).items():
            if name.startswith("_") or name in SKIP_MEMBERS or name in seen:
                continue
            if isinstance(v, property):
                out.append((name, "property", ""))
            elif isinstance(v, (classmethod, staticmethod)):
                out.append((name, type(v).__name__, signature(v.__func__, drop_self=isinstance(v, classmethod))))
            elif inspect.isfunction(v):
                out.append((name, "method", signature(v, drop_self=True)))
            else:
                continue
            seen.add(name)
    return out


def member_doc(cls, name: str) -> str:
    """The docstring a member has itself (property getter or function), not an inherited one."""
    for base in cls.__mro__:
        if name in vars(base):
            v = vars(base)[name]
            f = v.fget if isinstance(v, property) else getattr(v, "__func__", v)
            return inspect.cleandoc(f.__doc__ or "")
    return ""


def constant_doc(module, name: str) -> str:
    """The ``#:`` comment lines right above ``name = ...`` in the module's source."""
    lines = inspect.getsource(module).splitlines()
    for node in ast.parse("\n".join(lines)).body:
        targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            doc, i = [], node.lineno - 2
            while i >= 0 and lines[i].lstrip().startswith("#:"):
                doc.insert(0, lines[i].lstrip()[2:].strip())
                i -= 1
            return " ".join(doc)
    return ""


def is_constant(obj) -> bool:
    return not (inspect.isclass(obj) or callable(obj) or inspect.ismodule(obj))


def doc_of(module, name: str, obj) -> str:
    return constant_doc(module, name) if is_constant(obj) else inspect.getdoc(obj) or ""


# ------------------------------------------------------------------------------- the reference
def public_names() -> list[tuple[str, str, list[str]]]:
    """[(section, module name, names)]: ``cyclic.__all__`` by defining submodule, then the
    submodule-only names."""
    import cyclic
    by_module: dict[str, list[str]] = {}
    for name in cyclic.__all__:
        obj = getattr(cyclic, name)
        mod = getattr(obj, "__module__", None) if not is_constant(obj) else None
        if mod is None:  # a constant: the submodule whose __all__ lists it
            mod = next(m.__name__ for m in _submodules() if name in getattr(m, "__all__", ()))
        by_module.setdefault(mod, []).append(name)
    out = [("top", m, names) for m, names in by_module.items()]
    top = set(cyclic.__all__)
    for m in _submodules():
        extra = [n for n in getattr(m, "__all__", ()) if n not in top]
        if extra:
            out.append(("sub", m.__name__, extra))
    return out


def _submodules() -> list:
    names = sorted(p.stem for p in (ROOT / "cyclic").glob("*.py") if not p.stem.startswith("_"))
    return [importlib.import_module(f"cyclic.{n}") for n in names]


def entries():
    """Yield (qualified name, kind, doc) for every name and member the reference lists."""
    for _, modname, names in public_names():
        mod = importlib.import_module(modname)
        for name in names:
            obj = getattr(mod, name)
            yield f"{modname}.{name}", "constant" if is_constant(obj) else "object", doc_of(mod, name, obj)
            if inspect.isclass(obj):
                for m, kind, _ in members(obj):
                    yield f"{modname}.{name}.{m}", kind, member_doc(obj, m)


def _entry(mod, prefix: str, name: str, seen: dict) -> list[str]:
    obj = getattr(mod, name)
    doc = doc_of(mod, name, obj)
    if not is_constant(obj):
        if id(obj) in seen:
            return [f"#### `{prefix}{name}` (alias)", "", f"The same object as `{seen[id(obj)]}`.", ""]
        seen[id(obj)] = f"{prefix}{name}"
    if is_constant(obj):
        out = [f"#### `{prefix}{name}` (constant)", "", f"`{name} = {obj!r}`", ""]
        return out + ([clean(doc), ""] if doc else [])
    kind = "class" if inspect.isclass(obj) else "function"
    sig = signature(obj)
    if kind == "class" and sig.endswith(" -> None"):  # dataclass __init__
        sig = sig[:-len(" -> None")]
    out = [f"#### `{prefix}{name}` ({kind})", "", f"```python\n{name}{sig}\n```", ""]
    if summary(doc):
        out += [summary(doc), ""]
    layout, contract = layout_and_contract(doc)
    if layout:
        out.append(f"- **Layout:** {layout}")
    if contract:
        out.append(f"- **Contract:** {contract}")
    if layout or contract:
        out.append("")
    if inspect.isclass(obj):
        rows = []
        for m, k, sig in members(obj):
            line = first_sentence(member_doc(obj, m))
            shown = f"`{m}{sig}`" if k != "property" else f"`{m}` (property)"
            if k in ("classmethod", "staticmethod"):
                shown += f" ({k})"
            rows.append(f"- {shown}" + (f": {line}" if line else ""))
        if rows:
            out += ["Members:", ""] + rows + [""]
    return out


def render() -> str:
    import cyclic
    lines = [
        "# `cyclic` API reference",
        "",
        "Generated from the docstrings by `python3 -m tools.api_reference` -- do not edit by hand;",
        "`tests/test_api_reference.py` fails when this file is stale.  Conventions (see",
        "[walkthrough.md](walkthrough.md)): features last; a regular field block is laid out",
        "`(..., channels, u)` flattened (group index fastest); feature maps are `(..., channels, H, W)`;",
        "g = k is the counter-clockwise rotation by 2*pi*k/u.",
        "",
        f"`cyclic` {cyclic.__version__}: {len(cyclic.__all__)} names in `cyclic.__all__`.",
        "",
        "## Contents",
        "",
    ]
    sections = public_names()
    for sec, modname, names in sections:
        anchor = modname.replace(".", "") + ("" if sec == "top" else "-submodule")
        where = "" if sec == "top" else " (submodule only)"
        lines.append(f"- [`{modname}`](#{anchor}){where}: " + ", ".join(f"`{n}`" for n in names))
    lines.append("")
    done_top, seen = False, {}
    for sec, modname, names in sections:
        if sec == "top" and not done_top:
            lines += ["## Names in `cyclic.__all__` (`from cyclic import ...`)", ""]
            done_top = True
        if sec == "sub" and done_top:
            lines += ["## Names only in a submodule's `__all__` (`from cyclic.<module> import ...`)", ""]
            done_top = None
        mod = importlib.import_module(modname)
        anchor = modname.replace(".", "") + ("" if sec == "top" else "-submodule")
        lines += [f"<a id=\"{anchor}\"></a>", "", f"### Module `{modname}`", ""]
        if summary(mod.__doc__ or ""):
            lines += [f"*{summary(mod.__doc__)}*", ""]
        prefix = "cyclic." if sec == "top" else f"{modname}."
        for name in names:
            lines += _entry(mod, prefix, name, seen)
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="markdown file to write (default docs/api.md)")
    ap.add_argument("--check", action="store_true", help="compare with --out instead of writing; exit 1 if stale")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not args.out.exists() or args.out.read_text() != text:
            print(f"{args.out} is stale: run python3 -m tools.api_reference", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out} ({len(text.splitlines())} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
