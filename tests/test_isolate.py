"""Isolated child processes also start inside daemonic processes (Dask workers are daemonic)."""

from __future__ import annotations

import multiprocessing
import os

from mocap_retrieval.transforms.isolate import IsolatedPool


class _Echo:
    def pid(self):
        return os.getpid()


def _echo():
    return _Echo()


def _call_from_daemon(queue):
    try:
        pool = IsolatedPool(_echo, what="test worker")
        child_pid = pool.call("pid")
        pool.close()
        queue.put(("ok", child_pid != os.getpid(), multiprocessing.current_process().daemon))
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        queue.put(("error", f"{type(exc).__name__}: {exc}", None))


def test_pool_works_inside_a_daemonic_process():
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_call_from_daemon, args=(queue,), daemon=True)
    proc.start()
    status, detail, was_daemon = queue.get(timeout=120)
    proc.join(timeout=30)
    assert status == "ok", detail
    assert detail is True, "the call ran in a child of the daemonic process"
    assert was_daemon is True, "the daemon flag is restored after the child started"
