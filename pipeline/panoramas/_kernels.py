"""The renderer's numba kernels: depth-buffer rasterisers and the shading pass.

Every kernel takes its inputs as a few tuples of arrays (numba compiles a
function per tuple type, as it does for plain arguments, and unpacks them for
free). The tuples, all assembled by ``render.render_panorama``:

- ``cam = (sin_az, cos_az, tanp, heading, cam_h, cam_x, cam_y)``: per column the
  sine and cosine of its compass azimuth, per row the tangent of its pitch, the
  centre column's heading in radians, the camera height, and the camera's
  position in scene metres (for world-fixed noise).
- ``frame = (zbuf, kbuf, idbuf, tbuf)``: the H x W depth buffer: distance, what
  the pixel shows (``K_*``), the index within that kind's per-panorama arrays,
  and the position along the wall (0..1) or the lateral offset in metres for a
  billboard.
- ``facades = (p_wall, p_u0, p_len, w_bld, w_len, w_nx, w_ny, w_sign_start, b_col, b_h, b_style)``:
  the pieces in view (their wall, start along it, length), every wall of the
  scene (building, length, outward normal, first sign) and every building
  (colour, height, window style).
- ``signs = (s_u0, s_u1, s_z0, s_z1, s_slot, post_sign)``: every sign board's
  extent, its slot in the atlas (-1: not packed), and the sign of each post in view.
- ``tex = (a_off, a_tw, a_th, a_mean, atlas)``: ``_signs.pack_atlas``.
- ``trees = (t_rad, t_zc, t_col)``: crown radius, centre height and colour of the trees in view.
- ``env = (ground, g_res, g_pal, sky, sky_col, sky_hor, sun, fog_m)``: the ground
  class raster and its cell size and palette, the sky dome and the dome column of
  every image column, the horizon colour, the sun direction and the haze distance.
- ``hits = (out, col_sign, col_sign_d, col_sign_rows, px_bld)``: the outputs:
  the image, per column the nearest sign, its distance and how many sign pixels
  the column shows, and per pixel the building index.

``cut_views`` is the ``panos`` stage's view cutter (any provider's panorama):
``navigation.projection.four_views`` of a panorama rolled to a heading, with
``cut_view`` sampling each view in one pass and without the rolled copy,
pixel for pixel the same.
"""

from __future__ import annotations

import numba
import numpy as np

from navigation.projection import VIEW_YAWS_DEG, four_views, roll_columns, roll_to_heading, sample_map

# What a pixel shows (``kbuf``).
K_NONE, K_WALL, K_CROWN, K_TRUNK, K_BOARD, K_POLE = 0, 1, 2, 3, 4, 5


@numba.njit(cache=True)
def _raster_walls(pieces, cam, frame, nearest):
    """Depth-buffer every front-facing wall piece into the image, column by column.

    ``pieces`` is ``(x0, y0, x1, y1, h)`` relative to the camera; ``nearest`` is
    ``(col_d, col_w)``, per column the distance and piece of the nearest wall hit (updated).
    """
    x0, y0, x1, y1, h = pieces
    sin_az, cos_az, _, heading, cam_h, _, _ = cam
    zbuf, kbuf, idbuf, tbuf = frame
    col_d, col_w = nearest
    H, W = zbuf.shape
    two_pi = 2.0 * np.pi
    for i in range(x0.size):
        ax, ay, bx, by = x0[i], y0[i], x1[i], y1[i]
        ex, ey = bx - ax, by - ay
        cpe = ax * ey - ay * ex  # cross(p0, e): negative when the camera sees the outside
        if cpe >= 0.0:
            continue
        a0 = np.arctan2(ax, ay)  # compass azimuth of the endpoints
        a1 = np.arctan2(bx, by)
        span = (a1 - a0) % two_pi
        xs = (((a0 - heading) / two_pi + 0.5) % 1.0) * W
        c_first = int(np.ceil(xs - 0.5))
        c_last = int(np.floor(xs + span / two_pi * W - 0.5))
        top_rel = h[i] - cam_h
        for cc in range(c_first, c_last + 1):
            c = cc % W
            rx, ry = sin_az[c], cos_az[c]
            den = rx * ey - ry * ex  # cross(r, e)
            if den >= 0.0:
                continue
            t = (ax * ry - ay * rx) / den
            s = cpe / den
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
            if s < 0.3:
                s = 0.3
            y_top = (0.5 - np.arctan(top_rel / s) / np.pi) * H
            y_bot = (0.5 - np.arctan(-cam_h / s) / np.pi) * H
            r0 = max(0, int(np.ceil(y_top - 0.5)))
            r1 = min(H - 1, int(np.floor(y_bot - 0.5)))
            for r in range(r0, r1 + 1):
                if s < zbuf[r, c]:
                    zbuf[r, c] = s
                    kbuf[r, c] = K_WALL
                    idbuf[r, c] = i
                    tbuf[r, c] = t
            if s < col_d[c]:
                col_d[c] = s
                col_w[c] = i


