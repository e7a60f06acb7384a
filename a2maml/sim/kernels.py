"""Compiled (numba) kernels of the simulator's hot spots, and the backend switch.

The simulator has two backends that give the same observations, byte for byte:

* ``"numpy"``: the vectorised reference (raycast.py's ``_slab`` / ``_vertical`` / ``_shade``,
  geometry.py's ``boxes_overlap`` and ``PathTable.pose``, actors.py's ``nominal_s``, the
  simulator's ``_sensor_hits``), dense over every (agent, direction, box).
* ``"numba"`` (the default): loops that visit only the boxes a ray crosses and stop at the first
  overlap, compiled on first use and cached on disk (``cache=True``).

Why the two agree bit for bit: every transcendental (cos, sin, tan, arctan2, hypot) is
evaluated by numpy in both backends, on the same arrays, and only the arithmetic after it is
compiled. That arithmetic repeats numpy's in numpy's precision (float32 where the reference's
arrays are float32, including numpy's own promotions such as the float64 ``0.1 * xface`` of
the shading), with IEEE division (``error_model="numpy"``) and no fast-math, so no fused
multiply-adds. Interpolation is numba's ``np.interp``, a facsimile of numpy's. Where two boxes
give a ray exactly the same distance, both casters take the lower box index (the reference
sorts the nearest boxes it keeps). tests/test_raycast_compiled.py checks this on random scenes
and on whole trails.

``A2MAML_SIM_BACKEND=numpy`` (or ``backend="numpy"``) selects the reference; where numba does
not import the simulator warns once and runs the reference. numba is imported, and the kernels
compiled or loaded from its cache, at the first compiled call, so a process that never steps a
simulator does not pay for it.
"""
from __future__ import annotations

import contextvars
import os
import threading
import warnings

import numpy as np

BACKENDS = ("numba", "numpy")
ENV_VAR = "A2MAML_SIM_BACKEND"

_numba = None  # the module once imported
_numba_error = None  # why it does not import (None: not tried yet)
_warned = False


def numba_available() -> bool:
    """Whether numba imports (tried once; any failure, a missing package or a broken LLVM, is no)."""
    global _numba, _numba_error
    if _numba is None and _numba_error is None:
        try:
            import numba
        except Exception as exc:  # noqa: BLE001 - whatever stops the import means the reference
            _numba_error = f"{type(exc).__name__}: {exc}"
        else:
            _numba = numba
    return _numba is not None


def resolve_backend(backend: str | None = None) -> str:
    """The backend to run: ``backend``, else ``$A2MAML_SIM_BACKEND``, else ``"numba"``;
    ``"numba"`` without an importable numba falls back to ``"numpy"`` with a one-line warning."""
    global _warned
    name = backend if backend is not None else (os.environ.get(ENV_VAR) or "numba")
    if name not in BACKENDS:
        raise ValueError(f"simulator backend must be one of {BACKENDS}, got {name!r} "
                         f"(argument backend= or ${ENV_VAR})")
    if name == "numba" and not numba_available():
        if not _warned:
            warnings.warn(f"numba does not import ({_numba_error}); the simulator runs its numpy reference "
                          f"path (the same observations, slower)", RuntimeWarning, stacklevel=2)
            _warned = True
        return "numpy"
    return name


_ACTIVE = contextvars.ContextVar("a2maml_sim_backend", default=None)


def active() -> str:
    """The backend of the simulator code running now: the innermost ``using``, else the default."""
    b = _ACTIVE.get()
    return b if b is not None else resolve_backend()


class using:
    """``with using(backend):`` the simulator code called inside (scenario sampling, the expert,
    the collision test, the poses) runs under ``backend``. ``Simulator.reset``, ``step`` and
    ``expert_brake`` enter their simulator's; code called outside them runs under the default."""

    __slots__ = ("backend", "token")

    def __init__(self, backend: str) -> None:
        self.backend = backend

    def __enter__(self) -> "using":
        self.token = _ACTIVE.set(self.backend)
        return self

    def __exit__(self, *exc) -> None:
        _ACTIVE.reset(self.token)


