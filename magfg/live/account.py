"""Where every reading of a live run went: read = used + Σ dropped, per stream.

Each stage that handles a stream keeps its own ``StreamAccount``: the reader process
(read attempts; failed reads and queue overflows dropped), the pairer (readings received;
unpaired ones dropped), the estimator stage (paired readings; the estimator's verdicts).
What a stage neither used nor dropped it passed on (``passed``). ``chain`` joins the
stages of a stream without forcing anything: the total balances only if each stage
received exactly what the previous one passed on and the last stage settled everything.
"""

from collections import Counter
from dataclasses import dataclass, field


@dataclass
class StreamAccount:
    """One stage's counts: readings taken in (``read``), ``used``, ``dropped`` by reason."""

    read: int = 0
    used: int = 0
    dropped: Counter = field(default_factory=Counter)

    def drop(self, reason, n=1):
        if n:
            self.dropped[reason] += n

    @property
    def dropped_total(self):
        return sum(self.dropped.values())

    @property
    def passed(self):
        """Readings taken in but neither used nor dropped here: handed on to the next stage."""
        return self.read - self.used - self.dropped_total

    @property
    def balanced(self):
        return self.passed == 0

    def summary(self):
        reasons = ", ".join(f"{n} {reason}" for reason, n in sorted(self.dropped.items(), key=lambda kv: (-kv[1], kv[0])))
        text = f"{self.read} read = {self.used} used + {self.dropped_total} dropped"
        if not self.balanced:
            text += f" + {self.passed} UNACCOUNTED"
        return text + (f": {reasons}" if reasons else "")


@dataclass
class ChainedAccount(StreamAccount):
    """A stream's total over its stages, and the hand-overs that did not match."""

    mismatches: list = field(default_factory=list)  # phrases naming stage pairs that disagree


def chain(stages):
    """Total of a stream's stage accounts, in order; see the module docstring."""
    named = list(stages.items())
    total = ChainedAccount(read=named[0][1].read, used=named[-1][1].used)
    for (name, stage), (next_name, next_stage) in zip(named, named[1:]):
        if stage.used:
            total.mismatches.append(f"{name} counted {stage.used} as used but is not the last stage")
        if stage.passed != next_stage.read:
            total.mismatches.append(f"{name} passed on {stage.passed}, {next_name} received {next_stage.read}")
    for _, stage in named:
        total.dropped.update(stage.dropped)
    return total
