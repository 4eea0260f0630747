"""One task's training seeds, benched in several directories, as one task result.

A bench of the ``cpu`` preset trains and evaluates every method once per training seed; three seeds
of one task can outlast one machine's session.  Benches of the same preset and bench seed run with
disjoint ``--seeds`` (e.g. ``--seeds 0`` here, ``--seeds 1,2`` elsewhere) give the same datasets
and the same trial seeds, so their seeds pool exactly as if one bench had run them all: each
method's trials are re-pooled from ``trials_detail``, the paired comparisons re-counted trial for
trial within each seed, and each expert's ratio to its demonstrator re-derived from the per-seed
counts.  That the seeds trained on one dataset is checked, not assumed: every source must record
the same :func:`~bridge.data.replay_buffer.content_digest` for every dataset, and the same
demonstrator outcomes on the same resets.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from bridge.errors import BridgeError
from bridge.eval.success_stats import TrialResult, comparisons, pooled

SAME_INFO = ("positions", "rubric", "trials_per_position")


def _seeds(res: dict) -> list[int]:
    return [int(s) for s in res.get("info", {}).get("train_seeds") or ()]


def _check_sources(task: str, sources: Sequence[tuple[Path, dict]]) -> None:
    first_path, first = sources[0]
    seen: dict[int, Path] = {}
    for path, res in sources:
        for s in _seeds(res):
            if s in seen:
                raise BridgeError(f"{path}: task {task!r} is also in {seen[s]} with training seed {s}; "
                                  "each training seed of a task merges from one directory")
            seen[s] = path
        for key in SAME_INFO:
            if res["info"].get(key) != first["info"].get(key):
                raise BridgeError(f"{path}: task {task!r}: info.{key} differs from {first_path}; "
                                  "merge seeds of one protocol")
        digests = res["info"].get("dataset_digests")
        if not digests:
            raise BridgeError(f"{path}: task {task!r}: info records no dataset_digests, so nothing shows its "
                              "seeds trained on the same datasets as the others (re-run its bench)")
        if digests != first["info"].get("dataset_digests"):
            roles = sorted(r for r in set(digests) | set(first["info"]["dataset_digests"])
                           if digests.get(r) != first["info"]["dataset_digests"].get(r))
            raise BridgeError(f"{path}: task {task!r}: datasets differ from {first_path} ({', '.join(roles)}); "
                              "seeds merge only when trained on the same datasets")
        if _demo_counts(res) != _demo_counts(first):
            raise BridgeError(f"{path}: task {task!r}: the demonstrators' outcomes differ from {first_path} "
                              "(other resets or trial counts)")


def _check_same_entries(task: str, sources: Sequence[tuple[Path, dict]], methods: Sequence[str]) -> None:
    """Every source evaluated the same methods and experts: a seed missing one would otherwise
    drop out of that row, or the row out of the merge, without a word."""
    def entries(res: dict) -> tuple[set, set]:
        return {m for m in methods if m in res}, set(res.get("experts") or ())

    first_path, first = sources[0]
    want = entries(first)
    for path, res in sources[1:]:
        got = entries(res)
        for kind, a, b in (("methods", want[0], got[0]), ("experts", want[1], got[1])):
            if a != b:
                diff = ", ".join(sorted(a ^ b))
                raise BridgeError(f"{path}: task {task!r}: its {kind} differ from {first_path}'s ({diff}); "
                                  "seeds merge only when every source evaluated the same")


def _demo_counts(res: dict) -> dict | None:
    demo = res.get("demonstrator")
    return None if demo is None else {k: (d.get("successes"), d.get("trials")) for k, d in demo.items()}


def merge_task_seeds(task: str, sources: Sequence[tuple[Path, dict]]) -> dict:
    """``sources``: (directory, that directory's result for ``task``); every training seed once.

    The analysis (which a bench builds on its first training seed) comes from the source holding
    the lowest seed; a study benched in several sources (each on its own first seed) is pooled
    over them, one held by a single source is taken as it is; ``info.merged_from`` names each
    source and its seeds."""
    for path, res in sources:
        if not _seeds(res):
            other = next(p for p, _ in sources if p != path)
            raise BridgeError(f"{path}: task {task!r} is also in {other}, and a result without "
                              "info.train_seeds cannot merge by seed; merge each task from one directory")
    sources = sorted(sources, key=lambda pr: min(_seeds(pr[1])))
    _check_sources(task, sources)
    first_path, first = sources[0]
    info = first["info"]
    positions, rubric = info["positions"], info["rubric"]
    seeds = sorted(s for _, r in sources for s in _seeds(r))
    out: dict = {"info": {**info, "train_seeds": seeds,
                          "merged_from": [{"dir": str(p), "train_seeds": _seeds(r)} for p, r in sources]}}
    from bridge.eval.report import METHODS

    _check_same_entries(task, sources, METHODS)
    per_method: dict[str, dict[int, list[TrialResult]]] = {}
    for m in METHODS:
        if m in first:
            per_method[m], out[m] = pool_rows(f"task {task!r}", m, [(p, r[m]) for p, r in sources], positions, rubric)
    out["comparisons"] = comparisons(per_method)
    for key in ("analysis", "demonstrator"):
        if key in first:
            out[key] = first[key]
    by_seed = router_by_seed(sources)
    if by_seed:
        out["analysis"] = {**out.get("analysis", {}), "router_by_seed": by_seed}
    studies = _merge_studies(task, sources, positions, rubric)
    if studies:
        out["studies"] = studies
    if "demonstrator" in first and "experts" in first:
        from bridge.eval.demonstrator import expert_entry

        out["experts"] = {}
        for m, e in first["experts"].items():
            out["experts"][m] = expert_entry(e["measure"], e["demonstrator"],
                                             [s for _, r in sources for s in r["experts"][m]["seeds"]],
                                             first["demonstrator"])
    return out


def router_by_seed(sources: Sequence[tuple[Path, dict]]) -> dict:
    """Every source's router metrics per training seed: its ``analysis.router_by_seed``, or, from a
    bench that did not record it, its analysis' router, which is its first seed's."""
    from bridge.eval.analysis import ROUTER_SUMMARY

    out: dict = {}
    for _, res in sources:
        an = res.get("analysis") or {}
        own = an.get("router_by_seed")
        if own is None and an.get("router"):
            own = {str(min(_seeds(res))): {k: an["router"].get(k) for k in ROUTER_SUMMARY}}
        out.update(own or {})
    return dict(sorted(out.items(), key=lambda kv: int(kv[0])))


def pool_rows(where: str, method: str, rows: Sequence[tuple[Path | str, dict]], positions, rubric):
    """One method's rows from several sources (each with ``trials_detail``, every trial naming its
    training seed) as (seed -> attempts, the pooled row with all the trials)."""
    per_seed: dict[int, list[TrialResult]] = {}
    detail = []
    for path, row in rows:
        if "trials_detail" not in row:
            raise BridgeError(f"{path}: {where}: {method} has no trials_detail to pool")
        for d in row["trials_detail"]:
            if "train_seed" not in d:
                raise BridgeError(f"{path}: {where}: a {method} trial has no train_seed")
            per_seed.setdefault(int(d["train_seed"]), []).append(TrialResult.from_dict(d))
            detail.append(d)
    out = pooled(per_seed, positions, rubric)
    out["trials_detail"] = sorted(detail, key=lambda d: int(d["train_seed"]))
    return per_seed, out


def _study_methods(study: dict) -> list[str]:
    return [k for k, v in study.items() if isinstance(v, dict)]


def _merge_studies(task: str, sources: Sequence[tuple[Path, dict]], positions, rubric) -> dict:
    names: list[str] = []
    for _, res in sources:
        names += [n for n in res.get("studies") or {} if n not in names]
    out = {}
    for name in names:
        holders = [(p, r["studies"][name]) for p, r in sources if name in (r.get("studies") or {})]
        out[name] = holders[0][1] if len(holders) == 1 else pool_study(task, name, holders, positions, rubric)
    return out


def pool_study(task: str, name: str, holders: Sequence[tuple[Path, dict]], positions, rubric) -> dict:
    """One study benched on a different training seed in each of ``holders``, as one study: each
    row's trials pooled over the seeds, each paired test re-counted trial for trial within each seed."""
    from bridge.eval.studies import POOLED_PREFIX, note_of_one_seed, record_paired

    first_path, first = holders[0]
    methods = _study_methods(first)
    seeds: list[int] = []
    where = f"task {task!r}: study {name!r}"
    for path, study in holders:
        if set(_study_methods(study)) != set(methods):
            raise BridgeError(f"{path}: {where} evaluates {', '.join(sorted(_study_methods(study)))}, "
                              f"{first_path} {', '.join(sorted(methods))}; a study pools only over the same methods")
        if not study.get("_train_seeds"):
            raise BridgeError(f"{path}: {where} records no _train_seeds, so its trials cannot pool with "
                              f"{first_path}'s (it predates that record: re-run its bench with the study)")
        seeds += [int(s) for s in study["_train_seeds"]]
    out: dict = {}
    per_method: dict[str, dict[int, list[TrialResult]]] = {}
    for m in methods:
        per_method[m], out[m] = pool_rows(where, m, [(p, st[m]) for p, st in holders], positions, rubric)
    out["_note"] = (note_of_one_seed(first.get("_note", "")) + POOLED_PREFIX
                    + f"{', '.join(map(str, sorted(seeds)))}; the counts above are training seed {min(seeds)}'s.")
    out["_train_seeds"] = sorted(seeds)
    record_paired(out, per_method, [(r["method"], r["against"]) for r in first.get("_paired") or ()])
    return out
