"""Real-time scheduling of a loop thread (Linux ``SCHED_FIFO``)."""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def set_realtime(priority: int, what: str = "control thread") -> bool:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1..99).

    Needs root or ``CAP_SYS_NICE`` (``LimitRTPRIO`` in a systemd unit). A refusal is logged
    as a warning and the thread runs on under its normal policy. Returns True if set.
    ``what`` names the thread in the log lines.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, ValueError) as exc:
        log.warning("cannot set SCHED_FIFO priority %d for the %s: %s", priority, what, exc)
        return False
    log.info("%s runs under SCHED_FIFO, priority %d", what, priority)
    return True
