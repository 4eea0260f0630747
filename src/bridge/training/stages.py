"""The three BRIDGE training stages and the paper's two baselines.

Each stage validates its datasets first (a DataError before any training), trains with
:class:`bridge.training.trainer.Trainer` and writes into ``out_dir``:

* ``policy/``  the policy checkpoint (``BridgePolicy.save_pretrained``; EMA weights), what
  ``BridgePolicy.from_pretrained`` and ``--base`` / ``--support`` take;
* ``train/``   the trainer's checkpoints and ``log.csv`` (``resume=True`` continues from them);
* ``config.yaml`` the experiment config used; stage 3 also ``label_stats.json``.

Stage 1 ``train_base``: encoder + base adapter + base head on handheld data (observed targets).
Stage 2 ``train_support``: base expert and encoder frozen (checked bit-identical afterwards);
support adapter phi_s + smaller head on the support episodes' desired actions.
Stage 3 ``train_router``: base Z_latent of base and support samples from the frozen base, kNN
pseudo-labels (:mod:`bridge.training.knn`), distilled into the router with BCE.
Baselines: ``train_teleop`` (base architecture, full-teleop desired actions) and ``train_mix``
(base architecture, handheld observed + support desired, naively mixed).
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from bridge.atomic_io import write_json_atomic
from bridge.control.gains import Gains
from bridge.errors import ConfigError, DataError
from bridge.training.config import ExperimentConfig, TrainConfig, changed_leaves, load_config, save_config

Paths = Sequence[str | os.PathLike]
Hook = Callable[[int, float], None]


# ---------------------------------------------------------------------- data
def sampler_config(cfg: ExperimentConfig, expert: str = "base"):
    """The data layer's SamplerConfig: horizons (and whether ``expert``'s state has the force) from
    the policy config, the rest from ``sampler``."""
    from bridge.data.images import JitterConfig
    from bridge.data.sampler import SamplerConfig

    p, s = cfg.policy, cfg.sampler
    rgb = p.mode == "rgb"
    return SamplerConfig.from_policy(
        p, extra_latency_steps=s.latency_steps, image_size=(s.image_size or p.encoder.image_size) if rgb else None,
        jitter=JitterConfig() if s.jitter else None, mask_path=s.mask_path, validate=s.validate,
        action_rot6d=s.action_rot6d, action_norm=s.action_norm, use_force=p.expert_force(expert),
    )


def validate_datasets(paths: Paths, role: str, need_desired: bool = False) -> list[Path]:
    """Every path exists and is a valid replay buffer (DataError naming file/key/episode otherwise)."""
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.data.validate import check

    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    if not paths:
        raise DataError(f"no {role} dataset given (--data)")
    for p in paths:
        if not p.exists():
            raise DataError(f"{p}: {role} dataset does not exist")
        check(p)
        if need_desired:
            rb = ReplayBuffer.open(p)
            if "action" not in rb:
                raise DataError(f"{p}: key=action: the {role} dataset has no desired actions "
                                "(teleop episodes record them)")
    return paths


def _dataset(cfg: ExperimentConfig, paths: Paths, target: str, normalizer=None, train: bool = True,
             expert: str = "base"):
    from bridge.data.sampler import SequenceDataset

    ds = SequenceDataset([str(p) for p in paths], sampler_config(cfg, expert), target=target, normalizer=normalizer,
                         train=train)
    if len(ds) == 0:
        raise DataError(f"{paths[0]}: no training samples")
    return ds


def _processor(pcfg, normalizer, ds, expert: str = "base"):
    """The expert's run-time processor with the image preprocessing ``ds`` trains it on (resize,
    gripper mask; no jitter): saved with the checkpoint and applied in ``policy.step``."""
    from bridge.policy.processor import ExpertProcessor

    return ExpertProcessor.for_policy(pcfg, normalizer, transform=ds.image_transform, expert=expert)


def _fit_policy_to_data(pcfg, ds) -> None:
    """Low-dim mode: take scene_dim from the data (0 in the config = 'whatever the data has')."""
    if pcfg.mode != "lowdim":
        if not ds.has_images:
            raise DataError(f"{ds.source.paths[0]}: key=camera0_rgb: an rgb policy needs images "
                            "(or use a lowdim config)")
        return
    if pcfg.encoder.scene_dim == 0 and ds.has_scene:
        pcfg.encoder.scene_dim = int(ds.scene_dim)
    elif pcfg.encoder.scene_dim and (not ds.has_scene or ds.scene_dim != pcfg.encoder.scene_dim):
        got = ds.scene_dim if ds.has_scene else "none"
        raise DataError(f"{ds.source.paths[0]}: key=scene_state: policy.encoder.scene_dim={pcfg.encoder.scene_dim}, "
                        f"data has {got}")


def _recorded_gains(ds) -> Gains | None:
    """The controller gains the episodes were recorded with (their metadata), so that an expert runs
    at the gains its demonstrations were made at.  Episodes that disagree give the per-axis median,
    with a warning; damping where every episode records it, else critical for the stiffness."""
    metas = [m for m in ds.source.metas if m.stiffness is not None]
    if not metas:
        return None
    k = np.asarray([m.stiffness for m in metas], dtype=np.float64)
    d = np.asarray([m.damping for m in metas], dtype=np.float64) if all(m.damping is not None for m in metas) else None
    if np.ptp(k, axis=0).max() > 1e-6 * max(1.0, float(np.abs(k).max())):
        warnings.warn(f"{ds.source.paths[0]}: episodes were recorded at different stiffnesses "
                      f"({np.unique(k, axis=0).tolist()}); the expert runs at their per-axis median", stacklevel=3)
    return Gains(stiffness=[float(v) for v in np.median(k, axis=0)],
                 damping=None if d is None else [float(v) for v in np.median(d, axis=0)])


# ---------------------------------------------------------------------- modules the trainer sees
class ExpertObjective(nn.Module):
    """What the trainer of one expert prepares: the expert and every module its loss reads.

    The expert's upstream modules (the shared encoder; for a support expert on Z_latent, the base
    adapter) are submodules here, so that moving this module to the trainer's device moves all the
    loss touches.  Stage 1 trains the encoder; in stage 2 it and the base adapter are frozen: the
    trainer gives the optimiser only parameters that require grad, the EMA copies frozen tensors
    instead of averaging them, and frozen modules stay in eval mode whatever ``train()`` says.
    The policy checkpoint is unaffected (the expert still does not own them).
    """

    def __init__(self, expert: nn.Module):
        super().__init__()
        self.expert = expert
        for name, module in expert.upstream().items():
            self.add_module(name, module)

    def _frozen(self) -> list[nn.Module]:
        return [m for name, m in self.named_children()
                if name != "expert" and not any(p.requires_grad for p in m.parameters())]

    def train(self, mode: bool = True):
        super().train(mode)
        for m in self._frozen():
            m.eval()
        return self

    def compute_loss(self, batch):
        return self.expert.compute_loss(batch)


def _param_groups(module: ExpertObjective, cfg: TrainConfig) -> list[dict]:
    """AdamW groups: the pretrained vision backbone at encoder_lr, everything else at lr."""
    backbone = set()
    enc = getattr(module, "encoder", None)
    if enc is not None and getattr(enc, "vision", None) is not None:
        backbone = {id(p) for p in enc.vision.parameters()}
    rest = [p for p in module.parameters() if p.requires_grad and id(p) not in backbone]
    vis = [p for p in module.parameters() if p.requires_grad and id(p) in backbone]
    groups = [{"params": rest, "lr": cfg.optim.lr}]
    if vis:
        groups.append({"params": vis, "lr": cfg.optim.encoder_lr})
    return groups


def _train_cfg(cfg: ExperimentConfig, steps: int | None) -> TrainConfig:
    t = copy.deepcopy(cfg.train)
    if steps is not None:
        t.max_steps = int(steps)
        t.checkpoint_every_steps = min(t.checkpoint_every_steps, int(steps))
        t.optim.warmup_steps = min(t.optim.warmup_steps, max(1, int(steps) // 10))
    return t


# what a resumed training must share with the one whose checkpoints it continues (progress bars,
# threads, device, logging and the step budget may change between runs)
RESUME_FIXED = ("stage", "policy", "sampler", "router", "support_stiffness", "train.seed", "train.batch_size",
                "train.optim", "train.ema", "train.precision")


def _prepare_out(out_dir, cfg: ExperimentConfig) -> Path:
    """The training's folder with its ``config.yaml``; refused when it holds checkpoints of a training
    with another config, which a resume would otherwise continue as if it were this one."""
    from bridge.training.processes import is_main_process
    from bridge.training.trainer import latest_checkpoint

    out = Path(out_dir)
    saved = out / "config.yaml"
    if saved.is_file() and latest_checkpoint(out / "train" / "checkpoints") is not None:
        import json

        old, new = (json.loads(json.dumps(c.to_dict())) for c in (load_config(saved), cfg))
        differ = [k for k in changed_leaves(old, new) if any(k == f or k.startswith(f"{f}.") for f in RESUME_FIXED)]
        if differ:
            raise ConfigError(f"{saved}: {out} holds checkpoints of a training with another config "
                              f"({', '.join(differ)} differ); remove it to start afresh, or choose another --out")
    if is_main_process():  # under torchrun / accelerate launch only rank 0 writes
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.yaml")
    return out


def _save_policy(policy, path: Path) -> Path:
    """The policy checkpoint, written by the main process; every process returns once it exists."""
    from bridge.training.processes import is_main_process, wait_for_everyone

    if is_main_process():
        policy.save_pretrained(path)
    wait_for_everyone()
    return path


def resolve_checkpoint(path: str | os.PathLike, what: str) -> Path:
    """A policy folder, or a stage output folder holding ``policy/``."""
    p = Path(path)
    if (p / "config.json").is_file():
        return p
    if (p / "policy" / "config.json").is_file():
        return p / "policy"
    raise ConfigError(f"{p}: not a {what} checkpoint (no config.json in it or in {p / 'policy'})")


def _state_snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True) for k, v in module.state_dict().items()}


# ---------------------------------------------------------------------- stage 1 and baselines
def _train_single_expert(cfg: ExperimentConfig, paths: Paths, out_dir, resume: bool, target: str, name: str,
                         role: str, gains_from_data: bool, steps: int | None, hooks: Iterable[Hook]) -> Path:
    from bridge.policy import BridgePolicy

    paths = validate_datasets(paths, role, need_desired=target == "desired")
    ds = _dataset(cfg, paths, target)
    train_set, val_set = ds.split(cfg.train.val_fraction, seed=cfg.train.seed)
    if len(train_set) == 0:
        train_set, val_set = ds, None
    pcfg = copy.deepcopy(cfg.policy)
    pcfg.support, pcfg.router, pcfg.name = None, None, name
    pcfg.base = replace(pcfg.base, target=target if target != "auto" else "mixed")
    _fit_policy_to_data(pcfg, ds)
    if gains_from_data and (g := _recorded_gains(ds)) is not None:
        pcfg.base = replace(pcfg.base, gains=g)
    out = _prepare_out(out_dir, cfg)
    torch.manual_seed(cfg.train.seed)
    policy = BridgePolicy(pcfg, processors={"base": _processor(pcfg, ds.normalizer, ds)})
    module = ExpertObjective(policy.experts["base"])
    tcfg = _train_cfg(cfg, steps)
    from bridge.training.trainer import Trainer

    trainer = Trainer(module, train_set, tcfg, out / "train", val_set, _param_groups(module, tcfg), hooks=hooks,
                      name=name)
    result = trainer.fit(resume=resume)
    if result.ema is not None:
        result.ema.copy_to(module)
    return _save_policy(policy, out / "policy")


def train_base(cfg: ExperimentConfig, paths: Paths, out_dir, resume: bool = False, *, steps: int | None = None,
               hooks: Iterable[Hook] = ()) -> Path:
    """Stage 1: encoder + base adapter + base head on handheld data (observed actions)."""
    name = cfg.policy.name if cfg.policy.name != "bridge" else "base"
    return _train_single_expert(cfg, paths, out_dir, resume, "observed", name,
                                "base", False, steps, hooks)


def train_teleop(cfg: ExperimentConfig, paths: Paths, out_dir, resume: bool = False, *, steps: int | None = None,
                 hooks: Iterable[Hook] = ()) -> Path:
    """Baseline: the base architecture on full-teleop episodes' desired actions."""
    return _train_single_expert(cfg, paths, out_dir, resume, "desired", "teleop", "full_teleop", True, steps, hooks)


