"""Reliability of sim's dataset writing and reading: no deletion of files the collector did not
write, digest-protected index and shards, argument checking before any collection, and
fault injection (kill -9 at several points, disk full part-way through a write, truncated and
bit-flipped files).

Everything collects the ``place`` task at 16 px with one worker and 2 episodes per shard
(about 0.5 s per episode), so the whole file runs in well under a minute on 2 cores."""
import errno
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import safeio
import sim
from sim import data as D
from sim.collect import collect, main, narrow_kwargs, scene_frames

REPO = Path(__file__).resolve().parents[1]
TASK, N_EP, PER, IMG = "place", 5, 2, 16
CLI = ["--task", TASK, "--episodes", str(N_EP), "--workers", "1",
       "--episodes-per-shard", str(PER), "--image-size", str(IMG)]


def _collect(out, episodes=N_EP, **kw):
    return collect(TASK, episodes, out, image_size=IMG, workers=1, episodes_per_shard=PER,
                   progress=False, **kw)


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """An uninterrupted run: (root, index)."""
    root = tmp_path_factory.mktemp("ref") / "place"
    s = _collect(root)
    assert s["demos"] == N_EP and s["failures"] == 0
    return root, D.read_index(root)


def _copy(ref, tmp_path, name="copy"):
    dst = tmp_path / name
    shutil.copytree(ref[0], dst)
    return dst


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _names(root):
    return sorted(os.listdir(root))


def _assert_good_state(root):
    """What an index names is there and verifies; the index itself carries a digest."""
    root = Path(root)
    if not (root / "index.json").exists():
        assert not [n for n in _names(root) if n.endswith(".safetensors")], _names(root)
        return None
    raw = json.loads((root / "index.json").read_text())
    assert "sha256" in raw, "index.json is not digest-protected"
    idx = D.read_index(root)
    for s in idx["shards"]:
        sh = D.read_shard(root / s["file"], s["sha256"])
        assert sorted(set(sh["episode"].tolist())) == sorted(s["episodes"])
    if idx["episodes"]:
        assert D.DemoDataset(root).num_episodes == len(idx["episodes"])
    return idx


# ----------------------------------------------------------------------------- 1. no deletion of others' files
@pytest.mark.parametrize("case", ["ours_plus_foreign", "no_index_foreign", "foreign_index", "subdir"])
def test_foreign_directory_is_refused_and_left_untouched(ref, tmp_path, case):
    out = tmp_path / "out"
    if case == "ours_plus_foreign":
        out = _copy(ref, tmp_path, "out")
        planted = {"notes.tmp": b"mine", "model.safetensors": b"weights", "README.md": b"hi"}
    elif case == "no_index_foreign":
        out.mkdir()
        planted = {"model.safetensors": b"weights", "x.tmp": b"scratch"}
    elif case == "foreign_index":
        out.mkdir()
        planted = {"index.json": b'{"format": "something-else", "files": []}'}
    else:
        out = _copy(ref, tmp_path, "out")
        (out / "runs").mkdir()
        planted = {}
    for n, b in planted.items():
        (out / n).write_bytes(b)
    before = {n: (out / n).read_bytes() for n in _names(out) if (out / n).is_file()}
    with pytest.raises(D.DatasetError) as ei:
        _collect(out)
    msg = str(ei.value)
    assert str(out) in msg
    for n in planted if case != "foreign_index" else []:
        assert n in msg
    if case == "subdir":
        assert "runs" in msg
    after = {n: (out / n).read_bytes() for n in _names(out) if (out / n).is_file()}
    assert after == before  # nothing deleted, nothing written


def test_cli_refuses_a_foreign_directory_without_a_traceback(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "photo.png").write_bytes(b"png")
    with pytest.raises(SystemExit) as ei:
        main(CLI + ["--out", str(out)])
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "photo.png" in err and str(out) in err and "Traceback" not in err
    assert _names(out) == ["photo.png"]


