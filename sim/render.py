"""Images of the marked object seen by a pixel camera, through its lens
distortion, with optional blur and sensor noise.

Each image is rendered at ``supersample`` times the resolution and averaged
down (``cv2.resize(..., INTER_AREA)``: anti-aliased edges, as a lens and
sensor give). For every pixel of the supersampled image the renderer knows
the normalised coordinates ``(a, b)`` of its ray (the camera's distortion
inverted once, :meth:`onlinecal.model.cameras.Camera.normalised`); a
marker's pattern (``cv2.aruco.generateImageMarker``) is sampled there
through the inverse homography of the marker's plane (``cv2.remap``), so
straight marker sides come out curved as the lens bends them. Then, at the
camera's resolution, a Gaussian blur (``blur``: its sigma in pixels) and
Gaussian sensor noise (``noise``: grey levels) before the 8-bit rounding.

Pixel convention as OpenCV's: pixel centres at integer coordinates. The
supersampled image has pixel centres at ``s u + (s - 1) / 2`` for an image
coordinate u, which ``INTER_AREA`` averages back to u; the pattern's pixel
edges are at -0.5 and ``PATTERN - 0.5``, the marker's sides.
"""

from __future__ import annotations

import cv2
import numpy as np

from onlinecal.model.cameras import Camera
from onlinecal.model.markers import CORNERS, Markers

__all__ = ["MarkerRenderer", "render_markers"]

#: pattern pixels per marker side (the 36h11 family's 8 cells, 50 each)
PATTERN = 400
#: pixels beyond each image border whose rays the interpolation of the rays reads
MARGIN = 3


