"""The fixed-margin layout of the paper's gallery (:func:`vacjax.studies.figures.place_grid`):
every y tick label and axis label inside the figure and clear of the neighbouring column, as
a drawn figure measures them."""

import numpy as np
import pytest

from vacjax.studies import figures


def _grid(left_values, right_values, twin_values, twin_column):
    """Two columns of three panels, y ranges per column, a twin y axis in one column."""
    plt = figures.pyplot()
    fig, axes = plt.subplots(3, 2, figsize=(7.0, 4.8), sharex="col", squeeze=False)
    t = np.linspace(0.0, 0.6, 50)
    for c, values in enumerate((left_values, right_values)):
        for r in range(3):
            axes[r, c].plot(t, np.linspace(*values, t.size))
            axes[r, c].set_ylabel(r"$\dot x_x$ [mm/s]")
        axes[-1, c].set_xlabel("time [s]")
    twin = axes[1, twin_column].twinx()
    twin.plot(t, np.linspace(*twin_values, t.size))
    twin.set_ylabel("$K_d$ [N/m]")
    return fig, axes, [(twin_column, twin)]


@pytest.mark.parametrize("left_values, right_values, twin_values, twin_column", [
    ((0.1755, 0.1850), (-1000.0, 1000.0), (45.0, 150.0), 1),  # 6-character ticks, then 5
    ((-5.0, 0.0), (0.19, 0.22), (1e-4, 3e-4), 1),  # narrow ticks; a twin with an offset
    ((0.1755, 0.1850), (0.1755, 0.1850), (45.0, 150.0), 0),  # a twin between the columns
])
def test_labels_stay_inside_the_figure_and_clear_of_the_next_column(
        left_values, right_values, twin_values, twin_column):
    with figures.style():
        fig, axes, twins = _grid(left_values, right_values, twin_values, twin_column)
        figures.place_grid(fig, axes, twins, bottom=0.42, top=0.3, hspace=0.14)
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        width = fig.bbox.width

        def extents(axis):
            texts = [t for t in axis.get_ticklabels() if t.get_visible() and t.get_text()]
            return [t.get_window_extent(r) for t in texts] + [axis.label.get_window_extent(r)]

        for row in axes:
            assert min(b.x0 for b in extents(row[0].yaxis)) >= 0.0
            # the right column's labels start right of the left column's axes
            assert min(b.x0 for b in extents(row[1].yaxis)) > row[0].get_window_extent(r).x1
        twin = twins[0][1]
        twin_end = max(b.x1 for b in extents(twin.yaxis))
        if twin_column == 1:
            assert twin_end <= width
        else:  # the twin's labels end before the right column's labels begin
            assert twin_end < min(b.x0 for row in axes for b in extents(row[1].yaxis))
        # the estimate covers what the draw measures, with at most 0.35 in to spare
        used = axes[0, 0].get_window_extent(r).x0 - min(
            b.x0 for row in axes for b in extents(row[0].yaxis))
        room = figures.label_room(axes[0, 0].yaxis) * fig.dpi
        assert used <= room <= used + 0.35 * fig.dpi
        figures.pyplot().close(fig)
