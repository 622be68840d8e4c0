"""Run calls into native code (OpenCV decoding, HOG, onnxruntime) in a child process, so that a
native crash (SIGSEGV, abort) costs one input an error row instead of killing the job (Beam-free).

    pool = IsolatedPool(factory)            # factory(): builds the worker object IN the child
    result = pool.call("method", *args)     # runs child_object.method(*args)

- One long-lived child per concurrent caller (calls from one thread are sequential); the object
  is built once per child (a pose model session is loaded once, not per video).
- A `MotionError` raised in the child comes back as is; any other exception becomes
  MotionError("internal_error", "<type>: <message>").
- The child dying mid-call (a signal, `os._exit`, the OOM killer) becomes
  MotionError("crashed", ...) naming the signal; the dead child is dropped and the next call
  starts a fresh one. `timeout_s` (None: no limit) bounds one call: past it the child is killed
  and the call is MotionError("limit_exceeded", ...).
- Children start with the "spawn" method (a Beam worker has threads; forking one is unsafe).
  `factory` and the arguments must be picklable (top-level functions, functools.partial).
- Inside a daemonic process (a Dask worker, a multiprocessing pool worker) children start too:
  multiprocessing refuses them there only because a daemon cannot wait for its children at
  exit, and ours need no waiting: each child leaves its loop when the parent's end of the pipe
  closes, which the kernel does when the parent dies.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import threading
import time
from typing import Callable

from .motion import MotionError

__all__ = ["IsolatedPool"]


def _serve(conn, factory) -> None:
    """The child's loop: build the object, then answer (method, args) requests until None."""
    try:
        obj = factory()
        conn.send(("ready", None))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        conn.send(_encode_exc(exc))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        method, args, kwargs = msg
        try:
            out = ("ok", getattr(obj, method)(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001
            out = _encode_exc(exc)
        try:
            conn.send(out)
        except Exception as exc:  # an unpicklable result
            conn.send(("exc", f"{type(exc).__name__}: result could not be sent back ({exc})"))


def _encode_exc(exc: BaseException):
    if isinstance(exc, MotionError):
        return ("motion_error", (exc.kind, exc.message))
    if isinstance(exc, MemoryError):
        return ("motion_error", ("limit_exceeded", "MemoryError in the isolated process"))
    return ("exc", f"{type(exc).__name__}: {exc}")


def _signal_name(exitcode: int | None) -> str:
    if exitcode is None:
        return "no exit code"
    if exitcode < 0:
        try:
            return f"signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit status {exitcode}"


_DAEMON_FLAG = threading.Lock()


@contextlib.contextmanager
def _children_allowed():
    """Lifts multiprocessing's "daemonic processes are not allowed to have children" for one
    start (see the module doc for why that is safe here)."""
    config = multiprocessing.current_process()._config  # noqa: SLF001 - the flag Process.start checks
    if not config.get("daemon"):
        yield
        return
    with _DAEMON_FLAG:
        config["daemon"] = False
        try:
            yield
        finally:
            config["daemon"] = True


class _Child:
    def __init__(self, ctx, factory):
        self.conn, child_conn = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child_conn, factory), daemon=True)
        with _children_allowed():
            self.proc.start()
        child_conn.close()
        self.ready = False

    def close(self, kill: bool = False) -> None:
        try:
            if kill:
                self.proc.kill()
            else:
                try:
                    self.conn.send(None)
                except Exception:
                    pass
            self.proc.join(timeout=5)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(timeout=5)
        finally:
            self.conn.close()


class IsolatedPool:
    """Child processes running `factory()` objects; see the module doc."""

    def __init__(self, factory: Callable[[], object], *, timeout_s: float | None = None, what: str = "isolated call"):
        self.factory = factory
        self.timeout_s = timeout_s
        self.what = what
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: list[_Child] = []
        self._lock = threading.Lock()
        self.started = 0  # children started (for tests and benches)
        self.crashes = 0

    def _take(self) -> _Child:
        with self._lock:
            if self._idle:
                return self._idle.pop()
        self.started += 1
        return _Child(self._ctx, self.factory)

    def _wait(self, child: _Child, deadline: float | None, source: str):
        """The child's next message, or MotionError when it dies or runs past the deadline."""
        while True:
            wait = 0.5 if deadline is None else max(0.0, min(0.5, deadline - time.monotonic()))
            try:
                if child.conn.poll(wait):
                    return child.conn.recv()
            except (EOFError, OSError):
                pass  # the child closed its end: it died; reported below
            if not child.proc.is_alive() or child.conn.closed:
                child.proc.join(timeout=5)
                self.crashes += 1
                child.close(kill=True)
                raise MotionError(
                    "crashed",
                    f"{source}: the {self.what} crashed in its isolated process ({_signal_name(child.proc.exitcode)}); "
                    "this input was skipped, the job goes on",
                )
            if deadline is not None and time.monotonic() >= deadline:
                child.close(kill=True)
                raise MotionError("limit_exceeded", f"{source}: the {self.what} ran past {self.timeout_s:g} s; stopped")

    def call(self, method: str, *args, source: str = "", **kwargs):
        child = self._take()
        try:
            if not child.ready:
                kind, payload = self._wait(child, None, source or method)
                if kind != "ready":
                    child.close(kill=True)
                    self._raise(kind, payload, source)
                child.ready = True
            deadline = None if self.timeout_s is None else time.monotonic() + self.timeout_s  # start-up not counted
            child.conn.send((method, args, kwargs))
            kind, payload = self._wait(child, deadline, source or method)
        except MotionError:
            raise
        except (BrokenPipeError, EOFError, OSError) as exc:
            child.close(kill=True)
            raise MotionError("crashed", f"{source}: lost the isolated process ({type(exc).__name__}: {exc})") from None
        with self._lock:
            self._idle.append(child)
        if kind == "ok":
            return payload
        self._raise(kind, payload, source)

    @staticmethod
    def _raise(kind, payload, source):
        if kind == "motion_error":
            raise MotionError(*payload)
        raise MotionError("internal_error", f"{source}: {payload}" if source else str(payload))

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for c in idle:
            c.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __getstate__(self):  # a pool is per process: a pickled copy starts its own children
        return {"factory": self.factory, "timeout_s": self.timeout_s, "what": self.what}

    def __setstate__(self, state):
        self.__init__(state["factory"], timeout_s=state["timeout_s"], what=state["what"])
