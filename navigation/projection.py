"""Equirectangular panoramas: re-centring and perspective views.

Conventions, shared with the renderer (``render.py``) and the ``panos`` stage:

- An equirectangular image is ``H x W`` (2:1) with continuous coordinates
  ``x`` in ``[0, W)`` and ``y`` in ``[0, H)``; pixel ``(r, c)`` covers
  ``[c, c+1) x [r, r+1)`` and its centre is ``(c + 0.5, r + 0.5)``.
- The vertical line ``x = W / 2`` (the boundary between columns ``W/2 - 1`` and
  ``W/2``) is the *image centre*: it faces the panorama's centre heading.
- Yaw (relative to the centre) grows left to right:
  ``yaw(x) = (x / W - 0.5) * 360`` degrees, so column ``c`` looks at
  ``yaw = ((c + 0.5) / W - 0.5) * 360``. With compass bearings (0 = north,
  clockwise) this is the usual view from inside the sphere: east is to the right
  of north.
- Pitch grows upwards: ``pitch(y) = (0.5 - y / H) * 180``; the horizon is the
  line ``y = H / 2``.

This is the py360convert convention, implemented here in a few lines of numpy so
the pipeline needs no extra dependency.
"""

from __future__ import annotations

import functools

import numpy as np

#: The four views the paper's annotators see, as yaw relative to the heading.
VIEW_YAWS_DEG = {"left": -90.0, "front": 0.0, "right": 90.0, "rear": 180.0}


def _check_equi(equi: np.ndarray) -> np.ndarray:
    equi = np.asarray(equi)
    if equi.ndim not in (2, 3) or equi.shape[0] < 2 or equi.shape[1] < 2:
        msg = f"An equirectangular image must be H x W or H x W x C, got shape {equi.shape!r}."
        raise ValueError(msg)
    return equi


def perspective(
    equi: np.ndarray,
    *,
    yaw_deg: float,
    pitch_deg: float = 0.0,
    fov_deg: float = 90.0,
    width: int = 256,
    height: int = 256,
) -> np.ndarray:
    """Cut a pinhole (gnomonic) view out of an equirectangular panorama.

    ``yaw_deg`` is relative to the image centre (positive = to the right, wraps
    around 360), ``pitch_deg`` positive looks up, ``fov_deg`` is the horizontal
    field of view; the vertical one follows from ``height / width``. Sampling is
    bilinear, wrapping horizontally and clamping at the poles. The result has the
    input's dtype (rounded for integer images).
    """
    equi = _check_equi(equi)
    if not 0.0 < fov_deg < 180.0:
        msg = f"fov_deg must be between 0 and 180 (exclusive), got {fov_deg!r}."
        raise ValueError(msg)
    if int(width) < 1 or int(height) < 1:
        msg = f"width and height must be positive, got {width!r} x {height!r}."
        raise ValueError(msg)
    width, height = int(width), int(height)
    H, W = equi.shape[:2]
    x0, x1, y0, y1, wx, wy = sample_map(W, H, float(yaw_deg), float(pitch_deg), float(fov_deg), width, height)
    return _bilinear(equi, x0, x1, y0, y1, wx, wy)


@functools.lru_cache(maxsize=64)
def sample_map(W: int, H: int, yaw_deg: float, pitch_deg: float, fov_deg: float, width: int, height: int):
    """Return the bilinear sampling indices and weights of one view geometry.

    They depend only on the panorama size and the view parameters, never on the
    pixels, so the four views of every panorama reuse the same maps.
    """
    # Rays through the pixel centres of the image plane at distance 1.
    half_w = np.tan(np.radians(fov_deg) / 2.0)
    half_h = half_w * height / width
    a = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * half_w  # to the right, (width,)
    b = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * half_h  # up, (height,)
    a, b = np.meshgrid(a, b)  # (height, width) each

    # Pitch about the camera's right axis, then yaw about the vertical axis.
    p, y = np.radians(pitch_deg), np.radians(yaw_deg)
    up = b * np.cos(p) + np.sin(p)
    fwd = -b * np.sin(p) + np.cos(p)
    right = a * np.cos(y) + fwd * np.sin(y)
    fwd = -a * np.sin(y) + fwd * np.cos(y)

    lon = np.arctan2(right, fwd)  # relative to the image centre, radians
    lat = np.arctan2(up, np.hypot(right, fwd))
    # Continuous image coordinates minus 0.5: pixel centres sit on integers.
    fx = (lon / (2.0 * np.pi) + 0.5) * W - 0.5
    fy = (0.5 - lat / np.pi) * H - 0.5
    fy = np.clip(fy, 0.0, H - 1.0)
    x0 = np.floor(fx)
    y0 = np.minimum(np.floor(fy), H - 2)
    wx = (fx - x0).astype(np.float32)[..., None]  # (height, width, 1)
    wy = (fy - y0).astype(np.float32)[..., None]
    x0 = x0.astype(np.int64) % W
    x1 = (x0 + 1) % W
    y0 = y0.astype(np.int64)
    y1 = y0 + 1
    out = (x0, x1, y0, y1, wx, wy)
    for arr in out:
        arr.setflags(write=False)
    return out


