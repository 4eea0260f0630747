"""Render an experiment directory: ``results.json`` -> ``report.md`` + CSV tables + PNG figures.

Everything a figure needs is stored in ``results.json`` (small, subsampled arrays), so
``bridge report DIR`` re-renders a report without the checkpoints or datasets.  Layout of
``results.json``::

    {"_meta": {...},
     "<task>": {"base_handheld"|"naive_mix"|"bridge"|"base_teleop": <stats.aggregate(...)> + "trials_detail"
                    (a bench pools training seeds: stats.pooled(...), with "seeds" and "seed_interval"),
                "comparisons": {"bridge_vs_<baseline>": {"diff", "p_value", "n_pairs", "b", "c", "test"}},
                "info": {"positions": [...], "rubric": {label: points}, "trials_per_position": n,
                         ["train_seeds", "datasets", "trial_seeds"]},
                "analysis": {"dataset": {...}, "collection_time": {...}, "router": {...},
                             "epsilon_sweep": [...], "eta_sweep": [...], "tracking": {...},
                             "coverage": {...}}}}

The figures are drawn by :mod:`bridge.eval.report_figures`.  Tables follow the paper's format:
per-position sub-task counts ``4--5--2``, score ``11.25/30``, success rate ``44.0%`` plus a Wilson
95 % interval; over several training seeds also per-seed successes, a seed-level bootstrap interval
and BRIDGE's paired comparison with each baseline (exact McNemar p-values).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

from bridge.atomic_io import write_json_atomic, write_text_atomic
from bridge.errors import BridgeError
from bridge.eval.success_stats import rubric_order

METHODS = ("base_handheld", "naive_mix", "bridge", "base_teleop")
METHOD_NAMES = {
    "base_handheld": "Base Policy (Handheld)",
    "naive_mix": "Naive Mix",
    "bridge": "BRIDGE (Ours)",
    "base_teleop": "Base Policy (Teleoperated)",
    "bridge_smooth": "BRIDGE, smooth switching",
    "base_handheld_more": "Base Policy (Handheld, more demos)",
    "bridge_more_support": "BRIDGE (more support demos)",
    "base_teleop_robotB": "Base Policy (Teleoperated) on robot B",
    "bridge_robotB": "BRIDGE on robot B",
    "bridge_adapted_robotB": "BRIDGE adapted with robot-B support, on robot B",
    "base_teleop_spatial": "Base Policy (Teleoperated), spatial tokens",
    "base_teleop_cls": "Base Policy (Teleoperated), CLS only",
    "bridge_wide_support": "BRIDGE (support from where the base hands over)",
    "bridge_takeover": "BRIDGE (takeover support segments)",
    "support_alone": "Support expert alone",
    "support_alone_base_gains": "Support expert alone, at the base's gains",
    "bridge_base_gains": "BRIDGE, support at the base's gains",
    "bridge_clutch_labels": "BRIDGE (support cut by the clutch labels)",
    "bridge_gap_labels": "BRIDGE (support cut by the desired-observed gap)",
}
TASK_NAMES = {"pulley": "NIST Pulley Routing", "pipe": "Pipe Insertion", "battery": "Battery Insertion"}
TASK_ORDER = ("pulley", "pipe", "battery")
RESULTS = "results.json"


# ----------------------------------------------------------------------------------------- I/O


def load_results(path: str | os.PathLike) -> dict:
    """Read ``results.json`` (a directory holding it, or the file); one-line error if unusable."""
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS
    try:
        with open(path) as f:
            results = json.load(f)
    except FileNotFoundError:
        raise BridgeError(f"{path}: no such file (run `bridge bench` or `bridge eval` first)") from None
    except json.JSONDecodeError as e:
        raise BridgeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(results, dict):
        raise BridgeError(f"{path}: expected a JSON object of tasks")
    for task in tasks_of(results):
        if "info" not in results[task]:
            raise BridgeError(f"{path}: task {task!r} has no 'info' (positions, rubric)")
        for key in ("positions", "rubric"):
            if key not in results[task]["info"]:
                raise BridgeError(f"{path}: task {task!r} info lacks {key!r}")
    return results


def merge_results(paths) -> dict:
    """The tasks of several result directories in one ``results.json`` (e.g. benches of one preset
    run task by task, or one task's training seeds, on several machines or sessions).

    A task in several directories must hold other training seeds in each, on the same datasets
    (:mod:`bridge.eval.seed_merge` pools them); every directory must come from the same preset and
    trial seed (``_meta``), since the report pairs trials and reads sizes from there.
    ``_meta.sources`` keeps each directory's own meta (its commit, command, seeds);
    ``code.parts_by_commit`` and ``sizes`` are their union."""
    from bridge.eval.seed_merge import merge_task_seeds

    merged: dict = {}
    metas: list[tuple[Path, dict]] = []
    where: dict[str, list[tuple[Path, dict]]] = {}
    for p in map(Path, paths):
        res = load_results(p)
        for task in tasks_of(res):
            where.setdefault(task, []).append((p, res[task]))
        metas.append((p, res.get("_meta") or {}))
    first_path, first = metas[0]
    for p, meta in metas[1:]:
        for key in ("preset", "seed"):
            if meta.get(key) != first.get(key):
                raise BridgeError(f"{p}: _meta.{key} is {meta.get(key)!r} but {first_path} has {first.get(key)!r}; "
                                  "merge results of one preset and trial seed")
    for task, sources in where.items():
        merged[task] = sources[0][1] if len(sources) == 1 else merge_task_seeds(task, sources)
    by_commit: dict[str, list] = {}
    for _, meta in metas:
        for commit, parts in ((meta.get("code") or {}).get("parts_by_commit") or {}).items():
            by_commit[commit] = sorted(set(by_commit.get(commit, [])) | set(parts))
    seeds = sorted({s for _, m in metas for s in (m.get("train_seeds") or [])})
    merged["_meta"] = {
        "preset": first.get("preset"), "seed": first.get("seed"), "train_seeds": seeds,
        "version": first.get("version"),
        "command": " ; ".join(m.get("command", "") for _, m in metas if m.get("command")),
        "code": {"commits": sorted(by_commit), "parts_by_commit": by_commit},
        "sizes": {t: s for _, m in metas for t, s in (m.get("sizes") or {}).items() if t in merged},
        "note": " ".join(m["note"] for _, m in metas if m.get("note")),
        "sources": [{"dir": str(p), "tasks": [t for t in tasks_of(merged) if any(q == p for q, _ in where[t])],
                     "meta": m}
                    for p, m in metas],
    }
    return merged


def tasks_of(results: dict) -> list[str]:
    names = [k for k in results if not k.startswith("_")]
    return sorted(names, key=lambda t: (TASK_ORDER.index(t) if t in TASK_ORDER else 99, t))


# ----------------------------------------------------------------------------------- formatting


def fmt_counts(per_position: dict, positions) -> str:
    """Per-position counts in the paper's style: ``4--5--2``."""
    return "--".join(str(int(per_position.get(p, 0))) for p in positions)


def fmt_score(score: float, max_score: float) -> str:
    """``11/25`` for whole scores, ``17.25/30`` otherwise (as the paper prints them)."""
    s = f"{score:.0f}" if abs(score - round(score)) < 1e-9 else f"{score:.2f}"
    return f"{s}/{max_score:.0f}"


def fmt_pct(x) -> str:
    return "--" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100.0 * x:.1f}%"


