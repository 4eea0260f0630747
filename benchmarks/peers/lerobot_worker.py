"""The LeRobot side of the peer benchmark: runs in LeRobot's own virtual environment (see
``benchmarks/lerobot_peer.py``, which creates it and calls this script).

``train``: LeRobot 0.4.4's DiffusionPolicy on a ``bridge data convert --to lerobot`` export, read
through ``LeRobotDataset`` (``video_backend="pyav"``) with our window's offsets, turned into our
relative representation by ``bridge.eval.peer_adapter.training_batch`` (our sampler's arithmetic),
normalised by LeRobot's processor pipeline (its MIN_MAX defaults, statistics from these windows,
or with ``--stats-from`` bounds that reproduce our expert's normaliser)
and optimised by LeRobot's own ``update_policy`` step (accelerate, grad clipping, scheduler).
Checkpoints every ``--checkpoint-every`` steps; a rerun resumes from the last one.

``serve``: loads a checkpoint and answers length-prefixed npz messages on stdin/stdout
(``peer_adapter.pack``): unnormalised inputs and initial noise in, the unnormalised relative
chunk (B, H, 10) out, sampled by LeRobot's ``conditional_sample`` (DDIM, deterministic given the
noise) over the whole horizon.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"
sys.path.insert(0, str(SRC))  # bridge.eval.peer_adapter and bridge.data (numpy + scipy only)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bridge.data.schema import WindowSpec  # noqa: E402
from bridge.eval import peer_adapter as A  # noqa: E402

REPO_ID = "local/bridge_export"
MODEL_DIR = "pretrained_model"


def _versions() -> dict:
    import importlib.metadata as md

    names = ("lerobot", "torch", "torchvision", "diffusers", "datasets", "accelerate", "numpy", "av")
    return {n: md.version(n) for n in names if _has(md, n)}


def _has(md, name: str) -> bool:
    try:
        md.version(name)
        return True
    except md.PackageNotFoundError:
        return False


# ---------------------------------------------------------------------- data
def load_windows(root: Path, window: WindowSpec) -> dict[str, np.ndarray]:
    """Every anchor frame of the export as one of our windows, in our representation."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    scene = A.EXPORT_SCENE in meta.features
    for col in (A.EXPORT_STATE, A.ACTION, A.EXPORT_START, "action_is_desired"):
        if col not in meta.features:
            sys.exit(f"{root}: feature {col!r} missing (not a bridge export?)")
    ds = LeRobotDataset(REPO_ID, root=root, delta_timestamps=A.delta_timestamps(window, scene),
                        video_backend="pyav")
    loader = torch.utils.data.DataLoader(ds, batch_size=512, shuffle=False, num_workers=0)
    parts: dict[str, list] = {}
    for b in loader:
        if not bool(b["action_is_desired"].all()):
            sys.exit(f"{root}: frames without a desired action: the teleop base trains on desired actions")
        out = A.training_batch(b[A.EXPORT_STATE].numpy(), b[A.ACTION].numpy(), b[A.EXPORT_START].numpy(),
                               b[A.EXPORT_SCENE].numpy() if scene else None)
        out["action_is_pad"] = b["action_is_pad"].numpy()
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    arrays["_episodes"] = np.array(ds.num_episodes)
    return arrays