def _bilinear(img: np.ndarray, x0, x1, y0, y1, wx, wy) -> np.ndarray:
    """Sample ``img`` bilinearly at precomputed neighbour indices and weights."""
    if img.ndim == 2:
        wx, wy = wx[..., 0], wy[..., 0]
    # Gather the four neighbours first and convert only them to float.
    f32 = np.float32
    top = img[y0, x0].astype(f32) * (1.0 - wx) + img[y0, x1].astype(f32) * wx
    bot = img[y1, x0].astype(f32) * (1.0 - wx) + img[y1, x1].astype(f32) * wx
    out = top * (1.0 - wy) + bot * wy
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(img.dtype)
    return out.astype(img.dtype)


def four_views(equi: np.ndarray, *, fov_deg: float = 90.0, size: int | tuple[int, int] = 256) -> dict[str, np.ndarray]:
    """Return the paper's left / front / right / rear views (yaw -90 / 0 / +90 / 180).

    ``size`` is one side of a square view, or ``(width, height)``.
    """
    w, h = (size, size) if np.isscalar(size) else size
    return {
        name: perspective(equi, yaw_deg=yaw, fov_deg=fov_deg, width=w, height=h)
        for name, yaw in VIEW_YAWS_DEG.items()
    }


def roll_columns(from_centre_deg: float, to_centre_deg: float, width: int) -> float:
    """Return how many columns content moves to the *left* when re-centring.

    A feature at compass bearing ``az`` sits at ``x = (az - from) / 360 * W + W/2``
    before and at ``x - (to - from) / 360 * W`` after, so the content moves left by
    ``(to - from) / 360 * W`` columns (wrapped into ``[0, W)``).
    """
    return float(np.mod((to_centre_deg - from_centre_deg) / 360.0 * width, width))


def roll_to_heading(
    equi: np.ndarray, from_centre_deg: float, to_centre_deg: float, *, subpixel: str = "round"
) -> np.ndarray:
    """Re-centre a panorama whose centre faces ``from_centre_deg`` onto ``to_centre_deg``.

    A yaw rotation of an equirectangular image is a horizontal roll. The roll is
    ``(to - from) / 360 * W`` columns to the left; it is exact (a permutation of
    columns) when that is an integer. Sub-pixel handling:

    - ``subpixel="round"`` (default) rounds the shift to the nearest column, so
      pixels are never resampled; the centre is off by at most half a column
      (0.18 degrees at W = 1024). Rolling by ``+d`` then ``-d`` is the identity.
    - ``subpixel="linear"`` rolls by the integer part and blends the two nearest
      columns for the fraction (a slight horizontal blur, exact centring).
    """
    equi = _check_equi(equi)
    if subpixel not in {"round", "linear"}:
        msg = f"subpixel must be 'round' or 'linear', got {subpixel!r}."
        raise ValueError(msg)
    W = equi.shape[1]
    shift = roll_columns(from_centre_deg, to_centre_deg, W)
    if subpixel == "round":
        k = int(np.rint(shift)) % W
        return np.roll(equi, -k, axis=1)
    k = int(np.floor(shift))
    frac = shift - k
    a = np.roll(equi, -k, axis=1).astype(np.float32)
    if frac == 0.0:
        return a.astype(equi.dtype)
    b = np.roll(equi, -(k + 1), axis=1).astype(np.float32)
    out = a * (1.0 - frac) + b * frac
    if np.issubdtype(equi.dtype, np.integer):
        info = np.iinfo(equi.dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(equi.dtype)
    return out.astype(equi.dtype)