@numba.njit(cache=True)
def _raster_trees(trees, cam, frame):
    """Depth-buffer trees as camera-facing billboards: a trunk and an elliptic crown.

    ``trees`` is ``(tx, ty, rad, trunk, zc)``: position relative to the camera, crown radius,
    trunk height and crown centre height.
    """
    tx, ty, rad, trunk, zc = trees
    sin_az, cos_az, _, heading, cam_h, _, _ = cam
    zbuf, kbuf, idbuf, tbuf = frame
    H, W = zbuf.shape
    two_pi = 2.0 * np.pi
    for k in range(tx.size):
        D = np.hypot(tx[k], ty[k])
        R = rad[k]
        if D < R + 0.5:
            continue
        a = np.arctan2(tx[k], ty[k])
        half = np.arcsin(R / D)
        xs = (((a - half - heading) / two_pi + 0.5) % 1.0) * W
        c_first = int(np.ceil(xs - 0.5))
        c_last = int(np.floor(xs + 2.0 * half / two_pi * W - 0.5))
        for cc in range(c_first, c_last + 1):
            c = cc % W
            # Lateral offset and depth of the column's ray at the tree.
            o = tx[k] * cos_az[c] - ty[k] * sin_az[c]
            s = tx[k] * sin_az[c] + ty[k] * cos_az[c]
            if s <= 0.3 or abs(o) >= R:
                continue
            hh = np.sqrt(R * R - o * o)
            d = s - 0.6 * hh
            r0 = max(0, int(np.ceil((0.5 - np.arctan((zc[k] + hh - cam_h) / d) / np.pi) * H - 0.5)))
            r1 = min(H - 1, int(np.floor((0.5 - np.arctan((zc[k] - 0.85 * hh - cam_h) / d) / np.pi) * H - 0.5)))
            for r in range(r0, r1 + 1):
                if d < zbuf[r, c]:
                    zbuf[r, c] = d
                    kbuf[r, c] = K_CROWN
                    idbuf[r, c] = k
                    tbuf[r, c] = o
            tr = 0.12 + 0.05 * R
            if abs(o) < tr:
                r0 = max(0, int(np.ceil((0.5 - np.arctan((zc[k] - 0.3 * R - cam_h) / s) / np.pi) * H - 0.5)))
                r1 = min(H - 1, int(np.floor((0.5 - np.arctan(-cam_h / s) / np.pi) * H - 0.5)))
                for r in range(r0, r1 + 1):
                    if s < zbuf[r, c]:
                        zbuf[r, c] = s
                        kbuf[r, c] = K_TRUNK
                        idbuf[r, c] = k
                        tbuf[r, c] = o


