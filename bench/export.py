"""Policy inference latency: eager vs frozen (cyclic.export) vs the torch.export program vs ONNX
Runtime, side by side in one process (issue 22 item 3).  No asserts: it prints ratios.

    python3 -m bench.export --run runs/main-grounded-s0        # a trained run (read only)
    python3 -m bench.export --quick                            # a small random EquiVLA policy (seconds)
    python3 -m bench.export --run runs/main-grounded-s0 --batches 1 8 --onnx --threads 1

What is timed: one action chunk (``flow_steps`` Euler steps, the policy's) for the same
observation and noise (random uint8 images, random state, one instruction, tokenised once
outside the timed call for the program; the eager call tokenises inside ``predict_action_chunk``
as deployment would):

* ``eager``    -- ``Policy.predict_action_chunk`` of the loaded policy (memoised dense weights);
* ``frozen``   -- :class:`models.export.PolicyProgram` around ``cyclic.export(policy)``, eager;
* ``exported`` -- the ``torch.export`` program of the same (``ExportedProgram.module()``);
* ``onnx``     -- (``--onnx``) the ``torch.onnx.export(dynamo=True)`` file in ONNX Runtime.

The variants are interleaved per round (round 0 is warm-up); medians over ``--rounds``.  One JSON
line per batch size: the medians in ms, ``*_over_eager`` ratios and the max |diff| to eager.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
import torch


def _small_policy(u=8):
    from models.policy import build_policy
    torch.manual_seed(0)
    p = build_policy("equivla", u, control="absolute", fields=4, depth=2, heads=2, horizon=8, n_action_steps=4,
                     keypoints=2, grounding="fused",
                     backbone_kwargs=dict(image_size=32, patch=4, vit_dim=16, vit_depth=1, heads=2))
    p.fit_normalizer(torch.randn(200, 6) * 0.3, torch.randn(200, p.action_dim) * 0.1)
    return p.eval()


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m bench.export", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="run directory whose policy to time (default: a small random policy)")
    ap.add_argument("--quick", action="store_true", help="small random policy, few rounds")
    ap.add_argument("--batches", type=int, nargs="+", default=[1])
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave as is)")
    ap.add_argument("--onnx", action="store_true", help="also time the ONNX Runtime export")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    rounds = 5 if a.quick else a.rounds
    import cyclic
    from models.export import PolicyProgram, example_inputs, export_onnx, export_policy, onnx_session, run_onnx
    if a.run:
        from models.training import policy_of_run
        policy = policy_of_run(a.run)
    else:
        policy = _small_policy()
    frozen = PolicyProgram(cyclic.export(policy).eval())
    tmp = tempfile.mkdtemp(prefix="bench_export_")
    for B in a.batches:
        t0 = time.perf_counter()
        program = export_policy(policy, batch=B).module()
        export_s = time.perf_counter() - t0
        inputs = example_inputs(policy, B, seed=1)
        texts = ["put the red block on the blue pad"] * B
        obs = dict(top=inputs[0], wrist=inputs[1], state=inputs[2], instruction=texts)
        noise = inputs[-1]
        fns = {"eager": lambda: policy.predict_action_chunk(obs, noise=noise),
               "frozen": lambda: frozen(*inputs), "exported": lambda: program(*inputs)}
        if a.onnx:
            path = os.path.join(tmp, f"policy_b{B}.onnx")
            export_onnx(policy, path, batch=B)
            sess = onnx_session(path)
            fns["onnx"] = lambda: run_onnx(sess, inputs)
        times = {k: [] for k in fns}
        with torch.no_grad():
            ref = fns["eager"]()
            diffs = {k: float((f() - ref).abs().max()) for k, f in fns.items() if k != "eager"}
            for r in range(rounds + 1):
                for k, f in fns.items():
                    t = time.perf_counter()
                    f()
                    if r:
                        times[k].append(time.perf_counter() - t)
        med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
        row = {"bench": "export", "batch": B, "threads": torch.get_num_threads(), "rounds": rounds,
               "flow_steps": policy.config.flow_steps, "u": policy.u, "export_s": round(export_s, 2),
               **{f"{k}_ms": round(v, 3) for k, v in med.items()},
               **{f"{k}_over_eager": round(v / med["eager"], 3) for k, v in med.items() if k != "eager"},
               **{f"max_abs_diff_{k}": v for k, v in diffs.items()}}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
