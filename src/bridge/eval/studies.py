"""The optional studies of `bridge bench --study` (the paper's appendix, and support coverage).

Each study is declared once in :data:`REGISTRY`: its name, the tasks it runs on, the datasets it
collects (with their seed slots), the checkpoints it trains, the methods it evaluates, and the
function that runs it on one task of a :class:`~bridge.eval.bench.Bench` after the four main
methods.  A study returns a comparison table (method -> aggregate with its trials, plus a
``_note`` and the paired tests in ``_paired``) that the report renders as "Study: <name>".  The
bench studies its first training seed; studies of other seeds, benched in other directories, pool
with it in ``bridge report`` (:mod:`bridge.eval.seed_merge`).  Findings and the commands behind
them: docs/experiments.md.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.eval.presets import TASKS

if TYPE_CHECKING:
    from bridge.eval.bench import Bench

# switching: ramp and blend duration of the smooth expert switch (s), as long as the switch debounce
SMOOTH_S = 0.25
# data_scaling: the appendix's ratios, handheld 100 -> 200 demos and support 81 -> 200
HANDHELD_SCALE = 2
SUPPORT_SCALE = 200 / 81
# cross_robot: the appendix collects 50 support demos on the second robot (81 on the first)
CROSS_ROBOT_SUPPORT = 50 / 81
# support_coverage: support demos that start up to this far (m, per axis) from the opening instead
# of the scripted 3 mm: where the cpu_long battery base was measured to reach the contact phase
# (mostly 1.5-10 mm off the hole, docs/experiments.md); the paper collects support where the base
# is unreliable
SUPPORT_COVERAGE_LATERAL = 0.010


@dataclass
class TaskRun:
    """What a study builds on: one task's datasets, checkpoints and main results."""

    task: str
    data: dict[str, Path]  # dataset role -> replay buffer
    ckpts: dict[str, Path]  # training name (base, support, router, teleop, mix) -> checkpoint
    trials: dict[str, list]  # main method -> its attempts at the studied training seed
    positions: list[str]
    rubric: dict[str, float]
    train_seed: int = 0  # the studied training seed (the bench's first)

    def row(self, trials) -> dict:
        """A study's row: the aggregate of ``trials`` and the trials themselves, each with the
        studied training seed, so that seeds studied in other directories pool with it
        (:mod:`bridge.eval.seed_merge`)."""
        from bridge.eval.success_stats import aggregate

        out = aggregate(trials, self.positions, self.rubric)
        out["trials_detail"] = [{**t.to_dict(), "train_seed": self.train_seed} for t in trials]
        return out

    def main(self, method: str) -> dict:
        """The row of one of the bench's own methods at the studied seed."""
        return self.row(self.trials[method])


@dataclass(frozen=True)
class Study:
    name: str
    help: str  # one line for `bridge bench --help`
    run: Callable[[Bench, TaskRun], dict]
    evaluates: tuple[str, ...]  # the methods it evaluates (ledger eval/<method>, report names)
    trains: tuple[str, ...] = ()  # checkpoints it trains (ledger train/<name>)
    datasets: dict[str, int] = field(default_factory=dict)  # dataset role it collects -> seed slot
    tasks: tuple[str, ...] = TASKS  # where it runs (elsewhere it is skipped with a message)


def _switching(b: Bench, run: TaskRun) -> dict:
    smooth = b.evaluation(run.task, "bridge_smooth", run.ckpts["router"], smooth_s=SMOOTH_S)
    out = {"bridge": run.main("bridge"), "bridge_smooth": run.row(smooth),
           "_note": f"BRIDGE with a {SMOOTH_S} s gain ramp and action blend at each switch vs the paper's hard "
                    "switch; same checkpoint and trial seeds."}
    _paired(out, run, {"bridge_smooth": smooth, "bridge": run.trials["bridge"]}, (("bridge_smooth", "bridge"),))
    return out