@numba.njit(cache=True)
def _raster_posts(posts, cam, frame):
    """Depth-buffer freestanding sign boards: camera-facing billboards on one or two poles.

    ``posts`` is ``(px, py, u0, u1, z0, z1)``: the post relative to the camera, the
    board's lateral extent around it and its bottom and top heights.
    """
    px, py, u0, u1, z0, z1 = posts
    sin_az, cos_az, _, heading, cam_h, _, _ = cam
    zbuf, kbuf, idbuf, tbuf = frame
    H, W = zbuf.shape
    two_pi = 2.0 * np.pi
    for k in range(px.size):
        D = np.hypot(px[k], py[k])
        if D < 1.0:
            continue
        a = np.arctan2(px[k], py[k])
        half = np.arctan(max(-u0[k], u1[k]) / D)
        xs = (((a - half - heading) / two_pi + 0.5) % 1.0) * W
        c_first = int(np.ceil(xs - 0.5))
        c_last = int(np.floor(xs + 2.0 * half / two_pi * W - 0.5))
        legs = 0.4 * (u1[k] - u0[k]) if u1[k] - u0[k] > 2.5 else 0.0
        for cc in range(c_first, c_last + 1):
            c = cc % W
            cosd = px[k] * sin_az[c] / D + py[k] * cos_az[c] / D  # cos of the angle off the board centre
            if cosd <= 0.1:
                continue
            s = D / cosd  # where the ray meets the board's plane
            o = (px[k] * cos_az[c] - py[k] * sin_az[c]) / D * -s  # lateral position on the board
            if o < u0[k] or o >= u1[k]:
                continue
            r0 = max(0, int(np.ceil((0.5 - np.arctan((z1[k] - cam_h) / s) / np.pi) * H - 0.5)))
            r1 = min(H - 1, int(np.floor((0.5 - np.arctan((z0[k] - cam_h) / s) / np.pi) * H - 0.5)))
            for r in range(r0, r1 + 1):
                if s < zbuf[r, c]:
                    zbuf[r, c] = s
                    kbuf[r, c] = K_BOARD
                    idbuf[r, c] = k
                    tbuf[r, c] = o
            if abs(abs(o) - legs) < 0.05:
                r0 = r1 + 1
                r1 = min(H - 1, int(np.floor((0.5 - np.arctan(-cam_h / s) / np.pi) * H - 0.5)))
                for r in range(max(0, r0), r1 + 1):
                    if s < zbuf[r, c]:
                        zbuf[r, c] = s
                        kbuf[r, c] = K_POLE
                        idbuf[r, c] = k
                        tbuf[r, c] = o


@numba.njit(cache=True, inline="always")
def _sign_rgb(q, fx, fy, foot, tex, sh):
    """Sample sign texture ``q`` at (fx, fy) in [0, 1); pick the level by the pixel footprint.

    ``tex`` is ``_signs.pack_atlas``'s ``(a_off, a_tw, a_th, a_mean, atlas)``; ``sh`` is the
    board's height in metres and ``foot`` a pixel's footprint there.
    """
    a_off, a_tw, a_th, a_mean, atlas = tex
    texel = sh / a_th[q, 0]
    lvl = 0 if foot < 1.6 * texel else 1
    tw = a_tw[q, lvl]
    th = a_th[q, lvl]
    tx = min(tw - 1, max(0, int(fx * tw)))
    ty = min(th - 1, max(0, int(fy * th)))
    o = a_off[q, lvl] + (ty * tw + tx) * 3
    blend = min(1.0, max(0.0, (foot / texel - 4.0) / 4.0))  # beyond legibility: its mean colour
    return (_mix(atlas[o] / 255.0, a_mean[q, 0], blend),
            _mix(atlas[o + 1] / 255.0, a_mean[q, 1], blend),
            _mix(atlas[o + 2] / 255.0, a_mean[q, 2], blend))


@numba.njit(cache=True)
def _raster_ground(img, segments, value, res):
    """Paint capsules (segments with a half width) into a camera-centred raster, keeping the max value.

    ``segments`` is ``(x0, y0, x1, y1, half_w)`` relative to the camera; ``res`` is the cell size in metres.
    """
    x0, y0, x1, y1, half_w = segments
    N = img.shape[0]
    c0 = N / 2.0
    for i in range(x0.size):
        ax, ay, bx, by, hw = x0[i], y0[i], x1[i], y1[i], half_w[i]
        if hw <= 0.0:
            continue
        ex, ey = bx - ax, by - ay
        ll = ex * ex + ey * ey
        j0 = max(0, int(np.floor((min(ax, bx) - hw) / res + c0)))
        j1 = min(N - 1, int(np.floor((max(ax, bx) + hw) / res + c0)))
        i0 = max(0, int(np.floor(c0 - (max(ay, by) + hw) / res)))
        i1 = min(N - 1, int(np.floor(c0 - (min(ay, by) - hw) / res)))
        for ii in range(i0, i1 + 1):
            py = (c0 - ii - 0.5) * res
            for jj in range(j0, j1 + 1):
                px = (jj + 0.5 - c0) * res
                t = 0.0
                if ll > 0.0:
                    t = ((px - ax) * ex + (py - ay) * ey) / ll
                    t = min(1.0, max(0.0, t))
                dx = px - ax - t * ex
                dy = py - ay - t * ey
                if dx * dx + dy * dy <= hw * hw and img[ii, jj] < value:
                    img[ii, jj] = value


