"""Print RESULTS.md's tables (markdown) from the JSON files ``experiments/reproduce.sh`` writes.

    python3 -m experiments.results_tables [--dir docs/results] [--runs runs] [--plots docs/results]

Nothing here is typed in by hand: every cell comes from an ``eval.py ... --json`` output
(success counts with Wilson 95% intervals, success per rotation angle, epsilon_eq), and the
training wall time from the run's ``metrics.jsonl`` (or its copy in ``DIR/metrics/``).  Missing results print as "-".
"""
import argparse
import json
from pathlib import Path

from models.policy import FOCUS_SCALE
from sim.rollout import wilson

VARIANTS = (("baseline", "GR00T-style baseline"), ("equiactor", "baseline + EquiActor"), ("equivla", "EquiVLA"))


def load(d: Path, name):
    f = d / name
    return json.loads(f.read_text()) if f.exists() and f.stat().st_size else None


def success_of(d, run, task=None):
    """(successes, episodes) of run on all its tasks (or only on ``task``), or None."""
    j = load(d, f"success-{run}.json")
    if not j:
        return None
    r = next(iter(j["results"].values()))
    if task is not None:
        r = r["tasks"].get(task)
        if r is None:
            return None
    return r["successes"], r["episodes"]


def pooled(parts):
    ok = [x for x in parts if x]
    return (sum(x[0] for x in ok), sum(x[1] for x in ok)) if ok else None


RUNS = Path("runs")
ARCHIVE = Path("docs/results/metrics")


def metrics_file(run):
    """(path, finished) of a run's metrics log: ``RUNS/run/metrics.jsonl`` while the run is on
    this machine (finished once its final ``policy/`` exists), else the copy
    ``experiments/lib.sh`` archives in ``ARCHIVE/run.jsonl`` when a run finishes; (None, False) if neither."""
    m = RUNS / run / "metrics.jsonl"
    if m.exists():
        return m, (RUNS / run / "policy" / "manifest.json").exists()
    a = ARCHIVE / f"{run}.jsonl"
    return (a, True) if a.exists() else (None, False)


def metrics_rows(run):
    """The rows of the run's metrics log (one dict per logged step), [] if absent."""
    m, _ = metrics_file(run)
    return [json.loads(x) for x in m.read_text().splitlines() if x.strip()] if m else []


def train_time(run):
    """Training-loop seconds from metrics.jsonl; a killed-and-resumed run restarts its clock,
    so the segments are summed (marked with the number of segments).  A run without its final
    ``policy/`` is still training (or was stopped): its time is marked unfinished."""
    rows = metrics_rows(run)
    if not rows:
        return "-"
    total, segments, last = 0.0, 1, 0.0
    for r in rows:
        if r["time"] < last:  # clock restarted: a resume
            total, segments = total + last, segments + 1
        last = r["time"]
    total += last
    done = metrics_file(run)[1]
    return (f"{total:.0f} s" + (f" ({segments} segments, resumed)" if segments > 1 else "")
            + ("" if done else f" (unfinished, step {rows[-1]['step']})"))


def end_losses(run, last=10):
    """"focus / flow (step N)": the auxiliary focus loss (keypoints -> xy of the named object
    and its destination) and the flow-matching loss, averaged over the last ``last`` rows of the
    run's metrics.jsonl; "-" if the run has no such log."""
    rows = metrics_rows(run)
    if not rows or "focus_loss" not in rows[-1]:
        return "-"
    tail = rows[-last:]
    return (f"{sum(r['focus_loss'] for r in tail) / len(tail):.5f} / {sum(r['loss'] for r in tail) / len(tail):.4f}"
            f" (step {rows[-1]['step']})")


def end_mean(run, key, last=10):
    """Mean of ``key`` over the last ``last`` rows of the run's metrics log that have it, or None."""
    vals = [r[key] for r in metrics_rows(run) if key in r][-last:]
    return sum(vals) / len(vals) if vals else None


def focus_table(d, tasks, seed=1):
    """Open-loop focus diagnostic of the four-task runs (``focus-all-V-sS-TASK.json``, printed by
    ``python3 -m experiments.diagnostics.diagnose_policy --data data/TASK-heldout``): median error of the focus head's
    object prediction on held-out frames, and the median distance it moves when each frame gets
    another frame's instruction (cm)."""
    rows = {v: {t: load(d, f"focus-all-{v}-s{seed}-{t}.json") for t in tasks} for v, _ in VARIANTS}
    if not any(j for r in rows.values() for j in r.values()):
        return
    print(f"\nWhere the focus head puts the named object (four-task runs, seed {seed}; 256 held-out frames per "
          "task; medians in cm: error with the true instruction / shift when the instruction is swapped "
          "for another frame's):\n")
    print("| method | " + " | ".join(f"`{t}`" for t in tasks) + " |\n|---|" + "---|" * len(tasks))
    for v, name in VARIANTS:
        cells = []
        for t in tasks:
            j = rows[v][t]
            cells.append("-" if not j else f"{100 * j['focus_err_object_m']:.1f} / "
                         + (f"{100 * j['focus_shift_swapped_object_m']:.1f}" if "focus_shift_swapped_object_m" in j
                            else "(one instruction)"))
        print(f"| {name} | " + " | ".join(cells) + " |")


