"""Bad inputs against the project's commands and library entry points, as a markdown table.

    python3 -m tools.robustness [--out docs/robustness.md] [--quick]

Every case runs as its own process (``python3 train.py ...``, ``python3 -m sim.collect ...``,
or ``python3 -c`` for a library call), from the repository root, with a 60 s timeout, on files
in a temporary directory.  Each row records what was tried, the command, the exit status (or
the exception type a library call raised), the first line of the error message (temporary
paths shown as ``<tmp>``, the checkout as ``<repo>``) and the seconds until the process ended.

A case passes when the process fails (non-zero exit, or the call raises), without a raw
traceback (commands), before any long work started (nothing on stdout, no progress bar), and
the message names what is wrong (the case's ``expect`` substrings, case-insensitive).  Cases
that do not pass are listed under "Findings" at the end of the table.

Rows come in a fixed order; the timing column (and the date in the header) are the only things
that change from one run to the next.  ``--quick`` runs a fast subset (``Case.quick``), used by
``tests/test_robustness_table.py``; without ``--out`` it prints the table on stdout.

Why one file of over 500 lines: most of it is the table of cases (one line each), which
reads best in one place.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = "docs/robustness.md"
TIMEOUT_S = 60
MSG_CHARS = 160
EXC_MARK = "ROBUSTNESS-EXC "
NOEXC_MARK = "ROBUSTNESS-NOEXC"

# The tiny policy of tests/test_reliability.py::_policy_and_opt (used by the snippets and setups).
TINY_BACKBONE = dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)


def tiny_policy():
    """A seconds-to-build policy with fitted normalisers (equiactor, C_4, 2 fields, horizon 4)."""
    import torch

    from models import build_policy
    torch.manual_seed(0)
    p = build_policy("equiactor", 4, fields=2, depth=1, heads=1, horizon=4, n_action_steps=2,
                     backbone_kwargs=TINY_BACKBONE)
    p.fit_normalizer(torch.randn(20, p.state_dim), torch.randn(20, p.action_dim))
    return p


# ----------------------------------------------------------------------------- the cases


@dataclass(frozen=True)
class Case:
    """One bad input.  Exactly one of ``argv`` (arguments after ``python3``) or ``snippet``
    (code for ``python3 -c``, one line) is given; ``<tmp>`` in either is the temporary
    directory.  ``expect``: substrings the error message must contain (case-insensitive)."""
    what: str
    expect: tuple[str, ...]
    argv: tuple[str, ...] = ()
    snippet: str | None = None
    show: str | None = None            # how the command is shown (default: derived from argv)
    setup: tuple[str, ...] = ()        # names in SETUPS, run (once) before the case
    check: str | None = None           # name in CHECKS, run after the case
    absent: tuple[str, ...] = ()       # paths (with <tmp>) a failing run must not have created
    quick: bool = False

    def shown(self) -> str:
        if self.show is not None:
            return self.show
        if self.snippet is not None:
            return f"python3 -c '{self.snippet}'"
        return "python3 " + " ".join(self.argv)


TRAIN_PATHS = ("--out", "<tmp>/train-out", "--data-dir", "<tmp>/data", "--backbone",
               "<tmp>/backbone.safetensors", "--cache-dir", "<tmp>/cache")
TRAIN_ABSENT = ("<tmp>/train-out", "<tmp>/data", "<tmp>/cache", "<tmp>/backbone.safetensors")


def _train(what, flags, expect, quick=False, paths=TRAIN_PATHS, absent=TRAIN_ABSENT, **kw):
    return Case(what, tuple(expect), argv=("train.py",) + paths + tuple(flags),
                show="python3 train.py … " + " ".join(flags), absent=absent, quick=quick, **kw)


EVAL_POLICY = ("eval.py", "success", "--run", "<tmp>/policy")


def _eval(what, argv, expect, setup=("policy",), quick=False):
    return Case(what, tuple(expect), argv=tuple(argv), setup=setup, quick=quick)


COLLECT = ("-m", "sim.collect", "--task", "place", "--episodes", "1", "--out", "<tmp>/collect")


def _collect(what, overrides, expect, quick=False, out="<tmp>/collect", **kw):
    argv = list(COLLECT)
    argv[argv.index("<tmp>/collect")] = out
    for flag, *vals in overrides:
        if flag in argv:
            i = argv.index(flag)
            argv[i + 1:i + 2] = vals
        else:
            argv += [flag, *vals]
    absent = ("<tmp>/collect",) if out == "<tmp>/collect" else ()
    return Case(what, tuple(expect), argv=tuple(argv), absent=absent, quick=quick, **kw)


PRETRAIN = ("-m", "experiments.pretrain_backbone", "--out", "<tmp>/pretrained.safetensors")


def _pretrain(what, flags, expect, quick=False, data="<tmp>/missing-data", **kw):
    return Case(what, tuple(expect), argv=PRETRAIN + ("--data", data) + tuple(flags),
                absent=("<tmp>/pretrained.safetensors",), quick=quick, **kw)


def _snip(what, code, expect, setup=(), quick=False):
    return Case(what, tuple(expect), snippet=code, setup=tuple(setup), quick=quick)


_TINY = "from tools.robustness import tiny_policy; import torch; p = tiny_policy(); "

CASES: list[Case] = [
    # --- train.py (each row also passes --out/--data-dir/--backbone/--cache-dir under <tmp>)
    _train("train: no actions executed per chunk", ["--n-action-steps", "0"], ["--n-action-steps"]),
    _train("train: more actions per chunk than the horizon (16)", ["--n-action-steps", "17"],
           ["--n-action-steps", "horizon"], quick=True),
    _train("train: zero training steps", ["--steps", "0"], ["--steps"]),
    _train("train: negative training steps", ["--steps", "-1"], ["--steps"]),
    _train("train: zero batch size", ["--batch-size", "0"], ["--batch-size"]),
    _train("train: group order 0", ["--group-order", "0"], ["--group-order"]),
    _train("train: non-integer group order", ["--group-order", "2.5"], ["--group-order"]),
    _train("train: unknown task", ["--tasks", "fly"], ["--tasks", "fly"]),
    _train("train: unknown variant", ["--variant", "gr00t"], ["--variant", "gr00t"]),
    _train("train: unknown control mode", ["--control", "velocity"], ["--control", "velocity"]),
    _train("train: NaN learning rate", ["--lr", "nan"], ["--lr"], quick=True),
    _train("train: negative learning rate", ["--lr", "-1"], ["--lr"]),
    _train("train: data fraction 0", ["--data-fraction", "0"], ["--data-fraction"]),
    _train("train: data fraction above 1", ["--data-fraction", "1.5"], ["--data-fraction"]),
    _train("train: heads not dividing fields (16)", ["--heads", "3"], ["heads"]),
    _train("train: no keypoints while the focus loss (default on) needs them", ["--keypoints", "0"],
           ["keypoints"]),
    _train("train: gripper start disk beyond the workspace", ["--start-radius", "5"], ["--start-radius"]),
    _train("train: zero evaluation workers", ["--eval-workers", "0"], ["--eval-workers"]),
    _train("train: zero noise samples", ["--noise-samples", "0"], ["--noise-samples"]),
    _train("train: --resume on an empty run directory",
           ["--out", "<tmp>/train-empty", "--data-dir", "<tmp>/data-resume", "--resume"], ["--resume"],
           absent=("<tmp>/data-resume", "<tmp>/backbone.safetensors", "<tmp>/cache"),
           setup=("empty",), check="resume"),
    _train("train: nonsense device", ["--device", "nonsense"], ["--device", "nonsense"]),
    _train("train: misspelt flag", ["--stpes", "10"], ["--stpes"]),
    _train("train: --out is an existing file", ["--out", "<tmp>/a-file.txt"], ["--out", "a-file.txt"],
           absent=TRAIN_ABSENT[1:], setup=("file",)),
    _train("train: --out inside an existing file", ["--out", "<tmp>/a-file.txt/run"], ["--out", "a-file.txt"],
           absent=TRAIN_ABSENT[1:], setup=("file",)),
    _train("train: --data-dir is an existing file", ["--data-dir", "<tmp>/a-file.txt"], ["--data-dir", "a-file.txt"],
           absent=TRAIN_ABSENT[:1] + TRAIN_ABSENT[2:], setup=("file",)),
    _train("train: --backbone is a directory", ["--backbone", "<tmp>/empty-dir"], ["--backbone", "empty-dir"],
           setup=("empty",)),
    _train("train: --backbone file with one flipped bit (the 1-demo dataset exists)",
           ["--data-dir", "<tmp>/data-small", "--episodes", "1", "--backbone", "<tmp>/backbone-flipped.safetensors"],
           ["backbone-flipped.safetensors"], setup=("dataset", "backbone")),
    # --- eval.py (<tmp>/policy is a tiny valid policy directory, horizon 4)
    _eval("eval: run directory that does not exist", ["eval.py", "success", "--run", "<tmp>/missing-run"],
          ["missing-run"], setup=(), quick=True),
    _eval("eval: empty run directory", ["eval.py", "success", "--run", "<tmp>/empty-dir"], ["empty-dir"],
          setup=("empty",)),
    _eval("eval: --run is a file", ["eval.py", "success", "--run", "<tmp>/a-file.txt"], ["a-file.txt"],
          setup=("file",)),
    _eval("eval: zero episodes", EVAL_POLICY + ("--episodes", "0"), ["--episodes"]),
    _eval("eval: negative workers", EVAL_POLICY + ("--workers", "-1"), ["--workers"]),
    _eval("eval: non-numeric seed", EVAL_POLICY + ("--seed", "x"), ["--seed"]),
    _eval("eval: infinite rotation", EVAL_POLICY + ("--rotation", "inf"), ["--rotation"]),
    _eval("eval: unknown task", EVAL_POLICY + ("--tasks", "fly"), ["--tasks", "fly"]),
    _eval("eval: more actions per chunk than the policy's horizon (4)", EVAL_POLICY + ("--n-action-steps", "5"),
          ["--n-action-steps", "horizon"]),
    _eval("eval: misspelt subcommand", ["eval.py", "sucess", "--run", "<tmp>/policy"], ["sucess"]),
    _eval("eval: no subcommand", ["eval.py"], ["required"], setup=()),
    _eval("eval rotation: NaN angle", ["eval.py", "rotation", "--run", "<tmp>/policy", "--angles", "0", "nan"],
          ["--angles"]),
    _eval("eval equivariance: zero observations",
          ["eval.py", "equivariance", "--run", "<tmp>/policy", "--observations", "0"], ["--observations"]),
    _eval("eval latency: group order 0", ["eval.py", "latency", "--orders", "0"], ["--orders"], setup=()),
    # --- sim.collect (base: --task place --episodes 1 --out <tmp>/collect)
    _collect("collect: zero episodes", [("--episodes", "0")], ["--episodes"], quick=True),
    _collect("collect: unknown task", [("--task", "fly")], ["--task", "fly"]),
    _collect("collect: image size 0", [("--image-size", "0")], ["--image-size"]),
    _collect("collect: zero workers", [("--workers", "0")], ["--workers"]),
    _collect("collect: zero episodes per shard", [("--episodes-per-shard", "0")], ["--episodes-per-shard"]),
    _collect("collect: negative first seed", [("--seed-start", "-1")], ["--seed-start"]),
    _collect("collect: seeds reaching the evaluation seeds", [("--seed-start", "999999"), ("--episodes", "2")],
             ["--seed-start"]),
    _collect("collect: empty sector (LO > HI)", [("--sector", "90", "-90")], ["--sector"]),
    _collect("collect: gripper start disk beyond the workspace", [("--start-radius", "1")], ["--start-radius"]),
    _collect("collect: unknown control mode", [("--control", "velocity")], ["--control"]),
    _collect("collect: --out holds a foreign file (notes.txt)", [], ["notes.txt"], out="<tmp>/foreign",
             setup=("foreign",), check="foreign", quick=True),
    _collect("collect: --out is an existing file", [], ["a-file.txt"], out="<tmp>/a-file.txt", setup=("file",)),
    # --- models.pretrain (base: --out <tmp>/pretrained.safetensors)
    _pretrain("pretrain: zero steps", ["--steps", "0"], ["--steps"]),
    _pretrain("pretrain: NaN learning rate", ["--lr", "nan"], ["--lr"], quick=True),
    _pretrain("pretrain: negative scene count", ["--scenes", "-1"], ["--scenes"]),
    _pretrain("pretrain: data directory that does not exist", [], ["missing-data"]),
    _pretrain("pretrain: data directory that is empty", [], ["empty-dir"], data="<tmp>/empty-dir", setup=("empty",)),
    _pretrain("pretrain: held-out data directory that does not exist (the 1-demo dataset exists)",
              ["--eval-data", "<tmp>/missing-eval"], ["--eval-data", "missing-eval"],
              data="<tmp>/data-small/place-relative", setup=("dataset",)),
    # --- cyclic
    Case("cyclic.defect: group order 0", ("--order",), argv=("-m", "cyclic.defect", "--order", "0")),
    Case("cyclic.defect: grid side 0", ("--grid",), argv=("-m", "cyclic.defect", "--grid", "0")),
    _snip("cyclic: representation of a group of order 0", "from cyclic import Rep; Rep(\"1x0\", 0)",
          ["group order"], quick=True),
    _snip("cyclic: irrep frequency above u//2", "from cyclic import Rep; Rep(\"1x5\", 8)", ["frequency", "1x5"]),
    _snip("cyclic: unparsable representation spec", "from cyclic import Rep; Rep(\"2xfoo\", 4)", ["2xfoo"]),
    _snip("cyclic: EquivariantLinear between reps of C_4 and C_8",
          "from cyclic import Rep, EquivariantLinear; EquivariantLinear(Rep(\"1xreg\", 4), Rep(\"1xreg\", 8))",
          ["group orders"]),
    _snip("cyclic: EquivariantLinear input with the wrong last dimension",
          "import torch; from cyclic import Rep, EquivariantLinear; "
          "EquivariantLinear(Rep(\"2xreg\", 4), Rep(\"1xreg\", 4))(torch.randn(3, 7))",
          ["last axis", "(3, 7)"]),
    _snip("cyclic: attention heads not dividing the fields",
          "from cyclic import RegularMultiheadAttention; RegularMultiheadAttention(fields=6, heads=4, u=4)",
          ["6 fields", "4 heads"]),
    # --- files
    _snip("safeio: safetensors file with one flipped bit",
          "import safeio; safeio.load_safetensors(\"<tmp>/flipped.safetensors\")", ["flipped.safetensors"],
          setup=("safetensors",), quick=True),
    _snip("safeio: safetensors file truncated to half",
          "import safeio; safeio.load_safetensors(\"<tmp>/truncated.safetensors\")", ["truncated.safetensors"],
          setup=("safetensors",), quick=True),
    _snip("safeio: plain safetensors file (no digest)",
          "import safeio; safeio.load_safetensors(\"<tmp>/plain.safetensors\")", ["plain.safetensors", "digest"],
          setup=("safetensors",)),
    _snip("safeio: safetensors file that does not exist",
          "import safeio; safeio.load_safetensors(\"<tmp>/missing.safetensors\")", ["missing.safetensors"]),
    _snip("policy dir: model.safetensors with one flipped bit",
          "from models import Policy; Policy.from_pretrained(\"<tmp>/policy-flipped\")",
          ["model.safetensors"], setup=("policy_variants",)),
    _snip("policy dir: model.safetensors flipped, manifest.json rewritten to match",
          "from models import Policy; Policy.from_pretrained(\"<tmp>/policy-flipped-remanifest\")",
          ["model.safetensors"], setup=("policy_variants",)),
    _snip("policy dir: config.json edited (n_action_steps 2 -> 3)",
          "from models import Policy; Policy.from_pretrained(\"<tmp>/policy-config-edited\")",
          ["config.json"], setup=("policy_variants",)),
    _snip("policy dir: config.json edited, manifest.json rewritten to match",
          "from models import Policy; Policy.from_pretrained(\"<tmp>/policy-config-remanifest\")",
          ["config.json"], setup=("policy_variants",)),
    _snip("policy dir: manifest.json deleted",
          "from models import Policy; Policy.from_pretrained(\"<tmp>/policy-no-manifest\")",
          ["manifest.json"], setup=("policy_variants",)),
    _snip("policy dir that does not exist",
          "from models import Policy; Policy.from_pretrained(\"<tmp>/no-such-policy\")", ["no-such-policy"]),
    _snip("backbone file with one flipped bit",
          "from models.backbone import Backbone; Backbone.load(\"<tmp>/backbone-flipped.safetensors\")",
          ["backbone-flipped.safetensors"], setup=("backbone",)),
    _snip("backbone file that does not exist",
          "from models.backbone import Backbone; Backbone.load(\"<tmp>/no-backbone.safetensors\")",
          ["no-backbone.safetensors"]),
    _snip("fit_normalizer: states of shape (N, 3, 2)",
          _TINY + "p.fit_normalizer(torch.randn(20, 3, 2), torch.randn(20, p.action_dim))", ["states", "(20, 3, 2)"]),
    _snip("fit_normalizer: states holding a NaN",
          _TINY + "s = torch.randn(20, p.state_dim); s[3, 1] = float(\"nan\"); "
          "p.fit_normalizer(s, torch.randn(20, p.action_dim))", ["states", "NaN"]),
]


# ----------------------------------------------------------------------------- setups and checks


def _flip_data_bit(path: Path) -> None:
    """Flip the lowest bit of the middle byte of a safetensors file's data section."""
    raw = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", bytes(raw[:8]))
    pos = 8 + n + (len(raw) - 8 - n) // 2
    raw[pos] ^= 0x01
    path.write_bytes(bytes(raw))