def train_mix(cfg: ExperimentConfig, base_paths: Paths, support_paths: Paths, out_dir, resume: bool = False, *,
              steps: int | None = None, hooks: Iterable[Hook] = ()) -> Path:
    """Baseline "naive mix": the base architecture on handheld (observed) + support (desired) data."""
    validate_datasets(support_paths, "support", need_desired=True)
    paths = [*_as_list(base_paths), *_as_list(support_paths)]
    return _train_single_expert(cfg, paths, out_dir, resume, "auto", "mix", "base+support", False, steps, hooks)


def _as_list(p) -> list:
    return [p] if isinstance(p, (str, os.PathLike)) else list(p)


# ---------------------------------------------------------------------- stage 2
def train_support(cfg: ExperimentConfig, base_ckpt, paths: Paths, out_dir, resume: bool = False, *,
                  steps: int | None = None, hooks: Iterable[Hook] = ()) -> Path:
    """Stage 2: base expert + shared encoder frozen; support adapter + head on desired actions."""
    from bridge.policy import BridgePolicy
    from bridge.policy.processor import merge_normalizers

    paths = validate_datasets(paths, "support", need_desired=True)
    base_ckpt = resolve_checkpoint(base_ckpt, "base")
    policy = BridgePolicy.from_pretrained(base_ckpt)
    if "support" in policy.experts:
        raise ConfigError(f"{base_ckpt}: already has a support expert; stage 2 starts from a base-only checkpoint")
    policy.eval()  # frozen modules stay in eval mode (the trainer only switches the support expert)
    policy.requires_grad_(False)
    frozen_before = _state_snapshot(policy)
    # the support expert reads inputs through the base-fitted encoder/adapter: base input statistics,
    # its own (support data) action statistics
    ds = _dataset(cfg, paths, "desired", expert="support")
    normalizer = merge_normalizers(policy.experts["base"].normalizer, ds.normalizer)
    ds.normalizer = normalizer  # before the split, which shares it
    train_set, val_set = ds.split(cfg.train.val_fraction, seed=cfg.train.seed)
    if len(train_set) == 0:
        train_set, val_set = ds, None
    scfg = copy.deepcopy(cfg.policy.support)
    if scfg is None:
        raise ConfigError(f"{cfg.source}: policy.support is null; stage 2 needs a support expert config")
    recorded = _recorded_gains(ds)
    if recorded is not None:
        scfg.gains = recorded
    elif cfg.support_stiffness is not None:
        scfg.gains = Gains(stiffness=list(cfg.support_stiffness))
    scfg.target = "desired"
    out = _prepare_out(out_dir, cfg)
    torch.manual_seed(cfg.train.seed)
    support = policy.add_support(scfg, normalizer)
    support.processor = _processor(policy.cfg, normalizer, ds, expert="support")
    base_images = policy.experts["base"].processor.image_step
    if base_images is not None and not base_images.same_settings(support.processor.image_step):
        # at run time the shared encoder reads the images the base processor makes
        warnings.warn(f"{base_ckpt}: the base expert was trained on images preprocessed otherwise "
                      "(sampler.image_size / sampler.mask_path) than stage 2's support data", stacklevel=2)
    support.requires_grad_(True)
    module = ExpertObjective(support)  # with the frozen encoder (and base adapter): they move with it
    tcfg = _train_cfg(cfg, steps)
    from bridge.training.trainer import Trainer

    trainer = Trainer(module, train_set, tcfg, out / "train", val_set, _param_groups(module, tcfg), hooks=hooks,
                      name="support")
    result = trainer.fit(resume=resume)
    if result.ema is not None:
        result.ema.copy_to(module)
    after = _state_snapshot(policy)
    changed = [k for k, v in frozen_before.items() if not torch.equal(v, after[k])]
    if changed:
        raise RuntimeError(f"stage 2 changed frozen base/encoder weights: {changed[:3]}")
    return _save_policy(policy, out / "policy")