def fmt_num(x, digits: int = 3) -> str:
    return "--" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def fmt_ci(ci) -> str:
    return f"[{100.0 * ci[0]:.1f}, {100.0 * ci[1]:.1f}]"


def shown_levels(rubric: dict) -> list[str]:
    """Rubric columns of the table: all levels, except binary rubrics show only the top (pulley)."""
    order = rubric_order(rubric)
    return order[:1] if len(order) <= 2 else order


def level_header(label: str, rubric: dict) -> str:
    v = float(rubric[label])
    pts = f"{v:.1f}" if v == round(v, 1) else f"{v:g}"
    return f"{label.replace('_', ' ').title()} ({pts})"


# ------------------------------------------------------------------------------------- tables


def _evaluated(task_res: dict, methods):
    """(method, its result) for the methods this task's results hold, in ``methods``' order."""
    return [(m, task_res[m]) for m in methods if task_res.get(m) is not None]


def n_seeds(task_res: dict, methods=METHODS) -> int:
    """The most training seeds any evaluated method of the task was pooled over (1 without ``seeds``)."""
    return max([len(r.get("seeds") or [None]) for _, r in _evaluated(task_res, methods)] or [1])


def fmt_seeds(r: dict) -> str:
    """Per-seed successes, e.g. ``3/10 · 5/10 · 2/10`` (seeds in the order of ``info.train_seeds``)."""
    return " · ".join(f"{s['successes']}/{s['trials']}" for s in r.get("seeds") or []) or "--"