def _setup_file(tmp: Path) -> None:
    (tmp / "a-file.txt").write_text("a file, not a directory\n")


def _setup_dataset(tmp: Path) -> None:
    """A 1-demo dataset ``<tmp>/data-small/place-relative`` (train.py's layout for --tasks place)."""
    subprocess.run([sys.executable, "-m", "sim.collect", "--task", "place", "--episodes", "1", "--workers", "1",
                    "--out", str(tmp / "data-small" / "place-relative")], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=TIMEOUT_S)


def _setup_empty(tmp: Path) -> None:
    (tmp / "empty-dir").mkdir(exist_ok=True)
    (tmp / "train-empty").mkdir(exist_ok=True)


FOREIGN_TEXT = "my notes: do not delete\n"


def _setup_foreign(tmp: Path) -> None:
    (tmp / "foreign").mkdir(exist_ok=True)
    (tmp / "foreign" / "notes.txt").write_text(FOREIGN_TEXT)


def _setup_policy(tmp: Path) -> None:
    tiny_policy().save_pretrained(tmp / "policy", extra={"run": {"tasks": "place"}})


def _setup_policy_variants(tmp: Path) -> None:
    import safeio
    from models.policy import CONFIG_FILE, POLICY_FORMAT, WEIGHTS_FILE
    if not (tmp / "policy").is_dir():
        _setup_policy(tmp)

    def copy(name):
        d = tmp / name
        shutil.copytree(tmp / "policy", d)
        return d

    def remanifest(d):
        safeio.write_manifest(d, [CONFIG_FILE, WEIGHTS_FILE], {"format": POLICY_FORMAT})

    def edit_config(d):
        p = d / CONFIG_FILE
        meta = json.loads(p.read_text())  # the old "sha256" stays: it no longer matches
        meta["policy"]["n_action_steps"] = 3
        p.write_text(json.dumps(meta, indent=1) + "\n")

    _flip_data_bit(copy("policy-flipped") / WEIGHTS_FILE)
    d = copy("policy-flipped-remanifest")
    _flip_data_bit(d / WEIGHTS_FILE)
    remanifest(d)
    edit_config(copy("policy-config-edited"))
    d = copy("policy-config-remanifest")
    edit_config(d)
    remanifest(d)
    (copy("policy-no-manifest") / safeio.MANIFEST).unlink()


