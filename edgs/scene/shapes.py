"""The pieces of the generated world: a solid (3D) texture, spheres and oriented boxes.

Each primitive answers the queries the world needs: ray intersection (numpy; the fast numba
ray caster is edgs.scene.raycast), outward normals, unsigned distance, area and uniform
samples of its surface, and its bounding box. Coordinates are world units, arrays (N, 3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

EPS = 1e-6  # rays start this far along (world units): no self-hits at t = 0


# -- texture --------------------------------------------------------------------------
@dataclass
class SolidTexture:
    """Colour as a function of the 3D surface point (view independent).

    colour(p) = base + 0.5 * tanh(sum_k A_k * sin(2 pi f_k d_k . p + phi_k + kappa_k w(p)))
    with a low-frequency warp w(p) = sum_j sin(2 pi g_j e_j . p + psi_j).
    """

    directions: np.ndarray  # (K, 3) unit
    frequencies: np.ndarray  # (K,) cycles per world unit
    phases: np.ndarray  # (K,)
    warp_gain: np.ndarray  # (K,)
    mixing: np.ndarray  # (K, 3) colour weights per sinusoid
    base: np.ndarray  # (3,)
    warp_directions: np.ndarray  # (J, 3)
    warp_frequencies: np.ndarray  # (J,)
    warp_phases: np.ndarray  # (J,)

    @classmethod
    def random(cls, rng: np.random.Generator, n_terms: int = 24, f_min: float = 0.6, f_max: float = 9.0) -> "SolidTexture":
        def unit(n):
            v = rng.normal(size=(n, 3))
            return v / np.linalg.norm(v, axis=1, keepdims=True)

        freqs = np.exp(rng.uniform(math.log(f_min), math.log(f_max), n_terms))
        amplitude = 1.6 / np.sqrt(n_terms) * (freqs / f_min) ** -0.25
        mixing = rng.normal(size=(n_terms, 3)) * amplitude[:, None]
        n_warp = 4
        return cls(
            directions=unit(n_terms),
            frequencies=freqs,
            phases=rng.uniform(0, 2 * np.pi, n_terms),
            warp_gain=rng.uniform(0.0, 2.5, n_terms),
            mixing=mixing,
            base=rng.uniform(0.25, 0.75, 3),
            warp_directions=unit(n_warp),
            warp_frequencies=rng.uniform(0.2, 0.8, n_warp),
            warp_phases=rng.uniform(0, 2 * np.pi, n_warp),
        )

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(M, 3) world points -> (M, 3) float64 RGB in [0, 1].

        The sinusoid sum runs in float32 (5x faster; colours change by < 1e-5).
        """
        p = np.asarray(points, dtype=np.float64)
        warp = np.sin(2 * np.pi * (p @ self.warp_directions.T) * self.warp_frequencies + self.warp_phases).sum(1)
        waves = (self.directions * (2 * np.pi * self.frequencies)[:, None]).T.astype(np.float32)
        arg = p.astype(np.float32) @ waves
        arg += self.phases.astype(np.float32)
        arg += warp.astype(np.float32)[:, None] * self.warp_gain.astype(np.float32)
        np.sin(arg, out=arg)
        value = arg @ self.mixing.astype(np.float32)
        return np.clip(self.base + 0.5 * np.tanh(value.astype(np.float64)), 0.0, 1.0)


# -- primitives -------------------------------------------------------------------------
@dataclass
class Sphere:
    """Sphere of `radius` around `center` (3,)."""

    center: np.ndarray
    radius: float

    def intersect(self, origins, directions):
        """Nearest t > EPS (N,) along unit directions (N, 3) from origins (N, 3); inf where missed."""
        oc = origins - self.center
        b = np.einsum("ij,ij->i", oc, directions)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius**2
        disc = b * b - c
        ok = disc >= 0
        root = np.sqrt(np.where(ok, disc, 0.0))
        t_near, t_far = -b - root, -b + root
        t = np.where(t_near > EPS, t_near, t_far)
        t = np.where(ok & (t > EPS), t, np.inf)
        return t

    def normal(self, points):
        n = points - self.center
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def distance(self, points):
        return np.abs(np.linalg.norm(points - self.center, axis=1) - self.radius)

    def area(self):
        return 4 * np.pi * self.radius**2

    def sample(self, n, rng):
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return self.center + self.radius * v

    def bounds(self):
        return self.center - self.radius, self.center + self.radius


@dataclass
class Box:
    """Oriented box: points x = center + rotation @ local, |local_i| <= half_size_i.

    inside=True makes it a room: rays from inside hit its walls, normals point inwards.
    """

    center: np.ndarray
    half_size: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    inside: bool = False

    def _local(self, points):
        return (points - self.center) @ self.rotation

    def intersect(self, origins, directions):
        o = self._local(origins)
        d = directions @ self.rotation
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-self.half_size - o) * inv
            t2 = (self.half_size - o) * inv
        t1 = np.where(np.isnan(t1), -np.inf, t1)
        t2 = np.where(np.isnan(t2), np.inf, t2)
        t_enter = np.minimum(t1, t2).max(1)
        t_exit = np.maximum(t1, t2).min(1)
        ok = t_enter <= t_exit
        t = np.where(t_enter > EPS, t_enter, t_exit)
        return np.where(ok & (t > EPS), t, np.inf)

    def normal(self, points):
        q = self._local(points) / self.half_size
        axis = np.abs(q).argmax(1)
        n_local = np.zeros_like(q)
        n_local[np.arange(len(q)), axis] = np.sign(q[np.arange(len(q)), axis])
        n = n_local @ self.rotation.T
        return -n if self.inside else n

    def distance(self, points):
        q = np.abs(self._local(points)) - self.half_size
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(1), 0.0)
        return np.abs(outside + inside)

    def _face_areas(self):
        a, b, c = 2 * self.half_size
        return np.array([b * c, b * c, a * c, a * c, a * b, a * b])

    def area(self):
        return float(self._face_areas().sum())

    def sample(self, n, rng):
        areas = self._face_areas()
        face = rng.choice(6, size=n, p=areas / areas.sum())
        local = rng.uniform(-1, 1, size=(n, 3)) * self.half_size
        axis = face // 2
        sign = np.where(face % 2 == 0, -1.0, 1.0)
        local[np.arange(n), axis] = sign * self.half_size[axis]
        return self.center + local @ self.rotation.T

    def bounds(self):
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * self.half_size
        world = self.center + corners @ self.rotation.T
        return world.min(0), world.max(0)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A random (3, 3) rotation (from a normalised Gaussian quaternion: uniform over rotations)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