# ---------------------------------------------------------------------- stage 3
@torch.no_grad()
def extract_latents(policy, ds, batch_size: int = 256) -> dict[str, np.ndarray]:
    """Base Z_latent of every sample of ``ds`` with the frozen base, plus what labelling needs."""
    from torch.utils.data import DataLoader

    policy.eval()
    dev = policy.device
    out = {k: [] for k in ("latent", "privileged", "episode", "frame", "support_label")}
    for batch in DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0):
        b = {k: v.to(dev) for k, v in batch.items()}
        out["latent"].append(policy.base_latent(b).float().cpu())
        out["privileged"].append(batch["privileged"])
        out["episode"].append(batch["episode_index"])
        out["frame"].append(batch["frame_index"])
        out["support_label"].append(batch["support_label"][:, 0])
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def router_targets(labels: np.ndarray, episode: np.ndarray, frame: np.ndarray, horizon: int, step: int,
                   mode: str = "future") -> tuple[np.ndarray, np.ndarray]:
    """Per-step router targets (N, H) and a mask of which are known.

    ``future``: step j of sample (e, t) is the label of frame t + j*step of episode e (the last
    frame past the end; unknown where that frame has no label, e.g. it was dropped by the
    epsilon filter).  ``broadcast``: the sample's own label on every step.
    """
    labels = np.asarray(labels, dtype=np.float32)
    n = len(labels)
    if mode == "broadcast":
        t = np.repeat(labels[:, None], horizon, axis=1)
        return t, np.ones_like(t, dtype=bool)
    lookup = {(int(e), int(f)): i for i, (e, f) in enumerate(zip(episode, frame))}
    last = {}
    for e, f in zip(episode, frame):
        last[int(e)] = max(last.get(int(e), -1), int(f))
    targets = np.zeros((n, horizon), np.float32)
    known = np.zeros((n, horizon), bool)
    for i, (e, f) in enumerate(zip(episode, frame)):
        e, f = int(e), int(f)
        for j in range(horizon):
            k = lookup.get((e, min(f + j * step, last[e])))
            if k is not None and not np.isnan(labels[k]):
                targets[i, j] = labels[k]
                known[i, j] = True
    return targets, known