def cell(ks):
    if ks is None:
        return "-"
    k, n = ks
    lo, hi = wilson(k, n)
    return f"{k}/{n} = {100 * k / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def angle_table(d, kind, title, episodes=10, away=()):
    """Success per angle of ``{kind}-narrow-{variant}.json``, with the mean and the total count
    (``episodes`` per angle, as ``experiments/reproduce.sh`` runs them); with ``away`` given, also the
    count over the angles not in ``away`` (the orientations away from the training range)."""
    names = list(VARIANTS) + ([("grounded", "EquiVLA, grounded (the main job's configuration)")]
                              if load(d, f"{kind}-narrow-grounded.json") else [])
    rows = {v: load(d, f"{kind}-narrow-{v}.json") for v, _ in names}
    angles = next((list(next(iter(r["success_rate"].values())).keys()) for r in rows.values() if r), None)
    print(f"\n### {title}\n")
    if not angles:
        print("(not produced yet)")
        return
    far = [a for a in angles if float(a) not in away]
    extra = [f"successes away from {', '.join(f'{x:g}' for x in away)} deg"] if away else []
    print("| " + " | ".join(["method"] + [f"{a} deg" for a in angles] + ["mean", "successes"] + extra) + " |")
    print("|---|" + "---|" * (len(angles) + 2 + len(extra)))
    for v, name in names:
        r = rows[v]
        if not r:
            print(f"| {name} | " + " | ".join("-" for _ in angles) + " | - | - |" + " - |" * len(extra))
            continue
        sr = next(iter(r["success_rate"].values()))
        k = {a: round(sr[a] * episodes) for a in angles}
        far_cell = [f" {sum(k[a] for a in far)}/{episodes * len(far)} |"] if away else []
        print(f"| {name} | " + " | ".join(f"{100 * sr[a]:.0f}%" for a in angles)
              + f" | {100 * sum(sr.values()) / len(angles):.1f}% | {sum(k.values())}/{episodes * len(angles)} |"
              + "".join(far_cell))


def _table_rotation50(d: Path) -> None:
    """Table 2b: the grounded EquiVLA trained narrow, 50 episodes per angle, both training seeds;
    each angle's success against the 0-degree (in-distribution) one (issue 20: within 15 points)."""
    rows = [(s, load(d, f"rotation50-narrow-grounded{'' if s == 0 else '-s1'}.json")) for s in (0, 1)]
    if not any(j for _, j in rows):
        return
    print("\n### 2b. Rotation generalisation of the grounded EquiVLA (trained narrow), 50 episodes per angle\n")
    angles = None
    for s, j in rows:
        if not j:
            continue
        sr = next(iter(j["success_rate"].values()))
        if angles is None:
            angles = list(sr)
            print("| seed | " + " | ".join(f"{a} deg" for a in angles) + " | successes | worst angle - 0 deg |")
            print("|---|" + "---|" * (len(angles) + 2))
        k = {a: round(sr[a] * 50) for a in angles}
        worst = min(k[a] - k[angles[0]] for a in angles) * 2
        print(f"| {s} | " + " | ".join(f"{k[a]}/50" for a in angles) + f" | {sum(k.values())}/{50 * len(angles)} | "
              f"{worst:+d} points |")


def angle_plot(d, kind, title, out, episodes=10) -> Path | None:
    """The per-angle success of ``{kind}-narrow-{variant}.json`` (``episodes`` per angle, as
    ``angle_table``) as a PNG ``out``, one line per method, Wilson 95% error bars (``sim.plots``);
    None when no result exists yet."""
    from sim.plots import success_vs_angle
    names = list(VARIANTS) + [("grounded", "EquiVLA, grounded")]
    series = {}
    for v, name in names:
        r = load(d, f"{kind}-narrow-{v}.json")
        if r:
            sr = next(iter(r["success_rate"].values()))
            series[name] = {float(a): (round(x * episodes), episodes) for a, x in sr.items()}
    return success_vs_angle(series, out, title=title) if series else None


def _table_place(d: Path) -> None:
    """Table 1: success on ``place`` per variant and seed, pooled, and the training times."""
    print("### 1. Success on `place` (50 evaluation episodes per seed; Wilson 95% CI)\n")
    print("| method | seed 0 | seed 1 | pooled | training loop wall time (s0, s1) |\n|---|---|---|---|---|")
    for v, name in VARIANTS:
        s = [success_of(d, f"place-{v}-s{i}") for i in (0, 1)]
        print(f"| {name} | {cell(s[0])} | {cell(s[1])} | {cell(pooled(s))} | "
              f"{train_time(f'place-{v}-s0')}, {train_time(f'place-{v}-s1')} |")


