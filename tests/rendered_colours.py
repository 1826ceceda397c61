"""Where the red, blue and yellow objects of a multi-object Fetch scene appear in a rendered front view."""

import numpy as np

COLOUR_MASKS = {
    "red": lambda r, g, b: (r > 120) & (g < 60) & (b < 60),
    "blue": lambda r, g, b: (b > 100) & (r < 60) & (2 * g < b),
    "yellow": lambda r, g, b: (r > 150) & (g > 120) & (b < 60),
}


def colour_columns(front: np.ndarray, noun: str, seed: int) -> dict[str, float]:
    """The mean image column of each coloured object in an RGB frame (asserts each is clearly visible)."""
    r, g, b = np.moveaxis(np.asarray(front).astype(int), -1, 0)
    columns = {}
    for colour, mask in COLOUR_MASKS.items():
        _, cols = np.nonzero(mask(r, g, b))
        assert len(cols) >= 15, f"the {colour} {noun} is not clearly visible (seed {seed})"
        columns[colour] = cols.mean()
    return columns
