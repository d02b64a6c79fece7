"""Load a script (``train.py``, ``eval.py``, ``experiments/...``, ``tools/...``) by path, to drive its
``main`` in-process from a test: scripts are leaves, so no module imports them (``runpy`` runs
the file with ``__name__`` set to its stem, not ``"__main__"``, so nothing starts)."""
import runpy
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_LOADED: dict = {}


def load_script(relpath: str) -> types.SimpleNamespace:
    """The globals of ``ROOT/relpath`` as a namespace (loaded once per test session)."""
    if relpath not in _LOADED:
        name = Path(relpath).stem
        _LOADED[relpath] = types.SimpleNamespace(**runpy.run_path(str(ROOT / relpath), run_name=name))
    return _LOADED[relpath]
