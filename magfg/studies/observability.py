"""Observability (paper Sec. III-A): rank of the first-order codistribution ∇_T O.

∇_T O stacks the Jacobians of the paper's h = [|B_1| … |B_n|, B_1 … B_n, G] (factors'
analytic models: field norm in T, sensor-frame field in T, unit up direction G) with
respect to the right perturbation ξ = [ω, v] (rad, m) — the paper orders the columns
[p, R]; rank and singular values do not depend on the order. Rank is counted on the
whitened matrix R^(-1/2) ∇_T O (rows divided by the paper's measurement standard
deviations, so they are dimensionless): rank = #{σ_i > RANK_RTOL · σ_max}.

Why n = 1 has rank 5, and when n ≥ 2 does too: G fixes all rotations but the one about
gravity, ω = α u (u the up direction). Configuration i's field is unchanged to first
order if the sensor also moves by v = −α w_i, w_i = ∇B_i⁻¹ (B_i × u) (world frame, m per
rad), and |B_i| is then unchanged as well. So the pose is unobservable exactly when all
configurations agree on w_i: always for n = 1; for n ≥ 2 when configurations repeat,
when they differ only by a common sign or scale of all moments (B and ∇B flip
together), or when every field is parallel to gravity (B_i × u = 0).
"""

import time
from dataclasses import dataclass

import numpy as np
from scipy.stats import spearmanr

from factors import field_in_sensor, field_norm, gravity_direction
from magfg.core.rig import load_rig
from magfg.sim.sensor_motion import random_pose
from magfg.studies.configurations import configurations, independent_configurations
from magfg.studies.report import StudyOutput, figure, yes_no

RANK_RTOL = 1e-8  # singular values below this fraction of the largest count as zero (whitened matrix)

HELP = "Rank of the codistribution for n = 1, 2, ... and a search for degenerate EPM configurations."


@dataclass(frozen=True)
class Params:
    trials: int = 500  # random (pose, configurations) draws per (m, n)
    n_values: tuple = (1, 2, 3, 5, 10, 20)
    m_values: tuple = (1, 2, 3, 4, 5, 6)
    search: int = 20000  # random (pose, pair of configurations) draws in the degeneracy search
    seed: int = 0


QUICK = Params(trials=40, n_values=(1, 2, 5), m_values=(1, 2), search=1000)


def codistribution_blocks(rig, rotation, position, epm_position, epm_axis, epm_moment):
    """Per-configuration rows (..., n, 4, 6) [|B_i|; B_i] and gravity rows (..., 3, 6) of ∇_T O.

    rotation (..., 3, 3) world from sensor; position (..., 3) m, world; epm_position and
    epm_axis (..., n, m, 3) world; epm_moment (m,) A·m². Columns ξ = [ω, v]. The field is the
    rig's model (``Rig.field_model``).
    """
    R = np.asarray(rotation, dtype=float)[..., None, :, :]
    p = np.asarray(position, dtype=float)[..., None, :]
    _, norm_rows = field_norm(R, p, epm_position, epm_axis, epm_moment, rig.field_model)  # (..., n, 1, 6)
    _, field_rows = field_in_sensor(R, p, epm_position, epm_axis, epm_moment, rig.field_model)  # (..., n, 3, 6)
    _, gravity_rows = gravity_direction(rotation, rig.up_world)  # (..., 3, 6)
    return np.concatenate([norm_rows, field_rows], axis=-2), gravity_rows


def whitening(rig):
    """Row scales R^(-1/2): (4,) for a configuration's [|B|; B] rows (1/T) and (3,) for G."""
    ekf = rig.ekf
    config = 1.0 / np.sqrt(np.concatenate([[ekf.r_field_norm], ekf.r_field]))
    return config, np.full(3, 1.0 / np.sqrt(ekf.r_gravity))


def stack(rig, config_rows, gravity_rows, whiten):
    """∇_T O (..., 4n + 3, 6) in the paper's row order, optionally whitened by R^(-1/2)."""
    if whiten:
        config_scale, gravity_scale = whitening(rig)
        config_rows = config_rows * config_scale[:, None]
        gravity_rows = gravity_rows * gravity_scale[:, None]
    n = config_rows.shape[-3]
    norms = config_rows[..., 0, :]
    fields = config_rows[..., 1:, :].reshape(config_rows.shape[:-3] + (3 * n, 6))
    return np.concatenate([norms, fields, gravity_rows], axis=-2)


def codistribution(rig, rotation, position, epm_position, epm_axis, epm_moment, whiten=False):
    """∇_T O (..., 4n + 3, 6): rows in T, T, unit (or dimensionless if whitened), columns [ω, v]."""
    return stack(rig, *codistribution_blocks(rig, rotation, position, epm_position, epm_axis, epm_moment), whiten)


