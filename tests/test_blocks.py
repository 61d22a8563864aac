"""Block splitting and the sample account: a block holds n samples, received = used + dropped,
for ``blocks_of`` and for every online estimator, with saturation and outliers mixed in."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magfg.core.sample import GYRO_SATURATED, SampleAccount
from magfg.estimators import outliers
from magfg.estimators.blocks import blocks_of, make_block
from magfg.estimators.ekf import PaperEKF
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.noise import graph_noise
from magfg.estimators.smoother import FixedLagLocalizer
from magfg.sim.simulator import SimulationSpec, simulate


@pytest.fixture(scope="module")
def base():
    return simulate(SimulationSpec(seconds=2.8, seed=31))  # 140 samples: 7 blocks of 20


def damaged(recording, saturated, dropouts, nan_accel):
    """``recording`` with magnetometer saturation flags, EPM dropouts (zeros) and NaN accelerometer readings."""
    flags = recording.mag_saturated.copy()
    flags[saturated] = True
    position = recording.epm_position.copy()
    position[dropouts] = 0.0
    accel = recording.accel.copy()
    accel[nan_accel] = np.nan
    return replace(recording, mag_saturated=flags, epm_position=position, accel=accel)


indices = st.lists(st.integers(0, 139), max_size=30, unique=True)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(block=st.integers(1, 40), length=st.integers(1, 140), saturated=indices, dropouts=indices, nan_accel=indices)
def test_blocks_hold_n_samples_and_the_account_balances(rig, base, block, length, saturated, dropouts, nan_accel):
    recording = damaged(base, saturated, dropouts, nan_accel)
    recording = replace(recording, **{name: getattr(recording, name)[:length] for name in
                                      ("t", "accel", "mag", "epm_position", "epm_axis", "truth_position",
                                       "truth_orientation", "mag_saturated", "accel_saturated")})
    account = SampleAccount()
    blocks = blocks_of(recording, block, account)
    assert len(blocks) == length // block
    assert all(b.received == block for b in blocks)
    assert all(b.n_configurations + sum(b.dropped.values()) == block for b in blocks)
    assert account.received == length
    assert account.received == account.used + account.dropped_total
    assert account.dropped.get("incomplete final block", 0) == length % block
    assert sum(b.n_configurations for b in blocks) == account.used
    covered = set(range(length // block * block))
    bad_field = covered & (set(saturated) | set(dropouts))
    assert account.used == len(covered) - len(bad_field)
    assert account.dropped.get(outliers.EPM_IN_WORKSPACE, 0) == len(covered & set(dropouts))
    assert account.degraded.get(outliers.NON_FINITE, 0) == len((covered & set(nan_accel)) - bad_field)
    for b in blocks:
        assert np.all(np.isfinite(b.mag)) and np.all(np.isfinite(b.epm_position))
        assert b.up_sensor is None or np.all(np.isfinite(b.up_sensor))


@pytest.mark.parametrize("estimator", [PaperEKF, FixedLagLocalizer])
def test_online_estimators_keep_the_same_account_as_blocks_of(rig, base, estimator):
    recording = damaged(base, saturated=[5, 6, 70], dropouts=list(range(20, 40)), nan_accel=[3, 90])
    online = estimator(rig, recording.epm_moment)
    for sample in recording.samples():
        online.push(sample)
    reference = SampleAccount()
    blocks_of(recording, rig.block, reference)
    assert online.account.received == online.account.used + online.account.dropped_total == recording.n_samples
    assert online.account.dropped == reference.dropped
    assert online.account.degraded == reference.degraded
    assert online.account.used == reference.used


def test_an_all_zero_accelerometer_block_leaves_gravity_out_without_nan(rig, base):
    accel = base.accel.copy()
    accel[:20] = 0.0
    block = make_block(list(replace(base, accel=accel).samples())[:20])
    assert block.up_sensor is None and block.accel_count == 0
    assert block.n_configurations == 20
    factors = block_factors(0, block, base.epm_moment, graph_noise(rig), rig.up_world, field_model=rig.field_model)
    assert [f.dim() for f in factors] == [60]  # the field rows only: no gravity factor


def test_a_saturated_gyro_reading_keeps_its_block_out_of_the_imu_chain_and_is_counted(rig, base):
    """A gyro reading at its rail is not integrated: its block is no IMU link (``imu_ok``), its field
    is still used, and the sample is counted as used in part, in blocks_of and in the smoother."""
    flags = np.zeros(base.n_samples, dtype=bool)
    flags[[7, 45]] = True  # in blocks 0 and 2 of 20
    recording = replace(base, gyro_saturated=flags)
    account = SampleAccount()
    blocks = blocks_of(recording, rig.block, account)
    assert base.gyro is not None and all(b.imu_ok for b in blocks_of(base, rig.block))
    assert [b.imu_ok for b in blocks] == [k not in (0, 2) for k in range(7)]
    assert all(b.n_configurations == rig.block for b in blocks)
    assert account.degraded.get(GYRO_SATURATED) == 2
    smoother = FixedLagLocalizer(rig, recording.epm_moment)
    for sample in recording.samples():
        smoother.push(sample)
    assert smoother.account.degraded == account.degraded and smoother.account.used == account.used


def test_a_block_refuses_a_sample_whose_readings_change_shape(base):
    """A sample with one EPM fewer than the block's others is refused by name, not broadcast into the
    block's arrays (its one EPM row would silently stand for both)."""
    samples = list(base.samples())[:5]
    short = replace(samples[3], epm_position=samples[3].epm_position[:1], epm_axis=samples[3].epm_axis[:1])
    assert samples[0].epm_position.shape == (2, 3)
    with pytest.raises(ValueError, match=r"shape \(1, 3\) in a block of readings of shape \(2, 3\)"):
        make_block(samples[:3] + [short] + samples[4:])
    assert make_block(samples).epm_position.shape == (5, 2, 3)