# four-task runs of the current design (absolute control, 50 recovery demonstrations per task,
# the four-task absolute backbone): run name infix -> table row
ALL_TASK_RUNS = (("baseline-axis-hint", "GR00T-style baseline, current recipe (absolute control, 50 recovery demos "
                                        "per task, long-axis readout + yaw hints)"),
                 ("equiactor-axis-hint", "baseline + EquiActor, current recipe"),
                 ("grounded-axis-hint", "EquiVLA, grounded perception, current recipe"),
                 ("grounded-axis-hint-yrel", "EquiVLA, current recipe + the yaw as a turn from the gripper's "
                                             "(`--yaw-relative`; not adopted: worse on the validation scenes)"),
                 ("grounded-axis-hint-anchor", "EquiVLA, current recipe + the yaw as a turn from the hint's "
                                               "(`--yaw-hint-anchor`; not adopted: worse on the validation scenes)"),
                 ("baseline-axis-hint-axisbb-objects-teacher-anchor",
                  "GR00T-style baseline, the same recipe as the row below (axis-pretrained backbone, "
                  "`--axis-objects --axis-teacher --yaw-hint-anchor`)"),
                 ("equiactor-axis-hint-axisbb-objects-teacher-anchor", "baseline + EquiActor, the same recipe"),
                 ("grounded-axis-hint-axisbb-objects-teacher-anchor",
                  "EquiVLA, current recipe on the axis-pretrained backbone + `--axis-objects --axis-teacher "
                  "--yaw-hint-anchor` (best on the validation scenes)"),
                 ("grounded-axis-hint-axisbb-objects-teacher-anchor-ema",
                  "EquiVLA, the same + a moving average of the weights (`--ema 0.999`)"),
                 ("baseline-axis-hint-axisbb-objects-teacher-anchor-f0.25",
                  "GR00T-style baseline, the axis-backbone recipe on 25% of the demonstrations (`--data-fraction 0.25`)"),
                 ("equiactor-axis-hint-axisbb-objects-teacher-anchor-f0.25", "baseline + EquiActor, the same on 25%"),
                 ("grounded-axis-hint-axisbb-objects-teacher-anchor-f0.25", "EquiVLA, the same on 25%"))
# the same policies on the validation scenes (900,000+), where the recipe's choices are made:
# result-file suffix after the run name -> what differs
VALIDATION_RUNS = (("grounded-axis-hint", "-validation", "EquiVLA, current recipe"),
                   ("grounded-axis-hint-yrel", "-validation", "the same + `--yaw-relative`"),
                   ("grounded-axis-hint-anchor", "-validation", "the same + `--yaw-hint-anchor`"),
                   ("grounded-axis-hint-near", "-validation", "the same + `--axis-near 20`"),
                   ("grounded-axis-hint-near-slow", "-validation", "the same + `--axis-near 20`, experts turning "
                                                                   "at most 0.1 rad per step (`--expert-yaw-rate 0.1`)"),
                   ("grounded-axis-hint-objects", "-validation", "the same + one axis pool per named object, "
                                                                 "one shared axis map (`--axis-objects`)"),
                   ("grounded-axis-hint-teacher", "-validation", "the same + the head trained on hints from the "
                                                                 "true axes (`--axis-teacher`)"),
                   ("grounded-axis-hint-teacher", "-validation-oracle", "diagnostic: `--axis-teacher` evaluated "
                                                                        "with the TRUE axes (`eval.py --axis-oracle`, "
                                                                        "privileged; an upper bound)"),
                   ("grounded-axis-hint-objects-teacher-anchor", "-validation",
                    "the same + `--axis-objects --axis-teacher --yaw-hint-anchor`"),
                   ("grounded-axis-hint-objects-teacher-anchor", "-validation-oracle",
                    "diagnostic: that, evaluated with the TRUE axes (`eval.py --axis-oracle`)"),
                   ("grounded-axis-hint-objects-teacher-anchor-near", "-validation",
                    "the same + `--axis-objects --axis-teacher --yaw-hint-anchor --axis-near 20`"),
                   ("grounded-axis-hint-objects-teacher-anchor-near", "-validation-oracle",
                    "diagnostic: that, evaluated with the TRUE axes (`eval.py --axis-oracle`)"),
                   ("grounded-axis-hint-objects-teacher-anchor-near-open", "-validation",
                    "the same + `--axis-objects --axis-teacher --yaw-hint-anchor --axis-near 20 --axis-near-open`"),
                   ("grounded-axis-hint-objects-teacher-anchor-near-open", "-validation-oracle",
                    "diagnostic: that, evaluated with the TRUE axes (`eval.py --axis-oracle`)"),
                   ("grounded-axis-hint-axisbb", "-validation",
                    "the current recipe on the axis-pretrained backbone (`pretrain_backbone --axis-weight 1`)"),
                   ("grounded-axis-hint-axisbb-objects-teacher-anchor", "-validation",
                    "the same + `--axis-objects --axis-teacher --yaw-hint-anchor` on the axis-pretrained backbone "
                    "(`pretrain_backbone --axis-weight 1`)"),
                   ("grounded-axis-hint", "-validation-n4", "the current recipe, re-planning every 4 steps "
                                                            "(`eval.py --n-action-steps 4`; trained with 8)"),
                   ("grounded-axis-hint-axisbb-objects-teacher-anchor-ema", "-validation",
                    "the axis-backbone runs above with a moving average of the weights (`train.py --ema 0.999`)"),
                   ("grounded-axis-hint-axisbb-objects-teacher-anchor", "-validation-n4",
                    "the axis-backbone runs above, re-planning every 4 steps (`eval.py --n-action-steps 4`)"))


