"""LeRobot's DiffusionPolicy as a peer of our teleop base, on the same demonstrations and the same
step budget, evaluated closed loop in our sim through our evaluation (issue 16, item 4).

    python benchmarks/lerobot_peer.py all --task battery \\
        --data /root/bench/cpu/battery/data/full_teleop.zarr --reference /root/bench/cpu/battery/ckpt/teleop

Stages (``all`` runs setup, convert, train, eval and offline in order; each skips what is already
done, training resumes; ``ours`` runs only when asked):

* ``setup``: LeRobot 0.4.4 in its own virtual environment (``--venv``, ``$BRIDGE_LEROBOT_VENV``,
  default ``runs/peers/lerobot-venv``), created when missing: torch and torchvision first (a
  matched pair that pip takes from this machine's disk; LeRobot's DiffusionPolicy and dataset
  modules import torchvision, and PyPI's torchvision does not load beside the CPU-only torch
  2.13.0 wheel), then lerobot ``--no-deps`` and its own requirement list (read from its
  metadata) minus torch/torchvision/torchcodec (videos decode with pyav), plus scipy (our pose
  arithmetic).  LeRobot pins torch<2.11, which is not on this disk; no pin is overridden but that.
* ``convert``: ``bridge data convert DATA --to lerobot``.
* ``train``: ``benchmarks/peers/lerobot_worker.py train`` in that venv at the configuration of our
  teleop head (``--reference``: a teleop checkpoint whose config.yaml gives the window, head,
  optimiser, batch and steps; without it the cpu preset's values).
* ``eval``: the peer behind :class:`bridge.eval.peer_adapter.LeRobotPeerPolicy` (the worker
  process serves chunks over a pipe) through ``bridge.eval.trials.evaluate`` with our bench's
  protocol (seed 0, 10 retries, 0.4 s replanning); trials are saved as they finish and a rerun
  resumes.  Results: ``<out>/<task>/eval.json`` and ``<out>/<task>/summary.json``.
* ``ours``: our teleop base (``--reference``) under the same protocol, for the side-by-side
  (``eval_ours_teleop.json``, ``summary_ours_teleop.json``).
* ``compare``: our teleop base of training seed s against each peer variant of training seed s at
  ``--seeds`` (``--seed N`` trains and evaluates seed N; its files carry ``_seed<N>``), paired on
  the same trials (exact McNemar), with per-seed, pooled and seed-bootstrap success
  (``<out>/<task>/compare.md``, ``compare.json``).
* ``offline``: the open-loop chunk error against the recorded desired actions on 40
  demonstration windows, the peer beside our teleop base (``--reference``).

``--normalization ours`` trains another peer whose LeRobot MIN_MAX bounds reproduce our teleop
base's normaliser (files suffixed ``_ours_norm``): LeRobot's own statistics stretch the
near-constant rot6d dimensions (ranges of 1e-5) to [-1, 1], which our rule does not.
``--optim lerobot`` uses LeRobot DP's own optimiser preset, ``--schedule`` another learning-rate
schedule (benchmarks/peers/README.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from bridge.atomic_io import write_json_atomic  # noqa: E402
from bridge.data.schema import WindowSpec  # noqa: E402

WORKER = ROOT / "benchmarks" / "peers" / "lerobot_worker.py"
LEROBOT = "lerobot==0.4.4"
# torch 2.14.1 + torchvision 0.29.1: the matched pair on this disk (a CUDA build, run on the CPU)
TORCH, TORCHVISION = "torch==2.14.1", "torchvision==0.29.1"
SKIP_REQS = ("torch", "torchvision", "torchcodec")
EXTRA_REQS = ("scipy",)


def _env() -> dict:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
               WANDB_MODE="disabled")
    return env


def _run(cmd: list[str], **kw) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    rc = subprocess.call([str(c) for c in cmd], **kw)
    if rc != 0:
        sys.exit(f"command failed (rc={rc}): {' '.join(str(c) for c in cmd)}")


# ---------------------------------------------------------------------- setup
def venv_python(args) -> Path:
    return Path(args.venv) / "bin" / "python"


def setup(args) -> dict:
    venv = Path(args.venv)
    marker = venv / "bridge_peer_versions.json"
    py = venv_python(args)
    if marker.is_file() and py.is_file():
        return json.loads(marker.read_text())
    if not py.is_file():
        _run([sys.executable, "-m", "venv", venv])
    pip = [py, "-m", "pip", "install", "--disable-pip-version-check"]
    _run(pip + [args.torch, args.torchvision])
    _run(pip + ["--no-deps", LEROBOT])
    reqs = subprocess.run([py, "-c", "import importlib.metadata as m; print('\\n'.join(m.requires('lerobot')))"],
                          check=True, capture_output=True, text=True).stdout.splitlines()
    keep = []
    for r in reqs:
        name = r.split(";")[0].strip()
        base = name.split("[")[0].split("<")[0].split(">")[0].split("=")[0].split("!")[0].split("~")[0].strip()
        if "extra ==" in r or base.lower() in SKIP_REQS:
            continue
        keep.append(r)
    # the torch pair is named again so no requirement can replace it
    _run(pip + keep + list(EXTRA_REQS) + [args.torch, args.torchvision])
    versions = json.loads(subprocess.run([py, WORKER, "versions"], check=True, capture_output=True, text=True,
                                         env=_env()).stdout)
    versions["skipped_requirements"] = [r for r in reqs if "extra ==" not in r and r not in keep]
    write_json_atomic(marker, versions)
    print(json.dumps(versions), flush=True)
    return versions


# ---------------------------------------------------------------------- reference configuration
def reference(args) -> dict:
    """Our teleop head's training setup: from a checkpoint's config.yaml, else the cpu preset's."""
    ref = {"window": WindowSpec().to_dict(), "down_dims": [32, 64, 128], "kernel_size": 5, "n_groups": 8,
           "step_embed_dim": 32, "train_timesteps": 50, "inference_steps": 16, "prediction_type": "epsilon",
           "lr": 5e-4, "warmup_steps": 100, "schedule": "constant", "grad_clip": 1.0, "batch_size": 64,
           "steps": 5000, "stiffness": None, "damping": None, "source": "cpu preset defaults"}
    if args.reference:
        import yaml

        f = Path(args.reference) / "config.yaml"
        if not f.is_file():
            sys.exit(f"{f}: missing (--reference must be a teleop checkpoint folder)")
        c = yaml.safe_load(f.read_text())
        head, optim, train = c["policy"]["base"]["head"], c["train"]["optim"], c["train"]
        ref.update(window=c["policy"]["window"], down_dims=head["down_dims"], kernel_size=head["kernel_size"],
                   n_groups=head["n_groups"], step_embed_dim=head["step_embed_dim"],
                   train_timesteps=head["num_train_timesteps"], inference_steps=head["num_inference_steps"],
                   prediction_type=head["prediction_type"], lr=optim["lr"], warmup_steps=optim["warmup_steps"],
                   schedule=optim["schedule"], grad_clip=optim["grad_clip"], batch_size=train["batch_size"],
                   steps=train["max_steps"], stiffness=c["policy"]["base"]["gains"]["stiffness"],
                   damping=c["policy"]["base"]["gains"]["damping"], source=str(f))
    if args.steps is not None:
        ref["steps"] = args.steps
    if args.optim == "lerobot":
        ref.update(LEROBOT_OPTIM)
    if args.schedule:
        ref["schedule"] = args.schedule
    return ref