class RouterObjective(nn.Module):
    """Masked BCE of the router's per-step logits against the kNN pseudo-labels."""

    def __init__(self, router: nn.Module):
        super().__init__()
        self.router = router

    def compute_loss(self, batch):
        logits = self.router(batch["z"])
        loss = nn.functional.binary_cross_entropy_with_logits(logits, batch["target"], reduction="none")
        mask = batch["known"].float()
        return (loss * mask).sum() / mask.sum().clamp_min(1.0)


class _TensorSet(torch.utils.data.Dataset):
    def __init__(self, **tensors):
        self.t = tensors
        self.n = len(next(iter(tensors.values())))

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {k: v[i] for k, v in self.t.items()}

    def get_batch(self, indices):  # a collated batch in one gather (the trainer's batched fetch)
        i = torch.as_tensor(list(indices), dtype=torch.int64)
        return {k: v[i] for k, v in self.t.items()}


def _binary_stats(pred: np.ndarray, truth: np.ndarray) -> dict:
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    tp, fp = int((pred & truth).sum()), int((pred & ~truth).sum())
    fn, tn = int((~pred & truth).sum()), int((~pred & ~truth).sum())
    return {"n": int(pred.size), "accuracy": (tp + tn) / max(1, pred.size), "precision": tp / max(1, tp + fp),
            "recall": tp / max(1, tp + fn), "tp": tp, "fp": fp, "tn": tn, "fn": fn}


