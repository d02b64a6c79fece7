"""Export a trained run's policy as a ``torch.export`` program, or reload one and compare it.

    python3 -m tools.export_policy --run runs/main-grounded-s0 --out policy.pt2 [--onnx policy.onnx]
    python3 -m tools.export_policy --check policy.pt2 --run runs/main-grounded-s0 [--onnx policy.onnx]

The command of :mod:`models.export` (a script, so it may render a simulator observation for
the check: ``models`` does not import ``sim``).  ``--check`` prints the max |exported - eager|
of the action chunk and the latencies of eager, the frozen copy and the program as JSON.
"""
import argparse
import dataclasses
import json
import sys
import time

import numpy as np
import torch

from models.export import (INPUT_NAMES, compare, export_onnx, export_policy, load_program, program_meta,
                           save_program)
from models.training import policy_of_run


def rendered_observation(policy, batch: int, task: str, seed: int) -> dict:
    """``batch`` simulator observations of ``task`` (scene seeds ``seed ..``) at the policy's image
    size, plus seeded flow noise (the simulator is imported here only: the command's check)."""
    import sim
    obs = []
    for i in range(batch):
        env = sim.TabletopEnv(task, image_size=policy.backbone.image_size)
        o, _ = env.reset(seed=seed + i)
        obs.append(o)
        env.close()
    g = torch.Generator().manual_seed(seed)
    return dict(top=np.stack([o["top"] for o in obs]), wrist=np.stack([o["wrist"] for o in obs]),
                state=np.stack([o["state"] for o in obs]).astype(np.float32),
                instruction=[o["instruction"] for o in obs],
                noise=torch.randn(batch, *policy.chunk_shape, generator=g))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m tools.export_policy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="run (or policy) directory whose policy to export; only read")
    ap.add_argument("--out", help="write the exported program here (.pt2)")
    ap.add_argument("--check", help="reload this .pt2 and compare it against the eager policy of --run")
    ap.add_argument("--onnx", help="with --out: also write an ONNX export here; with --check: also run this ONNX file")
    ap.add_argument("--batch", type=int, default=1, help="batch size of the program (fixed at export time)")
    ap.add_argument("--flow-steps", type=int, default=None, help="Euler steps (default: the policy's)")
    ap.add_argument("--task", default=None, help="task of the rendered observation for --check (default: the run's)")
    ap.add_argument("--seed", type=int, default=0, help="scene seed of the rendered observation and noise seed")
    ap.add_argument("--repeats", type=int, default=20, help="timed calls per latency (median)")
    a = ap.parse_args(argv)
    if bool(a.out) == bool(a.check):
        ap.error("give exactly one of --out (export) and --check (reload and compare)")
    if a.batch < 1 or a.repeats < 1:
        ap.error("--batch and --repeats must be >= 1")
    try:
        policy = policy_of_run(a.run)
    except (FileNotFoundError, ValueError) as e:
        ap.error(str(e))
    if a.out:
        t = time.perf_counter()
        program = export_policy(policy, batch=a.batch, flow_steps=a.flow_steps)
        meta = {"batch": a.batch, "flow_steps": a.flow_steps or policy.config.flow_steps, "run": str(a.run),
                "inputs": list(INPUT_NAMES)}
        path = save_program(program, a.out, meta)
        info = {"out": str(path), "bytes": path.stat().st_size, **meta, "export_s": round(time.perf_counter() - t, 2)}
        if a.onnx:
            t = time.perf_counter()
            export_onnx(policy, a.onnx, batch=a.batch)
            info.update(onnx=str(a.onnx), onnx_s=round(time.perf_counter() - t, 2))
        print(json.dumps(info))
        return 0
    try:
        program = load_program(a.check)
    except (ValueError, OSError, RuntimeError) as e:
        ap.error(f"cannot load {a.check}: {e}")
    if a.flow_steps:
        policy.config = dataclasses.replace(policy.config, flow_steps=a.flow_steps)
    meta = program_meta(a.check)
    if meta.get("flow_steps") and not a.flow_steps:  # eager must take the program's Euler steps
        policy.config = dataclasses.replace(policy.config, flow_steps=int(meta["flow_steps"]))
    batch = _program_batch(program)
    run_cfg = (getattr(policy, "run_config", {}) or {}).get("run") or {}
    run_cfg = run_cfg.get("config", run_cfg)  # train.py stores its settings under "config"
    task = a.task or str(run_cfg.get("tasks") or run_cfg.get("task") or "place").split(",")[0]
    obs = rendered_observation(policy, batch, task, a.seed)
    info = {"program": a.check, "task": task, **compare(policy, program, obs, a.repeats, a.onnx)}
    print(json.dumps(info))
    return 0


def _program_batch(program) -> int:
    """The batch size an exported program was traced with (the first input's leading dim)."""
    name = program.graph_signature.user_inputs[0]
    for node in program.graph.nodes:
        if node.op == "placeholder" and node.name == name:
            return int(node.meta["val"].shape[0])
    raise ValueError("the program has no top-image input")


if __name__ == "__main__":
    sys.exit(main())
