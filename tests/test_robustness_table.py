"""tools.robustness: the bad-input table (docs/robustness.md) -- its quick subset, run for real.

Every quick row must be an error (non-zero exit, or an exception from a library call) whose
message names what is wrong (the case's ``expect`` substrings), with no raw traceback, and the
foreign file of the ``sim.collect --out`` row must survive.
"""
import re
import subprocess
import sys
from pathlib import Path

from scripts import load_script

R = load_script("tools/robustness.py")

REPO = Path(__file__).resolve().parent.parent
_SPLIT = re.compile(r"(?<!\\)\|")


def _rows(text: str) -> list[list[str]]:
    rows = []
    for line in text.splitlines():
        if not line.startswith("| ") or line.startswith("| # ") or line.startswith("|---"):
            continue
        cells = [c.strip().replace("\\|", "|") for c in _SPLIT.split(line)[1:-1]]
        assert len(cells) == 6, line
        rows.append(cells)
    return rows


def test_quick_table_every_bad_input_gets_a_clear_error(tmp_path):
    out = tmp_path / "robustness.md"
    proc = subprocess.run([sys.executable, "-m", "tools.robustness", "--quick", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    assert text.startswith("# Robustness")
    assert "python3 -m tools.robustness --quick" in text.splitlines()[2]
    assert str(tmp_path) not in text and "/tmp/" not in text  # temporary paths are placeholders
    rows = _rows(text)
    quick = [(i, c) for i, c in enumerate(R.CASES, 1) if c.quick]
    assert 6 <= len(quick) <= 12
    assert [int(r[0]) for r in rows] == [i for i, _ in quick]  # fixed order, numbered as in the full table
    for (i, case), (num, what, call, status, message, secs) in zip(quick, rows):
        assert what.startswith(case.what)
        assert not status.startswith("exit 0") and "timeout" not in status and "returned" not in status, (i, status)
        assert "traceback" not in status, (i, status)
        if case.snippet is None:
            assert re.fullmatch(r"exit [1-9]\d*", status), (i, status)
        else:
            assert status.endswith("Error"), (i, status)
        for e in case.expect:
            assert e.lower() in message.lower(), (i, e, message)
        assert len(message) <= R.MSG_CHARS
        assert float(secs) < R.TIMEOUT_S
    foreign = [r for r in rows if "notes.txt" in r[1]]
    assert len(foreign) == 1 and "notes.txt still there, unchanged, nothing added" in foreign[0][1]
    findings = text.split("## Findings", 1)[1]
    assert "None:" in findings, findings


def test_summarize_recognises_argparse_errors_tracebacks_and_progress_bars():
    st, msg, probs = R.summarize(2, "", "usage: train.py [-h]\n       [--x X]\ntrain.py: error: --steps 0 is bad\n", False)
    assert (st, msg, probs) == ("exit 2", "--steps 0 is bad", [])
    tb = 'Traceback (most recent call last):\n  File "x.py", line 1\nsim.data.DatasetError: dataset index missing: /d\n'
    st, msg, probs = R.summarize(1, "", tb, False)
    assert st == "exit 1: traceback, sim.data.DatasetError" and msg == "dataset index missing: /d"
    assert probs and "traceback" in probs[0]
    st, msg, probs = R.summarize(1, "collecting 100 demos\n", "collect place:  10%|#   | 10/100 [00:01<00:09]\nboom\n", False)
    assert msg == "boom" and any("work started" in p for p in probs)
    st, msg, probs = R.summarize(0, "done\n", "", False)
    assert st == "exit 0" and any("NO ERROR" in p for p in probs)
    st, msg, probs = R.summarize(None, "", "", False)
    assert st.startswith("timeout") and probs
    st, msg, probs = R.summarize(1, "", R.EXC_MARK + '["safeio.IntegrityError", "checksum mismatch in f\\nmore"]\n', True)
    assert (st, msg, probs) == ("safeio.IntegrityError", "checksum mismatch in f", [])
    st, msg, probs = R.summarize(0, "", R.NOEXC_MARK + "\n", True)
    assert any("NO ERROR" in p for p in probs)
    assert R.trim("x" * 300).endswith("…") and len(R.trim("x" * 300)) == R.MSG_CHARS
