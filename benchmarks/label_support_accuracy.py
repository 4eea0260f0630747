"""How well do gap labels match a dataset's ground-truth phase, and how were the defaults chosen?

    python benchmarks/label_support_accuracy.py PATH... [--json FILE]

For each replay buffer with a ground-truth ``support_label`` (sim teleop / eval sets), prints the
per-frame precision / recall / F1 of ``bridge data label-support``'s labels at the defaults
(``bridge.data.support_labels.DEFAULTS``), how many episodes get exactly one segment on their
phase, how many segments fall outside any phase, how long after the phase starts the force first
passes the on threshold, and two small sweeps: the on threshold (off = on / 2, as the CLI does)
and the padding before / after each segment.  Low-dim keys only; a few seconds per file.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, replace

import numpy as np

from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.schema import ACTION, POS, SUPPORT_LABEL, TIMESTAMP
from bridge.data.support_labels import (
    DEFAULTS,
    LabelParams,
    episode_force,
    episode_time,
    has_ground_truth,
    label_from_force,
    score,
    segments,
    sum_scores,
)

ON_SWEEP = (4.0, 6.0, 8.0, 10.0, 12.0, 14.0)
PAD_SWEEP = ((0.0, 0.0), (2.0, 0.0), (4.0, 0.0), (6.0, 0.0), (4.0, 1.0))


def load(path: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(force, time, ground truth) per episode with ground truth."""
    rb = ReplayBuffer.open(path)
    keys = [k for k in (ACTION, POS, TIMESTAMP, SUPPORT_LABEL) if k in rb]
    out = []
    for i in range(rb.n_episodes):
        ep, meta = rb.get_episode(i, keys), rb.episode_meta(i)
        if not has_ground_truth(ep.get(SUPPORT_LABEL)):
            continue
        where = f"{path}: episode={i}"
        out.append((episode_force(ep, meta, where=where), episode_time(ep, meta, where), ep[SUPPORT_LABEL]))
    return out


def evaluate(episodes, params: LabelParams) -> dict:
    """Pooled per-frame scores and per-episode segment counts at ``params``."""
    scores, one, outside, missed, leads = [], 0, 0, 0, []
    for force, t, truth in episodes:
        mask = label_from_force(force, t, params)
        scores.append(score(mask, truth))
        phase = truth == 1
        hits = [bool(phase[a:b].any()) for a, b in segments(mask)]
        one += int(hits == [True])
        outside += hits.count(False)
        missed += int(phase.any() and not any(hits))
        starts = segments(phase)
        if len(starts):
            above = np.flatnonzero((force > params.on_n) & (np.arange(len(force)) >= starts[0][0]))
            if len(above):
                leads.append(float(t[above[0]] - t[starts[0][0]]))
    return {**sum_scores(scores), "episodes": len(episodes), "one_segment_on_phase": one,
            "segments_outside_phase": outside, "phases_missed": missed,
            "force_onset_after_phase_start_s": np.percentile(leads, [0, 50, 100]).tolist() if leads else None}


def row(label: str, r: dict) -> str:
    return (f"  {label:<22} P {r['precision']:.3f}  R {r['recall']:.3f}  F1 {r['f1']:.3f}   one-on-phase "
            f"{r['one_segment_on_phase']}/{r['episodes']}  outside {r['segments_outside_phase']}  "
            f"missed {r['phases_missed']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", metavar="PATH")
    ap.add_argument("--json", dest="json_out", metavar="FILE", help="also write every figure as JSON")
    args = ap.parse_args()
    d = DEFAULTS
    print(f"defaults: on {d.on_n:g} N, off {d.off_n:g} N, min {d.min_s:g} s, merge {d.merge_s:g} s, "
          f"pad {d.pad_before_s:g}/{d.pad_after_s:g} s (before/after)")
    report = {"defaults": asdict(d), "files": {}}
    for path in args.paths:
        episodes = load(path)
        if not episodes:
            print(f"{path}: no episode with a ground-truth support_label; skipped")
            continue
        res = {"defaults": evaluate(episodes, d)}
        lead = res["defaults"]["force_onset_after_phase_start_s"]
        lead_txt = f"{lead[0]:.1f} / {lead[1]:.1f} / {lead[2]:.1f} s" if lead else "-"
        print(f"{path} ({len(episodes)} episodes; force passes {d.on_n:g} N after the phase starts by "
              f"min / median / max {lead_txt})")
        print(row("defaults", res["defaults"]))
        res["on_sweep"] = {}
        for on in ON_SWEEP:
            r = evaluate(episodes, replace(d, on_n=on, off_n=on * d.off_n / d.on_n))
            res["on_sweep"][on] = r
            print(row(f"--on {on:g} (off {on * d.off_n / d.on_n:g})", r))
        res["pad_sweep"] = {}
        for before, after in PAD_SWEEP:
            r = evaluate(episodes, replace(d, pad_before_s=before, pad_after_s=after))
            res["pad_sweep"][f"{before:g},{after:g}"] = r
            print(row(f"--pad-s {before:g},{after:g}", r))
        report["files"][path] = res
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