def _data_scaling(b: Bench, run: TaskRun) -> dict:
    from bridge.training import stages

    task, data, ck = run.task, run.data, run.ckpts
    n_base, n_support = b.preset.counts(task)
    extra = b.dataset(task, "base_extra", n_base * (HANDHELD_SCALE - 1), kind="handheld")
    n_more = max(n_support + 1, round(n_support * SUPPORT_SCALE))
    more = b.dataset(task, "support_more", n_more, kind="support")
    base, both = [str(data["base"])], [str(data["base"]), str(extra)]
    base_x2 = b.train(task, "base_more", lambda cfg, d: stages.train_base(cfg, both, str(d), resume=True), stage="base")
    bridge_more = b.bridge_on(task, "more", ck["base"], base, [str(more)])
    out = {"base_handheld": run.main("base_handheld"),
           "base_handheld_more": run.row(b.evaluation(task, "base_handheld_more", base_x2)),
           "bridge": run.main("bridge"),
           "bridge_more_support": run.row(b.evaluation(task, "bridge_more_support", bridge_more))}
    out["_note"] = (f"Base on {n_base} vs {n_base * HANDHELD_SCALE} handheld demos; BRIDGE (same {n_base}-demo base) "
                    f"with {n_support} vs {n_more} support demos.")
    return out


def _cross_robot(b: Bench, run: TaskRun) -> dict:
    task, ck = run.task, run.ckpts
    n_support = b.preset.counts(task)[1]
    n_b = max(b.preset.min_demos, round(n_support * CROSS_ROBOT_SUPPORT))
    sup_b = b.dataset(task, "support_robotB", n_b, kind="support", robot="B")
    adapted = b.bridge_on(task, "robotB", ck["base"], [str(run.data["base"])], [str(sup_b)])
    on_b = lambda name, path: run.row(b.evaluation(task, name, path, robot="B"))  # noqa: E731
    out = {"base_teleop": run.main("base_teleop"), "base_teleop_robotB": on_b("base_teleop_robotB", ck["teleop"]),
           "bridge": run.main("bridge"), "bridge_robotB": on_b("bridge_robotB", ck["router"]),
           "bridge_adapted_robotB": on_b("bridge_adapted_robotB", adapted)}
    out["_note"] = (f"Trained on robot A; evaluated on robot B; adapted: the robot-A base with {n_b} support "
                    "demos collected on robot B (support expert and router retrained).")
    return out


def _tokens(b: Bench, run: TaskRun) -> dict:
    from bridge.eval.bench import training_config
    from bridge.training import stages

    task, p = run.task, b.preset
    n_tele = b.ledger.get(f"{task}/time_match")["n_teleop"]
    rgb = b.dataset(task, "full_teleop_rgb", n_tele, kind="teleop", image_size=p.image_size)
    out = {}
    for name, cls_only in (("base_teleop_spatial", False), ("base_teleop_cls", True)):
        over = {"policy": {"mode": "rgb", "encoder": {**p.vision, "cls_only": cls_only, "scene_dim": 0}}}
        if not p.vision.get("weights"):  # a random-init backbone learns at the policy's rate, not a fine-tuning one
            over["train"] = {"optim": {"encoder_lr": training_config(p, "teleop").train.optim.lr}}
        ck = b.train(task, f"teleop_rgb_{'cls' if cls_only else 'spatial'}", lambda cfg, d: stages.train_teleop(
            cfg, [str(rgb)], str(d), resume=True), stage="teleop", overrides=over)
        out[name] = run.row(b.evaluation(task, name, ck, image_size=p.image_size))
    enc = {k: v for k, v in p.vision.items() if k != "dino_overrides"}
    out["_note"] = (f"Teleop baseline on {n_tele} full-teleop demos with {p.image_size}-px wrist images, "
                    f"encoder {json.dumps(enc)}" + (" (random-init small ViT: no pretrained weights at this size)"
                                                    if not p.vision.get("weights") else "") + ".")
    return out


def _support_coverage(b: Bench, run: TaskRun) -> dict:
    task = run.task
    n_support = b.preset.counts(task)[1]
    wide = b.dataset(task, "support_wide", n_support, kind="support",
                     start_options={"start_lateral": SUPPORT_COVERAGE_LATERAL})
    bridge_wide = b.bridge_on(task, "wide", run.ckpts["base"], [str(run.data["base"])], [str(wide)])
    out = {"base_handheld": run.main("base_handheld"), "bridge": run.main("bridge"),
           "bridge_wide_support": run.row(b.evaluation(task, "bridge_wide_support", bridge_wide)),
           "base_teleop": run.main("base_teleop")}
    out["_note"] = (f"BRIDGE with {n_support} support demos starting within 3 mm of the opening (the default) vs "
                    f"{n_support} starting within {1e3 * SUPPORT_COVERAGE_LATERAL:.0f} mm (where the base arrives); "
                    "same base, support expert and router retrained.")
    return out


