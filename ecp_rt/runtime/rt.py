"""Real-time settings of a thread: shared by the control loop, the virtual rig and the benchmarks.

:func:`apply_realtime` is what ``ecp-rt run`` does to its loop thread (from the configuration's
``[loop]`` section); :func:`set_timer_slack` and :func:`set_sched_fifo` are its parts that a process
without a configuration (the virtual rig) uses on its own. Every setting falls back with a warning
when the system refuses it; none is required.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

from ecp_rt.config import RigConfig

__all__ = [
    "CPU_DMA_LATENCY",
    "RealtimeSetup",
    "apply_realtime",
    "limit_blas_threads",
    "lower_thread_priority",
    "set_sched_fifo",
    "set_timer_slack",
    "signal_on_parent_death",
]


@dataclass
class RealtimeSetup:
    """What :func:`apply_realtime` did (``applied``) and could not do (``warnings``);
    :meth:`restore` undoes it."""

    applied: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    _undo: list[Callable[[], object]] = field(default_factory=list, repr=False)

    def restore(self) -> None:
        """Undo the settings of the calling thread, newest first (for in-process runs;
        idempotent)."""
        while self._undo:
            try:
                self._undo.pop()()
            except OSError:
                pass

    def as_dict(self) -> dict[str, list[str]]:
        """For the run metadata and the JSON summary."""
        return {"applied": list(self.applied), "warnings": list(self.warnings)}


_PR_SET_PDEATHSIG = 1
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


def _hold_cpu_dma_latency(us: int, rt: RealtimeSetup, path: str = CPU_DMA_LATENCY) -> None:
    """Ask the kernel's PM QoS to keep every CPU out of idle states slower to leave than ``us`` (0:
    no deep C-states) for as long as the file stays open; :meth:`RealtimeSetup.restore` closes
    it."""
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as e:
        rt.warnings.append(
            f"cannot open {path} ({e.strerror}: needs root); deep CPU idle states may delay "
            "wake-ups"
        )
        return
    try:
        os.write(fd, int(us).to_bytes(4, sys.byteorder, signed=True))
    except OSError as e:
        os.close(fd)
        rt.warnings.append(
            f"cannot set {path} to {us} us ({e.strerror}); deep CPU idle states may delay wake-ups"
        )
        return
    rt.applied.append(f"CPU wake-up latency held at {us} us ({path})")
    rt._undo.append(lambda: os.close(fd))


def set_timer_slack(ns: int) -> int | None:
    """``prctl(PR_SET_TIMERSLACK, ns)`` for the calling thread (no privilege needed): the previous
    slack in ns, or None if it cannot be set. The kernel's default of 50 us lets a sleep end that
    late."""
    libc = _libc()
    if libc is None:
        return None
    old = int(libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0))
    if old < 0 or libc.prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) != 0:
        return None
    return old


def signal_on_parent_death(signum: int) -> bool:
    """``prctl(PR_SET_PDEATHSIG, signum)``: the kernel sends ``signum`` to this process when the
    thread that started it ends (e.g. the service process is killed). False if it cannot be set
    (then the caller must watch ``os.getppid()``)."""
    libc = _libc()
    return libc is not None and libc.prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0) == 0


SERVICE_THREAD_NICE = 10  # how far the service's I/O threads step back for the loop's process


def lower_thread_priority(by: int = SERVICE_THREAD_NICE) -> bool:
    """Make the calling thread ``by`` steps nicer (Linux: niceness is per thread; raising it
    needs no privilege): the service's socket, dashboard and viewer threads, so that under the
    normal scheduler the kernel runs the loop's process first when both want a CPU. False if the
    system refused."""
    import threading

    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + by))
    except OSError:
        return False
    return True


def set_sched_fifo(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for the calling thread: None, or why it was refused (then nothing
    changed)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as e:
        return (
            f"SCHED_FIFO priority {priority} not permitted ({e}: needs CAP_SYS_NICE or an rtprio "
            "limit); "
            "running with the normal scheduler"
        )
    return None


def limit_blas_threads(rt: RealtimeSetup) -> None:
    """One BLAS thread for the process (threadpoolctl), undone by ``rt.restore()``.

    A multi-threaded BLAS (OpenBLAS by default) wakes its worker threads for a matrix operation;
    on a loop thread under SCHED_FIFO the first such call can take many periods, enough to stop
    a run on overruns. The daemon's matrices are 5x5 at most: one thread loses nothing.
    """
    from threadpoolctl import threadpool_info, threadpool_limits

    blas = [lib for lib in threadpool_info() if lib.get("user_api") == "blas"]
    if not blas:
        return
    was = ", ".join(f"{lib['internal_api']} {lib['num_threads']}" for lib in blas)
    limiter = threadpool_limits(limits=1, user_api="blas")
    rt.applied.append(f"BLAS single-threaded (was {was} threads)")
    rt._undo.append(limiter.restore_original_limits)


def apply_realtime(cfg: RigConfig, *, scheduling: bool = True) -> RealtimeSetup:
    """Real-time settings of the calling (loop) thread from ``cfg.loop``, each falling back with a
    warning.

    - ``gil_switch_interval_us`` > 0: ``sys.setswitchinterval``. A thread that wakes for its
      deadline while another (the log writer) holds the GIL waits until the holder is asked to let
      go, after Python's default of 5 ms; a short interval bounds that wait.
    - timer slack 1 ns (``prctl(PR_SET_TIMERSLACK)``; the default 50 us lets the kernel end a
      normal thread's sleep that much late).
    - BLAS single-threaded (:func:`limit_blas_threads`). None of these needs a privilege.

    With ``scheduling`` (``--realtime``), also:

    - ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (no page faults on the hot path);
    - ``sched_fifo_priority`` > 0: ``SCHED_FIFO`` at that priority for this thread;
    - ``cpu_dma_latency_us`` >= 0: hold ``/dev/cpu_dma_latency`` at that value (PM QoS), so that
      no CPU sleeps in an idle state that takes longer to leave (tens to hundreds of us for deep
      C-states);
    - ``cpu_affinity`` >= 0: pin this thread to that CPU.

    Call it after starting other threads (the log writer), which keep the normal scheduler.
    """
    lp = cfg.loop
    rt = RealtimeSetup()
    switch_us = lp.gil_switch_interval_us
    if switch_us > 0:
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(switch_us / 1e6)
        rt.applied.append(f"GIL switch interval {switch_us:g} us (was {old_switch * 1e6:g} us)")
        rt._undo.append(lambda: sys.setswitchinterval(old_switch))
    limit_blas_threads(rt)
    libc = _libc()
    old_slack = set_timer_slack(1)
    if old_slack is not None:
        rt.applied.append(f"timer slack 1 ns (was {old_slack} ns)")
        rt._undo.append(lambda: set_timer_slack(old_slack))
    else:
        rt.warnings.append("cannot set the timer slack (prctl); sleeps may end up to 50 us late")
    if not scheduling:
        return rt
    if lp.lock_memory:
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            rt.applied.append("mlockall(MCL_CURRENT|MCL_FUTURE)")
            rt._undo.append(libc.munlockall)
        else:
            err = ctypes.get_errno() if libc is not None else 0
            rt.warnings.append(
                f"mlockall failed ({errno.errorcode.get(err, err) if err else 'no libc'}: needs "
                "CAP_IPC_LOCK or a "
                "larger RLIMIT_MEMLOCK, see ulimit -l); memory is not locked, page faults may "
                "delay ticks"
            )
    prio = lp.sched_fifo_priority
    if prio > 0:
        old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
        problem = set_sched_fifo(prio)
        if problem is None:
            rt.applied.append(f"SCHED_FIFO priority {prio}")
            rt._undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
        else:
            rt.warnings.append(problem)
    dma_us = lp.cpu_dma_latency_us
    if dma_us >= 0:
        _hold_cpu_dma_latency(dma_us, rt)
    cpu = lp.cpu_affinity
    if cpu >= 0:
        try:
            old_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            rt.applied.append(f"pinned to CPU {cpu}")
            rt._undo.append(lambda: os.sched_setaffinity(0, old_cpus))
        except (OSError, AttributeError) as e:
            rt.warnings.append(f"cannot pin the loop to CPU {cpu} ({e}); running unpinned")
    return rt
