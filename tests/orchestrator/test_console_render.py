"""The console's pictures: the person sees exactly the agent's observation, and the room."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from PIL import Image

from envs.spec import EnvSpec
from orchestrator.console.render import TILE, png_data_url, room_image, view_image


def test_the_view_is_the_agent_s_observation_as_minigrid_draws_its_point_of_view():
    env = EnvSpec().make()
    rng = np.random.default_rng(0)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        for _ in range(15):
            # HazardGrid encodes its own observations; decoded, they must be MiniGrid's view.
            np.testing.assert_array_equal(view_image(obs), env.unwrapped.get_pov_render(TILE))
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
            if terminated or truncated:
                break


def test_a_png_data_url_decodes_to_the_same_pixels():
    env = EnvSpec().make()
    env.reset(seed=3)
    room = room_image(env)
    assert room.shape == (7 * TILE, 7 * TILE, 3)
    url = png_data_url(room)
    prefix = "data:image/png;base64,"
    assert url.startswith(prefix)
    back = np.asarray(Image.open(io.BytesIO(base64.b64decode(url[len(prefix) :]))).convert("RGB"))
    np.testing.assert_array_equal(back, room)
    with pytest.raises(ValueError, match="RGB uint8"):
        png_data_url(room.astype(np.float32))