def _table_all_tasks_validation(d: Path, tasks: tuple) -> None:
    """Table 1b, validation scenes: the four-task EquiVLA's recipe choices, both seeds."""
    rows = [(v, suf, name) for v, suf, name in VALIDATION_RUNS
            if any(load(d, f"success-all-{v}-s{i}{suf}.json") for i in (0, 1))]
    if not rows:
        return
    print("\nThe same on the validation scenes (900,000+; `eval.py success --seed-base 900000`), where "
          "the recipe's choices are made (50 episodes per task and seed, the two seeds pooled):\n")
    print("| method | " + " | ".join(f"`{t}`" for t in tasks) + " | all tasks | all tasks, s0 | all tasks, s1 |")
    print("|---|" + "---|" * (len(tasks) + 3))
    for v, suf, name in rows:
        runs = [f"all-{v}-s{i}{suf}" for i in (0, 1)]
        cells = [cell(pooled([success_of(d, r, t) for r in runs])) for t in tasks]
        print(f"| {name} | " + " | ".join(cells) + f" | {cell(pooled([success_of(d, r) for r in runs]))} | "
              + " | ".join(cell(success_of(d, r)) for r in runs) + " |")
    # the auxiliary losses at the end of training (focus, axis, and axis_objects' pool loss; its
    # RMS position error in cm is FOCUS_SCALE * sqrt(2 * loss))
    print("\nTheir auxiliary losses at the end of training (means of the last 10 logged values, `metrics.jsonl`; "
          "pool: `--axis-objects`' pool loss, its RMS position error in cm):\n")
    print("| run | focus s0 | focus s1 | axis s0 | axis s1 | pool s0 | pool s1 |\n|---|---|---|---|---|---|---|")
    fmt = lambda x, p: "-" if x is None else f"{x:.{p}f}"  # noqa: E731
    pool = lambda x: "-" if x is None else f"{x:.4f} ({100 * FOCUS_SCALE * (2 * x) ** 0.5:.1f} cm)"  # noqa: E731
    for v in dict.fromkeys(v for v, _, _ in rows):
        runs = [f"all-{v}-s{i}" for i in (0, 1)]
        print(f"| `{v}` | " + " | ".join([fmt(end_mean(r, "focus_loss"), 5) for r in runs]
                                        + [fmt(end_mean(r, "axis_loss"), 4) for r in runs]
                                        + [pool(end_mean(r, "axis_pool_loss")) for r in runs]) + " |")


def _table_all_tasks(d: Path, tasks: tuple) -> None:
    """Table 1b: the four-task policies per task, pooled and per seed; then their end-of-training
    losses and the focus table."""
    seeds = [i for i in (0, 1) if any(load(d, f"success-all-{v}-s{i}.json") for v, _ in VARIANTS)]
    which = "the two seeds pooled" if len(seeds) == 2 else (f"seed {seeds[0]} only" if seeds else "no seed evaluated yet")
    print("\n### 1b. Every task: one four-task policy per variant and seed "
          f"(50 episodes per task and seed, {which}; Wilson 95% CI)\n")
    print("| method | " + " | ".join(f"`{t}`" for t in tasks) + " | all tasks | all tasks, s0 | all tasks, s1 "
          "| training loop wall time (s0, s1) |")
    print("|---|" + "---|" * (len(tasks) + 4))
    # the paper-era rows (relative control, the paper's perception, no recovery demos), then the
    # current design's rows where they were run
    new = [(v, name) for v, name in ALL_TASK_RUNS if any(load(d, f"success-all-{v}-s{i}.json") for i in (0, 1))]
    for v, name in list(VARIANTS) + new:
        runs = [f"all-{v}-s{i}" for i in (0, 1)]
        cells = [cell(pooled([success_of(d, r, t) for r in runs])) for t in tasks]
        print(f"| {name} | " + " | ".join(cells) + f" | {cell(pooled([success_of(d, r) for r in runs]))} | "
              + " | ".join(cell(success_of(d, r)) for r in runs) + f" | {train_time(runs[0])}, {train_time(runs[1])} |")

    _table_all_tasks_validation(d, tasks)

    print("\nFocus loss / flow loss at the end of training (means of the last 10 logged values, "
          "`metrics.jsonl`):\n")
    print("| method | `place` s0 | `place` s1 | four tasks s0 | four tasks s1 |\n|---|---|---|---|---|")
    for v, name in VARIANTS:
        print(f"| {name} | {end_losses(f'place-{v}-s0')} | {end_losses(f'place-{v}-s1')} | "
              f"{end_losses(f'all-{v}-s0')} | {end_losses(f'all-{v}-s1')} |")
    focus_table(d, tasks)


