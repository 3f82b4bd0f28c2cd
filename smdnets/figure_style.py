"""The book's figure style: text a reader can read at the size a figure is shown.

A figure is rendered at ``dpi`` pixels per inch and shown in the page's text column, shrunk to
fit when it is wider: at an 800 px window the column is :data:`COLUMN_PX` px wide, so a
``w``-inch figure is shown at ``min(1, COLUMN_PX / (w * dpi))`` of its size
(:func:`display_scale`), and a ``s``-pt label is read at ``s`` times that. :func:`legible`
raises every text of a figure to at least :data:`MIN_PT` at the shown size (and lays it out
again); :func:`smallest_text_pt` is what the tests assert. :func:`plain_log_ticks` writes a
log axis's ticks as plain numbers (``2``, ``5``, not ``2x10^0``), :func:`short_label` cuts a
row label at a word with an ellipsis (the full name stays in the table beside the figure).
"""

from __future__ import annotations

__all__ = [
    "COLUMN_PX",
    "ABBREVIATIONS",
    "MIN_PT",
    "abbreviate",
    "display_scale",
    "legible",
    "plain_log_ticks",
    "short_label",
    "smallest_text_pt",
    "text_sizes",
]

#: Width (px) of a book page's text column at an 800 px window (sphinx-book-theme hides the
#: sidebars there; Chromium measured about 740 px of article, less its padding).
COLUMN_PX = 700
#: The smallest text a figure may show, in points at its displayed size.
MIN_PT = 9.0


def display_scale(fig, *, column_px: int = COLUMN_PX) -> float:
    """The factor a figure is shrunk by in the text column (1 when it fits)."""
    width_px = fig.get_figwidth() * fig.dpi
    return min(1.0, column_px / width_px) if width_px > 0 else 1.0


def text_sizes(fig, *, column_px: int = COLUMN_PX) -> list[tuple[str, float]]:
    """``(text, displayed size in pt)`` of every visible, non-empty text of ``fig`` (tick
    labels included: the figure is drawn first so that they exist)."""
    from matplotlib.text import Text

    fig.canvas.draw()
    scale = display_scale(fig, column_px=column_px)
    out = []
    for t in fig.findobj(Text):
        if t.get_visible() and t.get_text().strip() and t.get_figure() is not None:
            out.append((t.get_text(), float(t.get_fontsize()) * scale))
    return out


def smallest_text_pt(fig, *, column_px: int = COLUMN_PX) -> float:
    """The smallest displayed text size of ``fig`` in pt (inf for a figure without text)."""
    return min((s for _, s in text_sizes(fig, column_px=column_px)), default=float("inf"))


def legible(
    fig,
    *,
    min_pt: float = MIN_PT,
    column_px: int = COLUMN_PX,
    layout: bool = True,
    fit: bool = True,
):
    """Make ``fig`` readable in the text column: with ``fit`` a figure wider than the column
    is resized to its width first (aspect kept: drawn at the size it is shown), then every
    text below ``min_pt`` (at its displayed size) is raised to ``min_pt`` and the figure is
    laid out again (``tight_layout`` unless it has a layout engine). Returns ``fig``.
    """
    from matplotlib.text import Text

    scale = display_scale(fig, column_px=column_px)
    if fit and scale < 1:
        width, height = fig.get_size_inches()
        fig.set_size_inches(width * scale, height * scale)
    fig.canvas.draw()
    floor = min_pt / display_scale(fig, column_px=column_px)
    for t in fig.findobj(Text):
        if t.get_text().strip() and t.get_fontsize() < floor:
            t.set_fontsize(floor)
    for ax in fig.axes:  # tick labels are made anew on every draw: set their size at the axis
        for axis in (ax.xaxis, ax.yaxis):
            for which in ("major", "minor"):
                ticks = axis.get_major_ticks() if which == "major" else axis.get_minor_ticks()
                size = ticks[0].label1.get_fontsize() if ticks else floor
                if size < floor:
                    axis.set_tick_params(which=which, labelsize=floor)
    if layout and fig.get_layout_engine() is None:
        try:
            fig.tight_layout()
        except (ValueError, RuntimeError):  # a layout matplotlib cannot solve: keep it
            pass
    return fig


def plain_log_ticks(ax, axis: str = "y") -> None:
    """Plain-number tick labels on a log axis (``0.5, 1, 2, 5``), major and minor."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    target = ax.yaxis if axis == "y" else ax.xaxis
    target.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    target.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    target.set_minor_formatter(NullFormatter())


#: Words of the checks' labels and their short forms (the full label is in the table beside).
ABBREVIATIONS = (
    ("dim1 disparity (L1)", "L1"),
    ("dim2 unimodal", "unimodal"),
    ("_avg", ""),
    ("out-of-domain/", "ood/"),
    ("in-domain/", ""),
    ("binocular", "bino"),
    ("monocular", "mono"),
    ("flying pixels", "flying px"),
    ("elsewhere vs boundary band", "off vs on edges"),
    ("3840x2160", "4K"),
    ("960x540", "540p"),
)


def abbreviate(text: str) -> str:
    """A check or row label in the short words of :data:`ABBREVIATIONS`."""
    for long, short in ABBREVIATIONS:
        text = text.replace(long, short)
    return " ".join(text.split())


def short_label(text: str, limit: int) -> str:
    """``text`` cut at a word to at most ``limit`` characters, with an ellipsis when cut."""
    text = str(text)
    if len(text) <= limit:
        return text
    cut = text[: limit - 1].rsplit(" ", 1)[0] if " " in text[: limit - 1] else text[: limit - 1]
    return cut.rstrip(" ,;:") + "…"
