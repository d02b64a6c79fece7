"""Action-head cost: EquiActor vs the baseline DiT at EQUAL dense width and depth (issue 6, part 2).

    python3 -m bench.bench_head                          # C_4, C_8, C_16; train B 64, 256; inference B 1, 8
    python3 -m bench.bench_head --quick --threads 1      # tiny smoke run (seconds)
    python3 -m bench.bench_head --compile                # also torch.compile'd heads (slow to compile)
    python3 -m bench.bench_head --ref 35f2ee4            # + the heads of that revision, same weights, side by side

What is timed (one JSON line per case on stdout, then a summary line):

* ``train``: one training step of the head alone -- ``velocity`` (forward, incl. prepare_context) +
  flow-matching MSE + backward + ``AdamW.step``.  The context tensors require grad, as in the
  policy where gradients flow back into the perceptor / projector.  Train batches ``--batches``
  (default 64 and 256; train.py's batch 64 with ``--noise-samples 4`` feeds the head 256 rows).
* ``infer``: one action chunk as ``Policy.predict_action_chunk`` computes it once the context is
  known: ``prepare_context`` once, then K = ``--flow-steps`` (default 8) Euler steps of
  ``velocity_prepared``; eval mode, ``torch.no_grad``.  Batches ``--infer-batches`` (default 1, 8).
  (Both heads compute the context keys/values once per chunk: ``models.actor.memo_context_kv``.)

Heads (built with their constructors, exactly as ``models.policy.Policy`` configures them,
keypoints K=8 included as the ``extra`` state-token features):

* ``baseline``  -- :class:`models.baseline.BaselineDiT`, width W, invariant context (the
  ``baseline`` variant);
* ``equiactor`` -- :class:`models.actor.EquiActor`, ``context="invariant"`` (the ``equiactor``
  variant), ``fields = W / u`` regular fields, i.e. the same dense width W;
* ``equivla``   -- the same EquiActor with ``context="equivariant"`` (the ``equivla`` variant).

The dense width W (``--width``, default 128 = the policy default fields 16 x C_8) is the same
for every group order: fields = W/u (C_4: 32, C_8: 16, C_16: 8), so one baseline serves as the
reference of all three orders.  depth, heads, horizon, cond_dim are the policy defaults (4, 4,
16, 128).  Contexts are random tensors of the sizes the policy feeds (default Backbone: 8x8 = 64
top tokens, 16 wrist tokens, 16 language tokens, width 64):

* baseline / equiactor: ``ctx (B, 96, 64)`` invariant fused tokens + key mask (language padding);
* equivla: ``ctx (B, 64, W)`` regular top tokens (the adapter output) + ``inv_ctx (B, 96, 64)``
  invariant tokens with their mask (lifted to regular inside EquiActor.prepare_context).

The variants are interleaved within every round in one process (round 0 is warm-up and not
counted); medians over ``--rounds`` rounds.  Ratios are ``equi* / baseline``; targets: training
step <= 1.3x, inference <= 1.2x.  Each case runs in fp32 and under
``torch.autocast('cpu', dtype=torch.bfloat16)`` (``--no-bf16`` skips it); ``--compile`` adds
torch.compile'd fp32 heads (compile time reported, failures reported, never fatal; compiling
takes about a minute per head and case on 2 cores).  ``--ref REV`` also builds the heads of
``models/actor.py`` / ``models/baseline.py`` at git revision REV with the same weights and times
them in the same rounds (``*_ref``, ``speedup_vs_ref``): before/after numbers from one run.

Cost of the default full run (estimated, not run at full size on the dev machine): 1.5-4 minutes
on 2 cores -- the batch-256 training steps dominate, bf16 roughly doubles fp32 on CPUs without
bf16 matmul units; ``--rounds`` scales it linearly, ``--ref`` doubles it.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from bench.common import load_ref_modules
from models.actor import ACTION_REPS, STATE_REP, EquiActor
from models.backbone import Backbone
from models.baseline import BaselineDiT

VARIANTS = ("baseline", "equiactor", "equivla")
TARGETS = {"train": 1.3, "infer": 1.2}


def build_heads(u, width, depth, heads, horizon, cond_dim, ctx_dim, keypoints, actor_cls=EquiActor,
                baseline_cls=BaselineDiT):
    """The three heads at dense width ``width`` (EquiActor: ``width // u`` regular fields)."""
    if width % u:
        raise SystemExit(f"--width {width} is not a multiple of the group order {u}")
    fields = width // u
    if fields % heads:
        raise SystemExit(f"C_{u}: {fields} fields (width {width}) are not divisible by {heads} heads")
    K = keypoints
    common = dict(depth=depth, heads=heads, horizon=horizon, cond_dim=cond_dim)
    arep = ACTION_REPS["relative"]
    torch.manual_seed(0)
    return fields, {
        "baseline": baseline_cls(width=width, state_dim=6, action_dim=5, ctx_dim=ctx_dim, extra_dim=2 * K, **common),
        "equiactor": actor_cls(u=u, fields=fields, state_rep=STATE_REP, action_rep=arep, context="invariant",
                               ctx_dim=ctx_dim, extra_rep=f"{K}xR1" if K else None, **common),
        "equivla": actor_cls(u=u, fields=fields, state_rep=STATE_REP, action_rep=arep, context="equivariant",
                             ctx_fields=fields, ctx_dim=ctx_dim, extra_rep=f"{2 * K}xreg" if K else None, **common),
    }


def make_inputs(variant, B, u, width, horizon, sizes, keypoints, grad, seed=0):
    """Random inputs of the shapes ``Policy`` feeds the head of ``variant``."""
    g = torch.Generator().manual_seed(seed)
    nv, nw, L, dc = sizes["top_tokens"], sizes["wrist_tokens"], sizes["lang_tokens"], sizes["ctx_dim"]
    M = nv + nw + L
    mask = torch.ones(B, M, dtype=torch.bool)
    mask[:, nv + nw + 8:] = False  # an 8-word instruction, the rest language padding
    d = dict(noisy=torch.randn(B, horizon, 5, generator=g), k=torch.rand(B, generator=g),
             state=torch.randn(B, 6, generator=g), target=torch.randn(B, horizon, 5, generator=g))
    K = keypoints
    if variant == "equivla":
        d.update(ctx=torch.randn(B, nv, width, generator=g), cmask=None, inv=torch.randn(B, M, dc, generator=g),
                 imask=mask, extra=torch.randn(B, 2 * K * u, generator=g) if K else None)
    else:
        d.update(ctx=torch.randn(B, M, dc, generator=g), cmask=mask, inv=None, imask=None,
                 extra=torch.randn(B, 2 * K, generator=g) if K else None)
    if grad:
        for key in ("ctx", "inv", "extra"):
            if d[key] is not None:
                d[key].requires_grad_(True)
    return d


def train_step(fn, model, opt, d, bf16):
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        v = fn(d["noisy"], d["k"], d["ctx"], d["state"], d["cmask"], d["inv"], d["imask"], d["extra"])
        loss = (v.float() - d["target"]).pow(2).mean()
    opt.zero_grad(set_to_none=True)
    for key in ("ctx", "inv", "extra"):
        if d[key] is not None:
            d[key].grad = None
    loss.backward()
    opt.step()


def infer_chunk(step_fn, model, d, K, bf16):
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        ctx, mask = model.prepare_context(d["ctx"], d["cmask"], d["inv"], d["imask"])
        x = d["noisy"]
        B = x.shape[0]
        for i in range(K):
            k = torch.full((B,), i / K)
            x = x + step_fn(x, k, ctx, mask, d["state"], d["extra"]).float() / K
    return x


def timed(f):
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def run_case(mode, u, B, args, sizes, bf16, compiled, ref=None):
    fields, models = build_heads(u, args.width, args.depth, args.heads, args.horizon, args.cond_dim,
                                 sizes["ctx_dim"], args.keypoints)
    if ref is not None and not compiled:  # the same heads (same weights) as of --ref, timed side by side
        _, old = build_heads(u, args.width, args.depth, args.heads, args.horizon, args.cond_dim, sizes["ctx_dim"],
                             args.keypoints, actor_cls=ref["actor"].EquiActor, baseline_cls=ref["baseline"].BaselineDiT)
        for v, m in old.items():
            m.load_state_dict(models[v].state_dict())
            models[f"{v}_ref"] = m
    calls, errors, compile_s = {}, {}, {}
    for v, m in models.items():
        d = make_inputs(v.removesuffix("_ref"), B, u, args.width, args.horizon, sizes, args.keypoints,
                        grad=(mode == "train"))
        if mode == "train":
            m.train()
            opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
            fn = m.velocity
            if compiled:
                fn = torch.compile(m)
            calls[v] = (lambda fn=fn, m=m, opt=opt, d=d: train_step(fn, m, opt, d, bf16))
        else:
            m.eval()
            fn = m.velocity_prepared
            if compiled:
                fn = torch.compile(m.velocity_prepared)
            calls[v] = (lambda fn=fn, m=m, d=d: infer_chunk(fn, m, d, args.flow_steps, bf16))
        if compiled:  # compile (and warm up) outside the timed rounds; a failure drops the variant
            try:
                compile_s[v] = round(timed(calls[v]), 2)
            except Exception as e:  # noqa: BLE001 - report, never fatal
                errors[v] = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
                del calls[v]
    times = {v: [] for v in calls}
    for r in range(args.rounds + 1):
        for v, f in calls.items():
            t = timed(f)
            if r:  # round 0: warm-up
                times[v].append(t)
    ms = {v: round(1000 * statistics.median(t), 3) for v, t in times.items()}
    out = {"bench": "head", "mode": mode, "dtype": "bf16" if bf16 else "fp32", "compiled": compiled, "u": u,
           "batch": B, "width": args.width, "fields": fields, "depth": args.depth, "heads": args.heads,
           "horizon": args.horizon, "flow_steps": args.flow_steps if mode == "infer" else None, "rounds": args.rounds, "median_ms": ms,
           "params": {v: sum(p.numel() for p in m.parameters()) for v, m in models.items() if v in VARIANTS}}
    if "baseline" in ms:
        out["ratio_vs_baseline"] = {v: round(ms[v] / ms["baseline"], 3) for v in ("equiactor", "equivla") if v in ms}
        out["target"] = TARGETS[mode]
        out["meets_target"] = {v: r <= TARGETS[mode] for v, r in out["ratio_vs_baseline"].items()}
    if ref is not None and "baseline_ref" in ms:
        out["ref"] = args.ref
        out["ratio_vs_baseline_ref"] = {v: round(ms[f"{v}_ref"] / ms["baseline_ref"], 3)
                                        for v in ("equiactor", "equivla") if f"{v}_ref" in ms}
        out["speedup_vs_ref"] = {v: round(ms[f"{v}_ref"] / ms[v], 3) for v in VARIANTS if v in ms and f"{v}_ref" in ms}
    if compiled:
        out["compile_s"] = compile_s
        if errors:
            out["compile_errors"] = errors
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python3 -m bench.bench_head", description=__doc__.split("\n")[0])
    ap.add_argument("--orders", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 256], help="training-step batches")
    ap.add_argument("--infer-batches", type=int, nargs="+", default=[1, 8], help="inference batches")
    ap.add_argument("--rounds", type=int, default=7, help="timed rounds per case (plus one warm-up round)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--width", type=int, default=128, help="dense width W of every head (EquiActor fields = W/u)")
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--cond-dim", type=int, default=128)
    ap.add_argument("--keypoints", type=int, default=8)
    ap.add_argument("--flow-steps", type=int, default=8)
    ap.add_argument("--no-bf16", action="store_true", help="skip the bf16-autocast cases")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile'd heads (fp32)")
    ap.add_argument("--ref", default=None, metavar="REV",
                    help="also time models/actor.py + baseline.py as of git revision REV (same weights), "
                         "interleaved: before/after numbers of a change from one run")
    ap.add_argument("--quick", action="store_true", help="tiny smoke run: small heads, 2 rounds")
    return ap


