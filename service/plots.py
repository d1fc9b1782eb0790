"""Paper-ready pictures of a sweep for `higoc plot`: learning curves (mean and a band over
seeds) and a table's metric as bars with error bars, written as PNG, SVG or PDF.

Drawn with matplotlib (Agg, no display) from the API's JSON (GET /sweeps/{id}/curves and
/table), so a picture shows the numbers the service reports. Only the CLI imports this
module: the API process never loads matplotlib.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

FORMATS = ("png", "svg", "pdf")
STYLE: dict[str, Any] = {
    "figure.figsize": (6.4, 4.0),
    "figure.dpi": 100,
    "savefig.dpi": 200,
    "font.size": 10,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "legend.frameon": False,
    "svg.fonttype": "none",  # text stays text in an SVG: editable, searchable
    "pdf.fonttype": 42,
    "ps.fonttype": 42,  # TrueType in PDFs, as journals ask
}


def _format(out: Path) -> str:
    fmt = out.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"{out}: the file must end in .png, .svg or .pdf")
    return fmt


def _label(value: Any) -> str:
    return "-" if value is None else str(value)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def curves_figure(curves: Mapping[str, Any], title: str | None = None) -> Any:
    """The figure `plot_curves` writes (a matplotlib Figure; call inside plt.rc_context(STYLE)):
    one line per group (the mean over seeds at each gradient step) and a shaded band of
    mean ± one sample std where two or more seeds logged the step. The legend's n is the
    group's distinct seeds; it sits right of the axes, clear of the x-axis title."""
    plt = _pyplot()
    if not curves.get("groups"):
        raise ValueError("the sweep has no learning curves to draw")
    fig, ax = plt.subplots(layout="constrained")
    for g in curves["groups"]:
        steps, mean = g["steps"], g["mean"]
        (line,) = ax.plot(
            steps, mean, marker="o" if len(steps) < 12 else None, ms=3, label=f"{g['label']} (n={g['seeds']})"
        )
        band = [(s, m - d, m + d) for s, m, d in zip(steps, mean, g["std"], strict=True) if d is not None]
        if band:
            xs, lo, hi = zip(*band, strict=True)
            ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    # eval/* is measured once after training: its points sit at the policy's last gradient step
    ax.set_xlabel("gradient steps" + (" (eval/*: at the policy's last step)" if curves.get("note") else ""))
    ax.set_ylabel(str(curves["metric"]))
    # outside the axes, on the right: constrained layout makes room for it, so it covers
    # neither the lines nor the x-axis title
    ax.legend(
        title=", ".join(curves["group_by"]) + " (n seeds)", fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0)
    )
    where = f" ({', '.join(curves['where'])})" if curves.get("where") else ""
    ax.set_title(title or f"{curves['metric']}: mean ± std over seeds{where}", fontsize=10)
    return fig


def plot_curves(curves: Mapping[str, Any], out: Path, title: str | None = None) -> Path:
    """`curves_figure` written to ``out`` (PNG, SVG or PDF)."""
    fmt = _format(out)
    plt = _pyplot()
    with plt.rc_context(cast(Any, STYLE)):  # matplotlib types the keys as a Literal of every rc name
        fig = curves_figure(curves, title)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, format=fmt)
        plt.close(fig)
    return out


def plot_bars(table: Mapping[str, Any], out: Path, title: str | None = None) -> Path:
    """Grouped bars: one group per table row, one bar per column, height the mean over seeds,
    error bars the sample std (or the bootstrap interval when the table has interval=ci).
    Missing cells draw no bar; they are named in the x tick label."""
    fmt = _format(out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows, cols = table["row_values"], table["col_values"]
    intervals = table.get("intervals")
    width = 0.8 / max(len(cols), 1)
    with plt.rc_context(cast(Any, STYLE)):  # matplotlib types the keys as a Literal of every rc name
        fig, ax = plt.subplots(layout="constrained")
        x = np.arange(len(rows))
        for j, col in enumerate(cols):
            xs, heights, err_lo, err_hi = [], [], [], []
            for i in range(len(rows)):
                cell = table["cells"][i][j]
                if cell is None:
                    continue
                xs.append(x[i] - 0.4 + width * (j + 0.5))
                heights.append(cell["mean"])
                if intervals is not None:
                    iv = intervals[i][j]
                    err_lo.append(0.0 if iv is None else cell["mean"] - iv[0])
                    err_hi.append(0.0 if iv is None else iv[1] - cell["mean"])
                else:
                    err_lo.append(cell["std"] or 0.0)
                    err_hi.append(cell["std"] or 0.0)
            ax.bar(xs, heights, width * 0.95, yerr=[err_lo, err_hi], capsize=3, label=", ".join(_label(v) for v in col))
        ax.set_xticks(x, [", ".join(_label(v) for v in r) for r in rows])
        ax.set_xlabel(", ".join(table["rows"]))
        ax.set_ylabel(str(table["metric"]))
        ax.legend(title=", ".join(table["cols"]), fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        ax.grid(axis="x", visible=False)
        what = "and its 95 % bootstrap interval" if intervals is not None else "± std"
        ax.set_title(title or f"{table['metric']}: mean {what} over seeds", fontsize=10)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, format=fmt)
        plt.close(fig)
    return out