def eval_table_rows(task_res: dict, methods=METHODS) -> tuple[list[str], list[list[str]]]:
    """Header and rows of one task's evaluation table (Tables 2-4), pooled over training seeds; with
    several seeds also the per-seed successes and the seed-level (bootstrap) interval."""
    info = task_res["info"]
    positions, rubric = info["positions"], info["rubric"]
    levels = shown_levels(rubric)
    several = n_seeds(task_res, methods) > 1
    header = ["Method"] + [level_header(lv, rubric) for lv in levels] + ["Score", "Success", "Wilson 95% CI", "Faults",
                                                                         "Gave up"]
    if several:
        header += ["Per seed", "Seed-level 95% CI"]
    rows = []
    for m, r in _evaluated(task_res, methods):
        row = ([METHOD_NAMES.get(m, m)]
               + [fmt_counts(r["counts"].get(lv, {}), positions) for lv in levels]
               + [fmt_score(r["score"], r["max_score"]), fmt_pct(r["success_rate"]), fmt_ci(r["ci95"]),
                  str(r["faults"]), str(r.get("gave_up", "--"))])
        if several:
            ci = (r.get("seed_interval") or {}).get("ci95")
            row += [fmt_seeds(r), fmt_ci(ci) if ci else "--"]
        rows.append(row)
    return header, rows


COMPARED = (("base_handheld", "bridge_vs_base_handheld"), ("naive_mix", "bridge_vs_naive_mix"),
            ("base_teleop", "bridge_vs_base_teleop"))


def fmt_p(p) -> str:
    return "--" if p is None else (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}")


def comparison_rows(task_res: dict) -> tuple[list[str], list[list[str]]]:
    """BRIDGE against each baseline on the same trials (exact McNemar over the discordant pairs)."""
    header = ["Comparison", "Paired trials", "Only BRIDGE succeeded (b)", "Only the baseline succeeded (c)",
              "Difference (b - c) / n", "p-value (exact McNemar)"]
    rows = []
    for m, key in COMPARED:
        c = (task_res.get("comparisons") or {}).get(key)
        if not c:
            continue
        diff = c.get("diff")
        rows.append([f"BRIDGE vs {METHOD_NAMES.get(m, m)}", c["n_pairs"], c["b"], c["c"],
                     "--" if diff is None else f"{100.0 * diff:+.1f} pts", fmt_p(c.get("p_value"))])
    return header, rows


def contact_rows(task_res: dict, methods=METHODS) -> tuple[list[str], list[list[str]]]:
    """The contact phase per method (tasks with a spring terminal): who pushed it home, and how."""
    header = ["Method", "Reached terminal", "Seated", "Seated on first push", "Pushes to seat (median)",
              "Contact to seat, s (median)", "Seated within 1 / 2 / 5 s of contact",
              "Unseated: deepest push (median, mm)"]
    rows = []
    for m in methods:
        c = (task_res.get(m) or {}).get("contact")
        if not c:
            continue
        n = c["trials"]
        travel = c.get("travel_mm")
        deep = c.get("max_compression_mm_median")
        rows.append([METHOD_NAMES.get(m, m), f"{c['touched']}/{n}", f"{c['seated']}/{n}", f"{c['first_push']}/{n}",
                     fmt_num(c.get("pushes_median"), 1), fmt_num(c.get("contact_to_seat_s_median"), 2),
                     " / ".join(str(v) for v in (c.get("seated_within_s") or {}).values()) or "--",
                     "--" if deep is None else f"{deep:.2f} of {travel:.1f}"])
    return header, rows


def demonstrator_rows(task_res: dict) -> tuple[list[str], list[list[str]]]:
    demo = task_res.get("demonstrator") or {}
    rows = [[kind, f"{r['successes']}/{r['trials']} ({fmt_pct(r['success_rate'])})", fmt_ci(r["ci95"]),
             str(r["faults"]), r.get("start", "")] for kind, r in demo.items()]
    return ["demonstrator", "success", "Wilson 95 %", "faults", "start"], rows


EXPERT_NAMES = {"base_teleop": "Base (teleop)", "support_alone": "Support expert alone",
                "base_handheld": "Base (handheld)"}


