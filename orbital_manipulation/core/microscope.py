"""The microscope and the fundus grid: which fundus points the surgical microscope sees.

Model (parameters in ``cell.microscope``; docs/reference/view_and_force.md):

* The eye is a sphere of radius r about the fixed centre c. Its **pupil** is an eye-fixed
  circular opening of radius ``a = pupil_radius`` at the top of the eye: the disc of centre
  ``h e_z`` (eye frame, ``h = sqrt(r^2 - a^2)``, so its rim lies on the sphere) and normal
  ``e_z``. It rotates with the eye (world: ``c + R_e x``).
* The microscope's optical axis is vertical through c, looking down. It forms its image from
  the rays that reach its objective: from a fundus point these are the rays within the
  **view cone** of half-angle ``alpha = view_half_angle_deg`` about the world vertical (the
  cone the objective aperture subtends at the eye; the lateral field of a surgical microscope,
  some 30 mm, is wider than the eye, so the pupil is the stop that limits the view).
* A fundus point x is **visible** when its view cone meets the pupil disc: some ray from x,
  within alpha of the vertical, leaves the eye through the pupil. Straight rays (the
  BionicEyE of the paper's experiment has no cornea or lens in front: "without the face"),
  no occlusion by the instruments.

Only the microscope's up direction in the eye frame, ``u = R_e' e_z``, matters (a turn of the
eye about the vertical changes nothing). The visible region is fixed in the world; the fundus
turns with the eye, so in eye coordinates the seen region moves when the eye rotates.

Static visible cap (R_e = I): with theta the polar angle of x from the bottom pole,
x = (r sin theta, ., -r cos theta), the cone at x meets the pupil iff
``r sin theta - (h + r cos theta) tan alpha <= a``; the left side increases with theta on
[0, pi/2 + alpha], so the region is the cap theta <= theta* with

    r sin(theta* - alpha) = a cos alpha + h sin alpha,
    theta* = alpha + asin((a cos alpha + h sin alpha) / r),   area = 2 pi r^2 (1 - cos theta*).

With a = r sin(beta) and h = r cos(beta) this is simply theta* = 2 alpha + asin(a / r) (while
beta + alpha <= 90 deg); alpha = 0 gives the pupil's projection, rho <= a.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


# ---------------------------------------------------------------- the microscope
@dataclass
class Microscope:
    """The pupil (radius a at height h, eye-fixed) and the view cone (half-angle alpha) of the model above."""

    radius: float          # eye radius r
    pupil_radius: float    # a
    half_angle: float      # alpha (rad)
    rim_samples: int = 48

    @classmethod
    def from_cell(cls, cell) -> "Microscope":
        return cls(cell.radius, cell.pupil_radius, cell.view_half_angle)

    @property
    def pupil_height(self) -> float:
        """h: the pupil plane's height above c (eye frame); its rim is on the sphere."""
        return math.sqrt(self.radius ** 2 - self.pupil_radius ** 2)

    @property
    def static_cap_angle(self) -> float:
        """theta* = alpha + asin((a cos alpha + h sin alpha) / r): the static visible cap (rad)."""
        a, al, h, r = self.pupil_radius, self.half_angle, self.pupil_height, self.radius
        return al + math.asin(min(1.0, (a * math.cos(al) + h * math.sin(al)) / r))

    @property
    def static_cap_area(self) -> float:
        """2 pi r^2 (1 - cos theta*) (m^2)."""
        return 2.0 * math.pi * self.radius ** 2 * (1.0 - math.cos(self.static_cap_angle))

    def rim(self) -> np.ndarray:
        phi = np.linspace(0.0, 2.0 * math.pi, self.rim_samples, endpoint=False)
        a = self.pupil_radius
        return np.column_stack([a * np.cos(phi), a * np.sin(phi), np.full_like(phi, self.pupil_height)])

    def visible(self, x: np.ndarray, up: np.ndarray, chunk: int = 20000) -> np.ndarray:
        """Which eye-frame points x (N, 3) see the pupil within alpha of the eye-frame vertical ``up``.

        Exact test: the ray x + s up (s > 0) crosses the pupil disc (angle 0), or else the
        smallest angle between ``up`` and a ray to the pupil is reached on its rim (the angle has
        no interior minimum on a plane other than the ray's own crossing), sampled at
        ``rim_samples`` points (sag a (1 - cos(pi/K)) = 9 um at K = 48, a = 4 mm).
        """
        x = np.atleast_2d(np.asarray(x, float))
        up = np.asarray(up, float) / np.linalg.norm(up)
        h, a = self.pupil_height, self.pupil_radius
        out = np.zeros(len(x), bool)
        below = x[:, 2] < h
        if up[2] > 1e-9:
            s = (h - x[:, 2]) / up[2]
            hit = x[:, :2] + s[:, None] * up[None, :2]
            out |= below & (np.einsum("ij,ij->i", hit, hit) <= a * a)
        rim = self.rim()
        cos_a = math.cos(self.half_angle)
        uy = rim @ up
        todo = np.flatnonzero(below & ~out)
        for start in range(0, len(todo), chunk):
            idx = todo[start:start + chunk]
            xi = x[idx]
            dist2 = (rim * rim).sum(1)[None, :] - 2.0 * xi @ rim.T + (xi * xi).sum(1)[:, None]
            cosang = (uy[None, :] - (xi @ up)[:, None]) / np.sqrt(np.maximum(dist2, 1e-30))
            out[idx] = np.any(cosang >= cos_a, axis=1)
        return out


