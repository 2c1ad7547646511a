"""Worker processes that do not outlive their parent: evaluation, collection, decision inference,
the trainer's parallel runs and the results suite's units run in pools of these, and the local
actor backend starts its actors the same way.

Why: a pool's workers are processes of their own. When the parent is killed (a signal, the
session ending, a user's kill) they would go on computing and writing into the same output
folders as a rerun of the command, two writers for one unit. On Linux each worker asks the kernel
to send it SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``); elsewhere nothing changes.
"""

from __future__ import annotations

import ctypes
import os
import signal
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int | None = None) -> None:
    """In a child: the kernel sends it SIGTERM when its parent dies. ``parent``, the pid that
    started it: if that one has died already (before the request took effect), the child
    terminates itself now."""
    prctl = getattr(ctypes.CDLL(None, use_errno=True), "prctl", None)  # the C library the process runs on
    if prctl is None:         # not Linux: no parent-death signal
        return
    prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if parent is not None and os.getppid() != parent:
        os._exit(128 + signal.SIGTERM)  # as if the signal had come, whatever handler the process has for it


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes (a fresh interpreter each: no state inherited from
    the parent's simulators) that terminate when the process that made the pool dies. Strictly,
    the kernel watches the thread that started each worker: the pool starts them in ``submit``,
    so submit from a thread that lives as long as the pool (every caller here submits from the
    thread that made it), and do not add ``max_tasks_per_child`` (its replacement workers are
    started by the pool's manager thread)."""
    return ProcessPoolExecutor(max_workers=max(1, workers), mp_context=get_context("spawn"),
                               initializer=die_with_parent, initargs=(os.getpid(),))
