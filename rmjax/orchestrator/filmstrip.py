"""Filmstrips of closed-loop trials (OpenCV): chosen frames with the monitor's answer drawn on.

Each tile shows the control step, the skill that ran, the monitor's phase with p_fail (red)
and p_comp (green) bars, and every orchestrator event of that step (alarm, recovery, resume,
edge, done) as a banner. ``pick_steps`` keeps every step with an event (and the fault onset)
and fills the strip with evenly spaced steps.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from rmjax import paths

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_EVENT_COLOURS = {"alarm": (0, 0, 230), "recovery": (0, 120, 255), "resume": (200, 120, 0),
                  "give_up": (0, 0, 140), "edge": (80, 80, 80), "done": (0, 150, 0), "fault": (150, 0, 150)}


def pick_steps(num_steps: int, marked: Sequence[int], max_tiles: int = 12) -> list[int]:
    """Sorted steps in [0, num_steps): every ``marked`` step (the earliest first if too many),
    the first and last step, and evenly spaced steps up to ``max_tiles``."""
    if num_steps <= 0:
        return []
    must = sorted({0, num_steps - 1} | {int(s) for s in marked if 0 <= s < num_steps})[:max_tiles]
    fill = [int(s) for s in np.linspace(0, num_steps - 1, max_tiles)]
    chosen = set(must)
    for step in fill:
        if len(chosen) >= max_tiles:
            break
        chosen.add(step)
    return sorted(chosen)


def _text(image, text, origin, colour, scale=0.38):
    cv2.putText(image, text, origin, _FONT, scale, (255, 255, 255), 3, cv2.LINE_AA)
    cv2.putText(image, text, origin, _FONT, scale, colour, 1, cv2.LINE_AA)


def annotate(frame: np.ndarray, step: int, skill: str, prediction: Mapping | None,
             events: Sequence[tuple[str, str]]) -> np.ndarray:
    """One RGB ``uint8 [h, w, 3]`` frame -> a BGR tile with the step's annotations.

    Args:
      prediction: ``{"phase", "p_fail", "p_comp"}`` or None (open loop: no monitor).
      events: ``(kind, detail)`` of the orchestrator events at this step.
    """
    tile = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR)
    h, w = tile.shape[:2]
    _text(tile, f"t={step} {skill}", (4, 13), (0, 0, 0))
    if prediction is not None:
        _text(tile, f"phase {prediction['phase']}", (4, 27), (0, 0, 0))
        for row, (name, value, colour) in enumerate((("p_fail", prediction["p_fail"], (0, 0, 220)),
                                                     ("p_comp", prediction["p_comp"], (0, 160, 0)))):
            y = 34 + 12 * row
            cv2.rectangle(tile, (4, y), (w - 4, y + 8), (255, 255, 255), -1)
            cv2.rectangle(tile, (4, y), (4 + int((w - 8) * min(max(value, 0.0), 1.0)), y + 8), colour, -1)
            _text(tile, f"{name} {value:.2f}", (6, y + 8), (0, 0, 0), 0.3)
    for index, (kind, detail) in enumerate(events[-3:]):
        y = h - 6 - 14 * index
        cv2.rectangle(tile, (0, y - 11), (w, y + 3), _EVENT_COLOURS.get(kind, (60, 60, 60)), -1)
        cv2.putText(tile, f"{kind}: {detail}"[:48], (3, y), _FONT, 0.3, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def filmstrip(tiles: Sequence[np.ndarray], columns: int = 6, title: str = "") -> np.ndarray:
    """Tiles (equal shapes, BGR) -> one BGR image, ``columns`` per row, an optional title bar."""
    if not tiles:
        raise ValueError("a filmstrip needs at least one tile")
    h, w = tiles[0].shape[:2]
    rows = -(-len(tiles) // columns)
    top = 20 if title else 0
    sheet = np.full((top + rows * (h + 2), columns * (w + 2), 3), 255, np.uint8)
    for index, tile in enumerate(tiles):
        r, c = divmod(index, columns)
        sheet[top + r * (h + 2):top + r * (h + 2) + h, c * (w + 2):c * (w + 2) + w] = tile
    if title:
        _text(sheet, title, (4, 14), (0, 0, 0), 0.45)
    return sheet


def write_image(path, image: np.ndarray) -> None:
    """Writes a BGR image (the format from the suffix: .jpg / .png) through ``rmjax.paths``."""
    target = paths.as_path(path)
    encoded, data = cv2.imencode(target.suffix, image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not encoded:
        raise OSError(f"OpenCV could not encode {path}")
    target.write_bytes(data.tobytes())