# ---------------------------------------------------------------------- convert / train
def convert(args) -> Path:
    from bridge.data.convert import umi_to_lerobot

    dst = Path(args.out) / args.task / "lerobot_dataset"
    if not (dst / "meta" / "info.json").is_file():
        umi_to_lerobot(args.data, dst)
    return dst


# LeRobot 0.4.4's DiffusionConfig optimiser preset (Adam, cosine after warmup) and its train
# config's gradient clip (AdamConfig.grad_clip_norm)
LEROBOT_OPTIM = {"lr": 1e-4, "warmup_steps": 500, "schedule": "cosine", "grad_clip": 10.0}


def suffix(args) -> str:
    """File and folder suffix of a variant ("" for LeRobot's normalisation and our optimiser settings)."""
    norm = "" if args.normalization == "lerobot" else "_ours_norm"
    sched = f"_{args.schedule}" if args.schedule else ""
    seed = f"_seed{args.seed}" if args.seed else ""
    return norm + ("" if args.optim == "ours" else "_lerobot_optim") + sched + seed


def model_dir(args) -> Path:
    return Path(args.out) / args.task / ("model" + suffix(args))


def our_normalizer(args) -> Path:
    f = Path(args.reference or "") / "policy" / "normalizer_base.json"
    if not args.reference or not f.is_file():
        sys.exit(f"--normalization ours needs --reference with {f}")
    return f


