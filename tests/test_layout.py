"""The layering of the checkout (``python3 -m tools.import_graph``): no circles, ``cyclic`` <-
``models``, ``sim`` on neither, nothing imports the scripts, no ``sys.path`` manipulation."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_graph_rules_hold():
    r = subprocess.run([sys.executable, "-m", "tools.import_graph", "--json"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    res = json.loads(r.stdout)
    assert res["broken"] == [] and r.returncode == 0, res["broken"]
    assert res["edges"]["models"] == ["cyclic", "safeio"] and res["edges"]["sim"] == ["safeio"]
    assert "cyclic" not in res["edges"] and "safeio" not in res["edges"]
