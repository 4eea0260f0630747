"""Sampler throughput on one core: low-dim and 224 px image samples per second.

    python benchmarks/data_sampler.py [--seconds 3] [--codec blosc|jpegxl]

Targets (issue 2): >= 2000 low-dim and >= 200 image samples/s per core, so that loading never
limits training.  Three ways side by side: samples one at a time, a DataLoader collating batches
of 64, and ``SequenceDataset.get_batch`` (the trainer's: one vectorised call per batch of 64).
Prints what it measures next to the targets (the last column: the trainer's path against its
target); asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from bridge.data.sampler import SamplerConfig, SequenceDataset
from bridge.data.synthetic import make_buffer


def rate(ds, seconds: float, batch_size: int | None = None, batched: bool = False) -> float:
    """Samples/s of random access (or of a DataLoader with default collate when batch_size is set,
    or of ``get_batch`` on batches of 64 when batched)."""
    g = torch.Generator().manual_seed(0)
    n, t0 = 0, time.perf_counter()
    if batched:
        while time.perf_counter() - t0 < seconds:
            ds.get_batch(torch.randint(len(ds), (64,), generator=g).tolist())
            n += 64
    elif batch_size is None:
        while time.perf_counter() - t0 < seconds:
            for i in torch.randint(len(ds), (64,), generator=g).tolist():
                ds[i]
            n += 64
    else:
        loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=0, generator=g)
        while time.perf_counter() - t0 < seconds:
            for batch in loader:
                n += len(batch["action"])
                if time.perf_counter() - t0 >= seconds:
                    break
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--codec", default="blosc", choices=("blosc", "jpegxl"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        low = make_buffer(Path(d) / "low.zarr", n_episodes=20, lengths=[300] * 20, source="teleop", scene_dim=6)
        img = make_buffer(Path(d) / "img.zarr", n_episodes=4, lengths=[150] * 4, image_size=224, image_codec=args.codec)
        rows = []
        for name, path, cfg, target, train in [
            ("low-dim, observed", low, SamplerConfig(), "observed", True),
            ("low-dim, desired", low, SamplerConfig(), "desired", True),
            ("224px image, eval (resize only)", img, SamplerConfig(image_size=224), "observed", False),
            ("224px image, train (+ jitter)", img, SamplerConfig(image_size=224), "observed", True),
            ("224px image -> 96px, train", img, SamplerConfig(image_size=96), "observed", True),
        ]:
            ds = SequenceDataset(path, cfg, target=target, train=train)
            ds[0]
            r = rate(ds, args.seconds)
            rb = rate(ds, args.seconds, batch_size=64)
            rg = rate(ds, args.seconds, batched=True)
            target_rate = 200 if "image" in name else 2000
            rows.append((name, r, rb, rg, target_rate))
    print(f"sampler throughput, 1 thread, image codec {args.codec}")
    print(f"{'case':<34} {'samples/s':>10} {'collated':>10} {'get_batch':>10} {'vs coll.':>8} {'target':>8} "
          f"{'get_batch / target':>19}")
    for name, r, rb, rg, tr in rows:
        print(f"{name:<34} {r:>10.0f} {rb:>10.0f} {rg:>10.0f} {rg / rb:>7.1f}x {tr:>8d} {rg / tr:>18.1f}x")


if __name__ == "__main__":
    main()
