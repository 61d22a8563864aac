"""Tables of a corpus run: outcomes per mutation kind and method, failures, worst offenders."""

from collections import Counter, defaultdict
from dataclasses import dataclass

from hostile.corpus import KINDS
from hostile.run import FAILURES, METHOD_ARGS, OUTCOMES


@dataclass
class Record:
    """One (item, method) run."""

    seed: int
    index: int
    kind: str
    detail: str
    method: str
    result: dict

    @property
    def outcome(self):
        return self.result["outcome"]

    @property
    def wrong(self):
        return self.result.get("wrong", 0)

    def reproduce(self):
        return f"python benchmarks/bench_hostile.py --seed {self.seed} --item {self.index} --method {self.method}"


def is_failure(record):
    """A run that misses the target: traceback, crash, hang, odd exit, or a confidently wrong ok."""
    return record.outcome in FAILURES or record.wrong > 0


COLUMNS = OUTCOMES + ("ok_est", "wrong_est", "wrong_runs")


def _counts(records):
    c = Counter(r.outcome for r in records)
    row = [c.get(o, 0) for o in OUTCOMES]
    row += [sum(r.result.get("ok", 0) for r in records), sum(r.wrong for r in records),
            sum(r.wrong > 0 for r in records)]
    return row


def table(records):
    """Lines: one row per (kind, method) with its outcome counts, then totals per method and overall."""
    methods = [m for m in METHOD_ARGS if any(r.method == m for r in records)]
    by = defaultdict(list)
    for r in records:
        by[r.kind, r.method].append(r)
    widths = [max(len(c), 5) for c in COLUMNS]
    head = f"{'kind':<20} {'method':<13} {'runs':>5} " + " ".join(f"{c:>{w}}" for c, w in zip(COLUMNS, widths))
    lines = [head, "-" * len(head)]

    def row(kind, method, rs):
        flag = " <-" if any(is_failure(r) for r in rs) else ""
        return (f"{kind:<20} {method:<13} {len(rs):>5} "
                + " ".join(f"{v:>{w}}" for v, w in zip(_counts(rs), widths)) + flag)

    for kind in KINDS:
        for method in methods:
            if by[kind, method]:
                lines.append(row(kind, method, by[kind, method]))
    lines.append("-" * len(head))
    for method in methods:
        lines.append(row("TOTAL", method, [r for r in records if r.method == method]))
    lines.append(row("TOTAL", "all", records))
    return lines


def failure_groups(records):
    """Lines: failures grouped by (kind, method, outcome, message), each with a count and a reproducer."""
    groups = defaultdict(list)
    for r in records:
        if r.outcome in FAILURES:
            groups[r.kind, r.method, r.outcome, r.result.get("where", ""), r.result.get("message", "")].append(r)
        elif r.wrong:
            groups[r.kind, r.method, "ok_but_wrong", "", ""].append(r)
    lines = []
    for (kind, method, outcome, where, message), rs in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        lines.append(f"{len(rs):>4} x {kind} / {method}: {outcome}" + (f": {message}" if message else ""))
        if where:
            lines.append(f"       at {where}")
        lines.append(f"       e.g. [{rs[0].detail}]  {rs[0].reproduce()}")
    return lines


def worst_offenders(records, count=25):
    """Lines: the confidently wrong runs with the largest ok-estimate errors."""
    wrong = sorted((r for r in records if r.wrong), key=lambda r: -r.result["wrong_error"])[:count]
    lines = []
    for r in wrong:
        res = r.result
        lines.append(f"{1e3 * res['wrong_error']:>10.1f} mm off, σ {1e3 * res['wrong_sigma']:.3g} mm at t = "
                     f"{res['wrong_t']:.2f} s ({res['wrong']}/{res['ok']} ok wrong)  {r.kind} / {r.method}: "
                     f"{r.detail}\n{'':>12}{r.reproduce()}")
    return lines


def refusal_messages(records, per_kind=2):
    """Lines: the most common refusal / no-ok messages of each kind (are the refusals meaningful?)."""
    lines = []
    for kind in KINDS:
        messages = Counter(r.result.get("message", "").split(": ", 1)[-1][:110]
                           for r in records if r.kind == kind and r.outcome in ("refused", "no_ok"))
        for message, n in messages.most_common(per_kind):
            lines.append(f"{kind:<20} {n:>4} x {message}")
    return lines
