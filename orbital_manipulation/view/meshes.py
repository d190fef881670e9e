"""Small geometry for the 3D scene: viser quaternions, frames about a direction, meshes, strips."""

from __future__ import annotations

import math

import numpy as np


def wxyz_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (viser's order)."""
    R = np.asarray(R, float)
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def rotation_to_z(d) -> np.ndarray:
    """A rotation matrix whose z axis is the unit vector d."""
    z = np.asarray(d, float) / np.linalg.norm(d)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def strip(points) -> np.ndarray:
    """A polyline (N, 3) as N - 1 segments (N - 1, 2, 3)."""
    p = np.asarray(points, float)
    return np.stack([p[:-1], p[1:]], axis=1)


def cap_mesh(radius, max_polar, n_theta=12, n_phi=36):
    """Spherical cap about the bottom pole (-z), polar angle <= max_polar: vertices, faces."""
    verts = [[0.0, 0.0, -radius]]
    for i in range(1, n_theta + 1):
        th = max_polar * i / n_theta
        for j in range(n_phi):
            ph = 2 * math.pi * j / n_phi
            verts.append([radius * math.sin(th) * math.cos(ph), radius * math.sin(th) * math.sin(ph),
                          -radius * math.cos(th)])
    faces = []
    for j in range(n_phi):
        faces.append([0, 1 + j, 1 + (j + 1) % n_phi])
    for i in range(1, n_theta):
        a0, b0 = 1 + (i - 1) * n_phi, 1 + i * n_phi
        for j in range(n_phi):
            j1 = (j + 1) % n_phi
            faces += [[a0 + j, b0 + j, b0 + j1], [a0 + j, b0 + j1, a0 + j1]]
    return np.array(verts, np.float32), np.array(faces, np.uint32)


def cone_mesh(length, half_angle, n=32):
    """A cone with its apex at the origin opening along +z: vertices, faces."""
    rr = length * math.tan(half_angle)
    verts = [[0.0, 0.0, 0.0]] + [[rr * math.cos(2 * math.pi * j / n), rr * math.sin(2 * math.pi * j / n), length]
                                 for j in range(n)]
    faces = [[0, 1 + j, 1 + (j + 1) % n] for j in range(n)]
    return np.array(verts, np.float32), np.array(faces, np.uint32)