@numba.njit(cache=True)
def _hash2(ix, iy, seed):
    """Integer hash of a grid cell to [0, 1)."""
    h = (ix * 374761393 + iy * 668265263 + seed * 1442695041) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return (h & 0xFFFF) / 65536.0


@numba.njit(cache=True)
def _value_noise(x, y, seed):
    """Bilinearly interpolated lattice noise in [0, 1), smooth across cells."""
    ix = int(np.floor(x))
    iy = int(np.floor(y))
    fx = x - ix
    fy = y - iy
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    a = _hash2(ix, iy, seed)
    b = _hash2(ix + 1, iy, seed)
    c = _hash2(ix, iy + 1, seed)
    d = _hash2(ix + 1, iy + 1, seed)
    return (a + (b - a) * fx) * (1.0 - fy) + (c + (d - c) * fx) * fy


@numba.njit(cache=True)
def _mix(a, b, t):
    """Linear blend from ``a`` (t = 0) to ``b`` (t = 1)."""
    return a + (b - a) * t


@numba.njit(cache=True, inline="always")
def _window(u, z, L, hb, b, b_style):
    """Where (u, z) falls in building ``b``'s window grid on a wall ``L`` m long, ``hb`` m tall.

    Windows sit on a grid in the wall's own (u, z) metres, shop fronts on the
    ground floor. Returns ``(glass, frame, area, tint)``: 1 on glass, 1 on a
    window frame, the glass share of the grid cell (for the far-away average)
    and a per-window reflection tint.
    """
    storey = b_style[b, 0]
    spacing = b_style[b, 1]
    ww = b_style[b, 2]
    wh = b_style[b, 3]
    ncol = np.floor(L / spacing)
    glass = 0.0
    frame = 0.0
    area = 0.0
    tint = 1.0
    if ncol >= 1.0 and hb >= 4.0:
        lu = u - (L - ncol * spacing) / 2.0
        if lu >= 0.0 and lu < ncol * spacing:
            ci = np.floor(lu / spacing)
            du = abs(lu - (ci + 0.5) * spacing)
            kf = np.floor(z / storey)
            dz = z - (kf + 0.55) * storey
            if kf == 0.0:  # shop fronts on the ground floor
                hw = 0.4 * spacing
                hz = 0.31 * storey
                dz = z - 0.45 * storey
                area = 0.8 * 0.62
            else:
                hw = ww * spacing / 2.0
                hz = wh * storey / 2.0
                area = ww * wh
                if z >= hb - 0.6:
                    hw = 0.0
            if du < hw and abs(dz) < hz:
                glass = 1.0
                if du > hw - 0.09 or abs(dz) > hz - 0.09:
                    frame = 1.0
                tint = 0.8 + 0.45 * _hash2(int(ci), int(kf), b)
    return glass, frame, area, tint


@numba.njit(cache=True, inline="always")
def _facade_rgb(w, b, u, z, foot, tp, facades, sun):
    """The lit colour of wall ``w`` of building ``b`` at (u, z), and its Lambert term.

    ``foot`` is a pixel's footprint on the wall in metres and ``tp`` the tangent of
    the pixel's pitch (the sky the glass reflects). Returns ``(r, g, b, lam)``.
    """
    _, _, _, _, w_len, w_nx, w_ny, _, b_col, b_h, b_style = facades
    hb = b_h[b]
    lam = w_nx[w] * sun[0] + w_ny[w] * sun[1]
    if lam < 0.0:
        lam = 0.0
    shade = 0.58 + 0.42 * lam
    cr = b_col[b, 0]
    cg = b_col[b, 1]
    cb = b_col[b, 2]
    glass, frame, area, tint = _window(u, z, w_len[w], hb, b, b_style)
    # Far away the pattern is below a pixel: fade to its average.
    fade = min(1.0, max(0.0, (foot - 0.12) / 0.3))
    gw = glass * (1.0 - fade) + area * fade
    refl = (0.5 - 0.5 * tp) * tint
    gr, gg, gb = 0.2 + 0.16 * refl, 0.25 + 0.18 * refl, 0.32 + 0.22 * refl
    if frame > 0.0 and fade < 1.0:
        gr, gg, gb = 0.82, 0.81, 0.78
    cr = _mix(cr, gr, gw)
    cg = _mix(cg, gg, gw)
    cb = _mix(cb, gb, gw)
    if z > hb - 0.35 or z < 0.35:  # cornice and plinth
        cr *= 0.72
        cg *= 0.72
        cb *= 0.72
    occl = 0.86 + 0.14 * min(1.0, z / 4.0)  # a little darker near the ground
    shade *= occl
    cr *= shade
    cg *= shade
    cb *= shade
    return cr, cg, cb, lam


