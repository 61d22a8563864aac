"""magfg localize --mcap: the MCAP file validates with the mcap reader, every channel carries a Foxglove
schema, and the decoded messages are the recording's samples and the run's estimates."""

from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from magfg.cli import main
from magfg.io.estimates import read_estimates_csv
from magfg.io.mcap_messages import TOPICS
from magfg.io.recording import read_recording
from magfg.plots.runs import read_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mcap")
    rec, est, mcap = folder / "rec.h5", folder / "est.csv", folder / "run.mcap"
    assert main(["simulate", str(rec), "--seconds", "3", "--seed", "6", "--epms", "2"]) == 0
    assert main(["localize", str(rec), "--method", "smoother", "--out", str(est), "--mcap", str(mcap), "--quiet"]) == 0
    with open(mcap, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        messages = defaultdict(list)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            messages[channel.topic].append((message.log_time, decoded))
    return read_recording(rec), est, summary, messages


def test_every_channel_carries_a_foxglove_schema_and_the_summary_counts_agree(run):
    _, _, summary, messages = run
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(topics) == set(TOPICS)
    for topic, schema in topics.items():
        assert schema.name.startswith("foxglove.") and schema.encoding == "protobuf" and schema.data, topic
    assert summary.statistics.message_count == sum(len(m) for m in messages.values())


def test_samples_read_back_as_the_recording(run):
    recording, _, _, messages = run
    ns = np.round(recording.t * 1e9).astype(np.int64)
    field = messages["/sensor/field"]
    assert [t for t, _ in field] == list(ns)
    np.testing.assert_array_equal([[m.x, m.y, m.z] for _, m in field], recording.mag)
    epms = messages["/epm/poses"]
    position = np.array([[[p.position.x, p.position.y, p.position.z] for p in m.poses] for _, m in epms])
    np.testing.assert_array_equal(position, recording.epm_position)
    q = np.array([[[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in m.poses]
                  for _, m in epms])
    axis = Rotation.from_quat(q.reshape(-1, 4)).apply([0.0, 0.0, 1.0]).reshape(recording.epm_axis.shape)
    np.testing.assert_allclose(axis, recording.epm_axis, atol=1e-12)  # the pose's z axis is the magnetisation
    truth = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in messages["/sensor/truth"]])
    np.testing.assert_array_equal(truth, recording.truth_position)


def test_estimates_read_back_as_the_csv(run):
    _, est, _, messages = run
    t, position, quaternion, quality = read_estimates_csv(est, with_quality=True)
    logs = messages["/sensor/estimate/quality"]
    assert [m.message.split(":")[0] for _, m in logs] == list(quality)
    np.testing.assert_allclose([time for time, _ in logs], np.round(t * 1e9), atol=0)
    ok = quality == "ok"
    assert np.count_nonzero(ok) >= 5
    poses = messages["/sensor/estimate"]
    got = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in poses])
    np.testing.assert_allclose(got, position[ok], rtol=0, atol=1e-9)  # the CSV keeps 9 digits
    q = np.array([[m.pose.orientation.w, m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z]
                  for _, m in poses])
    np.testing.assert_allclose(np.abs(np.sum(q * quaternion[ok], axis=1)), 1.0, atol=1e-8)
    run_ = read_run(est)
    world = run_.rotation @ run_.covariance[:, 3:, 3:] @ np.swapaxes(run_.rotation, 1, 2)
    sigma = np.array([[m.x, m.y, m.z] for _, m in messages["/sensor/estimate/sigma"]])
    np.testing.assert_allclose(sigma, np.sqrt(np.diagonal(world, axis1=1, axis2=2)), rtol=1e-6)
    ellipsoids = [m.entities[0] for _, m in messages["/scene"] if m.entities[0].id == "estimate"]
    assert len(ellipsoids) == len(t)
    size = np.array([[e.spheres[0].size.x, e.spheres[0].size.y, e.spheres[0].size.z] for e in ellipsoids])
    np.testing.assert_allclose(np.sort(size, axis=1)[:, ::-1] ** 2 / 36.0,  # 3σ diameters: the eigenvalues
                               np.linalg.eigvalsh(world)[:, ::-1], rtol=1e-6)
