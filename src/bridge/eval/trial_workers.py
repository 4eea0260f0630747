"""Trials of :func:`bridge.eval.trials.evaluate` shared over worker processes (one per core).

Each worker is a spawned process with one torch thread: it loads the policy (from a checkpoint
folder; a policy object is saved to a temporary folder with ``save_pretrained`` first, or pickled
when it has no such method, as the scripted policy), runs its share of the trials with its own
batch of environments, and sends every finished attempt back at once, so the parent calls
``on_trial`` and keeps the progress bar as results arrive.  Trials are dealt out round-robin, so
every worker gets a mix of positions.
"""

from __future__ import annotations

import os
import pickle
import queue as queue_mod
import tempfile
import traceback
from collections.abc import Callable

from bridge.errors import BridgeError
from bridge.eval.success_stats import TrialResult

POLL_S = 1.0  # how often the parent checks that its workers are alive while it waits


def run_in_workers(policy, task: str, opts, keys: list, done_of: Callable, envs: int, workers: int,
                   arrived: Callable[[TrialResult], None], resolved: Callable[[], None]) -> None:
    import multiprocessing as mp

    with tempfile.TemporaryDirectory(prefix="bridge-eval-") as tmp:
        spec = _policy_spec(policy, tmp)
        ctx = mp.get_context("spawn")
        results = ctx.Queue()
        shares = [keys[w::workers] for w in range(workers)]
        procs = [ctx.Process(target=_worker, name=f"bridge-eval-{w}", daemon=True,
                             args=(w, spec, task, opts, share, [r.to_dict() for r in done_of(share)], envs, results))
                 for w, share in enumerate(shares)]
        for p in procs:
            p.start()
        try:
            _collect(procs, results, arrived, resolved)
        finally:
            for p in procs:
                if p.is_alive():
                    p.terminate()
                p.join()


def _policy_spec(policy, folder: str):
    """What a worker loads the policy from: a checkpoint folder (str) or the pickled object (bytes)."""
    if isinstance(policy, (str, os.PathLike)):
        return str(policy)
    if hasattr(policy, "save_pretrained"):
        return str(policy.save_pretrained(os.path.join(folder, "policy")))
    try:
        return pickle.dumps(policy)
    except (pickle.PicklingError, AttributeError, TypeError) as e:
        raise BridgeError(f"evaluate: workers > 1 need a checkpoint folder, a policy with save_pretrained or a "
                          f"picklable one; {type(policy).__name__} is none ({e}); pass workers=1") from None


def _collect(procs, results, arrived, resolved) -> None:
    running = len(procs)
    while running:
        try:
            kind, worker, payload = results.get(timeout=POLL_S)
        except queue_mod.Empty:
            dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
            if dead:
                raise BridgeError(f"evaluate: worker {dead[0].name} died (exit code {dead[0].exitcode})") from None
            continue
        if kind == "result":
            arrived(TrialResult.from_dict(payload))
        elif kind == "resolved":
            resolved()
        elif kind == "end":
            running -= 1
        else:  # "error": the worker's own message, first line first
            raise BridgeError(f"evaluate: worker {worker}: {payload}")


def _worker(index: int, spec, task: str, opts, keys: list, done: list[dict], envs: int, results) -> None:
    try:
        import torch

        torch.set_num_threads(1)
        from bridge.eval.trials import _Plan, load_policy, run_trials

        plan = _Plan(keys, opts, [TrialResult.from_dict(d) for d in done])

        def arrived(r: TrialResult) -> None:
            plan.add(r)
            results.put(("result", index, r.to_dict()))

        run_trials(load_policy(spec), task, opts, keys, plan, envs, arrived,
                   lambda: results.put(("resolved", index, None)))
        results.put(("end", index, None))
    except BaseException as e:  # noqa: BLE001  (every failure goes back to the parent as a message)
        msg = str(e) if isinstance(e, BridgeError) else f"{type(e).__name__}: {e}\n{traceback.format_exc()}"
        results.put(("error", index, msg))