@numba.njit(cache=True, inline="always")
def _wall_sign_at(j0, j1, u, z, signs):
    """The first of signs ``j0 .. j1 - 1`` (one wall's) covering (u, z), or -1 (also when it is not packed)."""
    s_u0, s_u1, s_z0, s_z1, s_slot, _ = signs
    for j in range(j0, j1):
        if u >= s_u0[j] and u < s_u1[j] and z >= s_z0[j] and z < s_z1[j]:
            if s_slot[j] < 0:
                return -1
            return j
    return -1


@numba.njit(cache=True, inline="always")
def _sign_sample(j, u, z, foot, signs, tex):
    """The texture colour of sign ``j`` at ``u`` along it and ``z`` above the ground."""
    s_u0, s_u1, s_z0, s_z1, s_slot, _ = signs
    return _sign_rgb(s_slot[j], (u - s_u0[j]) / (s_u1[j] - s_u0[j]), (s_z1[j] - z) / (s_z1[j] - s_z0[j]),
                     foot, tex, s_z1[j] - s_z0[j])


@numba.njit(cache=True, inline="always")
def _note_sign(c, j, s, hits):
    """Count a sign pixel in column ``c`` and keep sign ``j`` when it is the column's nearest."""
    _, col_sign, col_sign_d, col_sign_rows, _ = hits
    if s < col_sign_d[c]:
        col_sign_d[c] = s
        col_sign[c] = j
    col_sign_rows[c] += 1


@numba.njit(cache=True, inline="always")
def _tree_rgb(kind, k, z, o, trees):
    """The colour of tree ``k`` at height ``z`` and lateral offset ``o``: its trunk or its leafy crown."""
    t_rad, t_zc, t_col = trees
    if kind == K_TRUNK:
        side = 0.75 + 0.25 * (o / (0.12 + 0.05 * t_rad[k]))
        return 0.36 * side, 0.27 * side, 0.19 * side
    R = t_rad[k]
    ny = (z - t_zc[k]) / R
    nx = o / R
    light = 0.62 + 0.3 * ny + 0.12 * nx
    leaf = 0.72 + 0.28 * _value_noise(o * 2.5, z * 2.5, k) + 0.22 * _value_noise(o * 7.0, z * 7.0, k + 1)
    f = light * leaf
    return t_col[k, 0] * f, t_col[k, 1] * f, t_col[k, 2] * f


@numba.njit(cache=True, inline="always")
def _value_noise_memo(x, y, seed, memo):
    """``_value_noise(x, y, seed)``, keeping the last lattice cell's four hashes in ``memo``.

    ``memo`` is ``(ix, iy, a, b, c, d)`` as float64 (start with ``ix`` nan);
    neighbouring pixels mostly fall in the same cell, so most calls hash nothing.
    The value is the same as ``_value_noise``'s.
    """
    ix = int(np.floor(x))
    iy = int(np.floor(y))
    fx = x - ix
    fy = y - iy
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    if not (memo[0] == ix and memo[1] == iy):
        memo[0] = ix
        memo[1] = iy
        memo[2] = _hash2(ix, iy, seed)
        memo[3] = _hash2(ix + 1, iy, seed)
        memo[4] = _hash2(ix, iy + 1, seed)
        memo[5] = _hash2(ix + 1, iy + 1, seed)
    a = memo[2]
    b = memo[3]
    c = memo[4]
    d = memo[5]
    return (a + (b - a) * fx) * (1.0 - fy) + (c + (d - c) * fx) * fy


