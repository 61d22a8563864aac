"""magfg live --emulate --foxglove PORT: a WebSocket client (the Foxglove protocol) receives every channel.

Deterministic on a loaded machine: the run is a simulation (``SimClock``); its first sample waits until
the client has subscribed to every channel (the server's own on_subscribe events), and the server is
only stopped once the client has received a message on every channel. Nothing waits on a sleep.
"""

import argparse
import base64
import json
import socket
import struct
import threading

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from magfg.commands import live
from magfg.emulation import SimClock
from magfg.io.mcap_messages import TOPICS
from magfg.live import foxglove_server

TIMEOUT = 120.0  # s: generous, for a loaded 2-core machine
MESSAGE_DATA = 0x01  # Foxglove WebSocket binary opcode


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def message_class(schema_name, schema_base64):
    """The protobuf class of a channel from its advertised FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_base64))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class Client:
    """Connects when the server is up, subscribes to every advertised channel, keeps the first message of each."""

    def __init__(self, port):
        self.port = port
        self.server_up, self.received_all = threading.Event(), threading.Event()
        self.channels, self.first = {}, {}
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            if not self.server_up.wait(TIMEOUT):
                raise TimeoutError("the server never came up")
            with connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=TIMEOUT) as ws:
                while len(self.first) < len(TOPICS):
                    frame = ws.recv(timeout=TIMEOUT)
                    if isinstance(frame, str):
                        self._control(ws, json.loads(frame))
                    elif frame[0] == MESSAGE_DATA:
                        subscription, log_time = struct.unpack_from("<IQ", frame, 1)
                        channel = self.channels[subscription]
                        self.first.setdefault(channel["topic"], (log_time, channel, bytes(frame[13:])))
        except Exception as exc:  # reported by the test
            self.error = exc
        finally:
            self.received_all.set()

    def _control(self, ws, message):
        if message["op"] != "advertise":
            return
        subscriptions = []
        for channel in message["channels"]:
            self.channels[channel["id"]] = channel  # subscription id = channel id
            subscriptions.append({"id": channel["id"], "channelId": channel["id"]})
        ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))


def test_a_websocket_client_receives_every_live_channel(monkeypatch, capsys, rig):
    port = free_port()
    client = Client(port)

    class Gated(foxglove_server.FoxgloveLive):
        first_sample = True

        def on_sample(self, sample):
            if self.first_sample:
                self.first_sample = False
                client.server_up.set()
                assert self.wait_for_subscriptions(TOPICS, TIMEOUT), f"subscribed: {self.subscribed}"
            super().on_sample(sample)

        def close(self):
            client.received_all.wait(TIMEOUT)
            super().close()

    monkeypatch.setattr(foxglove_server, "FoxgloveLive", Gated)
    parser = argparse.ArgumentParser(prog="magfg live")
    live.configure(parser)
    args = parser.parse_args(["--emulate", "--seconds", "3", "--seed", "2", "--quiet", "--foxglove", str(port)])
    code = live.run(args, clock=SimClock(1000.0))
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert f"Foxglove WebSocket server on ws://127.0.0.1:{port}" in printed
    assert client.error is None, client.error
    assert set(client.first) == set(TOPICS)
    for topic, (_, channel, _) in client.first.items():
        assert channel["encoding"] == "protobuf" and channel["schemaName"].startswith("foxglove."), topic
    _, channel, data = client.first["/sensor/truth"]
    truth = message_class(channel["schemaName"], channel["schema"]).FromString(data)
    position = [truth.pose.position.x, truth.pose.position.y, truth.pose.position.z]
    emulated = live.draw_emulated_rig(rig, 2, 3.0, 2, 0.0)
    np.testing.assert_allclose(position, emulated.position, atol=1e-12)  # the emulated static pose
    _, channel, data = client.first["/sensor/field"]
    field = message_class(channel["schemaName"], channel["schema"]).FromString(data)
    assert 0 < np.linalg.norm([field.x, field.y, field.z]) < rig.magnetometer.range * np.sqrt(3)  # tesla


def test_the_port_option_is_checked():
    parser = argparse.ArgumentParser(prog="magfg live")
    live.configure(parser)
    assert parser.parse_args(["--emulate", "--foxglove"]).foxglove == foxglove_server.DEFAULT_PORT
    assert parser.parse_args(["--emulate"]).foxglove is None
    with pytest.raises(SystemExit):
        parser.parse_args(["--emulate", "--foxglove", "70000"])
