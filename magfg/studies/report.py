"""What every study writes into its output directory: summary.json, PNG figures, report.md.

Figures use matplotlib's object-oriented API (``matplotlib.figure.Figure``, Agg canvas),
so nothing here touches pyplot's global state or needs a display.
"""

import json
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

PAPER = "da Veiga et al., RA-L"
TABLE_HEAD = "| Claim | Paper | magfg | Agrees? |"
PAPER_STYLE = {"color": "black", "linestyle": ":", "linewidth": 1.2}  # marks the paper's value on figures


def _plain(value):
    """JSON-ready copy: numpy values as Python ones, tuples as lists, NaN and ±inf as null."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def figure(rows=1, columns=1, width=6.4, height=4.2, **kwargs):
    """A new Agg figure and its axes (squeezed like pyplot's subplots)."""
    fig = Figure(figsize=(width, height), layout="constrained")
    return fig, fig.subplots(rows, columns, **kwargs)


class StudyOutput:
    """One study's output directory. With ``figures=False`` (a sweep's points: the sweep draws one
    figure of the grid) figures are not rendered, and the report says so."""

    def __init__(self, out_dir, figures=True):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.draws_figures = figures
        self.figures = []

    def save_figure(self, fig, name):
        """Render ``fig`` to NAME.png (130 dpi); None, not rendered, without figures."""
        if not self.draws_figures:
            return None
        path = self.dir / f"{name}.png"
        fig.savefig(path, dpi=130)
        self.figures.append(path.name)
        return path

    def write_summary(self, summary):
        path = self.dir / "summary.json"
        path.write_text(json.dumps(_plain(summary), indent=2, allow_nan=False) + "\n")
        return path

    def write_report(self, title, comparison, sections):
        """report.md: a 'claim | paper | ours | agrees?' table, then free Markdown sections."""
        lines = [f"# {title}", "", f"Paper: {PAPER}. All units SI unless stated.", ""]
        lines += [TABLE_HEAD, "|---|---|---|---|"]
        lines += [f"| {claim} | {paper} | {ours} | {verdict} |" for claim, paper, ours, verdict in comparison]
        for heading, text in sections:
            lines += ["", f"## {heading}", "", text.strip()]
        lines += ["", "## Figures", ""] + ([f"![{name}]({name})" for name in self.figures] if self.draws_figures else
                                           ["Not drawn: a point of a sweep (its figure is the sweep's sweep.png)."])
        path = self.dir / "report.md"
        path.write_text("\n".join(lines) + "\n")
        return path


def yes_no(ok):
    return "yes" if ok else "**no**"


def percent(fraction):
    return f"{100.0 * fraction:.1f} %"


def comparison_table(report_path):
    """The 'claim | paper | magfg' table of a report.md written by ``StudyOutput``."""
    lines = Path(report_path).read_text().splitlines()
    start = lines.index(TABLE_HEAD)
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append(line)
    return "\n".join(rows)