@numba.njit(cache=True, inline="always")
def _ground_rgb(c, g, amp, cam, env, memo):
    """The street surface seen by column ``c`` on a row whose ray meets the ground ``g`` metres away.

    ``amp`` is the row's grain amplitude and ``memo`` the noise's cell memo
    (``_value_noise_memo``); returns ``(r, g, b)``.
    """
    sin_az, cos_az, _, _, _, cam_x, cam_y = cam
    ground, g_res, g_pal, _, _, _, _, _ = env
    N = ground.shape[0]
    g0 = N / 2.0
    cr = 0.0
    cg = 0.0
    cb = 0.0
    gx = g * sin_az[c]
    gy = g * cos_az[c]
    # Bilinear blend of the four nearest raster cells: smooth kerbs.
    fx = gx / g_res + g0 - 0.5
    fy = g0 - gy / g_res - 0.5
    j0 = int(np.floor(fx))
    i0 = int(np.floor(fy))
    wx = fx - j0
    wy = fy - i0
    for di in range(2):
        for dj in range(2):
            ii = i0 + di
            jj = j0 + dj
            cls = 0
            if ii >= 0 and ii < N and jj >= 0 and jj < N:
                cls = ground[ii, jj]
            wgt = (wy if di == 1 else 1.0 - wy) * (wx if dj == 1 else 1.0 - wx)
            cr += wgt * g_pal[cls, 0]
            cg += wgt * g_pal[cls, 1]
            cb += wgt * g_pal[cls, 2]
    if amp > 0.0:  # smooth value noise in world metres: the grain of the surface
        n = _value_noise_memo((cam_x + gx) * 2.5, (cam_y + gy) * 2.5, 7, memo) - 0.5
        cr += amp * n
        cg += amp * n
        cb += amp * n
    return cr, cg, cb


@numba.njit(cache=True)
def _shade(hits, frame, cam, facades, signs, tex, trees, env):
    """Colour every pixel from what the depth buffer says it shows (see the module docstring for the tuples).

    Walls get their façade (windows, cornice, Lambert shade from the sun) with
    the wall's signs on top, trees their trunk or crown, posts their board and
    legs, the ground the street raster, all hazed towards the horizon colour
    with distance; the sky comes from the precomputed dome.
    """
    out, _, _, _, px_bld = hits
    zbuf, kbuf, idbuf, tbuf = frame
    _, _, tanp, _, cam_h, _, _ = cam
    p_wall, p_u0, p_len, w_bld, _, _, _, w_sign_start, _, _, _ = facades
    post_sign = signs[5]
    _, _, _, sky, sky_col, sky_hor, sun, fog_m = env
    H, W = zbuf.shape
    px_m = 2.0 * np.pi / W  # angular size of a pixel, radians
    memo = np.full(6, np.nan)  # the ground grain's last noise cell
    for r in range(H):
        tp = tanp[r]
        # Below the horizon every column of the row meets the ground at the same distance:
        # its haze and grain amplitude are the row's.
        g_row = 0.0
        g_fog = 0.0
        g_amp = 0.0
        if tp < 0.0:
            g_row = -cam_h / tp
            g_fog = 1.0 - np.exp(-g_row / fog_m)
            g_amp = 0.05 * max(0.0, 1.0 - g_row * px_m / 0.15)
        for c in range(W):
            kind = kbuf[r, c]
            pid = idbuf[r, c]
            s = zbuf[r, c]
            cr = 0.0
            cg = 0.0
            cb = 0.0
            dist = 0.0
            on_ground = False
            px_bld[r, c] = -1
            if kind == K_WALL:  # ---- a wall, and maybe a sign on it
                w = p_wall[pid]
                b = w_bld[w]
                px_bld[r, c] = b
                u = p_u0[pid] + tbuf[r, c] * p_len[pid]
                z = cam_h + s * tp
                foot = s * px_m  # metres per pixel at this distance
                cr, cg, cb, lam = _facade_rgb(w, b, u, z, foot, tp, facades, sun)
                j = _wall_sign_at(w_sign_start[w], w_sign_start[w + 1], u, z, signs)
                if j >= 0:
                    sr, sg, sb = _sign_sample(j, u, z, foot, signs, tex)
                    lit = 0.86 + 0.14 * lam
                    cr, cg, cb = sr * lit, sg * lit, sb * lit
                    _note_sign(c, j, s, hits)
                dist = s
            elif kind == K_CROWN or kind == K_TRUNK:  # ---- a tree
                cr, cg, cb = _tree_rgb(kind, pid, cam_h + s * tp, tbuf[r, c], trees)
                dist = s
            elif kind == K_BOARD:  # ---- a freestanding sign board
                j = post_sign[pid]
                if signs[4][j] >= 0:
                    cr, cg, cb = _sign_sample(j, tbuf[r, c], cam_h + s * tp, s * px_m, signs, tex)
                    cr *= 0.95
                    cg *= 0.95
                    cb *= 0.95
                    _note_sign(c, j, s, hits)
                dist = s
            elif kind == K_POLE:  # ---- a sign post's leg
                cr, cg, cb = 0.22, 0.23, 0.24
                dist = s
            elif tp < 0.0:  # ---- the ground
                cr, cg, cb = _ground_rgb(c, g_row, g_amp, cam, env, memo)
                on_ground = True
            else:  # ---- the sky: a precomputed dome, fixed to compass directions
                q = sky_col[c]
                out[r, c, 0] = sky[r, q, 0]
                out[r, c, 1] = sky[r, q, 1]
                out[r, c, 2] = sky[r, q, 2]
                continue
            f = g_fog if on_ground else 1.0 - np.exp(-dist / fog_m)
            cr = _mix(cr, sky_hor[0], f)
            cg = _mix(cg, sky_hor[1], f)
            cb = _mix(cb, sky_hor[2], f)
            out[r, c, 0] = min(255.0, max(0.0, cr * 255.0 + 0.5))
            out[r, c, 1] = min(255.0, max(0.0, cg * 255.0 + 0.5))
            out[r, c, 2] = min(255.0, max(0.0, cb * 255.0 + 0.5))


