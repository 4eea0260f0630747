"""Which process of a training job this is, where it trains, and its random state.

A job is one process, or several under ``torchrun`` / ``accelerate launch`` (DDP: NCCL on GPUs,
gloo on CPUs).  Rank 0 is the one that prints and writes files; the launcher's RANK says so before
a trainer has made the process group.  Each process has its own RNG streams (the noise of its share
of a global batch), saved and restored per process so that a resumed job continues exactly.
"""

from __future__ import annotations

import os
import random

import numpy as np
import torch

from bridge.errors import ConfigError


def on_cpu(cfg) -> bool:
    """Whether a trainer with ``cfg`` (a TrainConfig) runs on the CPU; a clear error for a missing GPU."""
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: 'cuda' requested but no CUDA device is available")
    return cfg.device == "cpu" or (cfg.device == "auto" and not torch.cuda.is_available())


def training_device(cfg) -> torch.device:
    """The device a trainer with ``cfg`` trains on in this process (its own GPU under a launcher):
    where a stage runs the frozen networks it needs before training."""
    return torch.device("cpu") if on_cpu(cfg) else torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))


def is_main_process() -> bool:
    """Rank 0 of a launched job, or a lone process: the one that prints and writes files."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank() == 0
    return int(os.environ.get("RANK", "0")) == 0


def wait_for_everyone() -> None:
    """A barrier across the job's processes (nothing in a lone process)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()


def seed_all(seed: int) -> None:
    """Seed torch (CPU and GPUs), numpy's and Python's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002
    random.seed(seed)


def rng_state(cuda: bool = False) -> dict:
    """This process's global RNG states, JSON-able except ``torch`` (and ``cuda``: this GPU's)."""
    # the legacy global generators are what third-party code draws from
    np_state = np.random.get_state()  # noqa: NPY002
    py_state = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy_rng": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
             "python_rng": [py_state[0], list(py_state[1]), py_state[2]]}
    if cuda:
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    if "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"])
    n = state["numpy_rng"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))  # noqa: NPY002
    p = state["python_rng"]
    random.setstate((p[0], tuple(p[1]), p[2]))
