"""The board corners' noise model (onlinecal.io.board_noise) on exact
projections with known noise: each width group's noise recovered, the
blunders dropped one corner at a time, a view too small for a pose left out."""

import numpy as np

from onlinecal.io.board_noise import MIN_CORNERS, board_scales
from onlinecal.numerics.rotations import exp_so3
from onlinecal_sim.boards import BOARDS, board_world

#: two groups of views: corner width (pixels; onlinecal.io.corner_noise.BINS
#: puts them in different groups) and the noise of their corners (pixels)
GROUPS = ((2.5, 0.03), (5.0, 0.015))
VIEWS = 40                                   # per group


def _views(seed: int):
    """(setup, exact pixels (N, 1, P, 2), widths (N, 1, P), true sigma (N,))
    of the checkerboard seen face-on within 10 degrees, 130-170 away."""
    setup = board_world(BOARDS["checkerboard"], seed=0).setup
    cam, X = setup.rig.cameras[0], setup.object_points
    rng = np.random.default_rng(seed)
    centre = X.mean(axis=0)
    uv, widths, sigma = [], [], []
    for width, s in GROUPS:
        for _ in range(VIEWS):
            R = exp_so3(np.radians(rng.uniform(-10, 10, 3)))
            t = -R @ centre + [rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(130, 170)]
            uv.append(cam.project(X @ R.T + t)[0])
            widths.append(np.full(len(X), width))
            sigma.append(s)
    return setup, np.array(uv)[:, None], np.array(widths)[:, None], np.array(sigma)


def test_groups_noise_recovered_and_blunders_dropped():
    setup, exact, widths, sigma = _views(1)
    rng = np.random.default_rng(2)
    pixels = exact + rng.normal(size=exact.shape) * sigma[:, None, None, None]
    blunders = [(3, 5), (17, 40), (50, 0), (71, 53)]         # 0.4-0.5 px: > 13 sigmas
    for k, p in blunders:
        pixels[k, 0, p] += [0.4, -0.3]
    pixels[10, 0, MIN_CORNERS - 1:] = np.nan                  # a view one corner short of a pose
    moved, scale = board_scales(setup, pixels, widths)
    kept = np.isfinite(moved[..., 0])
    assert not any(kept[k, 0, p] for k, p in blunders)
    assert not kept[10].any()
    # every other corner stays: a right corner fails the test (25 of its
    # squared sigmas) with a chance of 4e-6, 0.02 of them here
    others = np.isfinite(pixels[..., 0])
    others[10] = False
    for k, p in blunders:
        others[k, 0, p] = False
    assert np.array_equal(kept, others)
    assert np.array_equal(moved[kept], pixels[kept])          # no shift: saddle corners
    # the scales' ratio is the noises' (2): each group's variance has
    # ~2 * 54 * 40 - 6 * 40 redundancy, its sigma a relative sd of
    # 1 / sqrt(2 * 4080) = 1.1%; the ratio's 99.9% band +-3.3 * sqrt(2) * 1.1%
    ratio = np.nanmean(scale[:VIEWS]) / np.nanmean(scale[VIEWS:])
    assert abs(ratio / 2.0 - 1) < 3.3 * np.sqrt(2) * 0.011
    # the scales' RMS over the corners kept is one (pixel_sigma is their RMS noise)
    assert abs(np.sqrt(np.mean(scale[kept] ** 2)) - 1) < 1e-12


def test_board_never_found():
    setup, exact, widths, _ = _views(3)
    pixels = np.full(exact.shape, np.nan)                     # the board never found
    moved, scale = board_scales(setup, pixels, widths)
    assert np.isnan(moved).all() and np.isnan(scale).all()
