"""The rollout video's text: its black outline hugs the letters (a thicker stroke drawn again would advance wider
and double the last characters of a line)."""

import cv2
import numpy as np

from jaxadapter.rollout import outlined_text


def test_the_outline_stays_within_a_pixel_of_the_letters():
    s = "t  2.0s  blocks 2  items 1  dist 3.2  agree btn 0.02 cam 0.17"
    img = np.full((40, 640, 3), 255, np.uint8)
    outlined_text(img, s, (8, 25), (0, 255, 0))
    green = (img[..., 1] > 128) & (img[..., 0] < 128)  # the letters' own pixels
    dark = img.max(axis=2) < 128  # the outline
    assert green.any() and dark.any()
    near_letters = cv2.dilate(green.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert not (dark & ~near_letters).any()
    right = np.nonzero(green.any(axis=0))[0].max()
    assert np.nonzero(dark.any(axis=0))[0].max() <= right + 2  # nothing of the outline runs past the text
    (w, _), _ = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    assert right <= 8 + w
