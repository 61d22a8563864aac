"""``magfg live --foxglove [PORT]``: the live samples and estimates served to Foxglove over WebSocket (localhost only).

The channels are those of an MCAP run (``magfg.io.mcap_messages``), on the Foxglove SDK's
WebSocket server bound to 127.0.0.1; times are the session's run time. A client connects
with Foxglove's "Open connection" to ``ws://127.0.0.1:PORT``. A message that cannot be
logged is counted and the run goes on (the first failure is reported on stderr).
"""

import sys
import threading
from contextlib import contextmanager

DEFAULT_PORT = 8765
HOST = "127.0.0.1"


def tcp_port(text):
    """A TCP port 0..65535 (0: any free port), for argparse."""
    value = int(text)
    if not 0 <= value <= 65535:
        raise ValueError(text)
    return value


tcp_port.__name__ = "TCP port"


class FoxgloveLive:
    """A running server and its channels; ``on_sample`` and ``on_estimate`` log to them, then call the next sinks."""

    def __init__(self, port, rig, truth, next_sample, next_estimate):
        import foxglove

        from magfg.io.mcap_messages import FoxgloveChannels

        self.truth, self.next_sample, self.next_estimate = truth, next_sample, next_estimate
        self.failures = 0
        self.subscribed = set()  # topics some client has subscribed to
        self._changed = threading.Condition()
        self.context = foxglove.Context()
        self.channels = FoxgloveChannels(self.context, rig, truth is not None)
        self.server = foxglove.start_server(name="magfg live", host=HOST, port=port, context=self.context,
                                            server_listener=self)
        self.port = self.server.port

    def on_subscribe(self, client, channel):  # foxglove.websocket.ServerListener
        with self._changed:
            self.subscribed.add(channel.topic)
            self._changed.notify_all()

    def wait_for_subscriptions(self, topics, timeout):
        """True once every topic in ``topics`` has a subscriber, False after ``timeout`` s without."""
        with self._changed:
            return self._changed.wait_for(lambda: set(topics) <= self.subscribed, timeout)

    def _log(self, log, *args):
        try:
            log(*args)
        except (ValueError, RuntimeError) as exc:
            self.failures += 1
            if self.failures == 1:
                print(f"magfg live: --foxglove: a message could not be served ({exc}); further failures are counted",
                      file=sys.stderr)

    def on_sample(self, sample):
        truth = None
        if self.truth is not None:
            rotation, position = self.truth([sample.t])
            truth = rotation[0], position[0]
        self._log(self.channels.log_sample, sample.t, sample.mag, sample.accel, sample.epm_position, sample.epm_axis,
                  truth)
        self.next_sample(sample)

    def on_estimate(self, estimate):
        self._log(self.channels.log_estimate, estimate)
        self.next_estimate(estimate)

    def close(self):
        self.channels.close()
        self.server.stop()


class _PassThrough:
    def __init__(self, on_sample, on_estimate):
        self.on_sample, self.on_estimate = on_sample, on_estimate


@contextmanager
def foxglove_sinks(port, rig, truth, on_sample, on_estimate):
    """Sinks that also serve each sample and estimate on ``port`` (None: no server, the sinks unchanged).

    ``truth`` is the emulated sensor's path, sample run times (n,) s → (rotation (n, 3, 3), position (n, 3) m,
    world from sensor) as ``emulated.truth_poses`` gives it, or None.
    """
    if port is None:
        yield _PassThrough(on_sample, on_estimate)
        return
    live = FoxgloveLive(port, rig, truth, on_sample, on_estimate)
    print(f"magfg live: Foxglove WebSocket server on ws://{HOST}:{live.port}", flush=True)
    try:
        yield live
    finally:
        live.close()
        if live.failures:
            print(f"  --foxglove: {live.failures} message(s) could not be served")