def _table_absolute(d: Path) -> None:
    """Table 1c: absolute against relative control on ``place``."""
    print("\n### 1c. Absolute control on `place` (seed 0, 50 episodes)\n")
    has_abs = any(load(d, f"success-place-abs-{v}-s0.json") for v, _ in VARIANTS)
    print("| method | relative (seed 0, from table 1) | absolute | training loop wall time (absolute) |\n|---|---|---|---|"
          if has_abs else "(not produced yet)")
    for v, name in VARIANTS if has_abs else ():
        print(f"| {name} | {cell(success_of(d, f'place-{v}-s0'))} | {cell(success_of(d, f'place-abs-{v}-s0'))} | "
              f"{train_time(f'place-abs-{v}-s0')} |")


GROUNDING = (("paper", "EquiVLA, the paper's perception (`--grounding none`)"),
             ("grounded", "EquiVLA, language-grounded perception (`--grounding fused`)"))


def _table_grounded(d: Path) -> None:
    """Table 1e: the main job's configuration (absolute control) with the paper's and the
    grounded EquiVLA perception, two training seeds, validation and evaluation scenes."""
    print("\n### 1e. The main job: EquiVLA on `place`, absolute control, the paper's against the grounded "
          "perception (50 episodes per cell; Wilson 95% CI)\n")
    runs = [(k, name, s) for k, name in GROUNDING for s in (0, 1)]
    if not any(load(d, f"success-main-{k}-s{s}.json") for k, _, s in runs):
        print("(not produced yet)")
        return
    print("| method | seed | validation scenes (900,000+) | evaluation scenes (1,000,000+) | training loop wall time |\n"
          "|---|---|---|---|---|")
    for k, name, s in runs:
        print(f"| {name} | {s} | {cell(success_of(d, f'main-{k}-s{s}-validation'))} | "
              f"{cell(success_of(d, f'main-{k}-s{s}'))} | {train_time(f'main-{k}-s{s}')} |")
    for k, name in GROUNDING:
        print(f"| {name} | pooled | {cell(pooled([success_of(d, f'main-{k}-s{s}-validation') for s in (0, 1)]))} | "
              f"{cell(pooled([success_of(d, f'main-{k}-s{s}') for s in (0, 1)]))} | |")
    for run, name in (("ablation-grounded-norec-s0", "ablation: grounded, no recovery demonstrations"),
                      ("ablation-paper-norec-s0", "ablation: the paper's perception, no recovery demonstrations")):
        if load(d, f"success-{run}-validation.json") or load(d, f"success-{run}.json"):
            print(f"| {name} | 0 | {cell(success_of(d, f'{run}-validation'))} | {cell(success_of(d, run))} | "
                  f"{train_time(run)} |")


def _main_success_rows(d: Path, runs) -> None:
    """The success table of main-job runs ``runs/main-{k}-s{s}`` (``runs``: (k, name) pairs):
    a row per finished seed, then a pooled row per k with both seeds, on the validation and the
    evaluation scenes."""
    print("| method | seed | validation scenes (900,000+) | evaluation scenes (1,000,000+) | training loop wall time |\n"
          "|---|---|---|---|---|")
    for k, name in runs:
        for s in (0, 1):
            if load(d, f"success-main-{k}-s{s}.json"):
                print(f"| {name} | {s} | {cell(success_of(d, f'main-{k}-s{s}-validation'))} | "
                      f"{cell(success_of(d, f'main-{k}-s{s}'))} | {train_time(f'main-{k}-s{s}')} |")
    for k, name in runs:
        if all(load(d, f"success-main-{k}-s{s}.json") for s in (0, 1)):
            print(f"| {name} | pooled | {cell(pooled([success_of(d, f'main-{k}-s{s}-validation') for s in (0, 1)]))} | "
                  f"{cell(pooled([success_of(d, f'main-{k}-s{s}') for s in (0, 1)]))} | |")