def _setup_safetensors(tmp: Path) -> None:
    import torch
    from safetensors.torch import save_file

    import safeio
    t = {"w": torch.arange(256, dtype=torch.float32).reshape(16, 16)}
    safeio.save_safetensors(tmp / "flipped.safetensors", t, {"note": "robustness"})
    _flip_data_bit(tmp / "flipped.safetensors")
    safeio.save_safetensors(tmp / "truncated.safetensors", t)
    raw = (tmp / "truncated.safetensors").read_bytes()
    (tmp / "truncated.safetensors").write_bytes(raw[:len(raw) // 2])
    save_file(t, str(tmp / "plain.safetensors"))


def _setup_backbone(tmp: Path) -> None:
    from models.backbone import Backbone
    p = tmp / "backbone-flipped.safetensors"
    Backbone(**TINY_BACKBONE).save(p)
    _flip_data_bit(p)


SETUPS = {"dataset": _setup_dataset, "file": _setup_file, "empty": _setup_empty, "foreign": _setup_foreign, "policy": _setup_policy,
          "policy_variants": _setup_policy_variants, "safetensors": _setup_safetensors,
          "backbone": _setup_backbone}


def _check_foreign(tmp: Path) -> tuple[str, list[str]]:
    """(note for the row, problems)."""
    p = tmp / "foreign" / "notes.txt"
    if not p.is_file():
        return "afterwards: notes.txt was DELETED", ["the foreign file notes.txt was deleted"]
    if p.read_text() != FOREIGN_TEXT:
        return "afterwards: notes.txt was CHANGED", ["the foreign file notes.txt was changed"]
    extra = sorted(set(os.listdir(tmp / "foreign")) - {"notes.txt"})
    if extra:
        return (f"afterwards: notes.txt still there, unchanged, but {', '.join(extra)} added",
                [f"wrote {', '.join(extra)} into a directory it refused"])
    return "afterwards: notes.txt still there, unchanged, nothing added", []


def _check_resume(tmp: Path) -> tuple[str, list[str]]:
    """What the failed ``--resume`` left in its (empty) run directory and data directory."""
    held = sorted(os.listdir(tmp / "train-empty"))
    parts = [f"<tmp>/train-empty holds {', '.join(held) if held else 'nothing'}"]
    data = tmp / "data-resume"
    if data.is_dir():
        for d in sorted(data.iterdir()):
            n = 0
            if (d / "index.json").is_file():
                n = len(json.loads((d / "index.json").read_text()).get("episodes", []))
            parts.append(f"<tmp>/data-resume/{d.name} holds {n} demos")
    probs = [f"wrote {', '.join(held)} into the run directory before failing"] if held else []
    return "afterwards: " + "; ".join(parts), probs


CHECKS = {"foreign": _check_foreign, "resume": _check_resume}


# ----------------------------------------------------------------------------- running a case

HARNESS = (
    "import json, sys\n"
    "try:\n"
    "    exec(compile(sys.argv[1], '<case>', 'exec'), {'__name__': '__case__'})\n"
    "except Exception as e:\n"
    "    t = type(e)\n"
    "    name = t.__qualname__ if t.__module__ == 'builtins' else t.__module__ + '.' + t.__qualname__\n"
    f"    sys.stderr.write({EXC_MARK!r} + json.dumps([name, str(e)]) + '\\n')\n"
    "    sys.exit(1)\n"
    f"sys.stderr.write({NOEXC_MARK!r} + '\\n')\n"
)

_TQDM = re.compile(r"\d+%\||\|\s*\d+/\d+ \[|\d+it \[|it/s\]|s/it\]")


@dataclass
class Result:
    status: str
    message: str
    seconds: float
    note: str = ""
    problems: list[str] = field(default_factory=list)


def _lines(text: str) -> list[str]:
    return [s.strip() for s in text.splitlines() if s.strip()]


def _is_progress(line: str) -> bool:
    return bool(_TQDM.search(line))


def placeholders(text: str, tmp: Path | None) -> str:
    if tmp is not None:
        for t in sorted({str(tmp), os.path.realpath(tmp)}, key=len, reverse=True):
            text = text.replace(t, "<tmp>")
    return text.replace(str(REPO), "<repo>")


def trim(text: str, n: int = MSG_CHARS) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[:n - 1].rstrip() + "…"


def summarize(rc: int | None, stdout: str, stderr: str, snippet: bool,
              clean=lambda s: s) -> tuple[str, str, list[str]]:
    """``(status, message, problems)`` of a finished (``rc``) or timed-out (``rc is None``) process;
    ``clean`` (e.g. the placeholder substitution) is applied to its output first.  The message is
    the untrimmed first line of the error; the caller trims it."""
    stdout, stderr = clean(stdout), clean(stderr)
    err = [s for s in _lines(stderr) if not _is_progress(s)]
    progress = any(_is_progress(s) for s in _lines(stderr))
    out = _lines(stdout)
    problems: list[str] = []
    if snippet:
        exc = [s for s in err if s.startswith(EXC_MARK)]
        if exc:
            name, msg = json.loads(exc[-1][len(EXC_MARK):])
            return name, (msg.splitlines() or [""])[0], problems
        if NOEXC_MARK in err:
            return "returned normally", "(no exception)", ["NO ERROR: the call returned normally"]
    if rc is None:
        last = (err or out or ["(nothing printed)"])[-1]
        return f"timeout: killed after {TIMEOUT_S} s", last, [f"no error within {TIMEOUT_S} s"]
    if rc == 0:
        last = (out or err or ["(nothing printed)"])[-1]
        return "exit 0", last, ["NO ERROR: exit status 0"]
    if "Traceback (most recent call last):" in stderr:
        last = err[-1] if err else ""
        m = re.match(r"^([A-Za-z_][\w.]*)(?::\s?(.*))?$", last)
        name, msg = (m.group(1), m.group(2) or "") if m else ("?", last)
        problems.append(f"raw traceback ({name}) instead of a one-line error")
        status, message = f"exit {rc}: traceback, {name}", msg
    else:
        argerr = [s for s in err if ": error: " in s]
        if argerr:
            message = argerr[0].split(": error: ", 1)[1]
        else:
            body = [s for s in err if not s.startswith("usage:") and "Warning" not in s]
            message = (body or out or ["(nothing printed)"])[0]
        status = f"exit {rc}"
    if not snippet and (out or progress):
        telling = [s for s in out if re.match(r"(collecting|pretraining|caching|data:)", s)]
        first = (telling or out or ["a progress bar"])[0]
        problems.append(f"work started before the error (printed {trim(first, 60)!r} first)")
    return status, message, problems


def run_case(case: Case, tmp: Path, timeout: float = TIMEOUT_S) -> Result:
    sub = lambda s: s.replace("<tmp>", str(tmp))  # noqa: E731
    if case.snippet is not None:
        cmd = [sys.executable, "-c", HARNESS, sub(case.snippet)]
    else:
        cmd = [sys.executable] + [sub(a) for a in case.argv]
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        stdout, stderr = p.communicate(timeout=timeout)
        rc = p.returncode
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)  # the process group of this case only (collect spawns workers)
        stdout, stderr = p.communicate()
        rc = None
    seconds = time.monotonic() - t0
    status, message, problems = summarize(rc, stdout, stderr, case.snippet is not None,
                                          clean=lambda s: placeholders(s, tmp))
    message = trim(message)
    for e in case.expect:
        if e.lower() not in message.lower():
            problems.append(f"message does not name {e!r}")
    note = ""
    if case.check:
        note, more = CHECKS[case.check](tmp)
        problems += more
    for a in case.absent:
        path = Path(sub(a))
        if path.exists():
            problems.append(f"created {a} before failing")
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    return Result(status, message, seconds, note, problems)


# ----------------------------------------------------------------------------- the table


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _code(text: str) -> str:
    text = _cell(text)
    return f"``{text}``" if "`" in text else f"`{text}`"


LEGEND = """\
Each row is one process started from the repository root with a {timeout} s timeout: a command
(`train.py`, `eval.py`, `python3 -m sim.collect`, `python3 -m experiments.pretrain_backbone`,
`python3 -m cyclic.defect`) or a library call run by `python3 -c` (the exception it raised is
caught and reported).  Files live in a fresh temporary directory, shown as `<tmp>`; the checkout
is shown as `<repo>`.

* **command / call** -- `train.py …` rows also pass `--out <tmp>/train-out --data-dir <tmp>/data
  --backbone <tmp>/backbone.safetensors --cache-dir <tmp>/cache` first (the flags shown after `…`
  come later and win), so nothing outside `<tmp>` is touched; `<tmp>/data-small` holds a 1-demo
  `place` dataset (`sim.collect --episodes 1`); `<tmp>/policy` is a tiny valid policy directory (`tools.robustness.tiny_policy()`:
  equiactor, C_4, horizon 4, saved with `save_pretrained`); the `policy-*` directories are copies
  of it with one thing broken.
* **exit status or exception type** -- `exit 2` is an argparse usage error, `exit 1` a
  `SystemExit` with a message; for `python3 -c` rows, the exception's type.
* **error message** -- the first line of the error (for argparse errors the text after
  `error:`), trimmed to {chars} characters.
* **s** -- seconds from process start to exit, including interpreter and `torch` import (about
  2-3 s on its own for the torch-importing commands; `sim.collect` imports no torch).  This column
  and the date above are the only things that change between runs.

A row passes when the process fails, with a one-line error (no raw traceback), before any long
work (nothing printed on stdout, no progress bar), leaves nothing behind, and the message names
what is wrong; rows that do not are listed under **Findings** below the table.
"""


def render(cases: list[tuple[int, Case]], results: list[Result], quick: bool, command: str) -> str:
    today = datetime.date.today().isoformat()
    mode = f"quick subset, {len(cases)} of {len(CASES)} cases" if quick else f"{len(cases)} cases"
    lines = ["# Robustness: bad inputs and their errors", "",
             f"Generated by `{command}` on {today} ({mode}).", "",
             LEGEND.format(timeout=TIMEOUT_S, chars=MSG_CHARS).rstrip(), "",
             "| # | what was tried | command / call | exit status or exception type | error message | s |",
             "|---|---|---|---|---|---|"]
    for (i, case), r in zip(cases, results):
        what = case.what + (f" — {r.note}" if r.note else "")
        lines.append(f"| {i} | {_cell(what)} | {_code(case.shown())} | {_cell(r.status)} | "
                     f"{_cell(r.message)} | {r.seconds:.1f} |")
    lines += ["", "## Findings", ""]
    bad = [(i, c, r) for (i, c), r in zip(cases, results) if r.problems]
    if not bad:
        lines.append("None: every bad input above got a clear, early error naming what is wrong.")
    for i, c, r in bad:
        lines.append(f"* **#{i} {_cell(c.what)}**: {_cell('; '.join(r.problems))}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m tools.robustness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None,
                    help=f"markdown file to write (default: {DEFAULT_OUT}; with --quick: stdout)")
    ap.add_argument("--quick", action="store_true", help="run only the fast subset (for the test)")
    a = ap.parse_args(argv)
    out = a.out if a.out is not None else (None if a.quick else DEFAULT_OUT)
    cases = [(i, c) for i, c in enumerate(CASES, 1) if c.quick or not a.quick]
    command = "python3 -m tools.robustness" + (" --quick" if a.quick else "") + \
              (f" --out {a.out}" if a.out is not None and not a.quick else "")
    results = []
    t_all = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="robustness-") as d:
        tmp = Path(d)
        done: set[str] = set()
        for i, case in cases:
            for s in case.setup:
                if s not in done:
                    SETUPS[s](tmp)
                    done.add(s)
            r = run_case(case, tmp)
            results.append(r)
            flag = "ok" if not r.problems else "CHECK: " + "; ".join(r.problems)
            print(f"[{i:>2}/{len(CASES)}] {case.what}: {r.status} in {r.seconds:.1f}s -- {flag}",
                  file=sys.stderr, flush=True)
    text = render(cases, results, a.quick, command)
    if out is None or out == "-":
        sys.stdout.write(text)
    else:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    n_bad = sum(bool(r.problems) for r in results)
    print(f"{len(results)} cases in {time.monotonic() - t_all:.0f}s, {n_bad} with findings"
          + (f" -> {out}" if out not in (None, "-") else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
