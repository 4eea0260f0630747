"""How far an expert's sampled action chunks land from the demonstrated ones, split into bias and spread.

    python benchmarks/chunk_precision.py CKPT --data DEMOS.zarr [--data MORE.zarr] [--expert base]
        [--samples 16] [--frames 40] [--step 3] [--seed 0]

For ``--frames`` frames spread over every episode of each dataset, the expert samples ``--samples``
chunks from the frame's observation window (its own sampler, as in closed loop) and the script
compares chunk step ``--step`` (0-based; step 3 is the last one executed at the bench's 0.4 s
replanning) with the demonstration's action at that step, position only, in the current EE frame:

- *bias*: the distance from the mean of the samples to the demonstrated waypoint (what more
  samples or a better sampler cannot remove: the network's function error);
- *spread*: the root-mean-square distance of the samples from their mean (the sampling noise);
- *error*: the mean distance of a sample from the demonstrated waypoint (what a rollout gets).

Rows are grouped by where the part in the hand is, from the scene state (object minus fixture,
lateral in the EE frame): far from the opening (> 30 mm), approaching (5-30 mm), over it (< 5 mm).
Give the training set and a held-out set (e.g. a bench's ``eval.zarr``, demos from the evaluation
resets) to tell an expert that did not fit its data from one that does not generalise beyond it.
The tasks tolerate about 1 mm (pipe) and 2 mm (battery) of command noise
(``benchmarks/noise_tolerance.py``).  Prints what it measures; asserts nothing.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

BUCKETS = ((">30 mm", 0.030, np.inf), ("5-30 mm", 0.005, 0.030), ("<5 mm", 0.0, 0.005))


def frame_indices(ds, frames: int) -> np.ndarray:
    """Dataset sample indices of ``frames`` frames evenly spread over each episode."""
    idx = []
    for e in ds.episodes:
        rows = ds.episode_samples(int(e))
        idx.append(rows[np.linspace(0, len(rows) - 1, min(frames, len(rows))).round().astype(int)])
    return np.concatenate(idx)


def measure(policy, expert: str, path: str, frames: int, samples: int, step: int, seed: int) -> dict:
    import torch

    from bridge.data.sampler import SamplerConfig, SequenceDataset

    exp = policy.experts[expert]
    norm = exp.normalizer
    # the checkpoint's normaliser carries the fitted ranges (rot6d, per-step): only the window matters here
    cfg = SamplerConfig.from_policy(policy.cfg, jitter=None, validate=False, use_force=policy.cfg.expert_force(expert))
    ds = SequenceDataset([path], cfg, target=exp.cfg.target, normalizer=norm, train=False)
    if not ds.has_scene:
        raise SystemExit(f"chunk_precision: {path}: no scene_state (the buckets need it)")
    idx = frame_indices(ds, frames)
    gen = torch.Generator().manual_seed(seed)
    lateral, bias, spread, err, dz = [], [], [], [], []
    for i in idx:
        raw = ds.raw_sample(int(i))
        item = ds[int(i)]
        batch = {k: v[None] for k, v in item.items() if k in ("state", "scene", "image")}
        with torch.no_grad():  # one conditioning, `samples` draws from it
            chunk = exp.sample(exp.batch_condition(batch).repeat_interleave(samples, 0), gen)
        pred = norm.unnormalize("action", chunk.numpy())[:, step, :3]
        target = raw["action"][step, :3]
        sc = raw["scene"][-1]
        lateral.append(float(np.linalg.norm(sc[9:11] - sc[0:2])))
        mean = pred.mean(0)
        bias.append(float(np.linalg.norm(mean[:2] - target[:2])))
        spread.append(float(np.sqrt(((pred[:, :2] - mean[:2]) ** 2).sum(1).mean())))
        err.append(float(np.linalg.norm(pred[:, :2] - target[:2], axis=1).mean()))
        dz.append(float(np.abs(pred[:, 2] - target[2]).mean()))
    return {k: np.asarray(v) for k, v in
            {"lateral": lateral, "bias": bias, "spread": spread, "error": err, "z_error": dz}.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("--data", action="append", required=True, help="a replay buffer (repeat for several)")
    ap.add_argument("--expert", default="base")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--frames", type=int, default=40, help="frames per episode")
    ap.add_argument("--step", type=int, default=3, help="the chunk step compared (0-based)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import torch

    from bridge.policy import BridgePolicy
    from bridge.precision import cpu_model

    torch.set_num_threads(1)
    print(f"cpu: {cpu_model()}; load average {os.getloadavg()[0]:.1f}")
    policy = BridgePolicy.from_pretrained(a.ckpt)
    if a.expert not in policy.experts:
        raise SystemExit(f"chunk_precision: {a.ckpt}: no expert {a.expert!r} (has {', '.join(policy.experts)})")
    horizon = policy.cfg.window.action_horizon
    if not 0 <= a.step < horizon:
        raise SystemExit(f"chunk_precision: --step {a.step} is outside the chunk (0 to {horizon - 1})")
    print(f"{a.ckpt}, expert {a.expert}: chunk step {a.step}, {a.samples} samples per frame, lateral (EE xy) mm; "
          f"z: mean |error| mm")
    print(f"{'data':40s} {'where':8s} {'frames':>6s} {'bias':>6s} {'spread':>6s} {'error':>6s} {'z':>6s}")
    for path in a.data:
        m = measure(policy, a.expert, path, a.frames, a.samples, a.step, a.seed)
        for name, lo, hi in BUCKETS + (("all", 0.0, np.inf),):
            sel = (m["lateral"] >= lo) & (m["lateral"] < hi)
            if not sel.any():
                continue
            row = [1000 * float(np.median(m[k][sel])) for k in ("bias", "spread", "error", "z_error")]
            print(f"{os.path.basename(path.rstrip('/')):40s} {name:8s} {int(sel.sum()):6d} "
                  + " ".join(f"{v:6.2f}" for v in row))
    print("(medians over frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
