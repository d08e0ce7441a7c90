"""The simulator's rendered boards (onlinecal_sim.boards.BoardRenderer)
against the exact projections of their corners, without sensor noise: a
board seen square to the pixel rows is where a renderer that samples its
pattern at points leaves its largest errors (an edge along the rows put
at one of the supersamples, the same along the whole row)."""

import numpy as np

from onlinecal.io.boards import BoardDetector
from onlinecal.numerics.rotations import exp_so3
from onlinecal_sim.boards import BOARDS, BoardRenderer, board_world

#: the saddle fit's own error on exactly integrated images of blurred
#: corners is 0.001 px RMS (docs/accuracy.md "Boards, eye-in-hand");
#: the renderer's 4 point samples a pixel add 0.023 px on a checkerboard
#: seen square to the rows, its footprint-averaged pattern and optical
#: blur 0.010 px
SQUARE_RMS = 0.015


def test_a_checkerboard_seen_square_to_the_rows_is_rendered_where_it_projects():
    world = board_world(BOARDS["checkerboard"], seed=0)
    setup, cam = world.setup, world.setup.rig.cameras[0]
    renderer, detector = BoardRenderer(cam), BoardDetector(setup, cam)
    rng = np.random.default_rng(0)
    centre = setup.object_points.mean(axis=0)
    errors = []
    for _ in range(3):
        R = exp_so3(np.radians([rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0]))
        t = -R @ centre + [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(140, 160)]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        out = detector(renderer.render_board(setup.board, T, blur=0.8))
        exact = cam.project(setup.object_points @ R.T + t)[0]
        assert np.isfinite(out[:, 0]).all()
        errors.append(out[:, :2] - exact)
    assert np.sqrt(np.mean(np.square(errors))) < SQUARE_RMS
