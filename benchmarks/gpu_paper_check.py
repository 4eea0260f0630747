"""Paper-size training step on a GPU: step time, throughput and peak memory (random data).

Builds the paper's policy (DINOv2 ViT-S/14 at 518 px, random init; Perceiver-IO adapter; base U-Net
[128, 256, 512]; support U-Net [96, 192, 384]) and runs stage-1 steps (encoder fine-tuned at
5e-5, AdamW, grad clip 1.0, bf16 autocast) and stage-2 steps (base frozen) on random batches that
live on the device, so the figure is the model's, not a data loader's.  Prints per-stage median
step time, samples/s, peak memory, the GPU-hours 300 epochs would take for ``--dataset-samples``,
and one DDIM-16 action chunk's latency at batch 1.

    python benchmarks/gpu_paper_check.py                  # on a GPU: 300 steps per stage, batch 64
    python benchmarks/gpu_paper_check.py --cpu-smoke      # tiny sizes, a few steps, on this CPU
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

VIT_S14 = {"hidden_size": 384, "num_attention_heads": 6, "num_hidden_layers": 12, "mlp_ratio": 4, "patch_size": 14}
TINY_VIT = {"hidden_size": 32, "num_attention_heads": 2, "num_hidden_layers": 2, "mlp_ratio": 2, "patch_size": 14}


def build_policy(args):
    from bridge.policy import BridgePolicy
    from bridge.training.config import load_config

    cfg = load_config("paper/base")
    p = copy.deepcopy(cfg.policy)
    p.encoder.weights = None  # random init: the machine may be offline; same FLOPs as the real weights
    p.encoder.dino_overrides = dict(TINY_VIT if args.cpu_smoke else VIT_S14)
    p.encoder.image_size = args.image_size
    if args.cpu_smoke:
        p.encoder.dim, p.encoder.n_heads, p.encoder.n_queries = 32, 2, 4
        for ex in (p.base, p.support):
            ex.adapter.n_heads = 2
            ex.head.down_dims = [16, 32]
        p.router.dim = p.router.hidden = 32
    support_cfg, router_cfg = p.support, p.router
    p.support, p.router = None, None
    policy = BridgePolicy(p)
    return cfg, policy, support_cfg, router_cfg


def random_batch(policy, batch: int, device, generator):
    c = policy.cfg
    s = c.encoder.image_size
    return {
        "image": torch.rand(batch, c.image_horizon, 3, s, s, device=device, generator=generator),
        "state": torch.randn(batch, c.state_horizon, c.state_dim, device=device, generator=generator),
        "action": torch.rand(batch, c.action_horizon, c.action_dim, device=device, generator=generator) * 2 - 1,
        "action_is_pad": torch.zeros(batch, c.action_horizon, dtype=torch.bool, device=device),
    }


def run_stage(name, expert, trainable_groups, policy, args, device, amp_dtype):
    opt = torch.optim.AdamW(trainable_groups, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    params = [p for g in trainable_groups for p in g["params"]]
    gen = torch.Generator(device=device).manual_seed(0)
    batches = [random_batch(policy, args.batch, device, gen) for _ in range(2)]
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times, losses = [], []
    for i in range(args.steps):
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype != torch.float32):
            loss = expert.compute_loss(batches[i % 2])
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        losses.append(float(loss.detach()))
    warm = times[min(len(times) - 1, max(1, args.steps // 10)):]
    med = statistics.median(warm)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    n_params = sum(p.numel() for p in params)
    print(f"{name:8s} trainable {n_params / 1e6:7.2f} M  step {med * 1e3:8.1f} ms (median of {len(warm)}; "
          f"first {times[0] * 1e3:.0f} ms)  {args.batch / med:8.1f} samples/s  peak mem {peak:6.2f} GiB  "
          f"loss {losses[0]:.3f} -> {losses[-1]:.3f}")
    if device.type != "cuda":
        return med
    hours = 300 * args.dataset_samples / (args.batch / med) / 3600
    print(f"{'':8s} 300 epochs x {args.dataset_samples} samples at this rate: {hours:.1f} GPU-hours on this device")
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--image-size", type=int, default=518)
    ap.add_argument("--precision", choices=("bf16", "fp32"), default="bf16")
    ap.add_argument("--dataset-samples", type=int, default=50_000, help="for the GPU-hours estimate")
    ap.add_argument("--cpu-smoke", action="store_true", help="tiny sizes on the CPU (checks the script runs)")
    args = ap.parse_args()
    if args.cpu_smoke:
        args.steps, args.batch, args.image_size = min(args.steps, 4), min(args.batch, 2), 56
        torch.set_num_threads(1)
    device = torch.device("cuda" if torch.cuda.is_available() and not args.cpu_smoke else "cpu")
    if device.type == "cpu" and not args.cpu_smoke:
        print("no CUDA device: running the paper-size check on the CPU will be slow (use --cpu-smoke)")
    amp = torch.bfloat16 if args.precision == "bf16" else torch.float32
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        print(f"device: {torch.cuda.get_device_name()}  torch {torch.__version__}  precision {args.precision}")
    else:
        print(f"device: cpu ({torch.get_num_threads()} threads)  torch {torch.__version__}  precision {args.precision}")

    cfg, policy, support_cfg, router_cfg = build_policy(args)
    policy.to(device).train()
    enc = policy.encoder
    print(f"policy: image {args.image_size} px, ViT {enc.vision.backbone.config.hidden_size}-d x "
          f"{enc.vision.backbone.config.num_hidden_layers} layers, patch tokens "
          f"{(args.image_size // 14) ** 2}, batch {args.batch}, {args.steps} steps per stage")
    o = cfg.train.optim
    enc.requires_grad_(True)
    vis = list(enc.vision.parameters())
    vis_ids = {id(p) for p in vis}
    rest = [p for p in list(enc.parameters()) + list(policy.experts["base"].parameters()) if id(p) not in vis_ids]
    run_stage("stage1", policy.experts["base"], [{"params": rest, "lr": o.lr}, {"params": vis, "lr": o.encoder_lr}],
              policy, args, device, amp)

    policy.requires_grad_(False)
    support = policy.add_support(support_cfg).to(device)
    support.requires_grad_(True)
    run_stage("stage2", support, [{"params": list(support.parameters()), "lr": o.lr}], policy, args, device, amp)

    policy.eval()
    gen = torch.Generator(device=device).manual_seed(0)
    b = random_batch(policy, 1, device, gen)
    with torch.no_grad(), torch.autocast(device.type, dtype=amp, enabled=amp != torch.float32):
        for _ in range(3):
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            cond = policy.experts["base"].batch_condition(b)
            policy.experts["base"].sample(cond)
            if device.type == "cuda":
                torch.cuda.synchronize()
            dt = time.perf_counter() - t0
    steps = policy.cfg.base.head.num_inference_steps
    print(f"inference: encoder + base adapter + DDIM-{steps} chunk at batch 1: {dt * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