def expert_rows(task_res: dict) -> tuple[list[str], list[list[str]]]:
    ex = task_res.get("experts") or {}
    rows = [[EXPERT_NAMES.get(m, m), r["measure"], f"{r['successes']}/{r['trials']} ({fmt_pct(r['rate'])})",
             fmt_ci(r["ci95"]), " / ".join(str(s["successes"]) for s in r["seeds"]),
             f"{r['demonstrator']} {fmt_pct(r['demonstrator_rate'])}",
             "--" if r["ratio"] is None else f"{r['ratio']:.2f}" + (" (>= 0.8)" if r["meets_target"] else "")]
            for m, r in ex.items()]
    return ["expert", "measured on", "success", "Wilson 95 %", "per seed", "its demonstrator", "ratio"], rows


def titled_table(title: str, note: str, header_rows: tuple[list[str], list[list[str]]]) -> list[str]:
    """A report section (heading, one-paragraph note, table) as markdown lines; none without rows."""
    header, rows = header_rows
    return [f"### {title}", "", note, "", md_table(header, rows), ""] if rows else []


def md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def _csv(path: Path, header, rows) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def eval_csv_rows(task_res: dict):
    info = task_res["info"]
    positions, rubric = info["positions"], info["rubric"]
    levels = rubric_order(rubric)
    header = ["method"] + [f"{lv}@{p}" for lv in levels for p in positions]
    header += ["trials", "successes", "score", "max_score", "success_rate", "ci95_lo", "ci95_hi", "faults"]
    header += ["gave_up", "seed_ci95_lo", "seed_ci95_hi", "successes_by_seed", "trials_by_seed", "train_seeds"]
    rows = []
    for m, r in _evaluated(task_res, METHODS):
        seeds = r.get("seeds") or []
        ci = (r.get("seed_interval") or {}).get("ci95") or ["", ""]
        rows.append(
            [m]
            + [r["counts"].get(lv, {}).get(p, 0) for lv in levels for p in positions]
            + [r["trials"], r["successes"], r["score"], r["max_score"], r["success_rate"], r["ci95"][0], r["ci95"][1],
               r["faults"]]
            + [r.get("gave_up", ""), ci[0], ci[1], ";".join(str(s["successes"]) for s in seeds),
               ";".join(str(s["trials"]) for s in seeds), ";".join(str(s["seed"]) for s in seeds)]
        )
    return header, rows


def dataset_rows(results: dict):
    header = ["Task", "Base #", "Support #", "Teleop# (time-matched)", "Support Temporal %", "Support Dist. %"]
    rows = []
    for task in tasks_of(results):
        d = results[task].get("analysis", {}).get("dataset")
        if not d:
            continue
        rows.append(
            [TASK_NAMES.get(task, task), d.get("base", 0), d.get("support", 0), d.get("full_teleop", 0),
             fmt_pct(d.get("support_temporal")), fmt_pct(d.get("support_distance"))]
        )
    return header, rows


def collection_rows(results: dict):
    header = ["Task", "Handheld (s)", "Targeted Teleoperation (s)", "Full-Task Teleoperation (s)"]
    rows = []
    for task in tasks_of(results):
        c = results[task].get("analysis", {}).get("collection_time")
        if not c:
            continue
        rows.append([TASK_NAMES.get(task, task), *(_mean_std(c.get(k)) for k in ("base", "support", "full_teleop"))])
    return header, rows


def _mean_std(v: dict | None) -> str:
    return "--" if not v else f"{v['mean']:.1f} ± {v['std']:.1f}"


def epsilon_rows(results: dict):
    header = ["Task", "Bank features", "epsilon", "Non-support bank size", "Accuracy", "Support precision",
              "Support recall"]
    rows = []
    for task in tasks_of(results):
        for r in results[task].get("analysis", {}).get("epsilon_sweep", []):
            rows.append([TASK_NAMES.get(task, task), r.get("features", "latent"), f"{r['epsilon']:.2f}", r["bank_size"],
                         fmt_pct(r.get("accuracy")), fmt_pct(r.get("precision")), fmt_pct(r.get("recall"))])
    return header, rows


def eta_rows(results: dict):
    header = ["Task", "Threshold (eta)", "Accuracy", "Support precision", "Support recall", "TP/FP/TN/FN"]
    rows = []
    for task in tasks_of(results):
        for r in results[task].get("analysis", {}).get("eta_sweep", []):
            rows.append([TASK_NAMES.get(task, task), f"{r['eta']:.1f}", fmt_pct(r.get("accuracy")),
                         fmt_pct(r.get("precision")), fmt_pct(r.get("recall")),
                         f"{r['tp']} / {r['fp']} / {r['tn']} / {r['fn']}"])
    return header, rows