_INLINE = ("_crossed", "_nearest", "_hit", "_u8", "_at")  # helpers inlined into the kernels that call them
_compiled = False
_compile_lock = threading.Lock()


def _njit(fn, **opts):
    """``numba.njit(cache=True)``: compiled once, then loaded from numba's disk cache. Without a
    writable cache location numba refuses ``cache=True`` (a RuntimeError at decoration); then the
    kernel compiles once per process. IEEE division (x / 0 is inf, as numpy's), no fast-math."""
    try:
        return _numba.njit(cache=True, error_model="numpy", **opts)(fn)
    except RuntimeError:
        return _numba.njit(cache=False, error_model="numpy", **opts)(fn)


def _compile_all() -> None:
    """Replace the helpers by numba functions (the kernels' globals at their compilation) and
    wrap every kernel; numba compiles each at its first call, or loads it from its cache."""
    global _compiled
    with _compile_lock:  # two threads' first calls: one compiles
        if _compiled:
            return
        if not numba_available():
            raise RuntimeError(f"numba does not import ({_numba_error}): run the numpy backend")
        g = globals()
        for name in _INLINE:
            g[name] = _njit(g[name], inline="always")
        for k in _Kernel.all:
            k.fn = _njit(k.py)
        _compiled = True


class _Kernel:
    """A kernel compiled at its first call (``_compile_all``)."""

    all: list["_Kernel"] = []

    def __init__(self, py) -> None:
        self.py = py
        self.fn = self._first
        _Kernel.all.append(self)

    def _first(self, *args):
        _compile_all()
        return self.fn(*args)

    def __call__(self, *args):
        return self.fn(*args)


# float32 constants: a bare float literal in a numba function is float64 and would promote
_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_F2 = np.float32(2.0)
_F255 = np.float32(255.0)
_EPS = np.float32(1e-7)
_S0 = np.float32(0.3)  # shading: 0.3 + 0.6 |cos incidence| (+ 0.1 on an x face, in float64)
_S1 = np.float32(0.6)
_INF = np.float32(np.inf)
SKY_ID = -2
GROUND_ID = -1


# ----------------------------------------------------------------------------------------------
# the ray caster
def _crossed(a, d, ox, oy, dx, dy, blen, bwid, bhgt, own_b, far, tin_o, tout_o, shade_o, hgt_o, id_o):
    """Slab test of direction ``d`` of agent ``a`` against every box (raycast._slab for one
    (agent, direction)); writes the crossed boxes in index order, returns their count."""
    n = 0
    for b in range(len(blen)):
        if b == own_b:
            continue  # a sensor never sees its own body
        ddx = dx[a, d, b]
        ddy = dy[a, d, b]
        ix = _F1 / (_EPS if abs(ddx) < _EPS else ddx)
        iy = _F1 / (_EPS if abs(ddy) < _EPS else ddy)
        cx = -ox[b] * ix
        hx = (blen[b] / _F2) * abs(ix)
        cy = -oy[b] * iy
        hy = (bwid[b] / _F2) * abs(iy)
        txmin = cx - hx
        tymin = cy - hy
        tin = txmin if txmin >= tymin else tymin
        a1 = cx + hx
        a2 = cy + hy
        tout = a1 if a1 <= a2 else a2
        if not ((tin <= tout) and (tout > _F0) and (tin < far)):
            continue
        xface = txmin > tymin
        w = abs(ddx) if xface else abs(ddy)
        s = _S0 + _S1 * w  # float32, as numpy's weak Python scalars
        tin_o[n] = tin if tin >= _F0 else _F0
        tout_o[n] = tout
        shade_o[n] = np.float32(np.float64(s) + (0.1 if xface else 0.0))  # numpy: + 0.1 * bool -> float64
        hgt_o[n] = bhgt[b]
        id_o[n] = b
        n += 1
    return n


