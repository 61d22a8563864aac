"""The end-of-run text of ``magfg live``: the account of every reading and the fault comparison."""

import numpy as np

from magfg.core.estimate import quality_summary
from magfg.drivers.i2c import FAULT_STUCK_DRDY
from magfg.live.readings import IMU, MAGNETOMETER
from magfg.live.view import sigmas

CHIP_OF_STREAM = {MAGNETOMETER: "MLX90395", IMU: "LSM6DS3"}
STUCK_READ = "read failed: stuck data-ready"


def _counts(counts):
    return ", ".join(f"{n} {kind}" for kind, n in counts.items()) or "none"


def faults_match(result):
    """True if every chip's driver counts equal the injected tally (emulation), else None when nothing was injected."""
    if result.injected is None:
        return None
    chips = set(result.faults) | set(result.injected)
    return all(result.faults.get(c, {}) == result.injected.get(c, {}) for c in chips)


def stuck_reads_match(result):
    """True if each chip's stuck data-ready faults equal its reads failed that way (one per fault)."""
    return all(result.faults.get(chip, {}).get(FAULT_STUCK_DRDY, 0) == result.stages[stream]["reader"].dropped[STUCK_READ]
               for stream, chip in CHIP_OF_STREAM.items() if chip in result.faults)


def account_lines(result):
    lines = ["account (every reading counted once: read = used + dropped):"]
    for stream, account in result.accounts.items():
        lines.append(f"  {stream:12s}  {account.summary()}")
        lines += [f"    MISMATCH: {m}" for m in account.mismatches]
    lines.append(f"  {'all':12s}  {result.total.summary()}")
    lines.append(f"  the estimator's own account: {result.estimator_account.summary()}")
    lines.append("  balanced: yes" if result.balanced else "  balanced: NO — readings are unaccounted for (a bug)")
    return lines


def fault_lines(result):
    if not result.faults:
        return []
    title = "bus faults: drivers' FaultCounters" + (" vs the emulators' injected tallies:" if result.injected is not None else ":")
    lines = [title]
    for chip in sorted(result.faults):
        driver = result.faults[chip]
        lines.append(f"  {chip:9s} driver:   {_counts(driver)}")
        if result.injected is not None:
            injected = result.injected.get(chip, {})
            verdict = "exact match" if driver == injected else "MISMATCH"
            lines.append(f"  {'':9s} injected: {_counts(injected)}  -> {verdict}")
    per_chip = [f"{chip} {result.faults.get(chip, {}).get(FAULT_STUCK_DRDY, 0)} faults = "
                f"{result.stages[stream]['reader'].dropped[STUCK_READ]} failed reads"
                for stream, chip in CHIP_OF_STREAM.items() if chip in result.faults]
    lines.append("  stuck data-ready: " + "; ".join(per_chip) + ("" if stuck_reads_match(result) else "  -> MISMATCH"))
    return lines


def estimate_lines(result):
    if not result.estimates:
        return []
    last = result.estimates[-1]
    text = (f"final pose at t = {last.t:.2f} s: position {np.round(1e3 * last.position, 3)} mm (world), "
            f"quaternion (w,x,y,z) {np.round(last.quaternion_wxyz, 4)}")
    lines = [text, f"  {quality_summary(result.estimates)}" + ("" if last.ok else f"; the last is {last.quality}: {last.reason}")]
    if last.covariance is not None:
        s_rot, s_pos = sigmas(last.covariance)
        lines.append(f"  uncertainty: σ position {1e3 * s_pos:.3f} mm, σ rotation {np.degrees(s_rot):.3f} deg")
    latency = 1e3 * result.latencies
    lines.append(f"  latency, reading to estimate: median {np.median(latency):.1f} ms, p99 {np.percentile(latency, 99):.1f} ms "
                 f"over {len(latency)} estimates")
    return lines
