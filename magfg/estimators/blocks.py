"""Blocks of consecutive samples as arrays, with unusable readings left out and counted.

Every sample is screened (``magfg.estimators.outliers.SampleScreen``) before it joins a
block: saturated readings and outliers are left out, each counted under its reason in
the block's ``dropped`` and in the caller's ``SampleAccount``.
"""

from dataclasses import dataclass, field

import numpy as np

from magfg.core.rig import load_rig
from magfg.core.sample import SampleAccount
from magfg.estimators.epm_steps import find_epm_steps
from magfg.estimators.outliers import SampleScreen


@dataclass
class Block:
    """The usable content of n consecutive samples.

    mag (k, 3) T sensor frame with its EPM states epm_position / epm_axis (k, m, 3) world,
    for the k ≤ n samples whose field configuration is usable; up_sensor (3,) the mean
    unit specific-force direction (sensor frame) over usable accelerometer readings, and
    accel_count how many there were (0: no gravity measurement). t is the last sample's time;
    ``received`` the n samples it was made from, ``dropped`` {reason: count} of those whose
    field configuration was left out.

    For a motion model the block also keeps every received sample's time ``t_samples`` (n,) s,
    raw ``accel`` (n, 3) m/s² and ``gyro`` (n, 3) rad/s (sensor frame; None when any sample
    lacks a gyro reading), ``field_index`` (k,): which received sample each configuration is, and
    ``imu_ok``: whether every sample's accelerometer and gyro readings passed the screen (finite,
    not saturated: what an IMU chain may integrate).
    """

    t: float
    mag: np.ndarray
    epm_position: np.ndarray
    epm_axis: np.ndarray
    up_sensor: np.ndarray | None
    accel_count: int
    received: int = 0
    dropped: dict = field(default_factory=dict)
    t_samples: np.ndarray | None = None
    accel: np.ndarray | None = None
    gyro: np.ndarray | None = None
    field_index: np.ndarray | None = None
    imu_ok: bool = False

    @property
    def n_configurations(self):
        return len(self.mag)

    @property
    def t_field(self):
        """(k,) s: the time of each configuration (all at ``t`` for a block built without sample times)."""
        if self.t_samples is None:
            return np.full(self.n_configurations, self.t)
        return self.t_samples[self.field_index]


def unit_direction(vector):
    """``vector`` / |vector|, or None when it has no direction (readings that cancel)."""
    norm = np.linalg.norm(vector)
    return vector / norm if norm > 1e-9 else None


class _Rows:
    """Equal-shaped rows (m/s², T, m, ...) copied one at a time into a preallocated float array that
    grows by doubling; ``take`` returns them as one array and starts over."""

    def __init__(self):
        self._array, self.count = None, 0

    def append(self, row):
        shape = np.shape(row)
        if self.count and shape != self._array.shape[1:]:  # numpy would broadcast some of them silently
            raise ValueError(f"a reading of shape {shape} in a block of readings of shape {self._array.shape[1:]}")
        if self._array is None or self.count == len(self._array) or shape != self._array.shape[1:]:
            grown = np.empty((max(2 * self.count, 32),) + shape)
            if self.count:
                grown[:self.count] = self._array[:self.count]
            self._array = grown
        self._array[self.count] = row
        self.count += 1

    def take(self, row_shape):
        """(count, *row_shape) array of the rows appended since the last take."""
        rows = self._array[:self.count].copy() if self.count else np.empty((0,) + row_shape)
        self.count = 0
        return rows.reshape((-1,) + row_shape)