def _nearest(n, tin, tout, hgt, T, h0):
    """raycast._vertical for one ray: (horizontal distance, hit id slot or -1, top face, ground
    distance). The first of equal distances wins (the lowest box index)."""
    best = _INF
    kb = -1
    top_b = True
    for k in range(n):
        z_in = h0 + tin[k] * T
        side = (z_in >= _F0) and (z_in <= hgt[k])
        if side:
            dk = tin[k]
        else:
            d_top = (hgt[k] - h0) / T
            if (z_in > hgt[k]) and (T < _F0) and (d_top <= tout[k]):
                dk = d_top
            else:
                continue
        if dk < best:
            best = dk
            kb = k
            top_b = not side
    dg = -h0 / T if T < _F0 else _INF
    return best, kb, top_b, dg


def _hit(dbox, kb, dg, bid):
    """(distance, hit id) of one ray: the nearest box where it comes before the ground, else the
    ground where the ray falls, else the sky (raycast._vertical's choice)."""
    if dbox < dg:
        return dbox, bid[kb]
    if np.isfinite(dg):
        return dg, GROUND_ID
    return dg, SKY_ID


def _u8(v):
    """``np.clip(v, 0, 255).astype(np.uint8)`` of one float32."""
    v = v if v >= _F0 else _F0
    v = v if v <= _F255 else _F255
    return np.uint8(v)


def _cast(ax, ay, bx, by, cb, sb, dx, dy, cos_w, sin_w, own, has_rgb, has_lidar, cam_h, lidar_h,
          blen, bwid, bhgt, bcol, cam_tan, cam_sec, sky, sky_u8, fog_rgb, cam_far, lidar_tan, lidar_sec,
          lidar_cos, lidar_sin, max_range, far, img, x0, y0, res, offroad,
          rgb, cam_id, points, mask, lidar_id):
    """Every sensor of every agent (SensorRig.cast), writing into the preallocated outputs.

    ``cb``/``sb``: cos/sin of the box yaws [B]; ``dx``/``dy``: cos/sin of every world azimuth
    minus every box yaw [A, D, B]; ``cos_w``/``sin_w``: of the world azimuths [A, D] (numpy's)."""
    A = len(ax)
    B = len(blen)
    W, H = cam_tan.shape
    n_az, C = len(lidar_cos), len(lidar_tan)
    ox = np.empty(B, np.float32)
    oy = np.empty(B, np.float32)
    tin = np.empty(B, np.float32)
    tout = np.empty(B, np.float32)
    shade = np.empty(B, np.float32)
    hgt = np.empty(B, np.float32)
    bid = np.empty(B, np.int64)
    ny, nx = img.shape[0], img.shape[1]
    for a in range(A):
        if not (has_rgb[a] or has_lidar[a]):
            continue
        for b in range(B):  # the sensor origin in every box's frame
            rx = ax[a] - bx[b]
            ry = ay[a] - by[b]
            ox[b] = rx * cb[b] + ry * sb[b]
            oy[b] = -rx * sb[b] + ry * cb[b]
        if has_rgb[a]:
            h0 = cam_h[a]
            for w in range(W):
                n = _crossed(a, w, ox, oy, dx, dy, blen, bwid, bhgt, own[a], far, tin, tout, shade, hgt, bid)
                for h in range(H):
                    T = cam_tan[w, h]
                    dbox, kb, top, dg = _nearest(n, tin, tout, hgt, T, h0)
                    dist, hid = _hit(dbox, kb, dg, bid)
                    if hid == SKY_ID:  # no fog on the sky (fog 0): its colour as it is
                        cam_id[a, h, w] = SKY_ID
                        for c in range(3):
                            rgb[a, c, h, w] = sky_u8[w, h, c]
                        continue
                    dist3 = dist * cam_sec[w, h]
                    # colour in three scalars: an array here would be reloaded around every store
                    c0, c1, c2 = sky[w, h, 0], sky[w, h, 1], sky[w, h, 2]
                    if hid >= 0:
                        f = _F1 if top else shade[kb]
                        c0, c1, c2 = bcol[hid, 0] * f, bcol[hid, 1] * f, bcol[hid, 2] * f
                    elif hid == GROUND_ID and dist3 < cam_far:  # GroundMap.lookup
                        gx = ax[a] + dist * cos_w[a, w]
                        gy = ay[a] + dist * sin_w[a, w]
                        ix = np.int64(np.floor((gx - x0) / res))
                        iy = np.int64(np.floor((gy - y0) / res))
                        if 0 <= ix < nx and 0 <= iy < ny:
                            c0, c1, c2 = (np.float32(img[iy, ix, 0]), np.float32(img[iy, ix, 1]),
                                          np.float32(img[iy, ix, 2]))
                        else:
                            c0, c1, c2 = offroad[0], offroad[1], offroad[2]
                    fog = _F0
                    if hid != SKY_ID and np.isfinite(dist3):
                        q = dist3 / cam_far
                        q = q if q >= _F0 else _F0
                        q = q if q <= _F1 else _F1
                        fog = q * q
                    g1 = _F1 - fog
                    rgb[a, 0, h, w] = _u8(c0 * g1 + fog_rgb[0] * fog)
                    rgb[a, 1, h, w] = _u8(c1 * g1 + fog_rgb[1] * fog)
                    rgb[a, 2, h, w] = _u8(c2 * g1 + fog_rgb[2] * fog)
                    cam_id[a, h, w] = hid
        if has_lidar[a]:
            h0 = lidar_h[a]
            for j in range(n_az):
                n = _crossed(a, W + j, ox, oy, dx, dy, blen, bwid, bhgt, own[a], far, tin, tout, shade, hgt,
                             bid)
                for c in range(C):
                    T = lidar_tan[c]
                    dbox, kb, top, dg = _nearest(n, tin, tout, hgt, T, h0)
                    dist, hid = _hit(dbox, kb, dg, bid)
                    ok = np.isfinite(dist) and (dist * lidar_sec[c] <= max_range)
                    p = c * n_az + j
                    d = dist if ok else _F0
                    points[a, p, 0] = d * lidar_cos[j]
                    points[a, p, 1] = d * lidar_sin[j]
                    points[a, p, 2] = d * lidar_tan[c]
                    mask[a, p] = 1 if ok else 0
                    lidar_id[a, p] = hid if ok else SKY_ID