class MarkerRenderer:
    """Renders one camera's images; the ray of each supersampled pixel is
    computed once, when it is made. ``prefilter``: each pattern is first
    averaged over a supersampled pixel's footprint (:func:`_prefiltered`)."""

    prefilter = False

    def __init__(self, camera: Camera, supersample: int = 4):
        s = self.supersample = supersample
        self.camera = camera
        # the rays of the camera's pixels and of MARGIN more around them,
        # interpolated linearly to the supersampled pixels (cv2.resize puts
        # their centres at s u + (s - 1) / 2): the ray is a smooth function
        # of the pixel (3e-4 px off at most for k1 = -0.25), the inversion
        # at every supersampled pixel s^2 times the work
        m, w, h = MARGIN, camera.width, camera.height
        u, v = np.meshgrid(np.arange(-m, w + m, dtype=float), np.arange(-m, h + m, dtype=float))
        ab = camera.normalised(np.stack([u, v], axis=-1))
        fine = cv2.resize(ab, (s * (w + 2 * m), s * (h + 2 * m)), interpolation=cv2.INTER_LINEAR)
        #: (s height, s width, 3): each supersampled pixel's ray (a, b, 1)
        self._rays = np.concatenate([fine[s * m:s * (m + h), s * m:s * (m + w)],
                                     np.ones((s * h, s * w, 1))], axis=-1)
        self._patterns = {}

    def _pattern(self, dictionary: str, marker_id: int) -> np.ndarray:
        key = (dictionary, marker_id)
        if key not in self._patterns:
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
            self._patterns[key] = cv2.aruco.generateImageMarker(d, marker_id, PATTERN) \
                .astype(np.float32)
        return self._patterns[key]

    def render(self, markers: Markers, T_cam_obj, background: int = 255, blur: float = 0.0,
               noise: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        """The 8-bit grey image (height, width) of ``markers`` with the
        object at pose ``T_cam_obj`` (4, 4) in the camera frame; markers
        facing away or behind the camera are not drawn. ``blur``: sigma
        of the Gaussian blur, pixels; ``noise``: standard deviation of the
        sensor noise, grey levels, drawn from ``rng``."""
        image = self._blank(background)
        self._draw(image, markers, T_cam_obj)
        return self._finished(image, blur, noise, rng)

    def _draw(self, image, markers: Markers, T_cam_obj) -> None:
        """Draw the markers facing the camera into the supersampled ``image``."""
        for i, side, T in zip(markers.ids, markers.sizes, markers.poses):
            M = T_cam_obj @ T                                   # marker frame -> camera
            if M[2, 3] <= 0 or M[:3, 2] @ M[:3, 3] >= 0:        # behind, or facing away
                continue
            # pattern pixel (x, y) -> marker plane (X, Y, 0): pixel edges at -0.5 and
            # PATTERN - 0.5
            A = np.array([[side / PATTERN, 0.0, -side / 2 + 0.5 * side / PATTERN],
                          [0.0, -side / PATTERN, side / 2 - 0.5 * side / PATTERN],
                          [0.0, 0.0, 1.0]])
            self._paint(image, self._pattern(markers.dictionary, i), M, A, CORNERS * side)

    def _blank(self, background: int) -> np.ndarray:
        """A supersampled image of the ``background`` grey level."""
        return np.full(self._rays.shape[:2], float(background), dtype=np.float32)

    def _paint(self, image, pattern, M, A, outline) -> None:
        """Draw the planar ``pattern`` (grey, float32) into the supersampled
        ``image``: pattern pixel (x, y, 1) -> plane point (X, Y) by ``A``
        (3, 3), plane frame -> camera by ``M`` (4, 4); ``outline`` (K, 3)
        plane points around the pattern (their box is drawn, :meth:`_box`)."""
        box = self._box(outline @ M[:3, :3].T + M[:3, 3])
        if box is None:
            return
        rows, cols = box
        # the plane's homography from the ray (a, b, 1) to the pattern pixel
        H = np.linalg.inv(M[:3, [0, 1, 3]] @ A)
        p = self._rays[rows, cols] @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            mx = (p[..., 0] / p[..., 2]).astype(np.float32)
            my = (p[..., 1] / p[..., 2]).astype(np.float32)
        if self.prefilter:
            pattern = _prefiltered(pattern, mx, my)
        warped = cv2.remap(pattern, mx, my, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        mask = cv2.remap(np.ones_like(pattern), mx, my, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        patch = image[rows, cols]
        image[rows, cols] = np.where(mask > 0, mask * np.maximum(warped, 0)
                                     + (1 - mask) * patch, patch)

    def _finished(self, image, blur: float, noise: float, rng) -> np.ndarray:
        """The supersampled ``image`` averaged down to the camera's pixels,
        blurred (sigma ``blur`` pixels), with sensor ``noise`` (grey levels,
        from ``rng``) and rounded to 8 bits."""
        cam = self.camera
        if blur > 0 and self.prefilter:
            image = cv2.GaussianBlur(image, (0, 0), blur * self.supersample)
        small = cv2.resize(image, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        if blur > 0 and not self.prefilter:
            small = cv2.GaussianBlur(small, (0, 0), blur)
        if noise > 0:
            small = small + (rng or np.random.default_rng()).normal(0.0, noise, small.shape)
        return np.clip(np.rint(small), 0, 255).astype(np.uint8)

    def _box(self, Y):
        """The supersampled pixels (row and column slices) around the points
        ``Y`` (K, 3) in the camera frame: the box of their projections,
        widened by a tenth of its size and two pixels (a side the lens
        bends bulges out of the straight corners' box); None when a point
        is behind the camera or the box leaves the image."""
        if np.any(Y[:, 2] <= 0):
            return None
        uv = self.camera.project(Y)[0]
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        pad = 0.1 * (hi - lo) + 2.0
        s, (h, w) = self.supersample, self._rays.shape[:2]
        c0, r0 = np.floor(s * (lo - pad)).astype(int)
        c1, r1 = np.ceil(s * (hi + pad)).astype(int)
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)


def _prefiltered(pattern, mx, my) -> np.ndarray:
    """``pattern`` averaged over the footprint of one supersampled pixel,
    whose pattern coordinates are ``mx``, ``my``: a box as wide along each
    pattern axis as the pixel's square reaches along it (the median over
    the image). A pattern sampled at points only puts an edge along the
    pixel rows at one of ``supersample`` places per pixel, so the corner of
    a board seen square to the image moves in steps (up to 0.02 px RMS
    at 4 samples a pixel); the averaged pattern's edge moves each pixel's
    grey level in proportion, as the sensor's pixel area does."""
    step = 8                                    # supersampled pixels between the differences
    with np.errstate(invalid="ignore"):
        reach = [sum(np.nanmedian(np.abs(np.diff(m[::step, ::step], axis=a))) / step
                     for a in (0, 1)) for m in (mx, my)]
    if not np.all(np.isfinite(reach)) or max(reach) <= 1.0:
        return pattern
    return cv2.sepFilter2D(pattern, -1, _box(reach[0]), _box(reach[1]),
                           borderType=cv2.BORDER_REPLICATE)


def _box(width: float) -> np.ndarray:
    """The centred 1-D kernel of a box ``width`` samples wide (its end
    samples partly inside), summing to one."""
    half = int(np.ceil((width - 1) / 2))
    k = np.clip(width / 2 + 0.5 - np.abs(np.arange(-half, half + 1)), 0.0, 1.0)
    return (k / k.sum()).astype(np.float32)


def render_markers(camera: Camera, markers: Markers, T_cam_obj, supersample: int = 4,
                   background: int = 255) -> np.ndarray:
    """One image of :meth:`MarkerRenderer.render` without blur or noise (a
    renderer made for it: many images of one camera take a
    :class:`MarkerRenderer`)."""
    return MarkerRenderer(camera, supersample).render(markers, T_cam_obj, background)
