"""docs/examples/: the runnable examples run (in a reduced mode) and print what they promise."""
import ast
import re
import subprocess
import sys

import torch

from scripts import ROOT, load_script

GLYPHS = "docs/examples/rotated_glyphs.py"
LINE = re.compile(r"^(C_4 group conv|plain CNN) +params +(\d+) +upright test acc ([01]\.\d{3}) +"
                  r"rotated test acc ([01]\.\d{3}) +\(\d+ s\)$")


def test_rotated_glyphs_runs_and_prints_both_models():
    proc = subprocess.run([sys.executable, GLYPHS, "--steps", "3", "--train", "128", "--test", "64"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    matches = [LINE.match(line) for line in lines]
    assert len(lines) == 2 and all(matches), proc.stdout
    assert [m.group(1) for m in matches] == ["C_4 group conv", "plain CNN"]
    assert all(0.0 <= float(m.group(k)) <= 1.0 for m in matches for k in (3, 4))


def test_rotated_glyphs_models_and_data():
    ex = load_script(GLYPHS)
    torch.manual_seed(0)
    x, y = ex.draw(8, __import__("numpy").random.default_rng(0))
    assert x.shape == (8, 1, ex.S, ex.S) and x.dtype == torch.float32 and 0 <= x.min() and x.max() <= 1
    assert set(y.tolist()) <= set(range(len(ex.GLYPHS))) and (x.flatten(1).amax(1) > 0.5).all()  # every glyph drawn
    eq, cnn = ex.equivariant().eval(), ex.plain().eval()
    with torch.no_grad():
        logits = eq(x)
        for k in (1, 2, 3):  # untrained, the group-conv model is already invariant to quarter turns
            torch.testing.assert_close(eq(torch.rot90(x, k, dims=(-2, -1))), logits, atol=1e-5, rtol=1e-5)
        assert not torch.allclose(cnn(torch.rot90(x, 1, dims=(-2, -1))), cnn(x), atol=1e-3)  # the plain CNN is not


def test_rotated_glyphs_is_short():
    src = (ROOT / GLYPHS).read_text()
    tree = ast.parse(src)
    doc_lines = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            doc_lines |= set(range(body[0].lineno, body[0].end_lineno + 1))
    code = [ln for i, ln in enumerate(src.splitlines(), 1)
            if ln.strip() and not ln.strip().startswith("#") and i not in doc_lines]
    assert len(code) <= 60, len(code)