def _main_focus_rows(d: Path, runs, where: str) -> None:
    """The focus head's open-loop errors of main-job runs (``focus-main-{k}-s{s}.json``, from
    ``experiments.diagnostics.diagnose_policy``): medians in cm, and how far the predictions move
    when every frame is given another frame's instruction."""
    focus = [(name, s, load(d, f"focus-main-{k}-s{s}.json")) for k, name in runs for s in (0, 1)]
    focus = [(name, s, j) for name, s, j in focus if j]
    if not focus:
        return
    print(f"\nThe focus head on held-out frames ({where}; medians, cm; moved: the prediction's shift when every "
          "frame is given another frame's instruction):\n")
    print("| method | seed | object error | destination error | object prediction moved | destination prediction "
          "moved |\n|---|---|---|---|---|---|")
    for name, s, j in focus:
        print(f"| {name} | {s} | {100 * j['focus_err_object_m']:.2f} | {100 * j['focus_err_destination_m']:.2f} | "
              f"{100 * j['focus_shift_swapped_object_m']:.2f} | {100 * j['focus_shift_swapped_destination_m']:.2f} |")


PICK_PLACE_RUNS = (("pp-grounded", "EquiVLA (the main job's configuration)"),
                   ("pp-baseline", "baseline (`--variant baseline`)"))


def _table_pick_place(d: Path) -> None:
    """Table 1g: the main job's configuration on `pick_place` (the instruction selects the block
    and the pad), EquiVLA and the baseline, two seeds, both scene sets, and the focus head's
    grounding on held-out frames."""
    if not any(load(d, f"success-main-{k}-s{s}.json") for k, _ in PICK_PLACE_RUNS for s in (0, 1)):
        return
    print("\n### 1g. The main job's configuration on `pick_place`: 3 blocks and 2 pads, the instruction names "
          "one of each (50 episodes per cell; Wilson 95% CI)\n")
    _main_success_rows(d, PICK_PLACE_RUNS)
    _main_focus_rows(d, PICK_PLACE_RUNS, "`QUEUE=main-pick-place`; 256 frames of 30 held-out `pick_place` "
                                         "demonstrations")


ALIGN_RUNS = (("grounded", "EquiVLA, grounded perception"),
              ("grounded-axis", "EquiVLA, grounded perception + long-axis readout (`--axis-aux`)"),
              ("grounded-axis-rec", "the same + 50 recovery demonstrations (`--axis-aux --recovery-episodes 50`)"),
              ("grounded-axis-hint-rec", "the same + the yaw hints of the axes (`--axis-aux --axis-hint --recovery-episodes 50`)"))


def failure_summary(d: Path, run: str):
    """The summary line of ``failures-RUN.jsonl`` (``experiments.diagnostics.failure_modes``), or None."""
    f = d / f"failures-{run}.jsonl"
    if not f.exists():
        return None
    last = [json.loads(x) for x in f.read_text().splitlines() if x.strip()][-1]
    return last.get("summary")


def _table_align(d: Path) -> None:
    """Table 1f: why `align` fails, and the long-axis readout: success and failure modes of
    single-task `align` runs on validation scenes (``failure_modes --seed-base 900000``)."""
    print("\n### 1f. `align`: success and failure modes on validation scenes (single-task runs, 50 episodes "
          "per seed; Wilson 95% CI)\n")
    rows = [(k, name, s, failure_summary(d, f"align-{k}-s{s}")) for k, name in ALIGN_RUNS for s in (0, 1)]
    if not any(r[-1] for r in rows):
        print("(not produced yet)")
        return
    print("| method | seed | success | never lifted | released off the marker | released misaligned (> 10 deg) | "
          "first grasp: yaw error, median (deg) | first grasp: offset along / across the jaws, median (cm) | "
          "last release: distance / axis error, median | axis loss at the end | training loop wall time |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")
    for k, name, s, m in rows:
        if not m:  # not run (the recovery row has seed 0 only)
            continue
        o, n = m["outcomes"], m["episodes"]
        g, r = m["first_grasp_median"], m["last_release_median"]
        axis = end_mean(f"align-{k}-s{s}", "axis_loss")
        print(f"| {name} | {s} | {cell((o.get('success', 0), n))} | {o.get('never_lifted', 0)} | "
              f"{o.get('released_off', 0)} | {o.get('released_misaligned', 0)} | {g['yaw_err_deg']} | "
              f"{g['along_cm']} / {g['across_cm']} | {r['dist_cm']} cm / {r['yaw_err_deg']} deg | "
              f"{'-' if axis is None else f'{axis:.3f}'} | {train_time(f'align-{k}-s{s}')} |")
    for k, name in ALIGN_RUNS:
        ms = [failure_summary(d, f"align-{k}-s{s}") for s in (0, 1)]
        parts = [(m["outcomes"].get("success", 0), m["episodes"]) for m in ms if m]
        if len(parts) == 2:
            print(f"| {name} | pooled | {cell(pooled(parts))} | | | | | | | | |")


def _table_language(d: Path) -> None:
    """Table 1d: the language ablation on ``place`` (and the garbled-instruction era's runs)."""
    old = d / "v3-garbled"
    print("\n### 1d. Language ablation on `place` (50 episodes each)\n")
    print("| method | s1, correct instruction | s1, `--instruction ''` | s1, correct instruction, the demonstrations' "
          "scenes (seeds 0-49) | bug era (old backbone; read an empty instruction): s0, s1 |\n|---|---|---|---|---|")
    for v, name in VARIANTS:
        bug = [success_of(old, f"place-{v}-s{i}") for i in (0, 1)]
        print(f"| {name} | {cell(success_of(d, f'place-{v}-s1'))} | {cell(success_of(d, f'place-{v}-s1-noinstr'))} | "
              f"{cell(success_of(d, f'place-{v}-s1-demoscenes'))} | {cell(bug[0])}, {cell(bug[1])} |")


