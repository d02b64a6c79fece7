"""Open-loop diagnosis of a trained policy on demonstration frames; prints one JSON object.

    python3 -m experiments.diagnostics.diagnose_policy --run runs/place-equivla-s0 --data data/place-heldout [--at-step 0]

For a sample of frames it predicts action chunks (mean of ``--samples`` flow samples) and
compares them with the demonstrated chunks: mean absolute error per action dimension next to
the error of the best constant (the mean action), and, on frames where the expert moves
(|dxy| > 1 cm), the cosine similarity between predicted and demonstrated xy motion of the
first action (1 = perfect direction, 0 = uninformative).

``--at-step T`` uses, instead of random frames, the frame at step T of every episode and
compares the summed xy motion of the first 8 actions: at T = 0 the gripper has not moved yet,
so the direction to the object can only come from the image (later, the state already points
towards the object -- the "copycat" shortcut RESULTS.md's history describes).

For runs with the auxiliary focus head (``train.py --focus-aux``) it also reports the median
error of the head's object/destination prediction, the gripper-object distance, and the
distance from the object prediction to the gripper (medians, metres), and how far the
predictions move when every frame gets another frame's instruction (language sensitivity).
"""
import argparse
import json

import numpy as np
import torch


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python3 -m experiments.diagnostics.diagnose_policy",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--data-fraction", type=float, default=1.0)
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--at-step", type=int, default=None)
    return ap


def _frame_indices(ds, frames: int, at_step):
    """``(idx, n)``: ``frames`` random frames of ``ds`` (seeded), or with ``at_step`` step
    ``at_step`` of every episode that long."""
    n = min(frames, len(ds))
    idx = np.random.default_rng(0).choice(len(ds), n, replace=False)
    if at_step is not None:
        fe = np.asarray(ds.frame_episode)
        idx = np.array([np.nonzero(fe == e)[0][at_step] for e in np.unique(fe)
                        if (fe == e).sum() > at_step])
        n = len(idx)
    return idx, n


def _observations(ds, idx, pol) -> dict:
    """The policy batch of frames ``idx`` (with ``focus_xy`` for a focus-oracle policy)."""
    obs = {"top": torch.from_numpy(ds.top[idx]), "wrist": torch.from_numpy(ds.wrist[idx]),
           "state": torch.from_numpy(ds.state[idx]), "instruction": [ds.instructions[ds.frame_episode[i]] for i in idx]}
    if pol.config.focus_oracle:  # the privileged points an oracle run reads (as eval passes them)
        obs["focus_xy"] = torch.from_numpy(ds.focus_xy[idx])
    return obs


def _direction_agreement(pred, gt, at_step):
    """``(moving, cos)``: the frames whose demonstrated xy motion exceeds 1 cm and, on them, the
    cosine between predicted and demonstrated xy motion (first action; first 8 with ``at_step``).
    ``pred``/``gt``: (n, H, A) action chunks."""
    if at_step is not None:
        g8, p8 = gt[:, :8, :2].sum(1), pred[:, :8, :2].sum(1)
        moving = g8.norm(dim=1) > 0.01
        cos = torch.nn.functional.cosine_similarity(p8[moving], g8[moving], dim=1)
    else:
        moving = gt[:, 0, :2].norm(dim=1) > 0.01
        cos = torch.nn.functional.cosine_similarity(pred[moving, 0, :2], gt[moving, 0, :2], dim=1)
    return moving, cos


def _focus_report(pol, ds, idx, obs: dict, n: int) -> dict:
    """Where the auxiliary focus head puts the named object / destination, against the truth
    (metres), and how far the gripper is from the object: if the keypoints track the gripper,
    the error grows with that distance.  Then its language sensitivity."""
    from models.policy import FOCUS_SCALE
    with torch.no_grad():
        f = pol.encode_frames(obs["top"], obs["wrist"])
        kp = pol.context(f, obs["instruction"], n)[4]
        fp = pol.focus_head(kp).reshape(n, 2, 2) * FOCUS_SCALE
    tf = torch.from_numpy(ds.focus_xy[idx])
    err = (fp - tf).norm(dim=-1)
    grip_obj = (tf[:, 0] - obs["state"][:, :2]).norm(dim=-1)
    err_to_grip = (fp[:, 0] - obs["state"][:, :2]).norm(dim=-1)
    focus = {"focus_err_object_m": float(err[:, 0].median()), "focus_err_destination_m": float(err[:, 1].median()),
             "gripper_to_object_m": float(grip_obj.median()),
             "object_prediction_to_gripper_m": float(err_to_grip.median())}
    focus.update(_language_sensitivity(pol, f, obs["instruction"], fp, tf, n))
    return focus


def _language_sensitivity(pol, f, instruction: list, fp, tf, n: int) -> dict:
    """The same frames (features ``f``) with another frame's instruction (rolled by n/2; only
    frames whose two instructions differ count).  A readout that finds the object the
    instruction names moves its prediction (the objects of a multi-block scene are several cm
    apart); one that ignores the instruction does not.  ``fp``/``tf``: (n, 2, 2) predicted /
    true focus points, metres."""
    from models.policy import FOCUS_SCALE
    other = instruction[n // 2:] + instruction[:n // 2]
    differ = torch.tensor([x != y for x, y in zip(instruction, other)])
    if not differ.any():
        return {}
    with torch.no_grad():
        fs = pol.focus_head(pol.context(f, other, n)[4]).reshape(n, 2, 2) * FOCUS_SCALE
    shift = (fs - fp).norm(dim=-1)[differ]
    return {"swapped_instruction_frames": int(differ.sum()),
            "focus_shift_swapped_object_m": float(shift[:, 0].median()),
            "focus_shift_swapped_destination_m": float(shift[:, 1].median()),
            "focus_err_object_swapped_m": float((fs - tf).norm(dim=-1)[differ][:, 0].median())}


def main():
    a = build_parser().parse_args()
    import sim
    from models.training import policy_of_run

    torch.manual_seed(0)
    try:
        pol = policy_of_run(a.run)
    except (OSError, ValueError) as e:
        raise SystemExit(f"cannot load the policy of {a.run}: {e}")
    ds = sim.data.DemoDataset(a.data, horizon=pol.config.horizon, control=pol.config.control,
                              data_fraction=a.data_fraction)
    idx, n = _frame_indices(ds, a.frames, a.at_step)
    obs = _observations(ds, idx, pol)
    gt = torch.from_numpy(np.stack([ds.actions[ds.chunk_frames(int(i))[0]] for i in idx]))
    with torch.no_grad():
        pred = torch.stack([pol.predict_action_chunk(obs) for _ in range(a.samples)]).mean(0)
    moving, cos = _direction_agreement(pred, gt, a.at_step)
    focus = _focus_report(pol, ds, idx, obs, n) if getattr(pol, "focus_head", None) is not None else {}
    print(json.dumps({
        "run": a.run, "frames": n, "moving_frames": int(moving.sum()), **focus,
        "at_step": a.at_step,
        ("xy_cosine_first_8_actions" if a.at_step is not None else "xy_cosine_first_action"):
            float(cos.mean()) if moving.any() else None,
        "mae_per_dim": (pred - gt).abs().mean((0, 1)).tolist(),
        "mae_constant_predictor": (gt - gt.mean((0, 1))).abs().mean((0, 1)).tolist(),
    }))


if __name__ == "__main__":
    main()
