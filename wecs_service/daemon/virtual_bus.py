"""python-can's ``virtual`` bus without the deep copy per frame and recipient.

:class:`can.interfaces.virtual.VirtualBus` hands every other handle on the channel its
own copy of each frame sent, made with :func:`copy.deepcopy` — 6.5 µs a frame on the
development machine, a tenth of a lockstep period through CAN (``wecs-bench``,
docs/performance.md). :class:`LightVirtualBus` is the same bus (same channels, queues,
timestamps, ``is_rx`` and error on a full queue) whose copy is made with the
``can.Message`` constructor and a new ``bytearray`` of the payload, as ``deepcopy``
makes (1 µs): a receiver that mutates its frame still changes nobody else's.
Handles of both classes can share one channel.

``recv(timeout=0)`` — the poll the service and the node make every cycle until the
queue is empty — also skips :meth:`can.BusABC.recv`'s generic loop (timing, filter
matching, a debug log call) and the ``queue.Empty`` exception of an empty queue when no
filters are set; with filters or a timeout it is python-can's own.
"""

from __future__ import annotations

import queue
import time

import can
from can.interfaces.virtual import VirtualBus


class LightVirtualBus(VirtualBus):
    """A ``virtual`` bus handle whose ``send`` copies frames without ``deepcopy``."""

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, or None (see the module docstring for the fast poll)."""
        if timeout != 0 or self._filters is not None:
            return super().recv(timeout)
        self._check_if_open()
        rx = self.queue
        if not rx.qsize():
            return None
        try:
            return rx.get_nowait()
        except queue.Empty:  # taken by another thread in between
            return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue a copy of ``msg`` for every other handle on the channel (see module doc).

        Raises :class:`can.CanOperationError` if the bus is closed or a recipient's queue
        stayed full for ``timeout`` s, like :meth:`VirtualBus.send`.
        """
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            own = bus_queue is self.queue
            if own and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp, arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=not own,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator, check=False,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")
