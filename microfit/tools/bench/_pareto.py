"""The Pareto front of (wall time, parameter error), per problem, and its plot."""

from __future__ import annotations

__all__ = ["TIE", "problem_key", "pareto_by_problem", "pareto_front", "pareto_plot"]

#: Relative differences of wall time and of error below this are ties on the Pareto front:
#: rows doing identical work (the default and ``starts=1`` when the grid has one basin)
#: differed by 7 % to 42 % between three runs of the median-of-3 timing on the idle machine
#: (this 20 % is a chosen tolerance, not a measured bound), and errors
#: of solvers stopping at the same optimum differ in the fourth digit.
TIE = 0.2



def problem_key(row):
    """Rows with the same key fit the same tables (model and sample count): only they are
    compared on the Pareto front."""
    return (row.get("model"), row.get("n"))


def pareto_by_problem(rows):
    """Indices of the rows on the Pareto front of their problem (:func:`problem_key`), with
    differences below :data:`TIE` counted as ties."""
    keys = {}
    for i, r in enumerate(rows):
        keys.setdefault(problem_key(r), []).append(i)
    front = set()
    for idx in keys.values():
        front |= {idx[k] for k in pareto_front([rows[i] for i in idx], tie=TIE)}
    return front


def pareto_front(rows, tie=0.0):
    """Indices of the rows not dominated in (wall time, relative error).

    Row ``b`` dominates row ``a`` when it is no worse in both and better by more than the
    relative ``tie`` in at least one (``tie=0``: the strict definition).
    """
    ok = [i for i, r in enumerate(rows) if not r.get("error")]
    front = []
    for i in ok:
        a = rows[i]
        dominated = any(
            rows[j]["wall_s"] <= a["wall_s"] * (1 + tie)
            and rows[j]["rel_err"] <= a["rel_err"] * (1 + tie)
            and (rows[j]["wall_s"] < a["wall_s"] * (1 - tie)
                 or rows[j]["rel_err"] < a["rel_err"] * (1 - tie))
            for j in ok if j != i)
        if not dominated:
            front.append(i)
    return front


def pareto_plot(rows, path, groups=None):
    """Wall time against parameter error, log-log, one point per row; the front joined.

    ``path`` is a file name or a binary file object; the figure is written as PNG. Each
    point carries a number; the key beside its panel names the configuration (labels
    written at the points overlapped wherever configurations cost the same).
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, LinearLocator, NullFormatter

    groups = groups or [("all rows", list(range(len(rows))))]
    fig, axes = plt.subplots(1, len(groups), figsize=(9.5 * len(groups), 6), squeeze=False)
    for ax, (title, idx) in zip(axes[0], groups):
        sub = [rows[i] for i in idx if not rows[i].get("error")]
        front = pareto_front(sub)
        pts = [(r["wall_s"], max(r["rel_err"], 1e-12)) for r in sub]
        for k, r in enumerate(sub):
            marker = "*" if r.get("baseline") else ("D" if r["label"] == "default" else "o")
            ax.scatter(*pts[k], marker=marker, color="C3" if k in front else "C0",
                       s=110 if marker != "o" else 40, zorder=3)
            ax.annotate(str(k + 1), pts[k], fontsize=7, xytext=(4, 2 + 7 * (k % 2)),
                        textcoords="offset points", annotation_clip=False)
        key = []
        for k, r in enumerate(sub):
            label = f"{r['label']}, n={r['n']}" if r.get("baseline") else r["label"]
            key.append(f"{k + 1:>2}  {label}{'  *' if k in front else ''}")
        key = "\n".join(key)
        ax.text(1.02, 1.0, key + "\n\n* on the Pareto front", transform=ax.transAxes,
                va="top", ha="left", fontsize=7, family="monospace")
        line = sorted(pts[k] for k in front)
        if line:
            ax.plot(*zip(*line), color="C3", lw=1, ls="--", zorder=2)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.margins(x=0.1, y=0.1)
        ys = [y for _, y in pts]
        if ys and max(ys) < 3 * min(ys):  # less than half a decade: plain numbers
            ax.yaxis.set_major_locator(LinearLocator(5))
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.4g}"))
            ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("median wall time per fit (s, compile excluded)")
        ax.set_ylabel("median max relative parameter error")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        legend = [Line2D([], [], ls="", marker="D", color="C0", label="default configuration"),
                  Line2D([], [], ls="", marker="o", color="C0", label="one factor changed"),
                  Line2D([], [], ls="", marker="*", color="C0", ms=10, label="baseline"),
                  Line2D([], [], ls="--", marker="o", color="C3",
                         label="on the Pareto front (same model and N)")]
        ax.legend(handles=legend, fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)
