"""Figures for print: one style (fonts ≥ 8 pt at the figure's own size), titles wrapped to the
figure's width instead of clipped, and one writer for PNG (300 dpi), PDF or SVG.

Figures are drawn at the size they are meant to be printed (a single column ≈ 3.4 in, a page
≈ 7 in), so point sizes here are point sizes on paper.
"""

from __future__ import annotations

import contextlib
import pathlib
import textwrap
from typing import Iterator

FORMATS = ("png", "pdf", "svg")
DPI = 300  # PNG resolution of committed figures
MIN_FONT = 8.0  # pt

RC = {
    "font.size": MIN_FONT,
    "axes.titlesize": 9.0,
    "axes.labelsize": MIN_FONT,
    "xtick.labelsize": MIN_FONT,
    "ytick.labelsize": MIN_FONT,
    "legend.fontsize": MIN_FONT,
    "figure.titlesize": 10.0,
    "lines.linewidth": 1.0,
    "savefig.dpi": DPI,
    "svg.fonttype": "none",  # text stays text in SVG
    "pdf.fonttype": 42,  # TrueType in PDF (editable, journal-friendly)
}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextlib.contextmanager
def style() -> Iterator[None]:
    """The print style for the figures drawn inside the block."""
    import matplotlib

    with matplotlib.rc_context(RC):
        yield


AVERAGE_GLYPH_EM = 0.55  # an average glyph's width in em, for sizing text before it is drawn
# DejaVu Sans advance widths in em: digits and the minus sign, the decimal point, others
_DEJAVU_EM = {**dict.fromkeys("0123456789\u2212-+", 0.636), ".": 0.318, " ": 0.318}


def em_width(line: str, glyphs: dict[str, float] | None = None,
             other: float = AVERAGE_GLYPH_EM) -> float:
    """Estimated width of one line of text in em: each glyph's width from ``glyphs``, ``other``
    for the rest (without ``glyphs``, every glyph is ``other`` wide)."""
    return sum(glyphs.get(ch, other) for ch in line) if glyphs else len(line) * other


def text_width(text: str, fontsize: float = 10.0) -> float:
    """Estimated width in inches of ``text``'s longest line at ``fontsize`` points."""
    return max((em_width(line) for line in text.split("\n")), default=0) * fontsize / 72


def wrap(text: str, width_in: float, fontsize: float = 10.0) -> str:
    """``text`` broken into lines that fit ``width_in`` inches at ``fontsize`` points (an
    average glyph is :data:`AVERAGE_GLYPH_EM` wide), keeping existing line breaks."""
    chars = max(int(width_in * 72 / (AVERAGE_GLYPH_EM * fontsize)), 20)
    return "\n".join(textwrap.fill(line, chars) for line in text.split("\n"))


def suptitle(fig, text: str, fontsize: float = 10.0, top: float | None = None) -> int:
    """A figure title wrapped to the figure's width (its top ``top`` inches below the
    figure's, default Matplotlib's place); returns its number of lines."""
    text = wrap(text, fig.get_figwidth() * 0.95, fontsize)
    at = {} if top is None else {"y": 1 - top / fig.get_figheight()}
    fig.suptitle(text, fontsize=fontsize, **at)
    return text.count("\n") + 1


def label_room(axis) -> float:
    """Inches from the axes' edge to the far side of ``axis``'s (a y axis) tick labels and
    label, from the labels its locator and formatter give now: what a layout engine would
    measure by drawing, estimated without a draw."""
    import matplotlib as mpl

    lo, hi = sorted(axis.get_view_interval())
    slack = 1e-9 * (hi - lo)  # the locator's ticks at the limits, to rounding
    locs = [v for v in axis.get_majorticklocs() if lo - slack <= v <= hi + slack]
    texts = axis.get_major_formatter().format_ticks(locs) if locs else []
    size = mpl.font_manager.FontProperties(
        size=mpl.rcParams["ytick.labelsize"]).get_size_in_points()
    width = max((em_width(t, _DEJAVU_EM, 0.7) for t in texts), default=0.0) * size
    tick = mpl.rcParams["ytick.major.size"] + mpl.rcParams["ytick.major.pad"]
    label = axis.label.get_fontsize() * 1.2 + axis.labelpad if axis.label.get_text() else 0.0
    return (tick + width + label) / 72 + 0.06  # slack for what the glyph-width estimate misses


def place_grid(fig, axes, twins=(), *, bottom: float, top: float, hspace: float,
               edge: float = 0.1) -> None:
    """Lay out ``fig``'s grid of ``axes`` (rows × columns) with margins and gaps in inches:
    ``bottom``, ``top`` and ``hspace`` given, the left margin and the gaps between columns
    sized from each column's y tick labels and labels (:func:`label_room`, and its ``twins``'
    on the right: (column, twin axes) pairs), ``edge`` inches to spare at the figure's sides.
    A layout engine (constrained, tight) measures every text of the figure in an extra draw:
    half as much again as the time to draw a gallery of many panels."""
    nrow, ncol = axes.shape
    need_left = [max(label_room(axes[r, c].yaxis) for r in range(nrow)) for c in range(ncol)]
    need_right = [0.0] * ncol
    for c, twin in twins:
        need_right[c] = max(need_right[c], label_room(twin.yaxis))
    left = edge + need_left[0]
    right = edge + need_right[-1]
    wspace = max((need_right[c - 1] + need_left[c] + edge for c in range(1, ncol)), default=0.0)
    w, h = fig.get_size_inches()
    ax_w = (w - left - right - (ncol - 1) * wspace) / ncol
    ax_h = (h - bottom - top - (nrow - 1) * hspace) / nrow
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=wspace / ax_w, hspace=hspace / ax_h)