def _apply_quick(args) -> None:
    """``--quick``: small heads, one batch each, 2 rounds, the group orders that fit width 64."""
    args.width, args.depth, args.heads, args.horizon, args.cond_dim = 64, 1, 2, 4, 32
    args.batches, args.infer_batches, args.rounds, args.flow_steps = [8], [1], 2, 2
    args.orders = [u for u in args.orders if 64 % u == 0 and (64 // u) % 2 == 0] or [4]


def _context_sizes(quick: bool) -> dict:
    """Token counts and width of the context the policy's default (``--quick``: tiny) backbone feeds."""
    bb = Backbone() if not quick else Backbone(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2)
    return dict(top_tokens=bb.num_tokens, wrist_tokens=bb.wrist_grid ** 2, lang_tokens=bb.tokenizer.max_len,
                ctx_dim=bb.dim)


def _run_cases(args, sizes: dict, ref) -> list:
    """Every case (fp32 and bf16 eager, then with ``--compile`` the compiled fp32 heads), each
    result printed as one JSON line as it is done."""
    results = []
    dtypes = [False] if args.no_bf16 else [False, True]
    for bf16 in dtypes:
        for u in args.orders:
            for mode, batches in (("train", args.batches), ("infer", args.infer_batches)):
                for B in batches:
                    r = run_case(mode, u, B, args, sizes, bf16, compiled=False, ref=ref)
                    results.append(r)
                    print(json.dumps(r), flush=True)
    if args.compile:
        for u in args.orders:
            for mode, batches in (("train", args.batches), ("infer", args.infer_batches)):
                for B in batches:
                    try:
                        r = run_case(mode, u, B, args, sizes, False, compiled=True)
                    except Exception as e:  # noqa: BLE001
                        r = {"bench": "head", "mode": mode, "u": u, "batch": B, "compiled": True,
                             "error": f"{type(e).__name__}: {str(e)[:200]}"}
                    results.append(r)
                    print(json.dumps(r), flush=True)
    return results


def _ratio_summary(rows: list) -> dict:
    """Per mode and equivariant head: the worst ratio to the baseline over ``rows``, where, all
    ratios, and whether the worst meets the target."""
    s = {}
    for mode in ("train", "infer"):
        for v in ("equiactor", "equivla"):
            rs = [(r["ratio_vs_baseline"][v], r["u"], r["batch"]) for r in rows
                  if r["mode"] == mode and v in r["ratio_vs_baseline"]]
            if rs:
                worst = max(rs)
                s[f"{mode}_{v}"] = {"max_ratio": worst[0], "at": f"C_{worst[1]} B={worst[2]}",
                                    "ratios": {f"C_{u}/B{B}": x for x, u, B in rs},
                                    "meets_target": worst[0] <= TARGETS[mode]}
    return s


def _summary(results: list, args, ref, t0: float) -> dict:
    """The summary line: worst ratios per dtype (fp32, bf16, compiled), bf16 / fp32 per head and
    case, and with ``--ref`` the speed-ups over that revision."""
    summ = {"bench": "head", "summary": True, "targets": TARGETS, "wall_s": round(time.perf_counter() - t0, 1)}
    for key in ("fp32", "bf16", "compiled"):
        rows = [r for r in results if "ratio_vs_baseline" in r
                and (r["compiled"] if key == "compiled" else (not r["compiled"] and r["dtype"] == key))]
        if not rows:
            continue
        summ[key] = _ratio_summary(rows)
    # bf16 / fp32 per head (is autocast worth it on this CPU?)
    fp = {(r["mode"], r["u"], r["batch"]): r for r in results if not r["compiled"] and r.get("dtype") == "fp32"}
    bf = [r for r in results if not r["compiled"] and r.get("dtype") == "bf16"]
    if bf:
        summ["bf16_over_fp32"] = {f"{r['mode']}_C{r['u']}_B{r['batch']}":
                                  {v: round(r["median_ms"][v] / fp[(r["mode"], r["u"], r["batch"])]["median_ms"][v], 3)
                                   for v in r["median_ms"]} for r in bf if (r["mode"], r["u"], r["batch"]) in fp}
    if ref is not None:
        summ["ref"] = args.ref
        summ["speedup_vs_ref"] = {f"{r['mode']}_{r['dtype']}_C{r['u']}_B{r['batch']}": r["speedup_vs_ref"]
                                  for r in results if "speedup_vs_ref" in r}
    return summ


def main(argv=None):
    args = build_parser().parse_args(argv)
    if args.quick:
        _apply_quick(args)
    torch.set_num_threads(args.threads)
    sizes = _context_sizes(args.quick)
    print(json.dumps({"bench": "head", "config": {k: v for k, v in vars(args).items()}, "context_sizes": sizes,
                      "torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    ref = load_ref_modules(args.ref) if args.ref else None
    t0 = time.perf_counter()
    results = _run_cases(args, sizes, ref)
    summ = _summary(results, args, ref, t0)
    print(json.dumps(summ), flush=True)
    return results, summ


if __name__ == "__main__":
    main()