def test_own_leftovers_are_kept_or_overwritten_never_deleted(ref, tmp_path):
    """A dead run's temp files (both the old ``NAME.tmp`` and safeio's ``.NAME.XXXX.tmp``) stay;
    a dead run's unindexed shard is overwritten by the shard of the same name, atomically."""
    out = _copy(ref, tmp_path)
    temps = [".shard_00003.safetensors.k2j_9x.tmp", "shard_00003.safetensors.tmp", ".index.json.ab12cd.tmp"]
    for n in temps:
        (out / n).write_bytes(b"partial")
    (out / "shard_00003.safetensors").write_bytes(b"garbage from a dead run")
    s = _collect(out, episodes=N_EP + 2)
    assert s["new_episodes"] == 2 and s["demos"] == N_EP + 2
    for n in temps:
        assert (out / n).read_bytes() == b"partial"
    assert sorted(s["leftover_files"]) == sorted(temps)
    idx = _assert_good_state(out)
    assert [x["file"] for x in idx["shards"]][-1] == "shard_00003.safetensors"
    assert idx["shards"][:3] == ref[1]["shards"]


def test_empty_existing_directory_is_fine(tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    s = _collect(out, episodes=1)
    assert s["demos"] == 1 and set(_names(out)) == {"index.json", "shard_00000.safetensors"}


def test_atomic_write_is_the_only_writer():
    """sim.data writes through safeio (unique temp names, own cleanup only)."""
    assert not hasattr(D, "_atomic_write_bytes")
    src = (REPO / "sim" / "data.py").read_text() + (REPO / "sim" / "collect.py").read_text()
    assert ".unlink(" not in src and "os.remove" not in src and "rmtree" not in src


# ----------------------------------------------------------------------------- 2. checksums
def test_index_is_digest_protected(ref, tmp_path):
    out = _copy(ref, tmp_path)
    p = out / "index.json"
    raw = json.loads(p.read_text())
    assert len(raw.get("sha256", "")) == 64 and raw["version"] == D.VERSION
    assert issubclass(D.DatasetError, safeio.IntegrityError)
    raw["episodes"][0]["seed"] = 12345  # valid JSON, edited content
    p.write_text(json.dumps(raw, indent=1))
    with pytest.raises(D.DatasetError, match="index.json"):
        D.read_index(out)
    with pytest.raises(D.DatasetError, match="index.json"):
        D.DemoDataset(out)
    del raw["sha256"]  # a current-version index without its digest is refused
    p.write_text(json.dumps(raw, indent=1))
    with pytest.raises(D.DatasetError, match="index.json.*digest"):
        D.read_index(out)


def test_legacy_index_without_digest_is_accepted(ref, tmp_path):
    """Version-1 indexes (written before the digest existed) are read; their shards are still
    checked against the sha256 in the index; resuming one rewrites it with a digest."""
    out = _copy(ref, tmp_path)
    raw = json.loads((out / "index.json").read_text())
    del raw["sha256"]
    raw["version"] = 1
    raw["shards"] = raw["shards"][:2]
    raw["episodes"] = raw["episodes"][:4]
    (out / "index.json").write_text(json.dumps(raw, indent=1))
    (out / "shard_00002.safetensors").unlink()
    assert D.read_index(out)["version"] == 1
    assert D.DemoDataset(out).num_episodes == 4
    _collect(out)
    assert D.read_index(out) == ref[1]


def test_shards_carry_their_own_digest(ref):
    """read_shard without the index's sha256 still verifies (the safeio digest in the metadata);
    safeio itself can verify a shard."""
    p = ref[0] / "shard_00000.safetensors"
    assert safeio.read_safetensors_metadata(p)["format"] == D.FORMAT
    assert D.read_shard(p)["top"].shape[1:] == (IMG, IMG, 3)


# ----------------------------------------------------------------------------- 3. bad input
BAD = [
    (dict(episodes=0), "--episodes.*0"),
    (dict(episodes=-3), "--episodes.*-3"),
    (dict(episodes=2.5), "--episodes.*2.5"),
    (dict(task="juggle"), "--task.*juggle"),
    (dict(image_size=0), "--image-size.*0"),
    (dict(image_size=-16), "--image-size.*-16"),
    (dict(image_size=100_000), "--image-size.*100000"),
    (dict(workers=0), "--workers.*0"),
    (dict(workers=-1), "--workers.*-1"),
    (dict(episodes_per_shard=0), "--episodes-per-shard.*0"),
    (dict(seed_start=-1), "--seed-start.*-1"),
    (dict(control="joint"), "--control.*joint"),
    (dict(env_kwargs={"sector": [1.0, 0.5]}), "--sector"),
    (dict(env_kwargs={"sector": [0.5, 0.5]}), "--sector"),
    (dict(env_kwargs={"sector": [0.0, 7.0]}), "--sector"),
    (dict(env_kwargs={"yaw_range": [0.3, -0.3]}), "--yaw-range"),
    (dict(env_kwargs={"yaw_range": [0.0, float("nan")]}), "--yaw-range"),
    (dict(env_kwargs={"start_radius": 0.25}), r"--start-radius.*\[0, 0\.2\].*0\.25"),
    (dict(env_kwargs={"start_radius": -0.01}), "--start-radius"),
    (dict(env_kwargs={"colour": "red"}), "colour"),
]


@pytest.mark.parametrize("kw,pattern", BAD, ids=[f"{i}-{list(k)[0]}" for i, (k, _) in enumerate(BAD)])
def test_collect_rejects_bad_arguments_before_collecting(tmp_path, kw, pattern):
    out = tmp_path / "out"
    args = dict(task=TASK, episodes=1, out=out, image_size=IMG, workers=1, episodes_per_shard=PER,
                progress=False)
    args.update(kw)
    with pytest.raises(ValueError, match=pattern):
        collect(**args)
    assert not out.exists()  # refused before anything was created


CLI_BAD = [
    (["--episodes", "0"], "--episodes"),
    (["--task", "juggle"], "--task"),
    (["--image-size", "0"], "--image-size"),
    (["--image-size", "5000"], "--image-size"),
    (["--workers", "0"], "--workers"),
    (["--episodes-per-shard", "0"], "--episodes-per-shard"),
    (["--seed-start", "-5"], "--seed-start"),
    (["--sector", "90", "10"], "--sector"),
    (["--sector", "0", "400"], "--sector"),
    (["--yaw-range", "10", "10"], "--yaw-range"),
    (["--start-radius", "0.5"], "--start-radius"),
    (["--control", "joint"], "--control"),
]


@pytest.mark.parametrize("extra,flag", CLI_BAD, ids=[" ".join(e) for e, _ in CLI_BAD])
def test_cli_bad_arguments_are_argparse_errors(tmp_path, capsys, extra, flag):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as ei:
        main(CLI + ["--out", str(out)] + extra)
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and flag in err and extra[-1] in err and "Traceback" not in err
    assert not out.exists()


def test_cli_help_shows_every_flag_with_its_default():
    r = subprocess.run([sys.executable, "-m", "sim.collect", "--help"], cwd=REPO, env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    text = r.stdout
    opts = text[text.index("options:"):]
    blocks, cur = [], None
    for line in opts.splitlines()[1:]:
        if line.startswith("  -"):
            cur = [line]
            blocks.append(cur)
        elif cur is not None:
            cur.append(line)
    flags = {b[0].split()[0].rstrip(",") for b in blocks}
    for f in ("--task", "--episodes", "--out", "--control", "--image-size", "--workers", "--seed-start",
              "--episodes-per-shard", "--sector", "--yaw-range", "--start-radius", "--json"):
        assert f in flags, f
    for b in blocks:
        flag = b[0].split()[0].rstrip(",")
        if flag in ("-h", "--help"):
            continue
        block = " ".join(b)
        assert "default" in block or "required" in block, block


# ----------------------------------------------------------------------------- 4a. kill -9
def _popen(out, tmp_path, tag, prefix=()):
    log = open(tmp_path / f"{tag}.log", "wb")
    cmd = [sys.executable, *prefix] if prefix else [sys.executable, "-m", "sim.collect"]
    p = subprocess.Popen(cmd + CLI + ["--out", str(out)], cwd=tmp_path, env=_env(), stdout=log, stderr=log)
    return p, log


def _run_cli(out, tmp_path, tag="rerun", prefix=()):
    p, log = _popen(out, tmp_path, tag, prefix)
    rc = p.wait(timeout=300)
    log.close()
    return rc, (tmp_path / f"{tag}.log").read_text(errors="replace")


def _shards_in_index(out):
    try:
        return len(json.loads((out / "index.json").read_text())["shards"])
    except Exception:
        return -1


def _kill_when(out, tmp_path, cond, tag):
    p, log = _popen(out, tmp_path, tag)
    t0 = time.time()
    try:
        while p.poll() is None and time.time() - t0 < 120:
            if cond(time.time() - t0):
                p.send_signal(signal.SIGKILL)
                break
            time.sleep(0.005)
        rc = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
        log.close()
    return rc


def _check_kill_then_resume(ref, tmp_path, cond, tag, want_shards=None):
    out = tmp_path / tag
    rc = _kill_when(out, tmp_path, cond, tag)
    assert rc == -signal.SIGKILL, (rc, (tmp_path / f"{tag}.log").read_text(errors="replace"))
    idx = _assert_good_state(out)
    if want_shards is not None:
        assert idx is not None and len(idx["shards"]) == want_shards
    if idx is not None:   # what was committed is a prefix of the uninterrupted run
        assert idx["shards"] == ref[1]["shards"][:len(idx["shards"])]
    rc, log = _run_cli(out, tmp_path, tag + "-rerun")
    assert rc == 0, log
    _assert_good_state(out)
    assert D.read_index(out) == ref[1]   # same episodes, same shards, same digests


def test_kill9_during_first_shard_and_between_shards(ref, tmp_path):
    """kill -9 of the CLI while the first shard's episodes run, and right after a shard was
    committed (the next shard's episodes running); each time the committed state verifies and
    the rerun ends with exactly the uninterrupted run's dataset."""
    rnd = random.Random(1234)
    delay = rnd.uniform(0.05, 0.5)
    first = {"t": None}

    def during_first(t):  # a random moment after the writer opened the directory
        if first["t"] is None and (tmp_path / "first" / "index.json").exists():
            first["t"] = t
        return first["t"] is not None and t - first["t"] > delay

    _check_kill_then_resume(ref, tmp_path, during_first, "first")
    _check_kill_then_resume(ref, tmp_path, lambda t: _shards_in_index(tmp_path / "between") >= 1,
                            "between", want_shards=1)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_kill9_at_random_times(ref, tmp_path, seed):
    delay = random.Random(seed).uniform(1.0, 3.0)  # startup ~0.9 s, the whole run ~3.5 s
    out = tmp_path / "r"
    rc = _kill_when(out, tmp_path, lambda t: t > delay, "r")
    if rc != -signal.SIGKILL:  # pragma: no cover - the run finished before the kill
        assert rc == 0
    _assert_good_state(out)
    rc, log = _run_cli(out, tmp_path)
    assert rc == 0, log
    assert D.read_index(out) == ref[1]


SELF_KILL = r"""
import os, signal, sys
import safeio
target, nth, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
real, seen = safeio.atomic_write, [0]
def patched(path, data):
    if os.path.basename(str(path)) != target:
        return real(path, data)
    seen[0] += 1
    if seen[0] == nth and mode == "mid-write":
        def partial(tmp):
            with open(tmp, "wb") as f:
                f.write(data[: len(data) // 2]); f.flush(); os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
        return real(path, partial)
    r = real(path, data)
    if seen[0] == nth and mode == "after-replace":
        os.kill(os.getpid(), signal.SIGKILL)
    return r
safeio.atomic_write = patched
sys.argv = sys.argv[:1] + sys.argv[4:]
import sim.collect
sim.collect.main()
"""


@pytest.mark.parametrize("target,nth,mode,committed", [
    ("shard_00001.safetensors", 1, "mid-write", 1),      # half a shard in the temp file
    ("shard_00001.safetensors", 1, "after-replace", 1),  # shard in place, index not yet updated
    ("index.json", 3, "mid-write", 1),                   # half an index in the temp file
])
def test_kill9_at_exact_points_of_a_write(ref, tmp_path, target, nth, mode, committed):
    out = tmp_path / "out"
    rc, log = _run_cli(out, tmp_path, "killed", prefix=("-c", SELF_KILL, target, str(nth), mode))
    assert rc == -signal.SIGKILL, log
    idx = _assert_good_state(out)
    assert len(idx["shards"]) == committed
    temps = [n for n in _names(out) if n.endswith(".tmp")]
    assert len(temps) == (1 if mode == "mid-write" else 0), _names(out)
    if mode == "after-replace":
        assert (out / target).exists()  # written, not indexed
    rc, log = _run_cli(out, tmp_path)
    assert rc == 0, log
    assert D.read_index(out) == ref[1]
    for n in temps:   # the dead run's temp file is not the rerun's to delete; it is reported
        assert (out / n).exists() and n in log


# ----------------------------------------------------------------------------- 4b. disk full
def _disk_full_on(monkeypatch, target, nth):
    real, seen = safeio.atomic_write, [0]

    def patched(path, data):
        if Path(path).name != target:
            return real(path, data)
        seen[0] += 1
        if seen[0] != nth:
            return real(path, data)

        def half_then_full(tmp):
            with open(tmp, "wb") as f:
                f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, half_then_full)

    monkeypatch.setattr(safeio, "atomic_write", patched)


@pytest.mark.parametrize("target,nth", [("shard_00001.safetensors", 1), ("index.json", 3)])
def test_disk_full_leaves_previous_state_and_resumes(ref, tmp_path, monkeypatch, target, nth):
    out = tmp_path / "out"
    _disk_full_on(monkeypatch, target, nth)
    with pytest.raises(OSError) as ei:
        _collect(out)
    assert ei.value.errno == errno.ENOSPC
    assert "disk full" in str(ei.value) and str(out / target) in str(ei.value)
    idx = _assert_good_state(out)
    assert idx["shards"] == ref[1]["shards"][:1]
    assert not [n for n in _names(out) if n.endswith(".tmp")], _names(out)
    monkeypatch.undo()
    s = _collect(out)
    assert s["demos"] == N_EP and D.read_index(out) == ref[1]


def test_cli_reports_disk_full_without_a_traceback(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    _disk_full_on(monkeypatch, "shard_00000.safetensors", 1)
    with pytest.raises(SystemExit) as ei:
        main(CLI[:3] + ["2"] + CLI[4:] + ["--out", str(out)])
    assert ei.value.code == 1
    err = capsys.readouterr().err
    assert "disk full" in err and "shard_00000.safetensors" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- 4c. corrupted files
def _flip(p, pos, bit=0):
    raw = bytearray(p.read_bytes())
    raw[pos] ^= 1 << bit
    p.write_bytes(bytes(raw))


@pytest.mark.parametrize("what", ["truncate", "flip"])
def test_corrupted_shard_raises_naming_the_file(ref, tmp_path, what):
    out = _copy(ref, tmp_path)
    name = "shard_00001.safetensors"
    p = out / name
    good = p.read_bytes()
    sha = {s["file"]: s["sha256"] for s in ref[1]["shards"]}[name]
    n = len(good)
    rnd = random.Random(7)
    points = ([0, 4, 8, 9, 100, n // 3, n // 2, n - 1] if what == "truncate"
              else [0, 3, 7, 8, 20, 60] + rnd.sample(range(n), 12))
    for pt in points:
        if what == "truncate":
            p.write_bytes(good[:pt])
        else:
            p.write_bytes(good)
            _flip(p, pt, pt % 8)
        for label, fn in (("read_shard", lambda: D.read_shard(p)),
                          ("read_shard+sha", lambda: D.read_shard(p, sha)),
                          ("DemoDataset", lambda: D.DemoDataset(out))):
            with pytest.raises(D.DatasetError, match=name):
                fn()
    p.write_bytes(good)
    assert D.DemoDataset(out).num_episodes == N_EP


@pytest.mark.parametrize("what", ["truncate", "flip"])
def test_corrupted_index_raises_naming_the_file(ref, tmp_path, what):
    out = _copy(ref, tmp_path)
    p = out / "index.json"
    good = p.read_bytes()
    n = len(good)
    rnd = random.Random(11)
    points = [0, 1, n // 2, n - 2] if what == "truncate" else rnd.sample(range(n), 60)
    raised = 0
    for pt in points:
        if what == "truncate":
            p.write_bytes(good[:pt])
        else:
            p.write_bytes(good)
            _flip(p, pt, rnd.randrange(8))
        for fn in (lambda: D.read_index(out), lambda: D.DemoDataset(out)):
            try:
                got = fn()
            except D.DatasetError as e:
                assert "index.json" in str(e), e
                raised += 1
            else:  # only a flip that leaves the content the same (e.g. '1e-05' -> '1E-05') passes
                assert what == "flip"
                if isinstance(got, dict):
                    assert got == ref[1]
    assert raised >= len(points)  # at least one reader refused each corruption, normally both


# ----------------------------------------------------------------------------- 5. the rest of sim/
@pytest.mark.parametrize("kw", [dict(horizon=0), dict(horizon=-2), dict(horizon=2.5), dict(horizon=True),
                                dict(obs_window=0), dict(data_fraction=0.0), dict(data_fraction=1.5),
                                dict(data_fraction=float("nan")), dict(data_fraction=-0.1),
                                dict(control="joint")])
def test_dataset_rejects_bad_arguments(ref, kw):
    with pytest.raises(ValueError, match=list(kw)[0]):
        D.DemoDataset(ref[0], **kw)


@pytest.mark.parametrize("kw,pattern", [
    (dict(n=0), "n must"), (dict(n=2.5), "n must"), (dict(image_size=0), "image_size"),
    (dict(image_size=4096), "image_size"), (dict(heights=(0.5, 0.6)), "heights"),
    (dict(heights=(0.2, 0.1)), "heights"), (dict(heights=(0.1,)), "heights"),
    (dict(seed_start=-1), "seed"), (dict(env_kwargs={"sector": [1.0, 0.0]}), "sector"),
])
def test_scene_frames_rejects_bad_arguments(kw, pattern):
    args = dict(task=TASK, n=2, image_size=IMG)
    args.update(kw)
    with pytest.raises(ValueError, match=pattern):
        scene_frames(**args)


@pytest.mark.parametrize("kw", [dict(sector_deg=[0, 90, 180]), dict(sector_deg=[90, 0]),
                                dict(yaw_range_deg=[10, 10]), dict(yaw_range_deg=[0, float("inf")]),
                                dict(sector_deg=[0, 720])])
def test_narrow_kwargs_rejects_bad_ranges(kw):
    with pytest.raises(ValueError):
        narrow_kwargs(**kw)


def test_narrow_kwargs_still_converts_degrees():
    kw = narrow_kwargs([0, 180], [0, 90])
    assert kw == {"sector": [0.0, math.pi], "yaw_range": [0.0, math.pi / 2]}


def test_index_structure_is_validated(ref, tmp_path):
    """A digest proves integrity, not that the index makes sense: shard names must be plain
    shard_NNNNN.safetensors names (no path outside the dataset), episodes must name listed shards."""
    out = _copy(ref, tmp_path)
    good = D.read_index(out)
    for edit, pattern in (
            (lambda i: i["shards"][0].__setitem__("file", "../../etc/passwd"), "shard"),
            (lambda i: i["episodes"][0].__setitem__("shard", "shard_00042.safetensors"), "shard_00042"),
            (lambda i: i["episodes"][1].__setitem__("id", i["episodes"][0]["id"]), "episode"),
            (lambda i: i["episodes"][0].__setitem__("length", 0), "length"),
            (lambda i: i.__setitem__("version", 99), "version"),
            (lambda i: i.pop("shards"), "shards")):
        bad = json.loads(json.dumps(good))
        edit(bad)
        safeio.write_json(out / "index.json", bad)   # a valid digest over nonsense
        with pytest.raises(D.DatasetError, match=pattern):
            D.read_index(out)


def test_shard_contents_are_checked(tmp_path):
    p = tmp_path / "shard_00000.safetensors"
    N = 3
    arrays = {"top": np.zeros((N, 8, 8, 3), np.uint8), "wrist": np.zeros((N, 8, 8, 3), np.uint8),
              "state": np.zeros((N, 6), np.float32), "actions_relative": np.zeros((N, 5), np.float32),
              "actions_absolute": np.zeros((N, 6), np.float32), "focus_xy": np.zeros((N, 2, 2), np.float32),
              "object_pos": np.zeros((N, 2, 3), np.float32), "object_yaw": np.zeros((N, 2), np.float32),
              "episode": np.zeros(N, np.int64), "step": np.arange(N, dtype=np.int64)}
    D.write_shard(p, arrays)
    assert D.read_shard(p)["state"].shape == (N, 6)
    for k, v in (("state", np.zeros((N, 7), np.float32)), ("wrist", np.zeros((N + 1, 8, 8, 3), np.uint8)),
                 ("top", np.zeros((N, 8, 8), np.uint8))):
        D.write_shard(p, {**arrays, k: v})
        with pytest.raises(D.DatasetError, match=f"shard_00000.*{k}"):
            D.read_shard(p)
    D.write_shard(p, {k: v for k, v in arrays.items() if k != "focus_xy"})
    with pytest.raises(D.DatasetError, match="focus_xy"):
        D.read_shard(p)


def test_datasets_of_different_image_sizes_are_refused_together(ref, tmp_path):
    other = tmp_path / "big"
    collect(TASK, 1, other, image_size=24, workers=1, progress=False)
    with pytest.raises(D.DatasetError, match="image"):
        D.DemoDataset([ref[0], other])


def test_in_process_collection_closes_its_env(tmp_path):
    _collect(tmp_path / "x", episodes=1)
    assert sim.collect._ENV is None


def test_worker_env_failure_is_reported_not_retried():
    """A pool initializer that raises makes multiprocessing respawn workers forever; the
    worker records the error and the first episode reports it."""
    try:
        sim.collect._init(TASK, "relative", IMG, {"start_radius": 5.0})
        with pytest.raises(RuntimeError, match="start_radius"):
            sim.collect._run(0)
    finally:
        sim.collect._close_env()


def test_writer_checks_its_arguments(tmp_path):
    with pytest.raises(ValueError, match="episodes_per_shard"):
        D.DemoWriter(tmp_path / "w", TASK, "relative", IMG, 10, episodes_per_shard=0)
    assert not (tmp_path / "w").exists()


def test_concurrent_writer_is_refused(tmp_path):
    w = D.DemoWriter(tmp_path / "w", TASK, "relative", IMG, 10, episodes_per_shard=PER)
    try:
        with pytest.raises(D.DatasetError, match="another"):
            D.DemoWriter(tmp_path / "w", TASK, "relative", IMG, 10, episodes_per_shard=PER)
    finally:
        w.close()
    D.DemoWriter(tmp_path / "w", TASK, "relative", IMG, 10, episodes_per_shard=PER).close()