# ---------------------------------------------------------------- the fundus grid
@dataclass
class FundusGrid:
    """The fundus on an azimuthal-equidistant map about the bottom pole (eye frame).

    Map coordinates ``(X, Y) = r theta (cos phi, sin phi)`` (mm along the sphere from the
    bottom pole, like a fundus chart), a Cartesian grid of ``spacing`` out to ``max_polar_deg``.
    Cell (X, Y) stands for the fundus point ``r (sin theta cos phi, sin theta sin phi, -cos theta)``
    and the sphere area ``spacing^2 sin(theta) / theta`` (dA = r^2 sin theta dtheta dphi,
    dX dY = r^2 theta dtheta dphi). Tilting the microscope by tau relative to the eye moves the
    seen region by about 2 tau on the fundus (the chord from the pupil, inscribed angle), so the
    map reaches beyond the equator.
    """

    radius: float
    spacing: float
    max_polar_deg: float = 100.0

    def __post_init__(self):
        rmax = self.radius * math.radians(self.max_polar_deg)
        n = int(math.ceil(rmax / self.spacing))
        c = (np.arange(-n, n) + 0.5) * self.spacing
        X, Y = np.meshgrid(c, c, indexing="xy")
        self.axis = c
        self.shape = X.shape
        rho = np.hypot(X, Y)
        self.inside = rho <= rmax
        th = rho[self.inside] / self.radius
        ph = np.arctan2(Y[self.inside], X[self.inside])
        self.points = self.radius * np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
        self.weights = self.spacing ** 2 * np.where(th > 1e-12, np.sin(th) / np.maximum(th, 1e-12), 1.0)
        self.edge = rho[self.inside] >= rmax - 2 * self.spacing

    def area(self, mask) -> float:
        return float(self.weights[mask].sum())

    def image(self, mask) -> np.ndarray:
        img = np.zeros(self.shape, bool)
        img[self.inside] = mask
        return img

    def map_xy(self, x_eye) -> np.ndarray:
        """Map coordinates (m) of eye-frame points (N, 3)."""
        x = np.atleast_2d(x_eye)
        th = np.arccos(np.clip(-x[:, 2] / np.linalg.norm(x, axis=1), -1, 1))
        ph = np.arctan2(x[:, 1], x[:, 0])
        return self.radius * th[:, None] * np.column_stack([np.cos(ph), np.sin(ph)])


def axis_on_fundus(microscope, ups) -> np.ndarray:
    """Where the microscope axis through the pupil centre meets the fundus (eye frame), per up vector."""
    c0 = np.array([0.0, 0.0, microscope.pupil_height])
    out = []
    for u in ups:
        d = -np.asarray(u) / np.linalg.norm(u)
        b = c0 @ d
        s = -b + math.sqrt(max(b * b - (c0 @ c0 - microscope.radius ** 2), 0.0))
        out.append(c0 + s * d)
    return np.array(out)


def distinct_up_vectors(rotations, min_angle_deg: float = 0.1) -> np.ndarray:
    """Eye-frame microscope directions u = R_e' e_z, thinned to changes >= ``min_angle_deg``."""
    ups = []
    cmin = math.cos(math.radians(min_angle_deg))
    for R in rotations:
        u = np.asarray(R)[2, :]   # R' e_z = third row of R
        if not ups or u @ ups[-1] < cmin:
            ups.append(u / np.linalg.norm(u))
    return np.array(ups)


def accumulate(microscope: Microscope, grid: FundusGrid, ups, margin_deg: float = 1.0) -> np.ndarray:
    """Mask of grid points visible for at least one eye-frame up direction."""
    seen = np.zeros(len(grid.points), bool)
    unit = grid.points / microscope.radius
    cap = microscope.static_cap_angle
    for u in ups:
        tilt = math.acos(min(1.0, max(-1.0, float(u[2]))))
        # prefilter: the region seen with tilt tau lies within theta* + tau of -u (checked numerically
        # for tau up to 40 deg), plus a margin
        near = unit @ (-u) >= math.cos(min(math.pi, cap + tilt + math.radians(margin_deg)))
        idx = np.flatnonzero(near & ~seen)
        if idx.size:
            seen[idx] = microscope.visible(grid.points[idx], u)
    return seen
