"""The microscope panel: the fundus as the surgeon sees it through the pupil, as an RGB image."""

from __future__ import annotations

import math

import numpy as np

from orbital_manipulation.core.microscope import FundusGrid, Microscope, accumulate


class MicroscopePanel:
    """What the surgeon sees through the pupil, as an RGB image (top view of the fundus).

    Pixel (X, Y) (world, relative to c, |(X, Y)| < r) stands for the fundus point straight below
    it on the lower hemisphere, w = (X, Y, -sqrt(r^2 - X^2 - Y^2)); in eye coordinates
    e = R_e' w. Colours: never seen dark red; seen so far at the start pose (the static cap,
    R_e = I) dim orange; the extra region opened so far (seen at some earlier eye pose, outside
    the static cap) green; visible now bright. Visibility is ``core.microscope``'s
    ``Microscope.visible`` and its ``FundusGrid`` accumulates what was seen.
    """

    def __init__(self, cell, pixels: int = 160, grid_mm: float = 0.25):
        self.micro = Microscope.from_cell(cell)
        self.grid = FundusGrid(cell.radius, grid_mm * 1e-3)
        self.r = cell.radius
        self.center = np.asarray(cell.center, float)
        self.n = int(pixels)
        ax = (np.arange(self.n) + 0.5) / self.n * 2.0 - 1.0
        X, Y = np.meshgrid(ax * self.r, -ax * self.r, indexing="xy")    # row 0 = +y (image up)
        rho2 = X ** 2 + Y ** 2
        self.disc = rho2 < (0.995 * self.r) ** 2
        self.w = np.column_stack([X[self.disc], Y[self.disc], -np.sqrt(self.r ** 2 - rho2[self.disc])])
        # grid index of every grid cell, to look up "seen" per pixel
        self._cell_index = np.full(self.grid.shape, -1, int)
        self._cell_index[self.grid.inside] = np.arange(int(self.grid.inside.sum()))
        self.static = self.micro.visible(self.grid.points, np.array([0.0, 0.0, 1.0]))
        self.seen = self.static.copy()
        self._last_up = None
        self._base = None
        self.extra_area = 0.0

    def _grid_lookup(self, e) -> np.ndarray:
        xy = self.grid.map_xy(e)
        n = self.grid.shape[0]
        ij = np.floor((xy - self.grid.axis[0]) / self.grid.spacing + 0.5).astype(int)
        ix, iy = np.clip(ij[:, 0], 0, n - 1), np.clip(ij[:, 1], 0, n - 1)
        return self._cell_index[iy, ix]

    def observe(self, R) -> bool:
        """Accumulate what is visible at eye rotation R; True if the eye moved (image changes)."""
        R = np.asarray(R, float)
        up = R[2, :] / np.linalg.norm(R[2, :])
        if self._last_up is not None and up @ self._last_up >= math.cos(math.radians(0.05)):
            return False
        self._last_up = up
        self.seen |= accumulate(self.micro, self.grid, [up])
        self.extra_area = self.grid.area(self.seen & ~self.static)
        e = self.w @ R               # rows: R' w
        idx = self._grid_lookup(e)
        ok = idx >= 0
        seen = np.zeros(len(e), bool)
        static = np.zeros(len(e), bool)
        seen[ok], static[ok] = self.seen[idx[ok]], self.static[idx[ok]]
        now = self.micro.visible(e, up)
        col = np.empty((len(e), 3), np.uint8)
        col[:] = (70, 12, 8)
        col[seen & static] = (150, 70, 25)
        col[seen & ~static] = (40, 150, 60)
        col[now] = (255, 150, 70)
        col[now & ~static] = (140, 255, 140)
        img = np.zeros((self.n, self.n, 3), np.uint8)
        img[self.disc] = col
        self._base = img
        return True

    def image(self, R, tips=()) -> np.ndarray:
        """The panel image at eye rotation R with the instrument tips (world) drawn as dots."""
        self.observe(R)
        img = self._base.copy()
        for p, rgb in tips:
            if p is None:
                continue
            x, y = (np.asarray(p, float) - self.center)[:2]
            u = (x / self.r + 1.0) / 2.0 * self.n
            v = (1.0 - y / self.r) / 2.0 * self.n
            yy, xx = np.ogrid[:self.n, :self.n]
            img[(xx - u) ** 2 + (yy - v) ** 2 <= (self.n / 40.0) ** 2] = rgb
        return img


def img_html(img: np.ndarray, width_px: int = 240) -> str:
    """An RGB array as an inline PNG <img>."""
    import base64
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG")
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return (f'<img alt="microscope view" src="data:image/png;base64,{data}" '
            f'style="width:{width_px}px;image-rendering:pixelated;border-radius:50%"/>')

