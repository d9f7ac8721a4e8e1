"""Figures: certified (and broken) attack levels against the limit (Figures 3a, 3b, 5)."""

from __future__ import annotations

from pathlib import Path

from nncert_cli.errors import ArgumentError

# Certifiers take their colour from the registry; the attacks that break a limit have these.
BREAKING_COLORS = {
    "attack": "black",
    "attack-sign": "dimgray",
    "montecarlo": "tab:brown",
}


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend, or an error naming the missing extra."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ArgumentError("plot", "a figure needs matplotlib: pip install 'nncert[plot]'") from None
    return plt


def save_figure(fig, path: Path) -> None:
    """Write and close `fig`; an unwritable path is the user's error, not ours."""
    import matplotlib.pyplot as plt

    try:
        fig.tight_layout()
        fig.savefig(path, dpi=130)
    except (OSError, ValueError) as exc:
        raise ArgumentError("plot", f"cannot write {path} ({getattr(exc, 'strerror', None) or exc})") from None
    finally:
        plt.close(fig)


def level_plot(
    curves: dict[str, tuple[list[float], list[float]]],
    path: Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    unsafe: set[str] | frozenset[str] = frozenset(),
) -> None:
    """One curve per name: (limits, levels). Certified curves shade the safe region under them,
    curves named in `unsafe` (attacks) shade the known-unsafe region above them."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    top = max((max(v) for _, v in curves.values() if v), default=1.0) * 1.15 or 1.0
    for name, (xs, ys) in curves.items():
        color = _colour(name.split(":")[0])
        style = "--" if name in unsafe else "-"
        (line,) = ax.plot(xs, ys, style, marker="o", ms=3, label=name, color=color)
        if name in unsafe:
            ax.fill_between(xs, ys, top, color=line.get_color(), alpha=0.08)
        else:
            ax.fill_between(xs, 0, ys, color=line.get_color(), alpha=0.12)
    ax.set_ylim(0, top)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, path)


def _colour(name: str) -> str | None:
    from nncert_cli.certificates.methods import METHODS

    return METHODS[name].colour if name in METHODS else BREAKING_COLORS.get(name)