def numerical_rank(singular_values, rtol=RANK_RTOL):
    """Count of singular values (..., 6) above rtol × the largest."""
    return np.sum(singular_values > rtol * singular_values[..., :1], axis=-1)


def null_shift(rig, position, epm_position, epm_axis, epm_moment):
    """w_i = ∇B_i⁻¹ (B_i × u) (..., n, 3): world-frame position shift (m per rad) that hides
    a rotation about gravity from configuration i (see the module docstring)."""
    field_world, gradient = rig.field_model(np.asarray(position)[..., None, :], epm_position, epm_axis, epm_moment)
    return np.linalg.solve(gradient, np.cross(field_world, rig.up_world)[..., None])[..., 0]


def _random_poses(rig, count, rng):
    poses = [random_pose(rig, rng) for _ in range(count)]
    return np.array([r for r, _ in poses]), np.array([p for _, p in poses])


def _spectrum(rig, rotation, position, epm_position, epm_axis, moment, whiten=True):
    J = codistribution(rig, rotation, position, epm_position, epm_axis, moment, whiten=whiten)
    return np.linalg.svd(J, compute_uv=False)


def _vertical_field_axes(rig, position, epm_position, rng):
    """Axes (…, m, 3) making each EPM's field at ``position`` parallel to gravity.

    B ∝ (3 r̂r̂ᵀ − I) μ̂ and (3 r̂r̂ᵀ − I)⁻¹ = (3/2) r̂r̂ᵀ − I, so μ̂ ∝ ((3/2) r̂r̂ᵀ − I) u.
    """
    r = position[..., None, None, :] - epm_position
    r_hat = r / np.linalg.norm(r, axis=-1, keepdims=True)
    u = rig.up_world
    axes = 1.5 * r_hat * np.einsum("...i,i->...", r_hat, u)[..., None] - u
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes * rng.choice([-1.0, 1.0], size=axes.shape[:-1] + (1,))


def degenerate_cases(rig, trials, rng):
    """Constructed n = 2, m = 2 configuration pairs: rank counts and median σ_min/σ_max each.

    The constructions are identities of the point dipole (e.g. ``_vertical_field_axes``), so
    they are evaluated with the dipole model whatever the rig's model is.
    """
    rig = rig.with_field_model("dipole")
    moment = np.full(2, rig.epm.moment)
    rotation, position = _random_poses(rig, trials, rng)
    first = [independent_configurations(rig, 2, 1, rng) for _ in range(trials)]
    pos1 = np.array([p for p, _ in first])  # (T, 1, 2, 3)
    ax1 = np.array([a for _, a in first])
    one_flipped = ax1 * np.array([-1.0, 1.0])[:, None]
    other = [independent_configurations(rig, 2, 1, rng)[0] for _ in range(trials)]
    pos_vertical = np.concatenate([pos1, np.array(other)], axis=1)
    cases = {
        "repeated configuration": (np.concatenate([pos1, pos1], 1), np.concatenate([ax1, ax1], 1)),
        "all moments reversed": (np.concatenate([pos1, pos1], 1), np.concatenate([ax1, -ax1], 1)),
        "fields parallel to gravity": (pos_vertical, _vertical_field_axes(rig, position, pos_vertical, rng)),
        "one of two moments reversed (control)": (np.concatenate([pos1, pos1], 1), np.concatenate([ax1, one_flipped], 1)),
    }
    result = {}
    for name, (epm_position, epm_axis) in cases.items():
        sv = _spectrum(rig, rotation, position, epm_position, epm_axis, moment)
        ranks = numerical_rank(sv)
        result[name] = {"rank_counts": _counts(ranks), "median_sigma_ratio": float(np.median(sv[:, -1] / sv[:, 0]))}
    return result


