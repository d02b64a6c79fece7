"""Print the README's performance tables from the JSON lines that ``bench/perf.sh`` wrote.

    python3 -m bench.perf_summary [--dir docs/perf]

Every figure is read from ``layers.jsonl``, ``head.jsonl``, ``perception.jsonl`` and
``e2e.jsonl``; the tables aggregate cases with medians and name the spread (min-max).
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def rows(d: Path, name: str) -> list[dict]:
    f = d / f"{name}.jsonl"
    if not f.exists():
        return []
    return [json.loads(x) for x in f.read_text().splitlines() if x.strip().startswith("{")]


def spread(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "-"
    return f"{statistics.median(xs):.2f} ({min(xs):.2f}-{max(xs):.2f})"


def layers(d):
    rs = [r for r in rows(d, "layers") if "layer" in r]
    if not rs:
        return
    print("#### `cyclic` layers vs dense torch (equal dense width; ratio equivariant / dense, median (min-max) over C_4/C_8/C_16 and widths 128-1536)\n")
    print("| layer | mode | 64 rows | 2048 rows |\n|---|---|---|---|")
    for layer in ("linear", "attention", "layernorm", "mlp"):
        for mode in ("train", "inference"):
            cells = []
            for n in (64, 2048):
                key = "eq_vs_best_dense" if layer == "attention" else "eq_vs_dense"
                cells.append(spread([r["ratio"].get(key, r["ratio"].get("eq_vs_dense")) for r in rs
                                     if r["layer"] == layer and r["mode"] == mode and r["rows"] == n]))
            print(f"| {layer} | {mode} | {cells[0]} | {cells[1]} |")
    s = next((r["summary"] for r in rows(d, "layers") if "summary" in r), None)
    if s:
        for k in ("train<=1.2x", "inference<=1.05x"):
            if k in s:
                print(f"\ntarget {k}: met in {s[k]['cases_met']} of {s[k]['cases']} cases (median {s[k]['median']:.2f}, worst {s[k]['worst']:.2f})", end="")
        print()
        fb = s.get("fourier_beats_dense_path")
        if fb is not None:
            print(f"\nFourier path faster than the dense-expanded path in {len(fb)} cases: " + ", ".join(fb))
    b16 = [r for r in rs if "dense_bf16" in r.get("ms", {}) and r["mode"] in ("train", "inference")]
    if b16:
        print("\nbf16 autocast time / fp32 time (C_8, train and inference cases): dense " + spread([r["ms"]["dense_bf16"] / r["ms"]["dense"] for r in b16])
              + ", equivariant " + spread([r["ms"]["eq_bf16"] / r["ms"][r.get("eq_side", "eq")] for r in b16 if "eq_bf16" in r["ms"]]))
    cons = [r for r in rows(d, "layers") if "construct" in r]
    if cons:
        print("\nconstruction at dense width ~1536: " + ", ".join(f"{r['construct']} C_{r['u']} {1e3 * r['first_s']:.1f} ms" for r in cons))
    print()


def head(d):
    rs = [r for r in rows(d, "head") if r.get("mode") in ("train", "infer")]
    if not rs:
        return
    print("#### Action head: EquiActor vs the baseline DiT at equal width 128 (ratio to the baseline)\n")
    print("| mode | dtype | batch | C_u | baseline ms | EquiActor (invariant context) | EquiActor (EquiVLA's equivariant context) |\n|---|---|---|---|---|---|---|")
    for r in rs:
        m = r["median_ms"]
        q = r["ratio_vs_baseline"]
        print(f"| {r['mode']} | {r['dtype']}{' compiled' if r.get('compiled') else ''} | {r['batch']} | C_{r['u']} | {m['baseline']:.1f} | "
              f"{q.get('equiactor', float('nan')):.2f} | {q.get('equivla', float('nan')):.2f} |")
    print()


def perception(d):
    rs = rows(d, "perception")
    if not rs:
        return
    print("#### Perception (ViT at the default size, random init: cost does not depend on the weights)\n")
    fa = [r for r in rs if r.get("case") == "fa"]
    if fa:
        print("| C_u | batch | one ViT pass ms | frame averaging ms | x one pass | x the bare B x G ViT call (rotation + alignment overhead) |\n|---|---|---|---|---|---|")
        for r in fa:
            m = r["median_ms"]
            print(f"| C_{r['u']} | {r['batch']} | {m['vit1']:.1f} | {m['fa']:.1f} | {r['ratio_fa_over_vit1']:.2f} | {r['ratio_fa_over_vit_BG']:.2f} |")
    tc = [r for r in rs if r.get("case") == "train_cache"]
    if tc:
        print("\ntraining step without / with the feature cache (batch {}, {} noise samples): ".format(tc[0]["batch"], tc[0]["noise_samples"])
              + ", ".join(f"{r['variant']} C_{r['u']} {r['ratio_no_cache_over_cache']:.2f}x" for r in tc))
    sfa = [r for r in rs if r.get("case") == "sfa"]
    if sfa:
        print(f"\nstochastic frame averaging, C_{sfa[0]['u']} (k of |G| rotations; error = mean relative equivariance error of z_eq over g != 0):\n")
        bs = list(sfa[0]["timing"])  # e.g. B1, B32
        print("| k | equivariance error | invariance error of z_inv | " + " | ".join(f"time / full FA, batch {b[1:]}" for b in bs)
              + " |\n|---|---|---|" + "---|" * len(bs))
        for r in sfa:
            t = r["timing"]
            print(f"| {r['k']} | {r['eq_err_g_ne_0']:.3f} | {r['inv_err']:.3f} | "
                  + " | ".join(f"{t[b]['ratio_sfa_over_full']:.2f}" if b in t else "-" for b in bs) + " |")
    print()


def e2e(d):
    rs = rows(d, "e2e")
    if not rs:
        return
    print("#### End to end (default sizes, 64 px images)\n")
    print("| policy | ms per control step (re-plan) | x baseline | bf16 x own fp32 | training step s | steps/s | x baseline |\n|---|---|---|---|---|---|---|")
    lat = {(r["policy"], r["bf16"]): r for r in rs if r.get("bench") == "latency"}
    tr = {(r["policy"], r["bf16"]): r for r in rs if r.get("bench") == "train"}
    for p in dict.fromkeys([k[0] for k in list(lat) + list(tr)]):
        a, b, t = lat.get((p, False)), lat.get((p, True)), tr.get((p, False))
        print(f"| {p} | {a['ms_per_control_step'] if a else '-'} | {a['ratio_vs_baseline_fp32'] if a else '-'} | "
              f"{b['ratio_vs_own_fp32'] if b else '-'} | {t['s_per_step'] if t else '-'} | {t['steps_per_s'] if t else '-'} | "
              f"{t['ratio_vs_baseline_fp32'] if t else '-'} |")
    mem = [r for r in rs if r.get("bench") == "memory"]
    if mem:
        print("\npeak training memory (fresh process, batch {}): ".format(mem[0]["batch"])
              + ", ".join(f"{r['policy']} {r['peak_rss_mib']:.0f} MiB (+{r['growth_over_imports_mib']:.0f} over the imports)" for r in mem))
    s = next((r for r in rs if r.get("bench") == "summary"), None)
    if s:
        print("\nsummary: " + json.dumps({k: v for k, v in s.items() if k != "bench"}))
    print()


def main():
    ap = argparse.ArgumentParser(prog="python3 -m bench.perf_summary",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", default="docs/perf")
    d = Path(ap.parse_args().dir)
    for f in (layers, head, perception, e2e):
        f(d)


if __name__ == "__main__":
    main()
