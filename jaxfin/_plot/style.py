"""The house style of every jaxfin figure (a matplotlib rc dict, applied with `rc_context`)."""

STYLE = {
    "figure.dpi": 110,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "font.size": 9,
    "axes.titlesize": 10,
    "legend.fontsize": 8,
    "legend.frameon": False,
}


def legend_below(ax, ncol: int = 1) -> None:
    """The legend of `ax` under its x label, outside the data (the README's rule: a legend
    never hides a curve); constrained layout makes room for it."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.2), borderaxespad=0.0, ncol=ncol)
