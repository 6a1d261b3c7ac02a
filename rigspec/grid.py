"""The action grid: the gantry positions an excavation may be made at.

``cols`` x ``rows`` locations around ``centre_mm``, ``pitch_mm`` apart (across,
downhill), index = row * cols + col, columns along +x (across), rows along +y
(downhill). The defaults put the 15 locations where the release's action images put
them when the camera is posed as the default simulated one (a D435 at 620 mm, fx 385
px): the release crops 300 x 260 px of the 640x480 frame and squeezes it to a square,
so its square 8 px pattern of 128 is 3.04 cm across by 2.68 cm downhill on the slope,
centred at (29.7, 35.4) cm.
"""

from __future__ import annotations

GRID_CENTRE_MM = (297.0, 354.0)  # gantry (x, y) of the grid's centre
GRID_PITCH_MM = (30.4, 26.8)  # (across, downhill)
GRID_COLS = 5
GRID_ROWS = 3


def grid_locations_mm(
    centre_mm: tuple[float, float] = GRID_CENTRE_MM,
    pitch_mm: tuple[float, float] = GRID_PITCH_MM,
    cols: int = GRID_COLS,
    rows: int = GRID_ROWS,
) -> list[tuple[float, float]]:
    """Gantry (x, y) mm of each location, index = row * cols + col."""
    cx, cy = centre_mm
    px, py = pitch_mm
    return [
        (cx + (c - (cols - 1) / 2.0) * px, cy + (r - (rows - 1) / 2.0) * py)
        for r in range(rows)
        for c in range(cols)
    ]