def degeneracy_search(rig, samples, rng):
    """Random n = 2, m = 2 pairs, independent and 20 ms apart on a path: σ_min/σ_max vs shift disagreement."""
    moment = np.full(2, rig.epm.moment)
    out = {}
    for model in ("independent", "path"):
        rotation, position = _random_poses(rig, samples, rng)
        pairs = [configurations(rig, model, 2, 2, rng) for _ in range(samples)]
        epm_position = np.array([p for p, _ in pairs])
        epm_axis = np.array([a for _, a in pairs])
        sv = _spectrum(rig, rotation, position, epm_position, epm_axis, moment)
        ratio = sv[:, -1] / sv[:, 0]
        w = null_shift(rig, position, epm_position, epm_axis, moment)
        disagreement = np.linalg.norm(w[:, 0] - w[:, 1], axis=-1) / np.linalg.norm(w, axis=-1).sum(axis=-1)
        field_world, _ = rig.field_model(position[:, None, :], epm_position, epm_axis, moment)
        unit = field_world / np.linalg.norm(field_world, axis=-1, keepdims=True)
        tilt = np.degrees(np.arccos(np.clip(np.abs(unit @ rig.up_world), 0.0, 1.0)))  # field vs vertical
        between = np.degrees(np.arccos(np.clip(np.sum(unit[:, 0] * unit[:, 1], axis=-1), -1.0, 1.0)))
        worst = np.argsort(ratio)[:5]
        out[model] = {
            "ratio": ratio, "disagreement": disagreement,
            "rank_counts": _counts(numerical_rank(sv)),
            "median_sigma_ratio": float(np.median(ratio)),
            "spearman_ratio_vs_disagreement": float(spearmanr(ratio, disagreement).statistic),
            "worst": [{"sigma_ratio": float(ratio[i]), "shift_disagreement": float(disagreement[i]),
                       "angle_between_fields_deg": float(between[i]),
                       "smallest_field_tilt_from_vertical_deg": float(tilt[i].min())} for i in worst],
        }
    return out


def _counts(ranks):
    values, counts = np.unique(ranks, return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts)}


def rank_sweep(rig, params, rng):
    """Rank counts and σ_min/σ_max ranges (whitened and raw) per (m, n) at random poses."""
    sweep = {}
    for m in params.m_values:
        moment = np.full(m, rig.epm.moment)
        for n in params.n_values:
            rotation, position = _random_poses(rig, params.trials, rng)
            draws = [independent_configurations(rig, m, n, rng) for _ in range(params.trials)]
            epm_position = np.array([p for p, _ in draws])
            epm_axis = np.array([a for _, a in draws])
            white = _spectrum(rig, rotation, position, epm_position, epm_axis, moment, whiten=True)
            raw = _spectrum(rig, rotation, position, epm_position, epm_axis, moment, whiten=False)
            ratio = white[:, -1] / white[:, 0]
            sweep[(m, n)] = {
                "rank_counts": _counts(numerical_rank(white)),
                "raw_rank_counts": _counts(numerical_rank(raw)),
                "sigma_ratio_min": float(ratio.min()), "sigma_ratio_max": float(ratio.max()),
                "ratio": ratio,
            }
    return sweep


def _rank_by_n(sweep, params):
    """The rank found in every trial and every m for each n, or the sorted ranks seen."""
    by_n = {}
    for n in params.n_values:
        seen = sorted({r for m in params.m_values for r in sweep[(m, n)]["rank_counts"]})
        by_n[str(n)] = seen[0] if len(seen) == 1 else seen
    return by_n


def _plot(output, sweep, search, params):
    fig, (left, right) = figure(1, 2, width=11.0, height=4.2)
    m = 2 if 2 in params.m_values else params.m_values[0]
    floor = 1e-18  # exact zeros are drawn here
    bins = np.linspace(np.log10(floor), 0, 73)
    for n in params.n_values[:4]:
        left.hist(np.log10(np.maximum(sweep[(m, n)]["ratio"], floor)), bins=bins, histtype="step", linewidth=1.5,
                  label=f"n = {n}")
    left.axvline(np.log10(RANK_RTOL), color="red", linestyle="--", label=f"rank tolerance {RANK_RTOL:g}")
    left.set_xlabel("log10(σ6 / σ1) of whitened ∇_T O (dimensionless)")
    left.set_ylabel("count of random poses")
    left.set_title(f"(a) smallest singular value, m = {m}, independent configurations\npaper: rank 5 for n = 1, 6 for n ≥ 2",
                   fontsize=10)
    left.legend(fontsize=8)
    for model, colour in (("independent", "tab:blue"), ("path", "tab:orange")):
        s = search[model]
        label = "independent configurations" if model == "independent" else "consecutive 50 Hz path samples"
        right.loglog(s["disagreement"], s["ratio"], ".", markersize=2, alpha=0.4, color=colour, label=label)
    right.axhline(RANK_RTOL, color="red", linestyle="--", label="rank tolerance")
    right.set_xlabel("shift disagreement |w1 − w2| / (|w1| + |w2|) (dimensionless)")
    right.set_ylabel("σ6 / σ1, whitened (dimensionless)")
    right.set_title("(b) n = 2, m = 2: near-degenerate pairs agree on the\nposition shift that hides a rotation about gravity",
                    fontsize=10)
    right.legend(fontsize=8, markerscale=4)
    output.save_figure(fig, "observability")