def _table_equivariance(d: Path) -> None:
    """Table 3: epsilon_eq per run, per angle, and its ratio to the baseline's."""
    print("\n### 3. Equivariance error epsilon_eq (C_8, 32 observations)\n")
    j = load(d, "equivariance-place.json")
    if j:
        print("| method | epsilon_eq mean +- std | per angle (0, 45, ..., 315 deg) | x baseline |\n|---|---|---|---|")
        res = j["results"]
        base = next((r["mean"] for r in res.values() if r["variant"] == "baseline"), None)
        for run, r in res.items():
            ratio = f"{base / r['mean']:.1f}x smaller" if base and r["variant"] != "baseline" and r["mean"] > 0 else "1"
            print(f"| {r['variant']} (`{Path(run).name}`) | {r['mean']:.3f} +- {r['std']:.3f} | "
                  + ", ".join(f"{x:.3f}" for x in r["per_angle"]) + f" | {ratio} |")
    else:
        print("(not produced yet)")
    main = [(k, load(d, f"equivariance-main-{k}-s0.json")) for k in ("paper", "grounded")]
    if any(j for _, j in main):
        print("\nThe main job's configuration (table 1e, seed 0):\n")
        print("| method | epsilon_eq mean +- std | per angle (0, 45, ..., 315 deg) |\n|---|---|---|")
        for k, j in main:
            for run, r in (j or {}).get("results", {}).items():
                print(f"| EquiVLA, {k} (`{Path(run).name}`) | {r['mean']:.3f} +- {r['std']:.3f} | "
                      + ", ".join(f"{x:.3f}" for x in r["per_angle"]) + " |")


# table 3b's sets of four-task policies: result-file infix -> what they are
EQUIVARIANCE_TASK_SETS = (("all", "The four-task policies of the current recipe (table 1b)"),
                          ("all-axisbb", "The four-task policies on the axis-pretrained backbone with "
                                         "`--axis-objects --axis-teacher --yaw-hint-anchor` (table 1b)"))


def _table_equivariance_tasks(d: Path) -> None:
    """Table 3b: epsilon_eq of the four-task policies (table 1b), both seeds, per set."""
    for infix, title in EQUIVARIANCE_TASK_SETS:
        _table_equivariance_set(d, infix, title)


def _table_equivariance_set(d: Path, infix: str, title: str) -> None:
    rows = [(s, load(d, f"equivariance-{infix}-s{s}.json")) for s in (0, 1)]
    if not any(j for _, j in rows):
        return
    print(f"\n{title}, C_8, 32 observations per seed:\n")
    print("| method | seed | epsilon_eq mean +- std | per angle (0, 45, ..., 315 deg) | x baseline |\n|---|---|---|---|---|")
    ratios = {}
    for s, j in rows:
        res = (j or {}).get("results", {})
        base = next((r["mean"] for r in res.values() if r["variant"] == "baseline"), None)
        for run, r in res.items():
            x = base / r["mean"] if base and r["mean"] > 0 else None
            if r["variant"] != "baseline" and x:
                ratios.setdefault(r["variant"], []).append(x)
            ratio = f"{x:.1f}x smaller" if x and r["variant"] != "baseline" else "1"
            print(f"| {r['variant']} (`{Path(run).name}`) | {s} | {r['mean']:.3f} +- {r['std']:.3f} | "
                  + ", ".join(f"{v:.3f}" for v in r["per_angle"]) + f" | {ratio} |")
    print("\n" + "; ".join(f"{v}: {min(x):.1f}-{max(x):.1f}x smaller than the baseline" for v, x in ratios.items()))


def _table_sample_efficiency(d: Path) -> None:
    """Table 4: success with 10%, 40% and 100% of the demonstrations."""
    print("\n### 4. Sample efficiency (fraction of the 100 demonstrations; 50 episodes)\n")
    print("| method | 10% | 40% | 100% (seed 0) | training loop wall time (10%, 40%) |\n|---|---|---|---|---|")
    for v, name in VARIANTS:
        cells = [cell(success_of(d, f"place-{v}-f{f}")) for f in ("0.1", "0.4")] + [cell(success_of(d, f"place-{v}-s0"))]
        if cells[0] == cells[1] == "-":
            continue  # this variant has no sample-efficiency runs
        times = ", ".join(train_time(f"place-{v}-f{f}") for f in ("0.1", "0.4"))
        print(f"| {name} | " + " | ".join(cells) + f" | {times} |")


