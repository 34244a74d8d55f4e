"""Rendering: ``rgb_array`` frames of a world, and GIF / MP4 writers.

Frames are drawn with numpy only (no display, no pygame): a white canvas showing
``[-1.25 B, 1.25 B]^2`` so that agents outside the play area stay visible, the play area
``[-B, B]^2`` as a grey square, every present entity as a disc coloured by its type, and a
black ring around entities that entered mid-episode (thick for the first 10 steps after
entering). A bar along the top shows the episode's progress ``t / t_max``.

With ``legend=True`` (the default) a white strip of :data:`LEGEND_HEIGHT` pixels below the play
view carries the env's name, the step counter ``t = <t> / <t_max>`` and a colour key (a swatch per
entity type with its name), so a GIF read on its own says what it shows; the frame is then
``(size + LEGEND_HEIGHT, size, 3)`` (448 x 400 by default: both multiples of 16, as video
encoders want). Text is drawn with Pillow's default font in dark grey, never in a type colour or
black, so the play view's colours and rings stay the only ones of their kind.

:func:`write_animation` takes ``fps`` as an int ``>= 1``; a ``.gif`` at most :data:`MAX_GIF_FPS`:
GIF frame delays are whole hundredths of a second (Pillow writes ``int(1000 / fps)`` ms truncated
to them), so above 100 fps the delay would be 0, which viewers replace by a default of their own.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mpev2.core import Scenario, World
from mpev2.fileio import atomic_file

#: Colours per type index (agents blue, then red, green, amber).
PALETTE = np.array([[52, 101, 164], [204, 0, 0], [78, 154, 6], [237, 160, 0]], dtype=np.uint8)
VIEW = 1.25  # visible half-width in units of B
FRESH_STEPS = 10
#: The fastest frame rate a GIF can hold: its frame delay is a whole number of hundredths of a second.
MAX_GIF_FPS = 100
#: Height in pixels of the legend strip under the play view (see the module docstring).
LEGEND_HEIGHT = 48
TEXT_COLOUR = (70, 70, 70)


def render_world(world: World, scenario: Scenario, *, size: int = 400, legend: bool = True) -> np.ndarray:
    """One uint8 frame of the current world state: ``(size, size, 3)``, plus the legend strip below
    (``LEGEND_HEIGHT`` more rows) when ``legend``."""
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    half = VIEW * scenario.bound
    scale = size / (2 * half)

    def px(v: np.ndarray) -> np.ndarray:
        return (v + half) * scale

    lo, hi = int(px(-scenario.bound)), min(int(px(scenario.bound)), size - 1)
    top, bottom = size - 1 - hi, size - 1 - lo
    grey = (170, 170, 170)
    img[[top, bottom], lo : hi + 1] = grey
    img[top : bottom + 1, [lo, hi]] = grey
    yy, xx = np.mgrid[0:size, 0:size]
    for slot in np.flatnonzero(world.present):
        cx, cy = px(world.pos[slot])
        cy = size - 1 - cy
        r = max(world.radius[slot] * scale, 3.0)
        box = (slice(max(int(cy - r - 4), 0), int(cy + r + 5)), slice(max(int(cx - r - 4), 0), int(cx + r + 5)))
        d2 = (xx[box] - cx) ** 2 + (yy[box] - cy) ** 2
        tile = img[box]
        tile[d2 <= r * r] = PALETTE[world.type_of[slot] % len(PALETTE)]
        entered = world.spawn_step[slot]
        if entered >= 0:
            ring = 2.5 if world.t - entered < FRESH_STEPS else 1.2  # entered at world.t == entered
            tile[(d2 > (r + 0.5) ** 2) & (d2 <= (r + 0.5 + ring) ** 2)] = 0
    progress = int(size * min(world.t / scenario.t_max, 1.0))
    img[:4, :progress] = [90, 90, 90]
    return np.concatenate([img, _legend(world, scenario, width=size)]) if legend else img


def _legend(world: World, scenario: Scenario, *, width: int) -> np.ndarray:
    """The ``(LEGEND_HEIGHT, width, 3)`` strip: env name and step counter, then a colour key."""
    from PIL import Image, ImageDraw, ImageFont

    strip = Image.new("RGB", (width, LEGEND_HEIGHT), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    font = ImageFont.load_default()
    draw.text((6, 4), f"{scenario.name}   t = {world.t} / {scenario.t_max}", fill=TEXT_COLOUR, font=font)
    x = 6
    for index, name in enumerate(world.type_names):
        colour = tuple(int(c) for c in PALETTE[index % len(PALETTE)])
        draw.rectangle((x, 28, x + 11, 39), fill=colour)
        draw.text((x + 16, 27), name, fill=TEXT_COLOUR, font=font)
        x += 16 + int(draw.textlength(name, font=font)) + 14
    return np.asarray(strip, dtype=np.uint8).copy()


def write_animation(frames: Sequence[np.ndarray], path: str | os.PathLike, *, fps: int = 10) -> Path:
    """Write frames to ``.gif`` (Pillow) or ``.mp4`` (imageio-ffmpeg); atomic (temp + rename)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"Animation path must end in .gif or .mp4, got {str(path)!r}")
    if not frames:
        raise ValueError("No frames to write")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps must be an int >= 1 (frames per second), got {fps!r}")
    if suffix == ".gif" and fps > MAX_GIF_FPS:
        raise ValueError(
            f"fps must be an int in [1, {MAX_GIF_FPS}] for a .gif, got {fps!r}: GIF frame delays are whole "
            "hundredths of a second, so a faster frame rate would be written as delay 0"
        )
    with atomic_file(path, suffix=suffix) as tmp:
        if suffix == ".gif":
            from PIL import Image

            images = [Image.fromarray(f) for f in frames]
            images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        else:
            try:
                import imageio.v2 as imageio
            except ImportError as e:  # pragma: no cover - depends on the install
                raise RuntimeError("Writing .mp4 needs imageio and imageio-ffmpeg; write a .gif instead") from e
            imageio.mimwrite(tmp, list(frames), fps=fps)
    return path
