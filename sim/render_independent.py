"""A second renderer of the marked object, sharing nothing with
:mod:`.render` but the scene (the camera's intrinsics and distortion
coefficients, the markers and the object's pose): images of another
making, to test that what ``onlinecal track`` claims about its corners
holds on images it was not tuned on.

Where :mod:`.render` samples a pattern image on a regular supersampled
grid through the camera's own inversion of its lens, averages the grid
down and adds a Gaussian blur and Gaussian noise to the 8-bit levels,
this one models a printed target, a lens and a sensor:

- **Geometry of its own.** The radial-tangential distortion
  (:func:`distort`, OpenCV's model written out here; the corners'
  projection :func:`project_corners` is checked against
  ``cv2.projectPoints`` in the tests) is inverted by Newton's method with
  a central-difference Jacobian at every sample of every pixel, once per
  camera; each sample's ray meets each marker's plane exactly.
- **Anti-aliasing.** ``SAMPLES`` points of the Halton (2, 3) sequence in
  the photosite (``FILL`` of the pixel's width: a sensor with gaps
  between its sites), centred on the pixel (their mean is its centre),
  averaged with equal weights.
- **Print.** Each marker is printed on a sheet ``SHEET`` times its side
  (the cube's face around the marker): paper of reflectance ``PAPER``
  and ink of ``INK``, both with a grain (a sum of random plane waves of
  ``GRAIN`` relative amplitude, fixed per marker); the ink bleeds
  ``BLEED`` of a cell beyond its cells (the black square prints larger
  than its nominal side, as toner and inkjet do).
- **Light.** Lambert shading of each face under a light from
  ``LIGHT`` (camera frame) over an ambient ``AMBIENT``; a background of
  ``BACKGROUND`` reflectance with a smooth gradient; vignetting
  ``1 - VIGNETTING (r / r_corner)^2``.
- **Optics.** A defocus disc (pillbox, its kernel's cells weighed by their
  area inside the disc) of radius ``2 blur`` (the disc's standard
  deviation per axis is half its radius: ``blur`` in the units of
  :mod:`.render`'s Gaussian sigma), on the linear irradiance.
- **Sensor.** ``FULL_WELL`` electrons at white: Poisson shot noise,
  Gaussian read noise (``noise`` grey levels of the linear 8-bit scale),
  then the sRGB-like gamma ``1 / GAMMA`` and the 8-bit rounding.

Pixel convention as OpenCV's: pixel centres at integer coordinates.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["IndependentRenderer", "distort", "project_corners", "undistort"]

#: samples per pixel (Halton 2, 3) and the photosite's share of the pixel width
SAMPLES, FILL = 16, 0.92
#: printed sheet around a marker (times its side), paper and ink reflectance
SHEET, PAPER, INK = 1.25, 0.82, 0.05
#: the grain's relative amplitude and its plane waves per marker; the ink's
#: bleed beyond its cells, cells
GRAIN, WAVES, BLEED = 0.03, 12, 0.006
#: light direction towards the light (camera frame), ambient share, background
LIGHT, AMBIENT, BACKGROUND = (-0.35, -0.45, -0.82), 0.35, 0.3
#: vignetting at the image's corner, electrons at white, display gamma
VIGNETTING, FULL_WELL, GAMMA = 0.35, 8000.0, 2.2
#: Newton iterations of the lens inversion and its finite-difference step
NEWTON, STEP = 30, 1e-6


def distort(camera, ab) -> np.ndarray:
    """The distorted normalised coordinates (..., 2) of ``ab`` (..., 2)
    under the camera's radtan coefficients ``k1 k2 p1 p2 k3`` (OpenCV's
    model) or none."""
    if camera.distortion == "none":
        return np.array(ab, dtype=float)
    if camera.distortion != "radtan":
        raise ValueError(f"independent renderer: distortion {camera.distortion!r} "
                         "(radtan or none)")
    k1, k2, p1, p2, k3 = camera.coefficients
    x, y = ab[..., 0], ab[..., 1]
    xx, yy, xy = x * x, y * y, x * y
    rr = xx + yy
    radial = 1.0 + k1 * rr + k2 * rr ** 2 + k3 * rr ** 3
    return np.stack([x * radial + 2.0 * p1 * xy + p2 * (rr + 2.0 * xx),
                     y * radial + p1 * (rr + 2.0 * yy) + 2.0 * p2 * xy], axis=-1)


def undistort(camera, xy, start=None) -> np.ndarray:
    """The normalised coordinates (..., 2) whose :func:`distort` is ``xy``:
    Newton's method from ``start`` (default ``xy``), the Jacobian by
    central differences (NaN where it does not converge)."""
    ab = np.array(xy if start is None else start, dtype=float)
    for _ in range(NEWTON):
        r = distort(camera, ab) - xy
        if np.nanmax(np.abs(r)) < 1e-13:
            break
        (a, c), (b, d) = [(distort(camera, ab + STEP * e) - distort(camera, ab - STEP * e))
                          .transpose(-1, *range(ab.ndim - 1)) / (2 * STEP) for e in np.eye(2)]
        det = a * d - b * c
        ab = ab - np.stack([d * r[..., 0] - b * r[..., 1], a * r[..., 1] - c * r[..., 0]],
                           axis=-1) / det[..., None]
    good = np.all(np.abs(distort(camera, ab) - xy) < 1e-10, axis=-1)
    return np.where(good[..., None], ab, np.nan)


def project_corners(camera, markers, T_cam_obj) -> np.ndarray:
    """(4 M, 2) the pixels of every marker's corners (corner c of marker k
    at row 4 k + c, OpenCV's ArUco order: top-left, top-right,
    bottom-right, bottom-left, the marker's x right and y up)."""
    unit = np.array([[-0.5, 0.5], [0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]])
    out = []
    for side, T in zip(markers.sizes, markers.poses):
        M = T_cam_obj @ T
        out.append(_pixels(camera, M[:3, 3] + side * unit @ M[:3, :2].T))
    return np.concatenate(out)