@numba.njit(cache=True)
def cut_view(equi, shift, smap, out):
    """Sample a perspective view of ``equi`` rolled ``shift`` columns to the left, into ``out``.

    ``equi`` is H x W x 3 uint8 (C-contiguous, as ``out``) and ``smap`` the bilinear map of one view geometry,
    ``navigation.projection.sample_map``'s ``(x0, x1, y0, y1, wx, wy)``. The
    result equals ``projection._bilinear(np.roll(equi, -shift, axis=1), *smap)``
    bit for bit: the same float32 operations in the same order, rounded half to even.
    """
    x0, x1, y0, y1, wx, wy = smap
    W = equi.shape[1]
    C = 3  # a constant: the channel loop unrolls (a third faster than equi.shape[2])
    src = equi.reshape(-1)  # flat offsets: a third of the index arithmetic of equi[r, c, k]
    dst = out.reshape(-1)
    one = np.float32(1.0)
    lo = np.float32(0.0)
    hi = np.float32(255.0)
    q = 0
    for i in range(x0.shape[0]):
        for j in range(x0.shape[1]):
            a = x0[i, j] + shift  # both in [0, W): one wrap at most
            if a >= W:
                a -= W
            b = x1[i, j] + shift
            if b >= W:
                b -= W
            p00 = (y0[i, j] * W + a) * C
            p01 = (y0[i, j] * W + b) * C
            p10 = (y1[i, j] * W + a) * C
            p11 = (y1[i, j] * W + b) * C
            fx = wx[i, j, 0]
            fy = wy[i, j, 0]
            gx = one - fx
            gy = one - fy
            for k in range(C):
                top = np.float32(src[p00 + k]) * gx + np.float32(src[p01 + k]) * fx
                bot = np.float32(src[p10 + k]) * gx + np.float32(src[p11 + k]) * fx
                dst[q + k] = np.uint8(min(hi, max(lo, np.rint(top * gy + bot * fy))))
            q += C


def cut_views(equi: np.ndarray, from_centre_deg: float, to_centre_deg: float, *, fov_deg: float,
              size: int) -> dict[str, np.ndarray]:
    """The four views at ``to_centre_deg`` of a panorama centred on ``from_centre_deg``.

    The same pixels as ``four_views(roll_to_heading(equi, from, to), ...)``,
    cut in one numba pass per view from the panorama itself (``cut_view``:
    the roll is an offset of the sampling map), about 7x faster.
    """
    if equi.ndim != 3 or equi.shape[2] != 3 or equi.dtype != np.uint8 or not 0.0 < fov_deg < 180.0:
        return four_views(roll_to_heading(equi, from_centre_deg=from_centre_deg, to_centre_deg=to_centre_deg),
                          fov_deg=fov_deg, size=size)
    H, W = equi.shape[:2]
    shift = int(np.rint(roll_columns(from_centre_deg, to_centre_deg, W))) % W  # as roll_to_heading rounds it
    src = np.ascontiguousarray(equi)
    views = {}
    for name, yaw in VIEW_YAWS_DEG.items():
        views[name] = np.empty((size, size, 3), np.uint8)
        cut_view(src, shift, sample_map(W, H, yaw, 0.0, float(fov_deg), size, size), views[name])
    return views