PAIRED_PREFIX = " Paired (exact McNemar): "
POOLED_PREFIX = " Pooled over training seeds "


def note_of_one_seed(note: str) -> str:
    """A study's note without the paired tests and the pooling that follow it (both re-counted
    whenever seeds are pooled)."""
    for marker in (POOLED_PREFIX, PAIRED_PREFIX):
        note = note.split(marker, 1)[0]
    return note


def record_paired(out: dict, per_seed: dict[str, dict[int, list]], pairs) -> None:
    """Exact McNemar of each (a, b) on the same trials of every training seed in ``per_seed``
    (method -> seed -> attempts), into ``out["_paired"]`` and the end of ``out["_note"]``."""
    from bridge.eval.success_stats import paired_comparison

    if not pairs:
        return
    rows, words = [], []
    for a, b in pairs:
        c = paired_comparison(per_seed[a], per_seed[b])
        rows.append({"method": a, "against": b, **c})
        words.append(f"{a} vs {b}: {c['b']} won, {c['c']} lost of {c['n_pairs']} paired trials, "
                     f"p = {c['p_value']:.2g}" if c["n_pairs"] else f"{a} vs {b}: no paired trials")
    out["_paired"] = rows
    note = out.get("_note", "").split(PAIRED_PREFIX, 1)[0]
    out["_note"] = note + PAIRED_PREFIX + "; ".join(words) + "."


def _paired(out: dict, run: TaskRun, trials: dict[str, list], pairs: tuple[tuple[str, str], ...]) -> None:
    record_paired(out, {m: {run.train_seed: t} for m, t in trials.items()}, pairs)


def _takeover(b: Bench, run: TaskRun) -> dict:
    task = run.task
    n_support = b.preset.counts(task)[1]
    taken = b.takeover_dataset(task, "support_takeover", n_support, run.ckpts["router"], handover="router")
    bridge_to = b.bridge_on(task, "takeover", run.ckpts["base"], [str(run.data["base"])], [str(taken)])
    rec = b.ledger.get(f"{task}/{b.seed_part(run.train_seed)}data/support_takeover")
    trials = {"bridge": run.trials["bridge"], "bridge_takeover": b.evaluation(task, "bridge_takeover", bridge_to)}
    out = {"base_handheld": run.main("base_handheld"), "bridge": run.main("bridge"),
           "bridge_takeover": run.row(trials["bridge_takeover"]), "base_teleop": run.main("base_teleop")}
    out["_note"] = (f"BRIDGE with {n_support} support demos from the operator's own start near the opening (the "
                    f"default) vs {n_support} takeover segments recorded from where BRIDGE's router switched "
                    f"({rec['attempts']} rollouts; handovers {rec['handovers']}); same base, support expert and "
                    "router retrained.")
    _paired(out, run, trials, (("bridge_takeover", "bridge"),))
    return out


def _gains(b: Bench, run: TaskRun) -> dict:
    from bridge.eval.bench import SUPPORT_ALONE

    task, ck = run.task, run.ckpts
    alone = dict(pin="support", start="pre_insert")
    trials = {SUPPORT_ALONE: b.evaluation(task, SUPPORT_ALONE, ck["support"], **alone),
              "support_alone_base_gains": b.evaluation(task, "support_alone_base_gains", ck["support"],
                                                       support_gains="base", **alone),
              "bridge": run.trials["bridge"],
              "bridge_base_gains": b.evaluation(task, "bridge_base_gains", ck["router"], support_gains="base")}
    out = {m: run.row(t) for m, t in trials.items()}
    cfg = json.loads((Path(ck["router"]) / "config.json").read_text())["config"]
    k = {e: cfg[e]["gains"]["stiffness"][:3] for e in ("base", "support")}
    out["_note"] = (f"The support expert at the gains its demos were recorded at (K = {k['support']} N/m) vs at "
                    f"the base's (K = {k['base']} N/m): alone from the support demos' start, and within BRIDGE on "
                    "the full task; same checkpoints, same trial seeds.")
    _paired(out, run, trials, ((SUPPORT_ALONE, "support_alone_base_gains"), ("bridge", "bridge_base_gains")))
    return out