def train_command(args, ref: dict, dataset: Path) -> list:
    schedule = {"constant": "constant_with_warmup", "cosine": "cosine"}[ref["schedule"]]
    extra = ["--stats-from", our_normalizer(args)] if args.normalization == "ours" else []
    return [venv_python(args), WORKER, "train", "--dataset", dataset, "--out", model_dir(args), *extra,
            "--window", json.dumps(ref["window"]), "--steps", ref["steps"], "--batch-size", ref["batch_size"],
            "--lr", ref["lr"], "--warmup-steps", ref["warmup_steps"], "--scheduler", schedule,
            "--grad-clip", ref["grad_clip"], "--down-dims", *ref["down_dims"], "--kernel-size", ref["kernel_size"],
            "--n-groups", ref["n_groups"], "--step-embed-dim", ref["step_embed_dim"],
            "--train-timesteps", ref["train_timesteps"], "--inference-steps", ref["inference_steps"],
            "--prediction-type", ref["prediction_type"], "--seed", args.seed, "--threads", 1]


def train(args, ref: dict, dataset: Path) -> dict:
    summary = model_dir(args) / "train_summary.json"
    if summary.is_file() and json.loads(summary.read_text())["steps"] >= ref["steps"]:
        return json.loads(summary.read_text())
    _run(train_command(args, ref, dataset), env=_env())
    return json.loads(summary.read_text())


# ---------------------------------------------------------------------- eval
def evaluate_peer(args, ref: dict) -> dict:
    from bridge.control.gains import Gains, profile
    from bridge.eval import peer_adapter as A
    from bridge.eval.success_stats import TrialResult, aggregate
    from bridge.eval.trials import evaluate
    from bridge.sim import make_env

    task_dir = Path(args.out) / args.task
    model = model_dir(args)
    if not (model / "pretrained_model").is_dir():
        sys.exit(f"{model}: no trained peer (run the train stage first)")
    info = json.loads((task_dir / "lerobot_dataset" / "meta" / "info.json").read_text())
    scene = info["features"].get(A.EXPORT_SCENE)
    scene_dim = int(scene["shape"][0]) if scene else 0
    gains = (Gains(np.asarray(ref["stiffness"]), np.asarray(ref["damping"])) if ref["stiffness"] is not None
             else profile("teleop"))
    results_file = task_dir / f"eval{suffix(args)}.json"
    done = [TrialResult.from_dict(r) for r in json.loads(results_file.read_text())] if results_file.is_file() else []
    backend = A.WorkerBackend([venv_python(args), WORKER, "serve", model, "--threads", 1], env=_env())
    policy = A.LeRobotPeerPolicy(backend, WindowSpec(**ref["window"]), scene_dim, gains=gains)
    t0 = time.perf_counter()
    try:
        trials = evaluate(policy, args.task, trials_per_position=args.trials, seed=0, method="lerobot_dp",
                          positions=args.positions,
                          max_retries=10, replan_period_s=0.4, done=done, workers=1,
                          on_trial=lambda rs: write_json_atomic(results_file, [r.to_dict() for r in rs]),
                          progress=True)
    finally:
        backend.close()
    write_json_atomic(results_file, [r.to_dict() for r in trials])
    env = make_env(args.task)
    positions, rubric = list(env.positions), dict(env.rubric)
    env.close()
    summary = aggregate(trials, positions, rubric)
    summary["eval_wall_s_this_run"] = time.perf_counter() - t0
    return summary