def train_router(cfg: ExperimentConfig, base_ckpt, support_ckpt, base_paths: Paths, support_paths: Paths, out_dir,
                 resume: bool = False, *, steps: int | None = None, hooks: Iterable[Hook] = ()) -> Path:
    """Stage 3: kNN pseudo-labels on frozen base latents, distilled into the router (BCE).

    ``base_ckpt`` may be None (the stage-2 checkpoint carries the frozen base); when given, its
    encoder and base expert must equal the support checkpoint's.
    """
    from bridge.policy import BridgePolicy
    from bridge.training import knn
    from bridge.training.processes import is_main_process, training_device
    from bridge.training.trainer import Trainer

    base_paths = validate_datasets(base_paths, "base")
    support_paths = validate_datasets(support_paths, "support", need_desired=True)
    support_ckpt = resolve_checkpoint(support_ckpt, "support")
    policy = BridgePolicy.from_pretrained(support_ckpt)
    if "support" not in policy.experts:
        raise ConfigError(f"{support_ckpt}: has no support expert (run `bridge train support` first)")
    if base_ckpt is not None:
        base = BridgePolicy.from_pretrained(resolve_checkpoint(base_ckpt, "base"))
        mine = {**{f"encoder.{k}": v for k, v in policy.encoder.state_dict().items()},
                **{f"base.{k}": v for k, v in policy.experts["base"].state_dict().items()}}
        theirs = {**{f"encoder.{k}": v for k, v in base.encoder.state_dict().items()},
                  **{f"base.{k}": v for k, v in base.experts["base"].state_dict().items()}}
        if mine.keys() != theirs.keys() or any(not torch.equal(v, theirs[k]) for k, v in mine.items()):
            raise ConfigError(f"{base_ckpt}: is not the base the support checkpoint {support_ckpt} was trained on")
        del base
    policy.requires_grad_(False)
    policy.to(training_device(cfg.train))  # the frozen base extracts the latents where the router trains
    rc = cfg.router
    out = _prepare_out(out_dir, cfg)
    base_norm = policy.experts["base"].normalizer
    base_ds = _dataset(cfg, base_paths, "observed", normalizer=base_norm, train=False)
    sup_ds = _dataset(cfg, support_paths, "desired", normalizer=base_norm, train=False)
    zb = extract_latents(policy, base_ds, rc.extract_batch_size)
    zs = extract_latents(policy, sup_ds, rc.extract_batch_size)

    kc = rc.knn
    priv_b = priv_s = stats = None
    if kc.use_privileged:
        both = np.concatenate([zb["privileged"], zs["privileged"]])
        stats = (both.mean(0), both.std(0))
        priv_b, priv_s = zb["privileged"], zs["privileged"]
    mean = np.concatenate([zb["latent"], zs["latent"]]).mean(0) if kc.center else None
    fb = knn.labelling_features(zb["latent"], priv_b, kc.privileged_weight, stats, mean)
    fs = knn.labelling_features(zs["latent"], priv_s, kc.privileged_weight, stats, mean)
    labels = knn.pseudo_label(fb, fs, k=kc.k, epsilon=kc.epsilon, eta_rho=kc.eta_rho, precision=kc.precision,
                              chunk_bytes=kc.chunk_mb << 20)

    # router training set: kept base latents + every support latent; episodes of the two banks kept apart
    kept = labels.keep_base
    base_lab = np.full(len(kept), np.nan, np.float32)
    base_lab[kept] = labels.base_labels
    H, step = policy.cfg.window.action_horizon, policy.cfg.window.action_step
    tb, mb = router_targets(base_lab, zb["episode"], zb["frame"], H, step, rc.targets)
    ts, ms = router_targets(labels.support_labels.astype(np.float32), zs["episode"], zs["frame"], H, step, rc.targets)
    z = np.concatenate([zb["latent"][kept], zs["latent"]])
    target = np.concatenate([tb[kept], ts])
    known = np.concatenate([mb[kept], ms])
    own = np.concatenate([labels.base_labels, labels.support_labels]).astype(bool)
    episode = np.concatenate([zb["episode"][kept], zs["episode"] + int(zb["episode"].max()) + 1])
    rng = np.random.default_rng(cfg.train.seed)
    eps = np.unique(episode)
    val_eps = rng.permutation(eps)[: int(round(rc.val_fraction * len(eps)))] if len(eps) > 1 else []
    is_val = np.isin(episode, val_eps)
    as_t = lambda a: torch.as_tensor(a)  # noqa: E731
    train_set = _TensorSet(z=as_t(z[~is_val]), target=as_t(target[~is_val]), known=as_t(known[~is_val]))
    val_set = None
    if is_val.any():
        val_set = _TensorSet(z=as_t(z[is_val]), target=as_t(target[is_val]), known=as_t(known[is_val]))

    torch.manual_seed(cfg.train.seed)
    router = policy.add_router(copy.deepcopy(cfg.policy.router) if cfg.policy.router is not None else None)
    router.requires_grad_(True)
    module = RouterObjective(router)
    tcfg = copy.deepcopy(cfg.train)
    tcfg.max_steps = int(steps or rc.steps)
    tcfg.batch_size = rc.batch_size
    tcfg.checkpoint_every_steps = min(tcfg.checkpoint_every_steps, tcfg.max_steps)
    tcfg.val_every_steps = max(1, tcfg.max_steps // 5)
    tcfg.precision = "fp32"
    tcfg.ema = replace(tcfg.ema, enabled=False)
    tcfg.optim = replace(tcfg.optim, lr=rc.lr, weight_decay=rc.weight_decay,
                         warmup_steps=min(rc.warmup_steps, max(1, tcfg.max_steps // 10)), encoder_lr=rc.lr)
    Trainer(module, train_set, tcfg, out / "train", val_set, hooks=hooks, name="router").fit(resume=resume)

    # what the router learnt, against its teacher and (where recorded) the ground-truth phase
    router.eval()
    dev = next(router.parameters()).device
    with torch.no_grad():
        prob = torch.cat([policy.gate(torch.as_tensor(z[i:i + 4096]).to(dev)).cpu()
                          for i in range(0, len(z), 4096)]).numpy()
    gi = policy.cfg.switching.gate_index
    pred = prob[:, gi] > policy.cfg.switching.eta
    report = {"knn": labels.stats, "router": {
        "train_vs_knn": _binary_stats(pred[~is_val], own[~is_val]),
        "val_vs_knn": _binary_stats(pred[is_val], own[is_val]) if is_val.any() else None,
        "gate_index": gi, "eta": policy.cfg.switching.eta}}
    gt = np.concatenate([zb["support_label"][kept], zs["support_label"]])
    if (gt >= 0).any():
        g = gt >= 0
        report["knn_vs_ground_truth"] = _binary_stats(own[g], gt[g] > 0.5)
        report["router_vs_ground_truth"] = _binary_stats(pred[g], gt[g] > 0.5)
    gtb = zb["support_label"]
    if (gtb >= 0).any():  # which base frames the epsilon filter removed, by ground-truth phase
        report["filter_removed_by_phase"] = {
            "support_phase": int((~kept & (gtb > 0.5)).sum()),
            "free_space": int((~kept & (gtb >= 0) & (gtb <= 0.5)).sum())}
    if is_main_process():
        write_json_atomic(out / "label_stats.json", report, indent=2)
    return _save_policy(policy, out / "policy")