def output_path(path: str | pathlib.Path, fmt: str | None) -> pathlib.Path:
    """``path`` with the suffix of ``fmt`` (or its own suffix when ``fmt`` is None and it has
    one of FORMATS; else .png)."""
    path = pathlib.Path(path)
    if fmt is None:
        suffix = path.suffix.lstrip(".").lower()
        fmt = suffix if suffix in FORMATS else "png"
    if fmt not in FORMATS:
        from vacjax.setup.schema import ConfigError

        raise ConfigError(f"--format {fmt!r}: expected one of {list(FORMATS)}")
    return path.with_suffix(f".{fmt}")


def save(fig, path: str | pathlib.Path, fmt: str | None = None, dpi: int = DPI) -> pathlib.Path:
    """Write ``fig`` (PNG at ``dpi``, 300 by default, or vector PDF/SVG) and close it; returns
    the path."""
    from vacjax import outputs

    plt = pyplot()
    path = output_path(path, fmt)
    path.parent.mkdir(parents=True, exist_ok=True)
    # drawn under a temporary name and renamed: a kill never leaves a truncated figure
    tmp = outputs.tmp_file(path)
    try:
        if path.suffix == ".png":
            _save_png(fig, tmp, dpi)
        else:  # no creation date and fixed SVG ids: the same figure gives the same bytes
            import matplotlib

            kind = path.suffix[1:]
            with matplotlib.rc_context({"svg.hashsalt": "vacjax"}):
                fig.savefig(tmp, format=kind, metadata={"svg": {"Date": None},
                                                        "pdf": {"CreationDate": None}}[kind])
        outputs.replace_file(tmp, path, fsync=False)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        plt.close(fig)
    return path


def _save_png(fig, path: pathlib.Path, dpi: int = DPI) -> None:
    """PNG with a 256-colour palette: line plots and heatmaps use few colours, and the palette
    keeps committed 300 dpi figures at the size of the former 80–110 dpi ones."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    # the intermediate PNG only carries the pixels: stored, not deflated
    fig.savefig(buf, dpi=dpi, format="png", pil_kwargs={"compress_level": 0})
    buf.seek(0)
    with Image.open(buf) as im:
        rgb = im.convert("RGB")
    pal = rgb.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    pal.save(path, format="png", optimize=True, dpi=(dpi, dpi))


def add_format_argument(parser, default: str = "png") -> None:
    parser.add_argument("--format", choices=FORMATS, default=default,
                        help="figure file format (PNG at 300 dpi, or vector PDF/SVG)")


class Drawing:
    """Figures drawn in worker processes while the caller goes on: ``Drawing(jobs)`` starts
    ``fn(*args)`` for each ``(fn, args)`` of ``jobs`` (module-level functions with picklable
    arguments), :meth:`submit` adds more, and :meth:`wait` returns their results in order.
    Drawing is single-threaded
    Python, so a gallery of tens of figures takes as many cores as there are to give; workers
    are started fresh (``spawn``: the parent runs XLA's threads, which a fork would copy in
    whatever state they were). With one core, or where processes cannot be started, the jobs
    run in the caller at :meth:`wait`."""

    def __init__(self, jobs, workers: int | None = None):
        from vacjax.xla_flags import host_cores

        self._jobs = list(jobs)
        n = min(workers or host_cores(), len(self._jobs), 4)
        self._pool, self._futures = None, None
        if n > 1:
            import concurrent.futures
            import multiprocessing

            from vacjax.compile_progress import collect_less

            try:
                self._pool = concurrent.futures.ProcessPoolExecutor(
                    n, mp_context=multiprocessing.get_context("spawn"), initializer=collect_less)
                self._futures = [self._pool.submit(fn, *args) for fn, args in self._jobs]
            except (OSError, RuntimeError, NotImplementedError):
                self._pool, self._futures = None, None

    def submit(self, jobs) -> None:
        """Start ``jobs`` too (after the ones before them)."""
        jobs = list(jobs)
        self._jobs += jobs
        if self._futures is not None:
            try:
                self._futures += [self._pool.submit(fn, *args) for fn, args in jobs]
            except RuntimeError:  # a broken pool: these are drawn at wait()
                self._futures += [None] * len(jobs)

    def wait(self) -> list:
        """Every job's result, in order; re-raises the first job's error. Jobs whose worker
        could not run (a broken pool) are drawn here instead."""
        if self._futures is None:
            return [fn(*args) for fn, args in self._jobs]
        from concurrent.futures.process import BrokenProcessPool

        out = []
        try:
            for (fn, args), future in zip(self._jobs, self._futures):
                try:
                    out.append(fn(*args) if future is None else future.result())
                except BrokenProcessPool:
                    out.append(fn(*args))
            return out
        finally:
            self._pool.shutdown()