def evaluate_ours(args) -> dict:
    """Our teleop base (``--reference``) under the same protocol, in the same run as the peer."""
    from bridge.eval.success_stats import TrialResult, aggregate
    from bridge.eval.trials import evaluate
    from bridge.sim import make_env

    if not args.reference:
        sys.exit("the ours stage needs --reference (our teleop checkpoint folder)")
    task_dir = Path(args.out) / args.task
    seed = f"_seed{args.seed}" if args.seed else ""
    results_file = task_dir / f"eval_ours_teleop{seed}.json"
    done = [TrialResult.from_dict(r) for r in json.loads(results_file.read_text())] if results_file.is_file() else []
    t0 = time.perf_counter()
    trials = evaluate(str(args.reference), args.task, trials_per_position=args.trials, seed=0, method="ours_teleop",
                      positions=args.positions, max_retries=10, replan_period_s=0.4, done=done, workers=1,
                      on_trial=lambda rs: write_json_atomic(results_file, [r.to_dict() for r in rs]), progress=True)
    write_json_atomic(results_file, [r.to_dict() for r in trials])
    env = make_env(args.task)
    summary = aggregate(trials, list(env.positions), dict(env.rubric))
    env.close()
    summary["eval_wall_s_this_run"] = time.perf_counter() - t0
    write_json_atomic(task_dir / f"summary_ours_teleop{seed}.json", {"reference": str(args.reference), "eval": summary})
    print(f"{args.task}: our teleop base {summary['successes']}/{summary['trials']} success "
          f"(ci95 {summary['ci95']}), {summary['faults']} faulted attempts", flush=True)
    return summary


def offline(args, ref: dict, n: int = 40) -> dict:
    """Open-loop chunk error against the recorded desired actions on ``n`` demonstration windows
    (random episodes and anchors, seed 0): the peer beside our teleop base (``--reference``)."""
    from bridge.control.gains import profile
    from bridge.data import schema
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.eval import peer_adapter as A
    from bridge.policy.bridge_policy import BridgePolicy

    window = WindowSpec(**ref["window"])
    rb = ReplayBuffer.open(args.data)
    keys = (schema.POS, schema.ROT, schema.GRIPPER, schema.SCENE, schema.START_POSE, schema.ACTION)
    arr = {k: np.asarray(rb.array(k)[:]) for k in keys if k in rb}
    rng = np.random.default_rng(0)
    reach = (window.state_horizon - 1) * window.state_step
    span = (window.action_horizon - 1) * window.action_step
    wins, targets, ts = [], [], []
    for e in rng.choice(rb.n_episodes, n):
        sl = rb.episode_slice(int(e))
        t = int(rng.integers(sl.start + reach, sl.stop - span))
        idx = t - np.arange(window.state_horizon - 1, -1, -1) * window.state_step
        w = {k: arr[k][idx] for k in (schema.POS, schema.ROT, schema.GRIPPER, schema.SCENE) if k in arr}
        w[schema.START_POSE] = arr[schema.START_POSE][t]
        wins.append(w)
        targets.append(arr[schema.ACTION][t + np.arange(window.action_horizon) * window.action_step])
        ts.append((t - sl.start) / window.fps)
    backend = A.WorkerBackend([venv_python(args), WORKER, "serve", model_dir(args), "--threads", 1], env=_env())
    try:
        scene_dim = wins[0][schema.SCENE].shape[-1] if schema.SCENE in wins[0] else 0
        peer = A.LeRobotPeerPolicy(backend, window, scene_dim, gains=profile("teleop"))
        streams = [peer] + [peer.fork() for _ in wins[1:]]
        for i, s in enumerate(streams):
            s.reset(i)
        outs = {"lerobot_dp": A.LeRobotPeerPolicy.step_batch(streams, wins, ts)}
    finally:
        backend.close()
    if args.reference:
        ours = BridgePolicy.from_pretrained(args.reference)
        outs["ours_teleop"] = []
        for i, (w, t) in enumerate(zip(wins, ts)):
            ours.reset(i)
            outs["ours_teleop"].append(ours.step(w, t))
    res = {}
    for name, o in outs.items():
        pos = np.array([np.linalg.norm(x.actions[:, :3] - y[:, :3], axis=-1) for x, y in zip(o, targets)])
        grip = np.array([np.abs(x.actions[:, 6] - y[:, 6]) for x, y in zip(o, targets)])
        res[name] = {"pos_err_mm_first": 1000 * float(pos[:, 0].mean()), "pos_err_mm_mean": 1000 * float(pos.mean()),
                     "grip_err_mm_mean": 1000 * float(grip.mean())}
    print(json.dumps(res), flush=True)
    return {"windows": n, **res}