def feature_stats(arrays: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's per-feature statistics (its own ``get_feature_stats``) over every window's frames."""
    from lerobot.datasets.compute_stats import get_feature_stats

    return {k: get_feature_stats(v.reshape(-1, v.shape[-1]), axis=0, keepdims=False)
            for k, v in arrays.items() if k in (A.OBS_STATE, A.OBS_ENV, A.ACTION)}


OUR_KEYS = {"state": A.OBS_STATE, "scene": A.OBS_ENV, "action": A.ACTION}


def stats_from_normalizer(stats: dict, path: Path) -> dict:
    """``stats`` with min/max replaced so that LeRobot's MIN_MAX ((x - min) / (max - min) * 2 - 1)
    is our normaliser's affine map (x * scale + offset) from a ``normalizer_<expert>.json``: the
    peer then sees its inputs and targets scaled exactly as our expert does (our rule clamps the
    range of near-constant dimensions and keeps the state's rot6d as it is)."""
    d = json.loads(path.read_text())
    if d.get("format") != "bridge-normalizer/1":
        sys.exit(f"{path}: format {d.get('format')!r}, expected 'bridge-normalizer/1'")
    out = {k: dict(v) for k, v in stats.items()}
    for ours, theirs in OUR_KEYS.items():
        if theirs not in out:
            continue
        if ours not in d["keys"]:
            sys.exit(f"{path}: key {ours!r} missing (needed for {theirs})")
        scale = np.asarray(d["keys"][ours]["scale"], dtype=np.float64)
        offset = np.asarray(d["keys"][ours]["offset"], dtype=np.float64)
        if scale.shape != out[theirs]["min"].shape:
            sys.exit(f"{path}: key {ours!r}: {scale.shape[0]} dimensions, the data has {out[theirs]['min'].shape[0]}")
        out[theirs]["min"] = (-1.0 - offset) / scale
        out[theirs]["max"] = (1.0 - offset) / scale
    return out


def make_config(args, window: WindowSpec, arrays: dict[str, np.ndarray]):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    inputs = {A.OBS_STATE: PolicyFeature(FeatureType.STATE, (arrays[A.OBS_STATE].shape[-1],))}
    if A.OBS_ENV in arrays:
        inputs[A.OBS_ENV] = PolicyFeature(FeatureType.ENV, (arrays[A.OBS_ENV].shape[-1],))
    outputs = {A.ACTION: PolicyFeature(FeatureType.ACTION, (arrays[A.ACTION].shape[-1],))}
    return DiffusionConfig(
        input_features=inputs, output_features=outputs, device="cpu", push_to_hub=False,
        n_obs_steps=window.state_horizon, horizon=window.action_horizon, n_action_steps=args.n_action_steps,
        down_dims=tuple(args.down_dims), kernel_size=args.kernel_size, n_groups=args.n_groups,
        diffusion_step_embed_dim=args.step_embed_dim, use_film_scale_modulation=True,
        noise_scheduler_type="DDIM", num_train_timesteps=args.train_timesteps,
        num_inference_steps=args.inference_steps, beta_schedule="squaredcos_cap_v2",
        prediction_type=args.prediction_type, clip_sample=True, do_mask_loss_for_padding=True,
        optimizer_lr=args.lr, optimizer_betas=(0.95, 0.999), optimizer_eps=1e-8, optimizer_weight_decay=1e-6,
        scheduler_name=args.scheduler, scheduler_warmup_steps=args.warmup_steps,
    )


# ---------------------------------------------------------------------- train
def train(args) -> None:
    torch.set_num_threads(args.threads)
    from accelerate import Accelerator
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    window = WindowSpec(**json.loads(args.window))
    t0 = time.perf_counter()
    cache = out / "windows.npz"
    key = json.dumps({"dataset": str(Path(args.dataset).resolve()), "window": window.to_dict()}, sort_keys=True)
    arrays = None
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            if str(z["_key"]) == key:
                arrays = {k: z[k] for k in z.files if k != "_key"}
    if arrays is None:
        arrays = load_windows(Path(args.dataset), window)
        np.savez(out / "windows.tmp.npz", _key=np.array(key), **arrays)
        os.replace(out / "windows.tmp.npz", cache)
    n_episodes = int(arrays.pop("_episodes"))
    load_s = time.perf_counter() - t0
    stats = feature_stats(arrays)
    if args.stats_from:
        stats = stats_from_normalizer(stats, Path(args.stats_from))
    cfg = make_config(args, window, arrays)
    torch.manual_seed(args.seed)
    policy = DiffusionPolicy(cfg)
    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=stats)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, num_training_steps=args.steps)
    state_file = out / "train_state.pt"
    step, log = 0, []
    if state_file.is_file() and (out / MODEL_DIR).is_dir():
        saved = torch.load(state_file, weights_only=False)
        policy = DiffusionPolicy.from_pretrained(out / MODEL_DIR, config=cfg)
        optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
        scheduler = cfg.get_scheduler_preset().build(optimizer, num_training_steps=args.steps)
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        step, log = int(saved["step"]), list(saved["log"])
        print(f"resumed at step {step}", flush=True)
    tensors = {k: torch.from_numpy(v) for k, v in arrays.items()}
    n = len(tensors[A.ACTION])
    accelerator = Accelerator(cpu=True, step_scheduler_with_optimizer=False)
    policy, optimizer, scheduler = accelerator.prepare(policy, optimizer, scheduler)
    meters = {k: AverageMeter(k, ":.4f") for k in ("loss", "grad_norm", "lr", "update_s", "dataloading_s")}
    tracker = MetricsTracker(args.batch_size, n, n_episodes, meters, initial_step=step, accelerator=accelerator)
    gen = torch.Generator().manual_seed(args.seed + step)
    order = torch.randperm(n, generator=gen)
    pos = 0
    print(f"{n} windows from {n_episodes} episodes loaded in {load_s:.1f} s; "
          f"{sum(p.numel() for p in policy.parameters())} parameters; training steps {step}..{args.steps}", flush=True)
    while step < args.steps:
        if pos + args.batch_size > n:  # epochs of a fresh permutation, the last partial batch dropped
            order, pos = torch.randperm(n, generator=gen), 0
        idx = order[pos:pos + args.batch_size]
        pos += args.batch_size
        t_data = time.perf_counter()
        batch = preprocessor({k: v[idx] for k, v in tensors.items()})
        tracker.dataloading_s = time.perf_counter() - t_data
        tracker, _ = update_policy(tracker, policy, batch, optimizer, args.grad_clip, accelerator, scheduler)
        step += 1
        tracker.step()
        log.append([step, float(tracker.loss.val), float(tracker.update_s.val) + float(tracker.dataloading_s.val)])
        if step % args.log_every == 0:
            recent = np.asarray(log[-args.log_every:])
            print(f"step {step} loss {recent[:, 1].mean():.4f} {1000 * recent[:, 2].mean():.1f} ms/step", flush=True)
        if step % args.checkpoint_every == 0 or step == args.steps:
            save(out, accelerator.unwrap_model(policy), preprocessor, postprocessor, optimizer, scheduler, step, log)
    times = np.asarray(log)[:, 2] if log else np.zeros(1)
    summary = {"steps": step, "batch_size": args.batch_size, "windows": n, "episodes": n_episodes,
               "threads": args.threads, "step_s_mean": float(times.mean()), "step_s_median": float(np.median(times)),
               "train_s": float(times.sum()), "final_loss": float(np.mean([r[1] for r in log[-100:]])) if log else None,
               "parameters": int(sum(p.numel() for p in policy.parameters())), "versions": _versions(),
               "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()
                          if k not in ("func",)}}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps({k: summary[k] for k in ("steps", "step_s_mean", "train_s", "final_loss")}), flush=True)


