"""Real-time scheduling for a control loop: the server's, or a robot process's.

Under the default (fair) scheduler a process that wakes up for a message shares its core
with whatever else is runnable there, so on a busy machine a round trip now and then waits
for the scheduler's next tick (4 ms at 250 Hz) — the tail of ``benchmarks/realtime.py``'s
one-robot round trips under load. A ``SCHED_FIFO`` process runs as soon as its message
arrives. Linux only; needs ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at least the
priority (``ulimit -r``). The kernel's real-time throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) still leaves the rest of the
machine some CPU should a real-time loop spin.
"""

from __future__ import annotations

import os

MAX_PRIORITY = 99
"""Highest ``SCHED_FIFO`` priority on Linux."""

_CAP_SYS_NICE = 23  # bit of the capability sets in /proc/<pid>/status


def realtime_permitted(priority: int) -> bool:
    """Whether this process may switch itself to ``SCHED_FIFO`` at ``priority`` (1..99)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if soft == resource.RLIM_INFINITY or soft >= priority:
        return True
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
    except OSError:
        pass
    return False


def set_realtime_priority(priority: int) -> None:
    """Schedule the calling thread ``SCHED_FIFO`` at ``priority`` (1..99; 0: leave it as
    it is).

    Raises
    ------
    PermissionError
        Not permitted (see :func:`realtime_permitted`).
    """
    if priority == 0:
        return
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"priority must be 0..{MAX_PRIORITY}, got {priority}")
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
