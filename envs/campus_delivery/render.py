"""Pictures of the campus: a text frame (``ansi``), an RGB image (``rgb_array``) and episode files.

Text frame, two characters per cell: ``. `` free, ``##`` blocked, an office letter, ``D|`` a closed
door, ``D/`` an open door, ``C`` plus the traffic's initial (``Ce`` empty, ``Cl`` light, ``Cb`` busy)
for a crosswalk, ``R3`` robot 3 (ids past 9 continue with letters), ``*2`` two robots in one cell. A
status line per robot follows the grid.

RGB image: ``cell_px`` pixels per cell; offices blue, walls dark, doors brown (a full bar when closed,
an outline when open), crosswalks striped and tinted by traffic (green empty, yellow light, red busy);
each robot a square in its own colour with its number, its goal outlined in the same colour.

:func:`save_episode` writes a list of RGB frames as a PNG strip (frames tiled in rows) or an animated
GIF; it uses Pillow, which comes with matplotlib.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from envs.campus_delivery.layout import CROSSWALK, DOOR, PLAIN, WALL, Layout
from envs.campus_delivery.world import WorldSnapshot
from multicas.errors import ConfigError
from multicas.types import HEADINGS

#: Robot colours (the "tab10" palette), cycled for more than ten robots.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
_FREE = (236, 236, 236)
_WALL = (64, 64, 64)
_OFFICE = (172, 202, 240)
_GRID = (205, 205, 205)
_DOOR = (140, 90, 40)
_TRAFFIC_TINT = ((196, 232, 196), (248, 222, 128), (236, 128, 116))
_ROBOT_IDS = "0123456789abcdefghijklmnopqrstuvwxyz"

# A 3x5 bitmap font for robot numbers.
_DIGITS: dict[str, tuple[str, ...]] = {
    "0": ("111", "101", "101", "101", "111"),
    "1": ("010", "110", "010", "010", "111"),
    "2": ("111", "001", "111", "100", "111"),
    "3": ("111", "001", "111", "001", "111"),
    "4": ("101", "101", "111", "001", "001"),
    "5": ("111", "100", "111", "001", "111"),
    "6": ("111", "100", "111", "101", "111"),
    "7": ("111", "001", "001", "001", "001"),
    "8": ("111", "101", "111", "101", "111"),
    "9": ("111", "101", "111", "001", "111"),
}
_GLYPHS = {d: np.array([[ch == "1" for ch in row] for row in rows]) for d, rows in _DIGITS.items()}


def robot_colour(robot: int) -> tuple[int, int, int]:
    """The colour of ``robot`` in RGB images."""
    return PALETTE[robot % len(PALETTE)]


class Renderer:
    """Draws one campus; the static background is computed once.

    Args:
        layout: the campus tables.
        cell_px: pixels per cell side in RGB images (>= 6).
    """

    def __init__(self, layout: Layout, cell_px: int = 16) -> None:
        if cell_px < 6:
            raise ConfigError(f"cell_px must be >= 6, got {cell_px}")
        self.layout = layout
        self.cell_px = cell_px
        self._background = self._draw_background()
        traffic = layout.traffic_values
        initials = [v[0] for v in traffic]
        self._traffic_marks = initials if len(set(initials)) == len(initials) else [str(i) for i in range(len(traffic))]

    # -- text --------------------------------------------------------------------------------------

    def ansi(self, snapshot: WorldSnapshot, names: Sequence[str] = (), done: Sequence[bool] = ()) -> str:
        """The text frame of ``snapshot``; ``names``/``done`` label the status lines."""
        layout = self.layout
        campus = layout.campus
        occupants: dict[tuple[int, int], list[int]] = {}
        for i, (row, col, _, _) in enumerate(snapshot.robots):
            occupants.setdefault((row, col), []).append(i)
        lines: list[str] = []
        for r in range(campus.height):
            parts: list[str] = []
            for c in range(campus.width):
                here = occupants.get((r, c))
                if here:
                    parts.append(f"R{_ROBOT_IDS[here[0] % 36]}" if len(here) == 1 else f"*{min(len(here), 9)}")
                    continue
                kind = layout.kind[layout.cell(r, c)]
                if kind == WALL:
                    parts.append("##")
                elif kind == DOOR:
                    parts.append("D/" if snapshot.doors[(r, c)] == "open" else "D|")
                elif kind == CROSSWALK:
                    value = layout.traffic_values.index(snapshot.traffic[(r, c)])
                    parts.append("C" + self._traffic_marks[value])
                else:
                    token = campus.grid[r][c]
                    parts.append(f"{token} " if token.islower() else ". ")
            lines.append("".join(parts).rstrip())
        context = " ".join(f"{k}={v}" for k, v in snapshot.globals.items())
        lines.append(f"step {snapshot.steps}" + (f"  {context}" if context else ""))
        for i, ((row, col, heading, dyn), goal) in enumerate(zip(snapshot.robots, snapshot.goals, strict=True)):
            name = names[i] if i < len(names) else f"robot_{i}"
            where = f"({row},{col})"
            if heading >= 0:
                where += f" {HEADINGS[heading]} {dyn}"
            status = " done" if i < len(done) and done[i] else ""
            lines.append(f"R{_ROBOT_IDS[i % 36]} {name}: {where} -> goal ({goal[0]},{goal[1]}){status}")
        return "\n".join(lines)

    # -- image -------------------------------------------------------------------------------------

    def _draw_background(self) -> np.ndarray:
        layout = self.layout
        px = self.cell_px
        img = np.empty((layout.height * px, layout.width * px, 3), dtype=np.uint8)
        for r in range(layout.height):
            for c in range(layout.width):
                kind = layout.kind[layout.cell(r, c)]
                token = layout.campus.grid[r][c]
                colour = _WALL if kind == WALL else _OFFICE if (kind == PLAIN and token.islower()) else _FREE
                block = img[r * px : (r + 1) * px, c * px : (c + 1) * px]
                block[:] = colour
                if kind != WALL:
                    block[-1, :] = _GRID
                    block[:, -1] = _GRID
        return img

    def rgb(self, snapshot: WorldSnapshot) -> np.ndarray:
        """The RGB image (H, W, 3) uint8 of ``snapshot``."""
        layout = self.layout
        px = self.cell_px
        img = self._background.copy()
        for (r, c), state in snapshot.doors.items():
            block = img[r * px : (r + 1) * px, c * px : (c + 1) * px]
            edge = max(2, px // 6)
            if state == "open":
                block[:edge, :] = _DOOR
                block[-edge:, :] = _DOOR
                block[:, :edge] = _DOOR
                block[:, -edge:] = _DOOR
            else:
                block[:] = _DOOR
        for (r, c), value in snapshot.traffic.items():
            block = img[r * px : (r + 1) * px, c * px : (c + 1) * px]
            index = layout.traffic_values.index(value)
            block[:] = _TRAFFIC_TINT[min(index, len(_TRAFFIC_TINT) - 1)]
            stripe = max(1, px // 8)
            for k in range(0, px, 2 * stripe):
                block[k : k + stripe, :] = (250, 250, 250)
        for i, (gr, gc) in enumerate(snapshot.goals):
            colour = robot_colour(i)
            block = img[gr * px : (gr + 1) * px, gc * px : (gc + 1) * px]
            block[:2, :] = colour
            block[-2:, :] = colour
            block[:, :2] = colour
            block[:, -2:] = colour
        occupants: dict[tuple[int, int], list[int]] = {}
        for i, (row, col, _, _) in enumerate(snapshot.robots):
            occupants.setdefault((row, col), []).append(i)
        for (r, c), robots in occupants.items():
            y0, x0 = r * px, c * px
            if len(robots) == 1:
                inset = max(2, px // 8)
                self._marker(img, robots[0], y0 + inset, x0 + inset, px - 2 * inset)
            else:
                half = px // 2
                for slot, robot in enumerate(robots[:4]):
                    dy, dx = divmod(slot, 2)
                    self._marker(img, robot, y0 + dy * half + 1, x0 + dx * half + 1, half - 2)
        return img

    def _marker(self, img: np.ndarray, robot: int, y: int, x: int, size: int) -> None:
        if size <= 0:
            return
        img[y : y + size, x : x + size] = robot_colour(robot)
        text = str(robot)
        scale = max(1, min((size - 2) // 5, (size - 2) // (4 * len(text) - 1)))
        width = (4 * len(text) - 1) * scale
        height = 5 * scale
        if width > size or height > size:
            return
        ty, tx = y + (size - height) // 2, x + (size - width) // 2
        for k, digit in enumerate(text):
            glyph = np.kron(_GLYPHS[digit], np.ones((scale, scale), dtype=bool))
            gx = tx + k * 4 * scale
            region = img[ty : ty + height, gx : gx + 3 * scale]
            region[glyph] = (255, 255, 255)


def save_episode(
    frames: Sequence[np.ndarray], path: str | Path, *, fps: float = 4.0, columns: int | None = None, gap: int = 4
) -> Path:
    """Save RGB frames (from ``render()`` with ``render_mode="rgb_array"``) as a PNG strip or a GIF.

    Args:
        frames: (H, W, 3) uint8 images, all of one size.
        path: where to write; the suffix chooses the format: ``.png`` tiles the frames left to right
            in rows of ``columns`` (default: all in one row up to 8 frames, else 8 per row), ``.gif``
            writes an animation at ``fps`` frames per second that loops forever.
        fps: GIF frame rate (> 0).
        columns: frames per row of a PNG strip (>= 1).
        gap: white pixels between frames of a PNG strip (>= 0).

    Returns:
        The path written.

    Raises:
        ConfigError: no frames, frames of different shapes or not uint8 RGB, an unknown suffix.
    """
    from PIL import Image  # Pillow: imported here so that the env itself does not need it

    out = Path(path)
    if not frames:
        raise ConfigError(f"{out}: no frames to save")
    shape = frames[0].shape
    for k, frame in enumerate(frames):
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ConfigError(f"{out}: frame {k} is not an (H, W, 3) uint8 image")
        if frame.shape != shape:
            raise ConfigError(f"{out}: frame {k} has shape {frame.shape}, expected {shape}")
    suffix = out.suffix.lower()
    if suffix == ".gif":
        if fps <= 0:
            raise ConfigError(f"{out}: fps must be > 0, got {fps}")
        images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
        images[0].save(out, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0)
        return out
    if suffix != ".png":
        raise ConfigError(f"{out}: unknown image format {suffix!r} (use .png or .gif)")
    if columns is None:
        columns = min(len(frames), 8)
    if columns < 1 or gap < 0:
        raise ConfigError(f"{out}: columns must be >= 1 and gap >= 0")
    rows = -(-len(frames) // columns)
    h, w = shape[0], shape[1]
    sheet = np.full((rows * h + (rows - 1) * gap, columns * w + (columns - 1) * gap, 3), 255, dtype=np.uint8)
    for k, frame in enumerate(frames):
        r, c = divmod(k, columns)
        sheet[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = frame
    Image.fromarray(sheet).save(out)
    return out


__all__ = ["PALETTE", "Renderer", "robot_colour", "save_episode"]
