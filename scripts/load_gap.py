"""How far commands reach, and how far the arm gets, while it carries a load.

    python scripts/load_gap.py --logs runs/pulley_gap/logs --data runs/cpu_long/pulley/data/base.zarr \
        runs/cpu_long/pulley/data/full_teleop.zarr [--axis 0] [--force 5]

For rollout logs (`bridge eval ... --logs`) and for demonstration replay buffers it prints, over the
frames whose end-effector force exceeds ``--force`` N (the loaded part of the task), the furthest
commanded and reached position along ``--axis`` and the mean command-minus-reached gap.  Handheld
buffers have no commands (their observed pose is the recorded action), so for them both columns
are the observed path: what a policy trained on them learns to command.  This is the measurement
behind docs/experiments.md's pulley finding (the handheld base stops short under the ring's pull).
"""

from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np


def _row(des: np.ndarray, obs: np.ndarray, force: np.ndarray, axis: int, thr: float) -> tuple | None:
    m = np.linalg.norm(force, axis=1) > thr
    if not m.any():
        return None
    gap = (des[m, axis] - obs[m, axis]) * 1e3
    peak_force = np.linalg.norm(force[m], axis=1).max()
    return m.sum(), des[m, axis].max() * 1e3, obs[m, axis].max() * 1e3, gap.mean(), peak_force


def _episodes(path: str):
    import zarr

    z = zarr.open(path, mode="r")
    ends = z["meta/episode_ends"][:]
    starts = np.r_[0, ends[:-1]]
    data = z["data"]
    obs, force = data["robot0_eef_pos"][:], data["robot0_eef_force"][:]
    des = data["action"][:, :3] if "action" in data else obs
    for a, b in zip(starts, ends):
        yield des[a:b], obs[a:b], force[a:b]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default=None, help="folder of rollout .npz logs")
    ap.add_argument("--data", nargs="*", default=[], help="replay buffers (.zarr)")
    ap.add_argument("--axis", type=int, default=0, help="0 x, 1 y, 2 z (base frame)")
    ap.add_argument("--force", type=float, default=5.0, help="load threshold (N)")
    args = ap.parse_args()
    ax = "xyz"[args.axis]
    print(f"loaded = |F| > {args.force:g} N; positions along {ax} in mm")
    header = ("source", "loaded s", "max cmd", "max reached", "mean cmd-reached", "peak F")
    print(f"{header[0]:40s} {header[1]:>8s} {header[2]:>8s} {header[3]:>11s} {header[4]:>16s} {header[5]:>7s}")
    if args.logs:
        for f in sorted(glob.glob(os.path.join(args.logs, "*.npz"))):
            d = np.load(f)
            fps = 1.0 / np.median(np.diff(d["t"])) if len(d["t"]) > 1 else 30.0
            r = _row(d["desired_pose"][:, :3], d["observed_pose"][:, :3], d["force"], args.axis, args.force)
            outcome = json.loads(str(d["meta_json"]))["summary"].get("outcome", {}).get("outcome", "?")
            name = f"{os.path.basename(f)[:-4]} ({outcome})"
            if r is None:
                print(f"{name:40s} never loaded")
                continue
            print(f"{name:40s} {r[0] / fps:8.1f} {r[1]:8.1f} {r[2]:11.1f} {r[3]:16.1f} {r[4]:7.1f}")
    for path in args.data:
        rows = [r for r in (_row(*e, args.axis, args.force) for e in _episodes(path)) if r is not None]
        if not rows:
            print(f"{path:40s} never loaded")
            continue
        med = np.median(np.array(rows, dtype=float), axis=0)
        name = f"{os.path.basename(path.rstrip('/'))} (median of {len(rows)})"
        print(f"{name:40s} {'':8s} {med[1]:8.1f} {med[2]:11.1f} {med[3]:16.1f} {med[4]:7.1f}")


if __name__ == "__main__":
    main()