def save(out: Path, policy, preprocessor, postprocessor, optimizer, scheduler, step: int, log: list) -> None:
    """Weights and processors (LeRobot's save_pretrained), then the optimiser state: the state file
    is written last, so a resume never pairs new weights with an older step."""
    tmp = out / (MODEL_DIR + ".tmp")
    policy.save_pretrained(tmp)
    preprocessor.save_pretrained(tmp)
    postprocessor.save_pretrained(tmp)
    final = out / MODEL_DIR
    if final.exists():
        old = out / (MODEL_DIR + ".old")
        final.rename(old)
        tmp.rename(final)
        for f in old.iterdir():
            f.unlink()
        old.rmdir()
    else:
        tmp.rename(final)
    torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "step": step, "log": log},
               out / "train_state.pt.tmp")
    os.replace(out / "train_state.pt.tmp", out / "train_state.pt")


# ---------------------------------------------------------------------- serve
def serve(args) -> None:
    # the pipe gets only our messages: whatever a library prints goes to stderr
    stdout = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    torch.set_num_threads(args.threads)
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    path = Path(args.checkpoint) / MODEL_DIR
    policy = DiffusionPolicy.from_pretrained(path)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(path))
    model = policy.diffusion
    cfg = policy.config
    stdin = sys.stdin.buffer
    env_dim = cfg.env_state_feature.shape[0] if cfg.env_state_feature else 0
    stdout.write(A.pack({"horizon": cfg.horizon, "n_obs_steps": cfg.n_obs_steps, "env_dim": env_dim,
                         "inference_steps": model.num_inference_steps}))
    stdout.flush()
    while (msg := A.read_message(stdin)) is not None:
        batch = {k: torch.from_numpy(v) for k, v in msg.items() if k != "noise"}
        with torch.no_grad():
            batch = preprocessor(batch)
            cond = model._prepare_global_conditioning(batch)
            noise = torch.from_numpy(msg["noise"]).to(cond.dtype)
            chunk = model.conditional_sample(len(noise), global_cond=cond, noise=noise)
            action = postprocessor(chunk)
        stdout.write(A.pack({A.ACTION: action.numpy().astype(np.float32)}))
        stdout.flush()


