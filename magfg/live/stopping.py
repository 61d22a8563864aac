"""Stop requests of a live run: Ctrl-C and SIGTERM counted, never raised, so stopping cannot lose data.

The first request stops the reader; the run then settles the readings in flight and
writes everything. Later requests (a second Ctrl-C 50 ms after the first) change
nothing but are acknowledged: the estimates and the record are written incrementally
and are closed properly whatever the number of requests.
"""

import signal
from contextlib import contextmanager


class StopRequests:
    """How many times a stop was requested (``request()``, or a signal under ``stop_on_signals``)."""

    def __init__(self):
        self.count = 0

    def request(self, *_):
        self.count += 1


@contextmanager
def stop_on_signals(requests, signals=(signal.SIGINT, signal.SIGTERM)):
    """While in the block, ``signals`` count as stop requests instead of raising KeyboardInterrupt."""
    previous = {signum: signal.signal(signum, requests.request) for signum in signals}
    try:
        yield requests
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