def _table_group_order(d: Path) -> None:
    """Table 5: EquiVLA's success and training time per group order."""
    print("\n### 5. Group order (EquiVLA; 50 episodes; training loop wall time)\n")
    print("| C_u | success | training loop |\n|---|---|---|")
    for u, run in ((4, "place-equivla-c4"), (8, "place-equivla-s0"), (16, "place-equivla-c16"),
                   ("8, rerun with the C_16 run's backbone", "place-equivla-s0-rerun")):
        print(f"| C_{u} | {cell(success_of(d, run))} | {train_time(run)} |")


# table 7's runs: the main job's configuration per patch layout and variant (run infix -> what it is)
POLAR_RUNS = (("grounded", "EquiVLA, square grid (table 1e)"),
              ("square", "EquiVLA, square grid, rerun beside the polar runs (`QUEUE=main-square`)"),
              ("polar", "EquiVLA, polar layout (`--patch-layout polar`)"),
              ("polar2", "EquiVLA, polar2 layout (`--patch-layout polar2`: 4 rings x 16 sectors)"),
              ("baseline", "baseline, square grid (`--variant baseline`)"))


def _table_polar(d: Path) -> None:
    """Table 7: the main job on the polar patch layout against the square grid (success on both
    scene sets, two seeds) and epsilon_eq with its ratio to the same configuration's baseline."""
    if not any(load(d, f"success-main-polar-s{s}.json") for s in (0, 1)):
        return
    print("\n### 7. Polar patch layouts: the main job, square grid against polar and polar2 patches "
          "(50 episodes per cell; Wilson 95% CI)\n")
    _main_success_rows(d, POLAR_RUNS)
    _main_focus_rows(d, POLAR_RUNS, "`QUEUE=main-focus`; 256 frames of 30 held-out `place` demonstrations")
    rows = [(k, s, load(d, f"equivariance-main-{k}-s{s}.json")) for k, _ in POLAR_RUNS for s in (0, 1)]
    rows = [(k, s, r) for k, s, j in rows if j for r in j["results"].values()]
    if not rows:
        return
    bases = [r["mean"] for k, s, r in rows if k == "baseline"]
    base = sum(bases) / len(bases) if bases else None
    print(f"\nepsilon_eq, C_8, 32 observations (x baseline: the baseline's epsilon_eq, averaged over its "
          f"{len(bases)} seed{'s' if len(bases) != 1 else ''}, over this run's):\n")
    print("| method | seed | epsilon_eq mean +- std | per angle (0, 45, ..., 315 deg) | x baseline |\n|---|---|---|---|---|")
    for k, s, r in rows:
        ratio = (f"{base / r['mean']:.2f}" if k == "baseline" else
                 (f"{base / r['mean']:.1f}x smaller" if base and r["mean"] > 0 else "-"))
        print(f"| {dict(POLAR_RUNS)[k]} | {s} | {r['mean']:.3f} +- {r['std']:.3f} | "
              + ", ".join(f"{x:.3f}" for x in r["per_angle"]) + f" | {ratio} |")


def main():
    ap = argparse.ArgumentParser(prog="python3 -m experiments.results_tables",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", default="docs/results")
    ap.add_argument("--runs", default="runs", help="where the runs' metrics.jsonl live (runs/v1 for the first configuration)")
    ap.add_argument("--plots", default=None, metavar="DIR",
                    help="also write the per-angle success plots (Wilson 95%% bars) DIR/rotation-narrow.png, "
                         "DIR/orientation-narrow.png")
    a = ap.parse_args()
    if a.plots is not None and Path(a.plots).exists() and not Path(a.plots).is_dir():
        ap.error(f"--plots {a.plots}: exists and is not a directory")
    global RUNS, ARCHIVE
    d, RUNS = Path(a.dir), Path(a.runs)
    ARCHIVE = d / "metrics"

    _table_place(d)
    _table_all_tasks(d, ("place", "pick_place", "stack", "align"))
    _table_absolute(d)
    _table_language(d)
    _table_grounded(d)
    _table_align(d)
    _table_pick_place(d)
    angle_table(d, "rotation", "2. Rotation generalisation (trained on the narrow distribution; "
                "success per whole-scene rotation, 10 episodes per angle)", away=(0.0, 45.0))
    _table_rotation50(d)
    _table_equivariance(d)
    _table_equivariance_tasks(d)
    _table_sample_efficiency(d)
    _table_group_order(d)
    angle_table(d, "orientation", "6. Orientation shift (narrow-trained runs, -25..25 degrees, 10 episodes per angle)")
    _table_polar(d)
    if a.plots is not None:
        for kind, title in (("rotation", "Table 2: rotation generalisation (trained narrow), 10 episodes per angle"),
                            ("orientation", "Table 6: orientation shift (trained narrow), 10 episodes per angle")):
            path = angle_plot(d, kind, title, Path(a.plots) / f"{kind}-narrow.png")
            print(f"\n{kind} plot: {path or '(no results yet)'}")


if __name__ == "__main__":
    main()
