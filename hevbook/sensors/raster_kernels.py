"""Compiled kernels of the grid sensor: every observer's grid of one scene in one call.

The kernels compute, with numba, exactly what the numpy reference
(:func:`hevbook.sensors.grid.rasterize` and :meth:`GridSensor.observe
<hevbook.sensors.grid.GridSensor.observe>` with ``backend="numpy"``) computes: per grid pose,
footprint and row, the open interval of columns whose cells meet the footprint (the
separating-axis test of the square cell against a box, the clamped distance to a disc), with the
same floating-point operations in the same order, so the grids are identical (the tests compare
both over thousands of random scenes). What differs is where the work goes: the loops over poses,
footprints, rows and cells run compiled, only the rows a footprint can touch are visited, and the
final channels are written directly (a kind's value is max-combined into its channel, agent
footprints go to ``self``, ``allies`` and ``agent`` by the observer), so there are no per-kind
or per-agent layers to combine afterwards.

Footprints come packed, one row each, float64:

* boxes ``(N, 7)``: ``x, y, angle, half_w, half_h, kind, agent``
* discs ``(M, 5)``: ``x, y, radius, kind, agent``

(``kind`` indexes the sensor's kinds, ``agent`` is the agent index for kind ``"agent"`` and -1
otherwise); :meth:`hevbook.sensors.grid.Footprints.packed` makes them. The environments write
their moving footprints straight into such arrays.

The one operation that may differ is the cosine and sine: the kernels call the C library's,
numpy may use its own vectorised routines on some CPUs. On the machines tested (x86-64 with AVX2,
numpy 2.4.6) they agree bit for bit; where they differ in the last bit, a cell could change only
if an interval's end fell within about 1e-15 of a cell edge.

Compiled functions are cached on disk (``cache=True``): the first process compiles them (seconds;
see :func:`warm_up`), later ones load them. With ``NUMBA_CACHE_DIR`` set the cache goes there;
otherwise beside this file (``__pycache__``, which git ignores) when that folder is writable,
else to numba's user-wide cache folder (``~/.cache/numba``). Where no folder is writable at all,
the kernels are compiled in every process instead.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

#: the frames as ``observe_grids`` reads them, the first entry of its ``config``
FRAME_CODES = {"world": 0, "ego": 1, "ego_forward": 2}
#: values in a packed box row: ``x, y, angle, half_w, half_h, kind, agent``
BOX_COLUMNS = 7
#: values in a packed disc row: ``x, y, radius, kind, agent``
DISC_COLUMNS = 5


def _compiled(fn):
    """``njit(cache=True)``, or ``njit`` where no cache folder is writable."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return njit(fn)


@_compiled
def _box_spans(u, v, cos_a, sin_a, h1, h2, H, W, c_lo, c_hi):
    """Covered columns ``c_lo[r] .. c_hi[r]`` per row of a box in cell units (see
    ``hevbook.sensors.grid._box_columns``, whose operations this repeats one by one); returns
    the rows ``r0 .. r1`` written (empty rows have ``c_hi < c_lo``)."""
    ac = abs(cos_a)
    as_ = abs(sin_a)
    widen = 0.5 * (ac + as_)
    k1 = max(ac, 1e-12)
    k2 = max(as_, 1e-12)
    s0 = (np.sign(cos_a) * sin_a) / k1
    s1 = (np.sign(sin_a) * cos_a) / -k2
    w0 = (h1 + widen) / k1
    w1 = (h2 + widen) / k2
    w2 = (h1 * ac + h2 * as_) + 0.5
    ey = (h1 * as_ + h2 * ac) + 0.5
    if not (v - ey < H + 1.0 and v + ey > -1.0):  # off the grid (or not a number)
        return 0, -1
    r0 = max(int(math.floor(v - ey)) - 1, 0)
    r1 = min(int(math.ceil(v + ey)) + 1, H - 1)
    for r in range(r0, r1 + 1):
        c_lo[r], c_hi[r] = 1, 0
        dv = (r + 0.5) - v
        if not abs(dv) < ey:
            continue
        c0 = u - dv * s0
        c1 = u - dv * s1
        c2 = u - dv * 0.0
        a0, a1, a2 = c0 - w0, c1 - w1, c2 - w2
        b0, b1, b2 = c0 + w0, c1 + w1, c2 + w2
        if a0 != a0 or a1 != a1 or a2 != a2 or b0 != b0 or b1 != b1 or b2 != b2:
            continue  # numpy's max and min propagate a nan, and a nan end covers nothing
        lo = max(max(a0, a1), a2)
        hi = min(min(b0, b1), b2)
        first = math.floor(max(lo, -1.0)) + 1.0
        last = math.ceil(min(hi, float(W))) - 1.0
        if last >= first:
            c_lo[r], c_hi[r] = int(first), int(last)
    return r0, r1


