"""What the person sees: the room and the agent's 5x5 view, as PNG data URLs (MiniGrid renders)."""

from __future__ import annotations

import base64
import io

import numpy as np
from minigrid.core.grid import Grid
from PIL import Image

TILE = 32  # pixels per cell


def png_data_url(rgb: np.ndarray) -> str:
    """An RGB uint8 image [H, W, 3] as a `data:image/png;base64,...` URL (no files, no network)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image, got {rgb.shape} {rgb.dtype}")
    buffer = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buffer, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def room_image(env) -> np.ndarray:
    """The whole room from above, the agent's field of view highlighted."""
    return env.unwrapped.get_full_render(True, TILE)


def view_image(obs: np.ndarray) -> np.ndarray:
    """The agent's own observation, decoded: the 5x5 cells it sees, facing up."""
    grid, visible = Grid.decode(obs)
    size = obs.shape[0]
    # MiniGrid's egocentric convention: the agent stands at the bottom centre, facing up (3).
    return grid.render(TILE, agent_pos=(size // 2, size - 1), agent_dir=3, highlight_mask=visible)