# ----------------------------------------------------------------------------------------------
# the expert's and the collision's box overlap (geometry.boxes_overlap, actors.overlap_any)
def _at(x, i, j):
    """x[i, j] of a 2-D array broadcast along its length-1 axes."""
    return x[i if x.shape[0] != 1 else 0, j if x.shape[1] != 1 else 0]


def _overlap_any(xa, ya, ca, sa, hla, hwa, xb, yb, cb, sb, hlb, hwb):
    """``geometry.boxes_overlap(...).any()`` for 2-D float64 arguments that broadcast (numpy's
    rule, along length-1 axes): the same separating-axis test in float64 and in its order of
    operations, stopping at the first overlapping pair. 1 / 0; -1 when the shapes do not
    broadcast (the caller then lets numpy raise)."""
    M, N = 1, 1
    for x in (xa, ya, ca, sa, hla, hwa, xb, yb, cb, sb, hlb, hwb):
        if x.shape[0] != 1:
            if M != 1 and x.shape[0] != M:
                return -1
            M = x.shape[0]
        if x.shape[1] != 1:
            if N != 1 and x.shape[1] != N:
                return -1
            N = x.shape[1]
    for x in (xa, ya, ca, sa, hla, hwa, xb, yb, cb, sb, hlb, hwb):
        if x.shape[0] == 0 or x.shape[1] == 0:
            return 0  # an empty broadcast: no pair
    for i in range(M):
        for j in range(N):
            xa_, ya_, ca_, sa_ = _at(xa, i, j), _at(ya, i, j), _at(ca, i, j), _at(sa, i, j)
            cb_, sb_ = _at(cb, i, j), _at(sb, i, j)
            hla_, hwa_, hlb_, hwb_ = _at(hla, i, j), _at(hwa, i, j), _at(hlb, i, j), _at(hwb, i, j)
            dx = _at(xb, i, j) - xa_
            dy = _at(yb, i, j) - ya_
            sep = False
            for k in range(4):
                if k == 0:
                    ux, uy = ca_, sa_
                elif k == 1:
                    ux, uy = -sa_, ca_
                elif k == 2:
                    ux, uy = cb_, sb_
                else:
                    ux, uy = -sb_, cb_
                proj_d = abs(dx * ux + dy * uy)
                ra = hla_ * abs(ca_ * ux + sa_ * uy) + hwa_ * abs(-sa_ * ux + ca_ * uy)
                rb = hlb_ * abs(cb_ * ux + sb_ * uy) + hwb_ * abs(-sb_ * ux + cb_ * uy)
                if proj_d > ra + rb:
                    sep = True
                    break
            if not sep:
                return 1
    return 0


