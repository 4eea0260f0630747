"""``bridge bench --jobs 2``: the two baselines trained and evaluated in a second process, and
one side of a training seed's studies.

The baselines need nothing from BRIDGE's stages, so on two cores they run beside them; studies
build only on the finished main methods and on parts of their own, so whole studies can run on two
sides.  Both processes work on the same bench directory and record into its (locked, merged)
ledger, so afterwards the main process finds the work done beside and skips it.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import TYPE_CHECKING

from bridge.errors import BridgeError

if TYPE_CHECKING:
    from bridge.eval.bench import Bench, BenchOptions


@contextmanager
def beside(bench: Bench, task: str, method: str, *args, keys: tuple[str, ...]) -> Iterator[None]:
    """With ``jobs >= 2``, run ``bench.<method>(task, *args)`` in a second process while the body
    runs here.  With one job, or when ``keys`` (ledger keys under the task) are all done, nothing happens."""
    if bench.opts.jobs < 2 or all(bench.ledger.done(f"{task}/{k}") for k in keys):
        yield
        return
    import multiprocessing as mp

    from bridge.eval.ledger import Ledger

    proc = mp.get_context("spawn").Process(target=run_beside, args=(bench.opts, method, task, args, os.getpid()),
                                           name=f"bench-{task}-{method}")
    proc.start()
    print(f"[bench] {task}: {method.replace('_', ' ')} in a second process (pid {proc.pid})", file=sys.stderr,
          flush=True)
    try:
        yield
    except BaseException:
        proc.terminate()  # its finished parts are in the ledger; a rerun resumes the rest
        proc.join()
        raise
    proc.join()
    bench.ledger = Ledger(bench.out)  # what the other process recorded
    if proc.exitcode != 0:
        raise BridgeError(f"{bench.out}: {task}: {method} in the second process failed (exit code "
                          f"{proc.exitcode}, its messages are above); rerun the same command to resume")


def run_beside(opts: BenchOptions, method: str, task: str, args: tuple, parent: int | None = None) -> None:
    """The second process: a Bench on the same directory running one method.  It stops when its
    parent goes away (killed, not just interrupted), so no orphan keeps training."""
    import threading

    import torch

    from bridge.eval.bench import Bench

    def watch():
        while True:
            if os.getppid() != parent:
                os._exit(1)  # the finished parts are in the ledger; a rerun resumes the rest
            time.sleep(2.0)

    if parent is not None:
        threading.Thread(target=watch, daemon=True, name="parent-watch").start()

    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    # no bars here: two processes' bars on one terminal garble each other; its stages still say
    # when they start and finish
    getattr(Bench(replace(opts, progress=False)).for_task(task), method)(task, *args)