@_compiled
def _disc_spans(u, v, radius, H, W, c_lo, c_hi):
    """As ``_box_spans`` for a disc (``hevbook.sensors.grid._disc_columns``)."""
    reach = radius + 0.5
    if not (v - reach < H + 1.0 and v + reach > -1.0):
        return 0, -1
    r0 = max(int(math.floor(v - reach)) - 1, 0)
    r1 = min(int(math.ceil(v + reach)) + 1, H - 1)
    r_sq = radius * radius
    for r in range(r0, r1 + 1):
        c_lo[r], c_hi[r] = 1, 0
        dv = (r + 0.5) - v
        dy = max(abs(dv) - 0.5, 0.0)
        r2 = r_sq - dy * dy
        if not r2 > 0:
            continue
        half = 0.5 + math.sqrt(r2)
        lo = u - half
        hi = u + half
        if lo != lo or hi != hi:
            continue
        first = math.floor(max(lo, -1.0)) + 1.0
        last = math.ceil(min(hi, float(W))) - 1.0
        if last >= first:
            c_lo[r], c_hi[r] = int(first), int(last)
    return r0, r1


@_compiled
def _put(grid, r0, r1, c_lo, c_hi, value):
    """Max-combine ``value`` into the covered cells of one ``(H, W)`` channel."""
    for r in range(r0, r1 + 1):
        for c in range(c_lo[r], c_hi[r] + 1):
            if grid[r, c] < value:
                grid[r, c] = value


@_compiled
def _spans(fp, is_box, ox, oy, th, up_x, up_y, cell_size, H, W, c_lo, c_hi):
    """The covered spans of footprint row ``fp`` in the grid at ``(ox, oy, th)``."""
    dx = fp[0] - ox
    dy = fp[1] - oy
    u = (dx * up_y - dy * up_x) + (W / 2 - 0.5)
    v = H / 2 - (dx * up_x + dy * up_y)
    if is_box:
        a = th - (fp[2] + np.pi / 2)
        return _box_spans(u, v, math.cos(a), math.sin(a), fp[3] / cell_size, fp[4] / cell_size,
                          H, W, c_lo, c_hi)
    return _disc_spans(u, v, fp[2] / cell_size, H, W, c_lo, c_hi)


@_compiled
def _draw_scene(out, p, parts, agents_pass, observers, config, kind_value, ox, oy, th,
                cell_size, c_lo, c_hi):
    """Draw footprints into grid ``p`` (and, in the world frame's agent pass, into every
    observer's grid): ``parts`` are the packed box and disc arrays; ``agents_pass`` 0 draws the
    non-agent kinds, 1 the agents, 2 both."""
    H, W = config[1], config[2]
    agent_kind, self_ch, allies_ch, agent_ch = config[4], config[5], config[6], config[7]
    up_x = math.cos(th) / cell_size
    up_y = math.sin(th) / cell_size
    for k in range(len(parts)):
        arr = parts[k]
        is_box = arr.shape[1] == 7
        kind_col = 5 if is_box else 3
        for i in range(arr.shape[0]):
            fp = arr[i]
            kind = int(fp[kind_col])
            if kind == agent_kind:
                if agents_pass == 0:
                    continue
                r0, r1 = _spans(fp, is_box, ox, oy, th, up_x, up_y, cell_size, H, W, c_lo, c_hi)
                if r1 < r0:
                    continue
                agent = max(int(fp[kind_col + 1]), 0)
                targets = range(observers.shape[0]) if agents_pass == 1 else range(p, p + 1)
                for q in targets:
                    if agent == observers[q]:
                        if self_ch >= 0:
                            _put(out[q, self_ch], r0, r1, c_lo, c_hi, np.float32(1.0))
                    elif allies_ch >= 0:
                        _put(out[q, allies_ch], r0, r1, c_lo, c_hi, np.float32(1.0))
                    if agent_ch >= 0:
                        _put(out[q, agent_ch], r0, r1, c_lo, c_hi, np.float32(1.0))
                continue
            if agents_pass == 1:
                continue
            channel = config[8 + kind]
            if channel < 0:
                continue
            r0, r1 = _spans(fp, is_box, ox, oy, th, up_x, up_y, cell_size, H, W, c_lo, c_hi)
            _put(out[p, channel], r0, r1, c_lo, c_hi, kind_value[kind])


