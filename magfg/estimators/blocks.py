"""Blocks of consecutive samples as arrays, with unusable readings left out and counted."""

from dataclasses import dataclass

import numpy as np

from magfg.core.sample import SampleAccount


@dataclass
class Block:
    """The usable content of n consecutive samples.

    mag (k, 3) T sensor frame with its EPM states epm_position / epm_axis (k, m, 3) world,
    for the k ≤ n samples whose magnetometer reading is usable; up_sensor (3,) the mean
    unit specific-force direction (sensor frame) over usable accelerometer readings, and
    accel_count how many there were (0: no gravity measurement). t is the last sample's time.
    """

    t: float
    mag: np.ndarray
    epm_position: np.ndarray
    epm_axis: np.ndarray
    up_sensor: np.ndarray | None
    accel_count: int

    @property
    def n_configurations(self):
        return len(self.mag)


def make_block(samples, account=None):
    """Build a ``Block`` from samples, counting what is left out in ``account``."""
    mag_ok = [s for s in samples if not s.mag_saturated]
    accel_ok = [s.accel for s in samples if not s.accel_saturated]
    if account is not None:
        for s in samples:
            account.record(s)
    up = None
    if accel_ok:
        mean = np.mean(accel_ok, axis=0)
        up = mean / np.linalg.norm(mean)
    m = samples[0].epm_position.shape[0]
    return Block(
        t=samples[-1].t,
        mag=np.array([s.mag for s in mag_ok]).reshape(-1, 3),
        epm_position=np.array([s.epm_position for s in mag_ok]).reshape(-1, m, 3),
        epm_axis=np.array([s.epm_axis for s in mag_ok]).reshape(-1, m, 3),
        up_sensor=up,
        accel_count=len(accel_ok),
    )


def blocks_of(recording, block_size, account=None):
    """Consecutive blocks of ``block_size`` samples of a recording (a partial tail is dropped and counted)."""
    account = account if account is not None else SampleAccount()
    samples = list(recording.samples())
    full = len(samples) // block_size * block_size
    blocks = [make_block(samples[i:i + block_size], account) for i in range(0, full, block_size)]
    for _ in samples[full:]:
        account.received += 1
        account.drop("incomplete final block")
    return blocks


def merge_blocks(blocks):
    """Several blocks as one ``Block``: all their configurations, the count-weighted mean up direction."""
    weighted = [b.up_sensor * b.accel_count for b in blocks if b.accel_count]
    up = None
    if weighted:
        total = np.sum(weighted, axis=0)
        up = total / np.linalg.norm(total)
    return Block(
        t=blocks[-1].t,
        mag=np.concatenate([b.mag for b in blocks]),
        epm_position=np.concatenate([b.epm_position for b in blocks]),
        epm_axis=np.concatenate([b.epm_axis for b in blocks]),
        up_sensor=up,
        accel_count=sum(b.accel_count for b in blocks),
    )
