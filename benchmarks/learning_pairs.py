"""Paired comparison of two learning-study evaluations on the same trials (exact McNemar).

    python benchmarks/learning_pairs.py BEFORE.json[,BEFORE2.json] AFTER.json[,AFTER2.json]

Each side is one or more ``eval_step<N>.json`` files of ``benchmarks/learning_study.py`` (one per
training seed, matched by their ``train_seed``) or bench evaluations
(``DIR/<task>/[seed<k>/]eval/<method>.json@<k>``); the trials pair by trial seed within a training
seed, as ``bridge bench`` pairs methods.  Prints both success counts, the trials won and lost by
AFTER and the exact McNemar p-value.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _load(arg: str) -> dict:
    from bridge.eval.success_stats import TrialResult

    out = {}
    for f in arg.split(","):
        f, _, seed = f.partition("@")
        d = json.loads(Path(f).read_text())
        if isinstance(d, list):  # a bench evaluation (DIR/<task>/[seed<k>/]eval/<method>.json): FILE@SEED
            if not seed:
                raise SystemExit(f"{f}: a bench evaluation has no training seed; name it as {f}@SEED")
            trials, tseed = d, int(seed)
        else:
            trials, tseed = d["trials"], int(seed or d["train_seed"])
        out[tseed] = [TrialResult.from_dict(t) for t in trials]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    a = ap.parse_args(argv)
    from bridge.eval.success_stats import paired_comparison, trial_outcomes

    before, after = _load(a.before), _load(a.after)
    if set(before) != set(after):
        print(f"learning_pairs: training seeds differ: {sorted(before)} against {sorted(after)}", file=sys.stderr)
        return 2
    r = paired_comparison(after, before)
    ok = lambda side: sum(o.success for v in side.values() for o in trial_outcomes(v))  # noqa: E731
    n = sum(len(trial_outcomes(v)) for v in before.values())
    print(f"before {ok(before)}/{n}, after {ok(after)}/{n}: after won {r['b']}, lost {r['c']}, "
          f"exact McNemar p = {r['p_value']:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