def _pixels(camera, Y) -> np.ndarray:
    """(M, 2) the pixels of camera-frame points ``Y`` (M, 3)."""
    return distort(camera, Y[:, :2] / Y[:, 2:]) * [camera.fx, camera.fy] \
        + [camera.cx, camera.cy]


def _black(cells, i, j) -> np.ndarray:
    """Whether cell (row i, column j) of ``cells`` is black (False outside)."""
    n = cells.shape[0]
    inside = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    return inside & cells[np.clip(i, 0, n - 1), np.clip(j, 0, n - 1)]


def _halton(n: int, base: int) -> np.ndarray:
    """The first ``n`` points (from the second) of the van der Corput
    sequence in ``base``, in [0, 1)."""
    out = np.zeros(n)
    for i in range(n):
        f, k = 1.0, i + 1
        while k:
            f /= base
            out[i] += f * (k % base)
            k //= base
    return out


def _disc(radius: float) -> np.ndarray:
    """The pillbox kernel of ``radius`` pixels, each cell weighed by its
    area inside the disc (16 x 16 points a cell), summing to one."""
    r = int(np.ceil(radius + 0.5))
    fine = (np.arange(16) + 0.5) / 16 - 0.5
    c = np.arange(-r, r + 1)
    x = (c[:, None] + fine[None, :]).ravel()
    inside = (x[:, None] ** 2 + x[None, :] ** 2 <= radius ** 2).astype(float)
    kernel = inside.reshape(c.size, 16, c.size, 16).mean(axis=(1, 3))
    return kernel / kernel.sum()