def report(args, ref: dict, versions: dict, train_summary: dict | None, eval_summary: dict | None,
           offline_summary: dict | None = None) -> None:
    out = {"task": args.task, "data": str(args.data), "reference": ref, "versions": versions,
           "normalization": args.normalization, "optim": args.optim, "schedule": ref["schedule"],
           "train": train_summary, "eval": eval_summary, "offline": offline_summary,
           "protocol": {"trials_per_position": args.trials, "seed": 0, "max_retries": 10, "replan_period_s": 0.4}}
    write_json_atomic(Path(args.out) / args.task / f"summary{suffix(args)}.json", out)
    if eval_summary:
        print(f"{args.task} ({args.normalization} normalisation): LeRobot DP "
              f"{eval_summary['successes']}/{eval_summary['trials']} success "
              f"(ci95 {eval_summary['ci95']}), {eval_summary['faults']} faulted attempts", flush=True)
    if train_summary:
        print(f"train: {train_summary['steps']} steps, {1000 * train_summary['step_s_mean']:.1f} ms/step mean, "
              f"{train_summary['train_s']:.0f} s", flush=True)


VARIANTS = {"": "LeRobot DP, LeRobot's min-max normalisation", "_ours_norm": "LeRobot DP, our normalisation",
            "_ours_norm_cosine": "LeRobot DP, our normalisation, cosine schedule",
            "_ours_norm_lerobot_optim": "LeRobot DP, our normalisation, LeRobot's optimiser preset"}


