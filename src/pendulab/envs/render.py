r"""``rgb_array`` rendering of the cart and pendulum, in plain NumPy.

Why NumPy and not pygame or matplotlib: pygame would be a new dependency, and a
matplotlib figure costs tens of milliseconds a frame. Each shape here is drawn from its
signed distance field :math:`d` (pixels; negative inside), with coverage
:math:`\mathrm{clip}(1/2 - d, 0, 1)`, which gives one-pixel anti-aliased edges; only the
shape's bounding box is evaluated, so a 600x400 frame takes about a millisecond.

Geometry (SI units, as in :mod:`pendulab.models`): the pivot rides on the cart at
``(x, 0)`` and the rod, of full length ``2 l_p``, points along ``(-sin alpha, cos alpha)``,
so its centre of mass is at ``(x - l_p sin alpha, l_p cos alpha)``: ``alpha > 0`` (counter-
clockwise) tilts it to the left, towards ``-x``. The view is fixed (it does not follow
the cart) and wide enough that the rod fits even lying flat at ``x = +/- x_threshold``.
The green band on the rail is ``|x| <= x_threshold`` and the green wedge at the pivot is
``|alpha| <= alpha_threshold``: the region that earns reward. The rod turns red when the
state is outside it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "BACKGROUND_BOTTOM", "BACKGROUND_TOP", "CART", "CART_EDGE", "PIVOT", "RAIL", "ROD",
    "ROD_OUT", "SAFE", "STOP", "TICK", "WHEEL", "CartPoleRenderer",
]

# The palette, one RGB constant per drawn element (a table of data: its lines repeat in
# shape on purpose, and tests import single colours such as ROD).
BACKGROUND_TOP = (248, 249, 251)
BACKGROUND_BOTTOM = (226, 231, 238)
RAIL = (70, 74, 82)
TICK = (150, 156, 166)
SAFE = (76, 175, 80)
STOP = (211, 47, 47)
CART = (48, 92, 150)
CART_EDGE = (28, 52, 88)
WHEEL = (40, 40, 44)
ROD = (230, 145, 40)
ROD_OUT = (211, 47, 47)
PIVOT = (245, 245, 245)


class _Canvas:
    """A float image with SDF-based anti-aliased drawing restricted to bounding boxes."""

    def __init__(self, img: np.ndarray) -> None:
        self.img = img
        self.h, self.w = img.shape[:2]

    def _box(self, x0: float, x1: float, y0: float, y1: float):
        i0, i1 = max(math.floor(y0), 0), min(math.ceil(y1) + 1, self.h)
        j0, j1 = max(math.floor(x0), 0), min(math.ceil(x1) + 1, self.w)
        if i0 >= i1 or j0 >= j1:
            return None
        py = np.arange(i0, i1, dtype=np.float32)[:, None] + 0.5
        px = np.arange(j0, j1, dtype=np.float32)[None, :] + 0.5
        return (slice(i0, i1), slice(j0, j1)), px, py

    def _blend(self, region, dist: np.ndarray, color, opacity: float) -> None:
        cov = np.clip(0.5 - dist, 0.0, 1.0) * opacity
        if not np.any(cov):
            return
        patch = self.img[region]
        patch += (np.asarray(color, dtype=np.float32) - patch) * cov[..., None]

    def segment(self, ax, ay, bx, by, radius, color, opacity=1.0) -> None:
        """Capsule: all points within ``radius`` of the segment a-b."""
        pad = radius + 1.0
        box = self._box(min(ax, bx) - pad, max(ax, bx) + pad, min(ay, by) - pad,
                        max(ay, by) + pad)
        if box is None:
            return
        region, px, py = box
        dx, dy = bx - ax, by - ay
        qx, qy = px - ax, py - ay
        L2 = dx * dx + dy * dy
        t = np.clip((qx * dx + qy * dy) / L2, 0.0, 1.0) if L2 > 0 else 0.0
        self._blend(region, np.hypot(qx - t * dx, qy - t * dy) - radius, color, opacity)

    def circle(self, cx, cy, radius, color, opacity=1.0) -> None:
        self.segment(cx, cy, cx, cy, radius, color, opacity)

    def rect(self, cx, cy, half_w, half_h, radius, color, opacity=1.0) -> None:
        """Rounded rectangle centred at (cx, cy)."""
        box = self._box(cx - half_w - 1, cx + half_w + 1, cy - half_h - 1, cy + half_h + 1)
        if box is None:
            return
        region, px, py = box
        qx = np.abs(px - cx) - (half_w - radius)
        qy = np.abs(py - cy) - (half_h - radius)
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        dist = outside + np.minimum(np.maximum(qx, qy), 0.0) - radius
        self._blend(region, dist, color, opacity)

    def wedge(self, cx, cy, radius, half_angle, color, opacity=1.0) -> None:
        """Circular sector about the upward vertical, |angle| <= half_angle."""
        if half_angle < math.pi / 2:  # the sector lies above the centre: a tighter box
            half_w = radius * math.sin(half_angle)
            box = self._box(cx - half_w - 1, cx + half_w + 1, cy - radius - 1, cy + 1)
        else:
            box = self._box(cx - radius - 1, cx + radius + 1, cy - radius - 1, cy + radius + 1)
        if box is None:
            return
        region, px, py = box
        dx, up = px - cx, cy - py
        r = np.hypot(dx, up)
        ang = np.abs(np.arctan2(dx, up))  # angle from the upward vertical
        side = r * np.sin(np.clip(ang - half_angle, -math.pi / 2, math.pi / 2))
        self._blend(region, np.maximum(r - radius, side), color, opacity)


class CartPoleRenderer:
    """Draws states ``(x, x_dot, alpha, alpha_dot)`` as ``(height, width, 3)`` uint8 images.

    The static part (background, rail, ticks, the rewarded band) is drawn once and
    copied for every frame.
    """

    def __init__(self, *, width: int = 600, height: int = 400, l_p: float = 0.3302,
                 x_threshold: float = 0.2, alpha_threshold: float = 0.2) -> None:
        self.width, self.height = int(width), int(height)
        self.rod_length = 2.0 * float(l_p)  # l_p is pivot -> centre of mass
        self.x_threshold = float(x_threshold)
        self.alpha_threshold = float(alpha_threshold)
        L = self.rod_length
        half_span = self.x_threshold + 1.1 * L
        # Fit horizontally, and vertically the rod both upright and hanging: the pivot
        # sits at 55 % of the height and the hanging rod reaches 98 %.
        self.scale = min(self.width / (2.0 * half_span), 0.43 * self.height / L)
        self.u0 = self.width / 2.0
        self.v_pivot = 0.55 * self.height
        s = self.scale
        self.cart_hw = max(0.1 * s, 0.06 * self.width)
        self.cart_hh = 0.42 * self.cart_hw
        self.rod_r = max(0.012 * s, 2.5)
        self.wheel_r = 0.32 * self.cart_hh
        self.rail_v = self.v_pivot + self.cart_hh + 1.6 * self.wheel_r
        self._background = self._draw_background()

    def _u(self, x: float) -> float:
        return self.u0 + x * self.scale

    def _draw_background(self) -> np.ndarray:
        t = np.linspace(0.0, 1.0, self.height, dtype=np.float32)[:, None, None]
        top = np.asarray(BACKGROUND_TOP, np.float32)
        bottom = np.asarray(BACKGROUND_BOTTOM, np.float32)
        img = np.broadcast_to(top + (bottom - top) * t, (self.height, self.width, 3)).copy()
        c = _Canvas(img)
        rv, hw = self.rail_v, self.cart_hw
        thick = max(0.008 * self.height, 2.0)
        c.segment(-10, rv + 2.2 * thick, self.width + 10, rv + 2.2 * thick, thick * 0.8,
                  (0, 0, 0), 0.08)  # soft shadow
        c.segment(-10, rv, self.width + 10, rv, thick, RAIL)
        span = (self.width / 2.0) / self.scale
        step = 0.1 if span < 3 else 10 ** math.floor(math.log10(span / 3))
        for k in range(-int(span / step) - 1, int(span / step) + 2):
            u = self._u(k * step)
            length = 2.6 * thick if k == 0 else 1.6 * thick
            c.segment(u, rv + thick, u, rv + thick + length, 0.6, TICK)
        u_lo, u_hi = self._u(-self.x_threshold), self._u(self.x_threshold)
        c.segment(u_lo, rv, u_hi, rv, thick * 0.55, SAFE)
        for u in (u_lo, u_hi):
            c.rect(u, rv - 0.22 * hw, 0.12 * hw, 0.22 * hw + thick, 1.5, STOP)
        return img

    def render(self, state) -> np.ndarray:
        """The image of one state (any 4-sequence; NaN or inf states draw no cart)."""
        x, _, alpha, _ = (float(v) for v in np.asarray(state, dtype=np.float64).reshape(4))
        img = self._background.copy()
        if math.isfinite(x) and math.isfinite(alpha):
            self._draw_state(_Canvas(img), x, alpha)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)

    def _draw_state(self, c: _Canvas, x: float, alpha: float) -> None:
        u, vp = self._u(x), self.v_pivot
        L = self.rod_length * self.scale
        c.wedge(u, vp, 1.04 * L, self.alpha_threshold, SAFE, 0.13)
        for side in (-1, 1):
            c.circle(u + side * 0.62 * self.cart_hw, vp + self.cart_hh, self.wheel_r * 1.6,
                     WHEEL)
        c.rect(u, vp, self.cart_hw, self.cart_hh, 0.25 * self.cart_hh, CART_EDGE)
        c.rect(u, vp, self.cart_hw - 2, self.cart_hh - 2, 0.25 * self.cart_hh, CART)
        inside = abs(x) <= self.x_threshold and abs(alpha) <= self.alpha_threshold
        tip_u, tip_v = u - L * math.sin(alpha), vp - L * math.cos(alpha)
        c.segment(u, vp, tip_u, tip_v, self.rod_r, ROD if inside else ROD_OUT)
        c.circle(u, vp, self.rod_r * 1.5, CART_EDGE)
        c.circle(u, vp, self.rod_r * 0.9, PIVOT)