# ---------------------------------------------------------------------- speed
def speed(args) -> None:
    """Time LeRobot's DiffusionPolicy at a given size (random weights, one thread): one action chunk
    (``generate_actions``: conditioning + DDIM) at batch 1, and one training step (``forward`` +
    backward + Adam) at ``--batch``; prints one JSON object."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.ours:  # our diffusion head at the same size, timed on this environment's torch
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from peer_speed import ours_head

        cond = args.n_obs * (args.state_dim + args.env_dim)
        print(json.dumps({**ours_head(args, cond), "global_cond_dim": cond, "versions": {"torch": torch.__version__}}))
        return
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs = {A.OBS_STATE: PolicyFeature(FeatureType.STATE, (args.state_dim,)),
              A.OBS_ENV: PolicyFeature(FeatureType.ENV, (args.env_dim,))}
    outputs = {A.ACTION: PolicyFeature(FeatureType.ACTION, (args.action_dim,))}
    cfg = DiffusionConfig(
        input_features=inputs, output_features=outputs, device="cpu", push_to_hub=False, n_obs_steps=args.n_obs,
        horizon=args.horizon, n_action_steps=args.horizon - args.n_obs + 1, down_dims=tuple(args.down_dims),
        kernel_size=5, n_groups=8, diffusion_step_embed_dim=args.step_embed_dim, use_film_scale_modulation=True,
        noise_scheduler_type="DDIM", num_train_timesteps=args.train_timesteps,
        num_inference_steps=args.inference_steps, beta_schedule="squaredcos_cap_v2", prediction_type="epsilon",
        clip_sample=True, do_mask_loss_for_padding=True)
    policy = DiffusionPolicy(cfg)
    model = policy.diffusion

    def obs(b):
        return {A.OBS_STATE: torch.randn(b, args.n_obs, args.state_dim),
                A.OBS_ENV: torch.randn(b, args.n_obs, args.env_dim)}

    chunk_ms, train_ms = [], []
    model.eval()
    with torch.no_grad():
        for i in range(args.steps + 1):
            batch = obs(1)
            t = time.perf_counter()
            model.generate_actions(batch)
            if i:
                chunk_ms.append((time.perf_counter() - t) * 1e3)
    model.train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    B = args.batch
    batch = {**obs(B), A.ACTION: torch.rand(B, args.horizon, args.action_dim) * 2 - 1,
             "action_is_pad": torch.zeros(B, args.horizon, dtype=torch.bool)}
    for i in range(args.train_steps + 1):
        t = time.perf_counter()
        loss, _ = policy.forward(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        if i:
            train_ms.append((time.perf_counter() - t) * 1e3)
    print(json.dumps({"params_m": sum(p.numel() for p in model.unet.parameters()) / 1e6,
                      "global_cond_dim": args.n_obs * (args.state_dim + args.env_dim), "chunk_ms": chunk_ms,
                      "train_ms": train_ms, "versions": _versions()}))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--dataset", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--window", required=True, help="our WindowSpec as JSON")
    t.add_argument("--steps", type=int, default=5000)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=5e-4)
    t.add_argument("--warmup-steps", type=int, default=100)
    t.add_argument("--scheduler", default="constant_with_warmup")
    t.add_argument("--grad-clip", type=float, default=1.0)
    t.add_argument("--down-dims", type=int, nargs="+", default=[32, 64, 128])
    t.add_argument("--kernel-size", type=int, default=5)
    t.add_argument("--n-groups", type=int, default=8)
    t.add_argument("--step-embed-dim", type=int, default=32)
    t.add_argument("--train-timesteps", type=int, default=50)
    t.add_argument("--inference-steps", type=int, default=16)
    t.add_argument("--prediction-type", default="epsilon")
    t.add_argument("--n-action-steps", type=int, default=4)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--stats-from", help="our normalizer_<expert>.json: normalise as that expert does "
                                        "(default: LeRobot's MIN_MAX over these windows)")
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--log-every", type=int, default=100)
    t.add_argument("--checkpoint-every", type=int, default=500)
    t.set_defaults(func=train)
    s = sub.add_parser("serve")
    s.add_argument("checkpoint")
    s.add_argument("--threads", type=int, default=1)
    s.set_defaults(func=serve)
    sp = sub.add_parser("speed")
    sp.add_argument("--state-dim", type=int, required=True)
    sp.add_argument("--env-dim", type=int, required=True)
    sp.add_argument("--action-dim", type=int, default=10)
    sp.add_argument("--n-obs", type=int, default=3)
    sp.add_argument("--horizon", type=int, default=24)
    sp.add_argument("--down-dims", type=int, nargs="+", default=[128, 256, 512])
    sp.add_argument("--step-embed-dim", type=int, default=32)
    sp.add_argument("--train-timesteps", type=int, default=50)
    sp.add_argument("--inference-steps", type=int, default=16)
    sp.add_argument("--steps", type=int, default=10, help="timed action chunks")
    sp.add_argument("--train-steps", type=int, default=6, help="timed training steps")
    sp.add_argument("--batch", type=int, default=64)
    sp.add_argument("--threads", type=int, default=1)
    sp.add_argument("--ours", action="store_true", help="time our diffusion head instead, on this torch")
    sp.set_defaults(func=speed)
    v = sub.add_parser("versions")
    v.set_defaults(func=lambda a: print(json.dumps(_versions())))
    args = p.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