def compare(args) -> dict:
    """Our teleop base against every peer variant evaluated at ``--seeds``: per-seed and pooled
    success (Wilson, and a bootstrap interval over training seeds) and an exact McNemar test on
    the trials both ran (training seed s of ours paired with training seed s of the peer, on the
    same reset seeds).  Writes ``<out>/<task>/compare.json`` and ``compare.md``."""
    from bridge.eval.success_stats import TrialResult, paired_comparison, pooled
    from bridge.sim import make_env

    task_dir = Path(args.out) / args.task
    seeds = [int(s) for s in args.seeds.split(",")]
    env = make_env(args.task)
    positions, rubric = list(env.positions), dict(env.rubric)
    env.close()

    def load(stem: str) -> dict:
        per_seed = {}
        for seed in seeds:
            f = task_dir / f"{stem}{f'_seed{seed}' if seed else ''}.json"
            if f.is_file():
                per_seed[seed] = [TrialResult.from_dict(r) for r in json.loads(f.read_text())]
        return per_seed

    ours = load("eval_ours_teleop")
    if not ours:
        sys.exit(f"{task_dir}: no evaluation of our teleop base at seeds {seeds} (run the ours stage)")
    rows = {"ours_teleop": {"label": "ours: teleop base", "pooled": pooled(ours, positions, rubric)}}
    for variant, label in VARIANTS.items():
        peer = load("eval" + variant)
        if not peer:
            continue
        rows["lerobot" + (variant or "_norm")] = {
            "label": label, "pooled": pooled(peer, positions, rubric),
            "ours_vs_peer": paired_comparison(ours, peer)}
    out = {"task": args.task, "seeds": seeds, "methods": rows,
           "protocol": {"trials_per_position": args.trials, "seed": 0, "max_retries": 10, "replan_period_s": 0.4}}
    write_json_atomic(task_dir / "compare.json", out)
    lines = ["| policy | " + " | ".join(f"seed {s}" for s in seeds)
             + " | pooled | Wilson 95 % | seed bootstrap 95 % | ours - peer (paired) | McNemar p |",
             "|---|" + "---|" * len(seeds) + "---|---|---|---|---|"]
    for row in rows.values():
        pl = row["pooled"]
        per = {s["seed"]: f"{s['successes']}/{s['trials']}" for s in pl["seeds"]}
        si = pl["seed_interval"]["ci95"]
        cmp_ = row.get("ours_vs_peer")
        diff = f"{100 * cmp_['diff']:+.0f} pts on {cmp_['n_pairs']} pairs" if cmp_ and cmp_["diff"] is not None else ""
        pv = f"{cmp_['p_value']:.2g}" if cmp_ and cmp_["p_value"] is not None else ""
        lines.append(f"| {row['label']} | " + " | ".join(per.get(s, "-") for s in seeds)
                     + f" | {pl['successes']}/{pl['trials']} | [{100 * pl['ci95'][0]:.0f}, {100 * pl['ci95'][1]:.0f}]"
                     + (f" | [{100 * si[0]:.0f}, {100 * si[1]:.0f}]" if si else " | -") + f" | {diff} | {pv} |")
    table = "\n".join(lines) + "\n"
    (task_dir / "compare.md").write_text(table)
    print(table, flush=True)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("stage", choices=("setup", "convert", "train", "eval", "offline", "ours", "compare", "all"))
    p.add_argument("--task", default="battery")
    p.add_argument("--data", help="our full-teleop replay buffer (.zarr) of the task")
    p.add_argument("--reference", help="our teleop checkpoint folder: the configuration to match")
    p.add_argument("--out", default=str(ROOT / "runs" / "peers"))
    venv = os.environ.get("BRIDGE_LEROBOT_VENV", str(ROOT / "runs" / "peers" / "lerobot-venv"))
    p.add_argument("--venv", default=venv,
                   help="LeRobot's virtual environment (created when missing)")
    p.add_argument("--torch", default=TORCH)
    p.add_argument("--torchvision", default=TORCHVISION)
    p.add_argument("--steps", type=int, help="training steps (default: the reference's)")
    p.add_argument("--trials", type=int, default=3, help="trials per fixture position")
    p.add_argument("--positions", nargs="+", help="fixture positions to evaluate (default: all the task's)")
    p.add_argument("--seed", type=int, default=0,
                   help="training seed of the peer (files of a seed other than 0 carry _seed<N>)")
    p.add_argument("--seeds", default="0,1,2", help="compare: the training seeds to pair")
    p.add_argument("--optim", choices=("ours", "lerobot"), default="ours",
                   help="ours: the reference's lr, warmup, schedule and clip; lerobot: LeRobot DP's own preset")
    p.add_argument("--schedule", choices=("constant", "cosine"),
                   help="learning-rate schedule after the warmup (default: the --optim choice's)")
    p.add_argument("--normalization", choices=("lerobot", "ours"), default="lerobot",
                   help="lerobot: its MIN_MAX over the training windows; ours: bounds that reproduce our teleop "
                        "base's normaliser (--reference's normalizer_base.json)")
    args = p.parse_args(argv)
    if args.stage == "ours":
        evaluate_ours(args)
        return
    if args.stage == "compare":
        compare(args)
        return
    versions = setup(args)
    if args.stage == "setup":
        return
    ref = reference(args)
    if args.stage in ("convert", "train", "all") and not args.data:
        sys.exit("--data is required to convert the demonstrations")
    dataset = convert(args) if args.data else Path(args.out) / args.task / "lerobot_dataset"
    train_summary = None
    if args.stage in ("train", "all"):
        train_summary = train(args, ref, dataset)
    summary_file = model_dir(args) / "train_summary.json"
    if train_summary is None and summary_file.is_file():
        train_summary = json.loads(summary_file.read_text())
    summary_out = Path(args.out) / args.task / f"summary{suffix(args)}.json"
    earlier = json.loads(summary_out.read_text()) if summary_out.is_file() else {}
    eval_summary, offline_summary = earlier.get("eval"), earlier.get("offline")
    if args.stage in ("eval", "all"):
        eval_summary = evaluate_peer(args, ref)
    if args.stage in ("offline", "all"):
        if not args.data:
            sys.exit("--data is required for the offline check")
        offline_summary = offline(args, ref)
    if args.stage != "convert":
        report(args, ref, versions, train_summary, eval_summary, offline_summary)


if __name__ == "__main__":
    main()