def _auto_labels(b: Bench, run: TaskRun) -> dict:
    task, ck = run.task, run.ckpts
    src = run.data["full_teleop"]
    clutch = b.segments_dataset(task, "support_clutch", src, "recorded")
    gap = b.segments_dataset(task, "support_gap", src, "gap")
    base = [str(run.data["base"])]
    with_clutch = b.bridge_on(task, "clutch", ck["base"], base, [str(clutch)])
    with_gap = b.bridge_on(task, "gap", ck["base"], base, [str(gap)])
    rec = b.ledger.get(f"{task}/data/support_gap")
    sc = rec.get("score") or {}
    trials = {"bridge_clutch_labels": b.evaluation(task, "bridge_clutch_labels", with_clutch),
              "bridge_gap_labels": b.evaluation(task, "bridge_gap_labels", with_gap)}
    out = {"base_handheld": run.main("base_handheld"),
           **{m: run.row(t) for m, t in trials.items()}, "bridge": run.main("bridge")}
    out["_note"] = (f"Support segments cut from the {rec['episodes']} full-teleop demos by their recorded phase labels "
                    f"(the clutch) vs by the desired-observed gap (`bridge data label-support`, defaults: "
                    f"{rec['segments']} segments; frame precision {sc.get('precision', float('nan')):.2f}, recall "
                    f"{sc.get('recall', float('nan')):.2f} against the phase); same base, support expert and router "
                    "retrained on each.")
    _paired(out, run, trials, (("bridge_gap_labels", "bridge_clutch_labels"),))
    return out


# in this order they run and are reported
REGISTRY: dict[str, Study] = {s.name: s for s in (
    Study("switching", "hard vs smooth expert switching, same checkpoint and trial seeds", _switching,
          evaluates=("bridge_smooth",)),
    Study("data_scaling", "more handheld demos for the base vs more support demos for BRIDGE", _data_scaling,
          evaluates=("base_handheld_more", "bridge_more_support"), trains=("base_more", "support_more", "router_more"),
          datasets={"base_extra": 5, "support_more": 6}),
    Study("cross_robot", "evaluate on sim robot B, then adapt with support demos collected on it", _cross_robot,
          evaluates=("base_teleop_robotB", "bridge_robotB", "bridge_adapted_robotB"),
          trains=("support_robotB", "router_robotB"), datasets={"support_robotB": 7},
          # the scripted pulley operator does not plan through robot B's calibration error (docs/sim.md)
          tasks=("pipe", "battery")),
    Study("tokens", "CLS vs spatial visual tokens, image observations", _tokens,
          evaluates=("base_teleop_spatial", "base_teleop_cls"), trains=("teleop_rgb_spatial", "teleop_rgb_cls"),
          datasets={"full_teleop_rgb": 4}),  # the full-teleop episodes (same seed) re-recorded with the camera
    Study("support_coverage", "BRIDGE with support demos starting where the base hands over", _support_coverage,
          evaluates=("bridge_wide_support",), trains=("support_wide", "router_wide"),
          datasets={"support_wide": 3},  # the support episodes (same seed) from wider starts
          tasks=("pipe", "battery")),  # the pulley's intermediate start is another shape
    Study("takeover", "BRIDGE on support segments recorded from where the base hands over (DAgger-style)",
          _takeover, evaluates=("bridge_takeover",), trains=("support_takeover", "router_takeover"),
          datasets={"support_takeover": 8}),
    Study("gains", "the support expert at its recorded gains vs at the base's, alone and within BRIDGE", _gains,
          evaluates=("support_alone_base_gains", "bridge_base_gains"),
          # where the contact phase has gains of its own (TaskSpec.support_gains); the pulley's support
          # runs at the base's teleop profile (docs/sim.md, "Gains of the contact phase"): nothing to compare
          tasks=("pipe", "battery")),
    Study("auto_labels", "BRIDGE on support segments labelled by the desired-observed gap vs by the clutch",
          _auto_labels, evaluates=("bridge_clutch_labels", "bridge_gap_labels"),
          trains=("support_clutch", "router_clutch", "support_gap", "router_gap")),
)}
STUDIES = tuple(REGISTRY)