# ----------------------------------------------------------------------------------------------
# poses along the paths (geometry.PathTable.pose) and the never-braking ego (actors.nominal_s)
def _pose(path_idx, s, length, offset, s_tab, x_tab, y_tab, h_tab):
    """PathTable.pose without the extrapolation past the path ends: numpy's clip, then numba's
    np.interp (a facsimile of numpy's). Flat float64 arrays (x, y, yaw, extra) and whether any
    ``extra`` (arc length beyond an end) is non-zero."""
    n = len(s)
    q = np.empty(n, np.float64)
    extra = np.empty(n, np.float64)
    beyond = False
    for i in range(n):
        L = length[path_idx[i]]
        v = s[i]
        sc = v if v > 0.0 else 0.0  # numpy's clip: max(s, 0), then min(., L), NaN aside
        sc = sc if sc < L else L
        q[i] = offset[path_idx[i]] + sc
        extra[i] = v - sc
        if extra[i] != 0.0:
            beyond = True
    return np.interp(q, s_tab, x_tab), np.interp(q, s_tab, y_tab), np.interp(q, s_tab, h_tab), extra, beyond


def _nominal_s(s0, v0, v_target, n, accel_dt, dt):
    """actors.nominal_s: ``np.r_[s0, s0 + dt * np.cumsum(np.minimum(v_target, v0 + accel_dt * j))]``
    for j = 1..n, with numpy's sequential cumulative sum."""
    out = np.empty(n + 1, np.float64)
    out[0] = s0
    acc = 0.0
    for j in range(1, n + 1):
        v = v0 + accel_dt * np.float64(j)
        v = v_target if v_target <= v else v  # np.minimum(v_target, v)
        acc = v if j == 1 else acc + v
        out[j] = s0 + dt * acc
    return out


# ----------------------------------------------------------------------------------------------
def _sensor_hits(cam_id, lidar_id, min_pixels, min_returns, hits):
    """Simulator._sensor_hits: hits[k, 0, b] = agent k's camera has >= ``min_pixels`` pixels of
    box b, hits[k, 1, b] its LiDAR >= ``min_returns`` returns. ``cam_id``/``lidar_id``: [n, rays]
    hit ids (negative: no box)."""
    n, n_boxes = hits.shape[0], hits.shape[2]
    counts = np.zeros(n_boxes, np.int64)
    for m in range(2):
        ids = cam_id if m == 0 else lidar_id
        least = min_pixels if m == 0 else min_returns
        for k in range(n):
            counts[:] = 0
            for r in range(ids.shape[1]):
                i = ids[k, r]
                if i >= 0:
                    counts[i] += 1
            for b in range(n_boxes):
                hits[k, m, b] = counts[b] >= least


cast_kernel = _Kernel(_cast)
overlap_any_kernel = _Kernel(_overlap_any)
sensor_hits_kernel = _Kernel(_sensor_hits)
pose_kernel = _Kernel(_pose)
nominal_s_kernel = _Kernel(_nominal_s)