class BlockBuilder:
    """Screens samples as they arrive (``add``) and packs them into a ``Block`` (``build``).

    Screening each sample on arrival, and copying its readings into the block's arrays, spreads
    their cost over the block instead of the sample that completes it. ``account`` (a
    ``SampleAccount``) counts every sample.
    """

    def __init__(self, screen, account=None):
        self.screen, self.account = screen, account
        self._mag, self._epm_position, self._epm_axis = _Rows(), _Rows(), _Rows()  # field-usable samples
        self._accel, self._gyro = _Rows(), _Rows()  # every sample
        self._start()

    def _start(self):
        self._t, self._field_ok, self._dropped = [], [], {}
        self._accel_sum, self._accel_ok = np.zeros(3), 0  # of the usable accelerometer readings
        self._epm_count = None  # m, from the block's first sample
        self._all_gyro = True  # every sample has a gyro reading
        self._gyro_refused = 0  # samples whose gyro reading may not be integrated (saturated, non-finite)

    def __len__(self):
        return len(self._t)

    def add(self, sample, epm_reverted=False):
        """Screen ``sample`` and keep it; ``epm_reverted``: it lies inside an EPM step undone later."""
        verdict = self.screen.check(sample, epm_reverted)
        if self.account is not None:
            self.account.record(sample, verdict)
        if self._epm_count is None:
            self._epm_count = np.shape(sample.epm_position)[0]
        if verdict.field is None:
            self._field_ok.append(len(self._t))
            self._mag.append(sample.mag)
            self._epm_position.append(sample.epm_position)
            self._epm_axis.append(sample.epm_axis)
        else:
            self._dropped[verdict.field] = self._dropped.get(verdict.field, 0) + 1
        self._t.append(sample.t)
        self._accel.append(sample.accel)
        if verdict.accel is None:
            self._accel_sum += sample.accel
            self._accel_ok += 1
        if sample.gyro is None:
            self._all_gyro = False
        elif self._all_gyro:
            self._gyro.append(sample.gyro)
        self._gyro_refused += verdict.gyro is not None

    def build(self):
        """The ``Block`` of the samples added since the last build (at least one)."""
        up = unit_direction(self._accel_sum) if self._accel_ok else None
        gyro = self._gyro.take((3,))
        gyro = gyro if self._all_gyro else None
        m = self._epm_count
        block = Block(
            t=self._t[-1],
            mag=self._mag.take((3,)),
            epm_position=self._epm_position.take((m, 3)),
            epm_axis=self._epm_axis.take((m, 3)),
            up_sensor=up,
            accel_count=self._accel_ok if up is not None else 0,
            received=len(self._t),
            dropped=self._dropped,
            t_samples=np.array(self._t, dtype=float),
            accel=self._accel.take((3,)),
            gyro=gyro,
            field_index=np.array(self._field_ok, dtype=int),
            imu_ok=gyro is not None and self._accel_ok == len(self._t) and not self._gyro_refused,
        )
        self._start()
        return block


def make_block(samples, account=None, screen=None, epm_reverted=None):
    """Build a ``Block`` from samples (in time order), counting what is left out in ``account``.

    ``screen`` (a ``SampleScreen``) carries the jump tests from one block to the next; without
    one, a fresh screen of the shipped rig judges this block alone. ``epm_reverted`` (len(samples),)
    bool marks samples inside an EPM step undone later (``magfg.estimators.epm_steps``).
    """
    builder = BlockBuilder(screen if screen is not None else SampleScreen(load_rig()), account)
    reverted = np.zeros(len(samples), dtype=bool) if epm_reverted is None else epm_reverted
    for s, r in zip(samples, reverted):
        builder.add(s, bool(r))
    return builder.build()


def blocks_of(recording, block_size, account=None, rig=None, epm_steps=None):
    """Consecutive blocks of ``block_size`` samples of a recording (a partial tail is dropped and counted).

    One screen of ``rig`` (default: the shipped one) judges the whole recording in order; with the
    whole record at hand, the samples inside EPM steps that are undone later are rejected too
    (``epm_steps``, an ``EpmSteps`` of the recording; found here when not given).
    """
    if int(block_size) < 1:
        raise ValueError(f"block must be at least 1 sample, got {block_size}")
    block_size = int(block_size)
    account = account if account is not None else SampleAccount()
    rig = rig or load_rig()
    screen = SampleScreen(rig)
    if epm_steps is None:
        epm_steps = find_epm_steps(recording.t, recording.epm_position, recording.epm_axis, rig)
    reverted = epm_steps.reverted
    samples = list(recording.samples())
    full = len(samples) // block_size * block_size
    blocks = [make_block(samples[i:i + block_size], account, screen, reverted[i:i + block_size])
              for i in range(0, full, block_size)]
    for _ in samples[full:]:
        account.received += 1
        account.drop("incomplete final block")
    return blocks


def merge_blocks(blocks):
    """Several blocks as one ``Block``: all their configurations, the count-weighted mean up direction,
    and, when every block has them, their sample times, IMU readings and field indices (consecutive
    blocks: what a motion model over the window integrates)."""
    weighted = [b.up_sensor * b.accel_count for b in blocks if b.accel_count]
    up = unit_direction(np.sum(weighted, axis=0)) if weighted else None
    dropped = {}
    for b in blocks:
        for reason, n in b.dropped.items():
            dropped[reason] = dropped.get(reason, 0) + n
    timed = all(b.t_samples is not None for b in blocks)
    starts = np.cumsum([0] + [len(b.t_samples) for b in blocks[:-1]]) if timed else None
    return Block(
        t=blocks[-1].t,
        mag=np.concatenate([b.mag for b in blocks]),
        epm_position=np.concatenate([b.epm_position for b in blocks]),
        epm_axis=np.concatenate([b.epm_axis for b in blocks]),
        up_sensor=up,
        accel_count=sum(b.accel_count for b in blocks) if up is not None else 0,
        received=sum(b.received for b in blocks),
        dropped=dropped,
        t_samples=np.concatenate([b.t_samples for b in blocks]) if timed else None,
        accel=np.concatenate([b.accel for b in blocks]) if timed else None,
        gyro=np.concatenate([b.gyro for b in blocks]) if timed and all(b.gyro is not None for b in blocks) else None,
        field_index=np.concatenate([b.field_index + s for b, s in zip(blocks, starts)]) if timed else None,
        imu_ok=all(b.imu_ok for b in blocks),
    )
