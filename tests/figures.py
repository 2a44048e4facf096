"""What a test can tell of a picture: how much of it a line of one colour covers.

A blank panel, or one with only its legend, has a few dozen pixels of a line's colour at most (the
legend's sample line); a drawn series covers most of the plot's width.
"""

from __future__ import annotations

import numpy as np

C0 = (31, 119, 180)  # matplotlib's first colour: the first run's series in every panel


def line_coverage(path, rgb=C0, tol: int = 40) -> tuple[int, float]:
    """(pixels of colour ``rgb`` within ``tol``, the fraction of the image's columns that hold one)."""
    import matplotlib.image as mpimg

    img = mpimg.imread(str(path))
    px = (img[..., :3] * 255.0 if img.dtype.kind == "f" else img[..., :3].astype(float))
    near = (np.abs(px - np.asarray(rgb, dtype=float)) <= tol).all(axis=-1)
    return int(near.sum()), float(near.any(axis=0).mean())


def assert_series_drawn(path, rgb=C0) -> None:
    pixels, width = line_coverage(path, rgb)
    assert pixels > 300 and width > 0.4, f"{path}: {pixels} pixels of {rgb} over {width:.0%} of the width"