class IndependentRenderer:
    """Renders one camera's images (module doc); the rays of every sample
    of every pixel are computed once, when it is made."""

    def __init__(self, camera, seed: int = 7):
        self.camera = camera
        w, h = camera.width, camera.height
        halton = np.stack([_halton(SAMPLES, 2), _halton(SAMPLES, 3)], axis=-1)
        offsets = FILL * (halton - halton.mean(axis=0))     # centred on the pixel
        u = np.arange(w)[None, :, None] + offsets[None, None, :, 0]
        v = np.arange(h)[:, None, None] + offsets[None, None, :, 1]
        xy = np.stack(np.broadcast_arrays((u - camera.cx) / camera.fx,
                                          (v - camera.cy) / camera.fy), axis=-1)
        # each sample's Newton starts from its pixel centre's ray
        centre = undistort(camera, xy.mean(axis=2, keepdims=True))
        #: (height, width, SAMPLES, 2) each sample's normalised ray (a, b)
        self._rays = undistort(camera, xy, centre + xy - xy.mean(axis=2, keepdims=True)) \
            .astype(np.float32)
        r = np.hypot(np.arange(w)[None] - camera.cx, np.arange(h)[:, None] - camera.cy)
        self._vignetting = 1.0 - VIGNETTING * (r / r.max()) ** 2
        gy, gx = np.mgrid[0:h, 0:w] / max(w, h)
        self._background = BACKGROUND * (0.8 + 0.3 * gx + 0.1 * gy)
        self._light = np.array(LIGHT) / np.linalg.norm(LIGHT)
        self._seed = seed
        self._prints = {}

    def render(self, markers, T_cam_obj, blur: float = 0.8, noise: float = 3.0,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """The 8-bit grey image (height, width) of ``markers`` with the
        object at pose ``T_cam_obj`` (4, 4) in the camera frame: ``blur``
        half the defocus disc's radius, pixels; ``noise`` the read noise,
        grey levels of the linear 8-bit scale, drawn from ``rng`` with the
        shot noise."""
        rng = rng or np.random.default_rng()
        image = self._background.copy()
        for k, (side, T) in enumerate(zip(markers.sizes, markers.poses)):
            M = T_cam_obj @ T
            normal = M[:3, 2]
            if M[2, 3] <= 0 or normal @ M[:3, 3] >= 0:
                continue
            box = self._box(M, side)
            if box is None:
                continue
            rows, cols = box
            shade = AMBIENT + (1 - AMBIENT) * max(0.0, normal @ self._light)
            ray = self._rays[rows, cols].astype(float)
            depth = (normal @ M[:3, 3]) / (ray[..., 0] * normal[0] + ray[..., 1] * normal[1]
                                           + normal[2])
            rel = np.concatenate([ray, np.ones(ray.shape[:-1] + (1,))], axis=-1) \
                * depth[..., None] - M[:3, 3]
            x, y = rel @ M[:3, 0], rel @ M[:3, 1]
            on = (np.abs(x) <= SHEET * side / 2) & (np.abs(y) <= SHEET * side / 2)
            cover = on.mean(axis=-1)
            seen = self._print(markers, k, x / side, y / side, on)
            patch = image[rows, cols]
            image[rows, cols] = np.where(cover > 0, shade * seen + (1 - cover) * patch, patch)
        if blur > 0:
            image = cv2.filter2D(image, -1, _disc(2.0 * blur), borderType=cv2.BORDER_REFLECT)
        electrons = rng.poisson(np.clip(image * self._vignetting, 0, None) * FULL_WELL) \
            + rng.normal(0.0, noise * FULL_WELL / 255.0, image.shape)
        level = np.clip(electrons / FULL_WELL, 0.0, 1.0) ** (1.0 / GAMMA)
        return np.rint(255.0 * level).astype(np.uint8)

    def _print(self, markers, k: int, x, y, on) -> np.ndarray:
        """The printed reflectance of each pixel over marker k's plane
        points ``(x, y)`` (..., SAMPLES; units of its side, centre 0, y up):
        the mean of its samples' on the sheet (``on``; ink where a black
        cell, grown by ``BLEED`` cells, reaches; paper elsewhere), none off
        it, times the grain at the samples' mean."""
        cells, waves = self._printed(markers, k)
        n = cells.shape[0]
        cx, cy = (x + 0.5) * n, (0.5 - y) * n                 # column, row in cells
        i, j = np.floor(cy).astype(int), np.floor(cx).astype(int)
        ink = _black(cells, i, j)
        # a white sample within BLEED of its cell's side may be in a neighbour's bleed
        edge = ~ink & ((cx - j < BLEED) | (j + 1 - cx < BLEED) | (cy - i < BLEED)
                       | (i + 1 - cy < BLEED))
        ci, cj, ei, ej = cy[edge], cx[edge], i[edge], j[edge]
        bled = np.zeros(ci.shape, dtype=bool)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                dx = np.maximum(np.maximum(ej + dj - cj, cj - ej - dj - 1), 0.0)
                dy = np.maximum(np.maximum(ei + di - ci, ci - ei - di - 1), 0.0)
                bled |= _black(cells, ei + di, ej + dj) & (np.hypot(dx, dy) <= BLEED)
        ink[edge] = bled
        albedo = np.where(on, np.where(ink, INK, PAPER), 0.0).mean(axis=-1)
        xm, ym = x.mean(axis=-1), y.mean(axis=-1)
        grain = np.ones(xm.shape)
        for f, p, a in zip(*waves):
            grain += a * np.sin(f[0] * xm + f[1] * ym + p)
        return albedo * grain

    def _printed(self, markers, k: int):
        """Marker k's cells (black: True), its border included, and its
        grain's plane waves ``(frequencies (WAVES, 2) per side, phases,
        amplitudes)``, made once."""
        key = (markers.dictionary, markers.ids[k])
        if key not in self._prints:
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, markers.dictionary))
            bits = cv2.aruco.Dictionary.getBitsFromByteList(
                d.bytesList[markers.ids[k]:markers.ids[k] + 1], d.markerSize)
            cells = np.ones((d.markerSize + 2,) * 2, dtype=bool)
            cells[1:-1, 1:-1] = bits == 0
            rng = np.random.default_rng([self._seed, markers.ids[k]])
            angle = rng.uniform(0, 2 * np.pi, WAVES)
            freq = rng.uniform(5.0, 60.0, WAVES)[:, None] * np.c_[np.cos(angle), np.sin(angle)]
            amp = GRAIN * rng.uniform(0.5, 1.5, WAVES) / np.sqrt(WAVES / 2)
            self._prints[key] = cells, (freq, rng.uniform(0, 2 * np.pi, WAVES), amp)
        return self._prints[key]

    def _box(self, M, side: float):
        """The pixels (row and column slices) of the sheet's projected
        corners' box, widened by a tenth and two pixels (the lens bends
        its sides); None outside the image."""
        unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * SHEET * side / 2
        Y = M[:3, 3] + unit @ M[:3, :2].T
        if np.any(Y[:, 2] <= 0):
            return None
        cam = self.camera
        uv = _pixels(cam, Y)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        pad = 0.1 * (hi - lo) + 2.0
        c0, r0 = np.maximum(np.floor(lo - pad).astype(int), 0)
        c1, r1 = np.minimum(np.ceil(hi + pad).astype(int) + 1, [cam.width, cam.height])
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)