def run(params, out_dir, execution=None, rig=None):
    """Run the observability study; writes summary.json, observability.png, report.md."""
    start = time.perf_counter()
    rig = rig or load_rig()
    rng = np.random.default_rng(params.seed)
    sweep = rank_sweep(rig, params, rng)
    cases = degenerate_cases(rig, max(params.trials // 2, 10), rng)
    search = degeneracy_search(rig, params.search, rng)
    output = StudyOutput(out_dir)
    _plot(output, sweep, search, params)
    rank_by_n = _rank_by_n(sweep, params)
    summary = {
        "study": "observability",
        "rank_by_n": rank_by_n,
        "rank_tolerance": RANK_RTOL,
        "rank_counts": {f"m={m},n={n}": v["rank_counts"] for (m, n), v in sweep.items()},
        "raw_rank_counts": {f"m={m},n={n}": v["raw_rank_counts"] for (m, n), v in sweep.items()},
        "sigma_ratio_range": {f"m={m},n={n}": [v["sigma_ratio_min"], v["sigma_ratio_max"]] for (m, n), v in sweep.items()},
        "degenerate_cases": cases,
        "search": {model: {k: v for k, v in s.items() if k not in ("ratio", "disagreement")} for model, s in search.items()},
        "params": {"trials": params.trials, "n_values": params.n_values, "m_values": params.m_values,
                   "search": params.search, "seed": params.seed},
        "seconds": time.perf_counter() - start,
    }
    output.write_summary(summary)
    _write_report(output, summary, params)
    return summary


def _write_report(output, summary, params):
    rank_by_n = summary["rank_by_n"]
    comparison = []
    for n, rank in rank_by_n.items():
        expected = 5 if n == "1" else 6
        comparison.append((f"rank(∇_T O), n = {n}, m ∈ {list(params.m_values)}", expected, rank, yes_no(rank == expected)))
    cases = summary["degenerate_cases"]
    case_lines = "\n".join(f"- {name}: ranks {c['rank_counts']}, median σ6/σ1 = {c['median_sigma_ratio']:.1e}"
                           for name, c in cases.items())
    search = summary["search"]
    search_lines = "\n".join(
        f"- {model}: median σ6/σ1 = {s['median_sigma_ratio']:.1e}, ranks {s['rank_counts']}, Spearman(σ6/σ1, shift "
        f"disagreement) = {s['spearman_ratio_vs_disagreement']:.2f}; worst σ6/σ1 = {s['worst'][0]['sigma_ratio']:.1e} "
        f"(disagreement {s['worst'][0]['shift_disagreement']:.1e}, fields {s['worst'][0]['angle_between_fields_deg']:.0f}° apart)"
        for model, s in search.items())
    ranges = summary["sigma_ratio_range"]
    head = " | ".join(f"n = {n} ({'largest' if n == 1 else 'smallest'})" for n in params.n_values)
    table = [f"| m | {head} |", "|---" * (len(params.n_values) + 1) + "|"]
    for m in params.m_values:
        cells = [ranges[f"m={m},n={n}"][1 if n == 1 else 0] for n in params.n_values]
        table.append(f"| {m} | " + " | ".join(f"{v:.1e}" for v in cells) + " |")
    sections = [
        ("Method", f"""
∇_T O is the stacked analytic Jacobian of h = [|B_1|..|B_n|, B_1..B_n, G] (factors.field_norm,
field_in_sensor, gravity_direction; G is the unit up direction as the EKF uses it) at {params.trials}
random poses (uniform in the workspace, uniform orientation) per (m, n), with n independent random EPM
configurations on the rig's planes. Rank = number of singular values of the whitened matrix
R^(-1/2) ∇_T O (rows divided by the paper's Table I standard deviations) above {RANK_RTOL:g} × σ_max.
The unwhitened matrix gives the same ranks (summary.json `raw_rank_counts`)."""),
        ("Separation of the numerical zero", f"""
Whitened σ6/σ1 over the trials: the largest for n = 1 (a numerical zero) and the smallest for n ≥ 2
(a genuine direction); the rank tolerance {RANK_RTOL:g} lies between them.

""" + "\n".join(table)),
        ("Degenerate configurations (n = 2, m = 2)", f"""
The null direction for n = 1 is a rotation α about gravity combined with the position shift −α w,
w = ∇B⁻¹(B × u) (world frame, m/rad): it leaves G, B and |B| unchanged to first order. With n ≥ 2 the
pose is unobservable exactly when all configurations share the same w. Constructed cases:

{case_lines}

Random search ({params.search} pairs per model):

{search_lines}

Pairs 20 ms apart on one smooth EPM path are full rank but orders of magnitude closer to degenerate than
independent configurations: consecutive samples nearly agree on w. This is why an EKF block of n
consecutive path samples is much weaker than n scattered configurations (see the conditioning study)."""),
    ]
    output.write_report("Observability of the measurement model", comparison, sections)