@_compiled
def _copy_grid(src, dst):
    """``dst[...] = src`` for two ``(C, H, W)`` grids (a loop compiles much faster than numba's
    broadcasting assignment)."""
    for c in range(src.shape[0]):
        for r in range(src.shape[1]):
            for k in range(src.shape[2]):
                dst[c, r, k] = src[c, r, k]


@_compiled
def observe_grids(agent_poses, observers, base, static_boxes, static_discs, boxes, discs,
                  config, kind_value, geometry):
    """The grids of all observers of one scene.

    Args:
        agent_poses: ``(n_agents, 3)`` float64 agent poses ``(x, y, heading)``.
        observers: ``(P,)`` int64 agent indices to observe for.
        base: ``(C, H, W)`` float32 drawing to start the world frame's grid from (the static
            footprints drawn once), or a ``(0, H, W)`` array for none.
        static_boxes, static_discs, boxes, discs: packed footprints (module docstring); the
            static ones are drawn like the others (pass empty ones when ``base`` holds them).
        config: int64 sensor layout: frame code (``FRAME_CODES``), rows, columns, channels,
            the agent kind (-1: agents not drawn), the channels ``self``, ``allies`` and
            ``agent`` (-1: absent), then each kind's channel (-1: not drawn).
        kind_value: float32 value of each kind in its channel.
        geometry: float64 ``(cell_size, forward_offset, center_x, center_y)``.

    Returns:
        ``(P, C, H, W)`` float32 grids.
    """
    frame, H, W, C = config[0], config[1], config[2], config[3]
    cell_size, forward_offset = geometry[0], geometry[1]
    n_obs = observers.shape[0]
    out = np.zeros((n_obs, C, H, W), dtype=np.float32)
    c_lo = np.empty(H, dtype=np.int64)
    c_hi = np.empty(H, dtype=np.int64)
    parts = (static_boxes, static_discs, boxes, discs)
    if frame == 0:
        if n_obs == 0:
            return out
        ox, oy, th = geometry[2], geometry[3], np.pi / 2
        if base.shape[0] > 0:
            _copy_grid(base, out[0])
        _draw_scene(out, np.int64(0), parts, np.int64(0), observers, config, kind_value, ox, oy,
                    th, cell_size, c_lo, c_hi)
        for q in range(1, n_obs):
            _copy_grid(out[0], out[q])
        if config[4] >= 0:
            _draw_scene(out, np.int64(0), parts, np.int64(1), observers, config, kind_value, ox,
                        oy, th, cell_size, c_lo, c_hi)
        return out
    for q in range(n_obs):
        pose = agent_poses[observers[q]]
        ox, oy, th = pose[0], pose[1], pose[2]
        if frame == 2:
            ox = ox + forward_offset * math.cos(th)
            oy = oy + forward_offset * math.sin(th)
        _draw_scene(out, q, parts, np.int64(2), observers, config, kind_value, ox, oy, th,
                    cell_size, c_lo, c_hi)
    return out


def warm_up() -> dict:
    """Load (or, in a first process, compile) the kernels, and say how long it took.

    Returns:
        ``{"seconds": wall-clock seconds of the first calls, "from_cache": whether numba
        loaded the kernels from its cache rather than compiling them}`` (a second call in the
        same process takes microseconds).
    """
    start = time.perf_counter()
    config = np.array([1, 4, 4, 3, 1, 0, 1, 2, 2, 0], dtype=np.int64)
    box = np.array([[0.0, 0.0, 0.3, 0.5, 0.5, 0.0, -1.0], [1.0, 0.0, 0.0, 0.5, 0.5, 1.0, 0.0]])
    disc = np.array([[0.0, 1.0, 0.5, 0.0, -1.0]])
    observe_grids(np.zeros((1, 3)), np.zeros(1, dtype=np.int64),
                  np.zeros((0, 4, 4), dtype=np.float32), box, disc, box, disc, config,
                  np.ones(2, dtype=np.float32), np.array([1.0, 0.0, 0.0, 0.0]))
    seconds = time.perf_counter() - start
    return {"seconds": seconds, "from_cache": bool(observe_grids.stats.cache_hits)}