# ------------------------------------------------------------------------------------- report


def write(results: dict, out_dir: str | os.PathLike) -> Path:
    """Write ``results.json`` (atomically) and render ``report.md``, CSVs and figures into out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / RESULTS, results)
    return render(out, results)


def render(out_dir: str | os.PathLike, results: dict | None = None) -> Path:
    """(Re-)render ``report.md``, CSV tables and PNG figures from ``results.json``."""
    from bridge.eval.report_figures import draw_figures

    out = Path(out_dir)
    if results is None:
        results = load_results(out)
    write_csvs(results, out)
    draw_figures(results, out / "figures")
    return write_text_atomic(out / "report.md", render_markdown(results))


def write_csvs(results: dict, out: Path) -> None:
    """Every table of the report as a CSV (the evaluation tables with one column per level and position)."""
    for name, (h, rows) in (("dataset_stats", dataset_rows(results)), ("collection_time", collection_rows(results))):
        if rows:
            _csv(out / f"{name}.csv", h, rows)
    for task in tasks_of(results):
        tr = results[task]
        if eval_table_rows(tr)[1]:
            _csv(out / f"table_{task}.csv", *eval_csv_rows(tr))
        h, rows = comparison_rows(tr)
        if rows:
            _csv(out / f"comparisons_{task}.csv", h, rows)
        h, rows = contact_rows(tr)
        if rows:
            _csv(out / f"contact_{task}.csv", h, rows)
    for name, (h, rows) in (("epsilon_sweep", epsilon_rows(results)), ("eta_sweep", eta_rows(results))):
        if rows:
            _csv(out / f"{name}.csv", h, rows)


def render_markdown(results: dict) -> str:
    """The text of ``report.md``; figures are linked as ``figures/<kind>_<task>.png``."""
    from bridge.eval.report_figures import task_figures

    meta = results.get("_meta", {})
    md = ["# BRIDGE benchmark report", ""]
    if meta:
        ts = meta.get("train_seeds")
        md.append(
            f"Preset `{meta.get('preset', '?')}`, seed {meta.get('seed', '?')}"
            + (f" (training seeds {', '.join(str(x) for x in ts)})" if ts else "") + ", "
            f"bridge-policy {meta.get('version', '?')}. Command: `{meta.get('command', '')}`"
        )
        if meta.get("note"):
            md += ["", meta["note"]]
        md.append("")
    h, rows = dataset_rows(results)
    if rows:
        md += ["## Dataset statistics (Table 1)", "", md_table(h, rows), ""]
    h, rows = collection_rows(results)
    if rows:
        md += ["## Demonstration duration (collection time, s, mean ± std)", "", md_table(h, rows), ""]
    for task in tasks_of(results):
        md += _task_markdown(task, results[task], set(task_figures(task, results[task])))
    h, rows = epsilon_rows(results)
    if rows:
        md += ["## kNN bank filtering (epsilon sweep)", "", md_table(h, rows), ""]
    h, rows = eta_rows(results)
    if rows:
        md += ["## Router threshold sweep (eta)", "", md_table(h, rows), ""]
    return "\n".join(md) + "\n"


def _task_markdown(task: str, tr: dict, figures: set[str]) -> list[str]:
    info = tr["info"]
    n = info.get("trials_per_position", "?")
    md = [f"## {TASK_NAMES.get(task, task)}", ""]
    seeds = info.get("train_seeds")
    counted = any("gave_up" in r for _, r in _evaluated(tr, METHODS))  # older results dropped such trials
    md.append(
        f"{n} trials in each of the {'-'.join(info['positions'])} positions; per-position sub-task counts "
        f"({'--'.join(info['positions'])}); "
        + ("a faulted attempt is re-run (Faults counts them) and a trial whose every attempt faulted counts as a "
           "failure (Gave up)." if counted else "faulted trials excluded and re-run (Faults column).")
    )
    if seeds:
        md.append(
            f"Training seeds {', '.join(str(s) for s in seeds)}, pooled: every method trained once per seed "
            f"(datasets: {info.get('datasets', 'shared by every training seed')}) and evaluated on the same trial "
            "seeds. "
            + ("Seed-level interval: percentile bootstrap over the training seeds of the pooled success rate."
               if len(seeds) > 1 else "One training seed: no seed-level interval (between-run spread unmeasured).")
        )
    md.append("")
    h, rows = eval_table_rows(tr)
    if rows:
        md += [md_table(h, rows), ""]
    md += titled_table("BRIDGE against each baseline on the same trials",
                       "Pairs: the same trial (position, index) of the same training seed; b and c count the pairs "
                       "where only one of the two succeeded; two-sided exact McNemar (binomial on the b + c "
                       "discordant pairs).", comparison_rows(tr))
    if "success" in figures:
        md += [f"![success {task}](figures/success_{task}.png)", ""]
    md += titled_table("The scripted demonstrators from the same resets",
                       "Each demonstrator once per evaluation trial (its reset seed and fixture; the support operator "
                       "from its own start, pre_insert): the ceiling of the expert trained on its demonstrations.",
                       demonstrator_rows(tr))
    md += titled_table("Each expert against its demonstrator",
                       "The teleop base on the full task; the support expert alone (pinned, no router) from the "
                       "support demos' start; the handheld base on reaching the task's support phase (its part of "
                       "the task). Pooled over training seeds; the ratio is to the demonstrator's success on the "
                       "same resets.", expert_rows(tr))
    md += titled_table("Contact phase: pushes against the spring terminal",
                       "Per valid trial, from the sim's terminal: a push is one compression past 0.5 mm (ended by "
                       "springing back above 0.2 mm); seated = latched. A command that tracks an observed "
                       "trajectory stops short of the seat, so a policy that seats must push past what it saw.",
                       contact_rows(tr))
    an = tr.get("analysis", {})
    router = an.get("router")
    if router:
        md += [
            "### Router on held-out teleop episodes (ground-truth phase labels)",
            "",
            f"Frames: {router.get('n', '?')}, threshold eta = {router.get('eta', 0.5)}: accuracy "
            f"{fmt_pct(router.get('accuracy'))}, support precision {fmt_pct(router.get('precision'))}, "
            f"support recall {fmt_pct(router.get('recall'))}, average precision "
            f"{fmt_num(router.get('average_precision'))}.",
            "",
        ]
    by_seed = an.get("router_by_seed") or {}
    if len(by_seed) > 1:
        md += ["By training seed (each seed's own router, the same frames): " + "; ".join(
            f"seed {s}: precision {fmt_pct(r.get('precision'))}, recall {fmt_pct(r.get('recall'))}, "
            f"average precision {fmt_num(r.get('average_precision'))}" for s, r in by_seed.items()) + ".", ""]
    if {"pr", "tsne"} <= figures:
        md += [f"![PR {task}](figures/pr_{task}.png) ![t-SNE {task}](figures/tsne_{task}.png)", ""]
    for study, sres in (tr.get("studies") or {}).items():
        study_methods = tuple(k for k, v in sres.items() if isinstance(v, dict))
        h, rows = eval_table_rows({"info": info, **sres}, methods=study_methods)
        md += [f"### Study: {study}", "", sres.get("_note", "") if isinstance(sres.get("_note"), str) else "",
               "", md_table(h, rows), ""]
        ch, crows = contact_rows(sres, methods=study_methods)
        if crows:
            md += ["Contact phase:", "", md_table(ch, crows), ""]
    if "tracking" in figures:
        md += ["### Desired vs observed tracking", "", f"![tracking {task}](figures/tracking_{task}.png)", ""]
    if "coverage" in figures:
        md += ["### Support coverage", "", f"![coverage {task}](figures/coverage_{task}.png)", ""]
    return md


def results_table_text(results: dict) -> str:
    """The evaluation tables as plain text (for the terminal)."""
    parts = []
    for task in tasks_of(results):
        h, rows = eval_table_rows(results[task])
        if not rows:
            continue
        widths = [max(len(str(r[i])) for r in [h] + rows) for i in range(len(h))]
        lines = [h, ["-" * w for w in widths], *rows]
        parts.append(f"{TASK_NAMES.get(task, task)} ({'-'.join(results[task]['info']['positions'])})")
        parts += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in lines]
        parts += [f"{r[0]}: {r[1]} pairs, b={r[2]} c={r[3]}, diff {r[4]}, p={r[5]} (exact McNemar)"
                  for r in comparison_rows(results[task])[1]] + [""]
    return "\n".join(parts)
