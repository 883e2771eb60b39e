"""Rotations: unit quaternions, the SO(3) exponential map and rotation angles.

Single-instance functions; callers batch with `jax.vmap`. Quaternions are scalar first,
`(qw, qx, qy, qz)`, and the rotation matrix `R` maps plate-frame vectors into the base frame.
"""

import jax.numpy as jnp
import numpy as np
from jax import Array


def skew(w: Array) -> Array:
    """Cross-product matrix `[w]x` of a 3-vector: `skew(w) @ a == cross(w, a)`."""
    x, y, z = w[0], w[1], w[2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])])


def so3_exp(w: Array) -> Array:
    """Rotation matrix of the rotation vector `w` (3,) in radians (Rodrigues' formula).

    Exact for every angle; a Taylor series near zero keeps it smooth and differentiable.
    """
    theta2 = jnp.dot(w, w)
    small = theta2 < 1e-12
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    k = skew(w)
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def rotation_angle(rotation: Array) -> Array:
    """Angle in radians, in [0, pi], of the rotation matrix `rotation` (3, 3).

    Uses atan2(|sin|, cos), accurate at small angles where arccos((tr R - 1)/2) loses half
    the digits (1e-8 rad instead of 1e-16).
    """
    axis_sin = 0.5 * jnp.stack(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    cos = 0.5 * (jnp.trace(rotation) - 1.0)
    return jnp.arctan2(jnp.linalg.norm(axis_sin), cos)


def quaternion_to_matrix(q: Array) -> Array:
    """Rotation matrices `(..., 3, 3)` of quaternions `(..., 4)` = `(qw, qx, qy, qz)`, each
    normalised first. Numpy in, numpy out (file reading needs no JAX dispatch); else JAX."""
    xp = np if isinstance(q, np.ndarray) else jnp
    q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_quaternion(rotation: Array) -> Array:
    """Unit quaternion `(qw, qx, qy, qz)` with `qw >= 0` of a rotation matrix (3, 3).

    Shepperd's method: of the four algebraically equal formulas, the one with the largest
    pivot is used, so no branch divides by a small number.
    """
    r = rotation
    tr = jnp.trace(r)
    pivots = jnp.stack([tr, r[0, 0], r[1, 1], r[2, 2]])
    candidates = jnp.stack(
        [
            jnp.stack([1 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
            jnp.stack(
                [r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - tr, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]
            ),
            jnp.stack(
                [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - tr, r[1, 2] + r[2, 1]]
            ),
            jnp.stack(
                [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - tr]
            ),
        ]
    )
    q = candidates[jnp.argmax(pivots)]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def abc_to_matrix(abc_deg: Array) -> Array:
    """Rotation matrices `(..., 3, 3)` of a controller's angles `(..., 3)` = `(A, B, C)` in
    degrees: roll A about x, then pitch B about y, then yaw C about z, all about the fixed
    base axes, `R = Rz(C) Ry(B) Rx(A)` (LinuxCNC's posemath `pmRpyMatConvert`, which
    genhexkins uses for the X Y Z A B C pose; checked against LinuxCNC in the test suite).
    Numpy in, numpy out; else JAX."""
    xp = np if isinstance(abc_deg, np.ndarray) else jnp
    a, b, c = (xp.radians(abc_deg[..., k]) for k in range(3))
    ca, sa, cb, sb, cc, sc = xp.cos(a), xp.sin(a), xp.cos(b), xp.sin(b), xp.cos(c), xp.sin(c)
    rows = [
        [cb * cc, sa * sb * cc - ca * sc, ca * sb * cc + sa * sc],
        [cb * sc, sa * sb * sc + ca * cc, ca * sb * sc - sa * cc],
        [-sb, sa * cb, ca * cb],
    ]
    return xp.stack([xp.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_abc(rotation: Array) -> Array:
    """The controller's angles `(..., 3)` = `(A, B, C)` in degrees of rotation matrices
    `(..., 3, 3)` (the inverse of `abc_to_matrix`), with B in [-90, 90] degrees. At B = +-90
    degrees (gimbal lock) only A - C (or A + C) is determined; A is then 0. Numpy in, numpy
    out; else JAX."""
    xp = np if isinstance(rotation, np.ndarray) else jnp
    r = rotation
    b = xp.arctan2(-r[..., 2, 0], xp.hypot(r[..., 0, 0], r[..., 1, 0]))
    locked = xp.hypot(r[..., 0, 0], r[..., 1, 0]) < 1e-12
    a = xp.where(locked, 0.0, xp.arctan2(r[..., 2, 1], r[..., 2, 2]))
    c = xp.where(locked, xp.arctan2(-r[..., 0, 1], r[..., 1, 1]),
                 xp.arctan2(r[..., 1, 0], r[..., 0, 0]))  # fmt: skip
    return xp.degrees(xp.stack([a, b, c], axis=-1))


def uvw_to_matrix(uvw_deg: Array) -> Array:
    """Rotation matrices `(..., 3, 3)` of PI hexapod angles `(..., 3)` = `(U, V, W)` in
    degrees: U about x, then V about the rotated y, then W about the twice-rotated z (PI's
    rotational axes move with the platform, "calculated from the individual rotations in
    the order U -> V -> W": the H-820 and H-850 manuals, MS207E and MS202E version 2.3.0,
    section 3.7.4), `R = Rx(U) Ry(V) Rz(W)`: the transpose of `abc_to_matrix(-uvw)`. Numpy
    in, numpy out; else JAX."""
    return abc_to_matrix(-uvw_deg).swapaxes(-1, -2)


def matrix_to_uvw(rotation: Array) -> Array:
    """PI's angles `(..., 3)` = `(U, V, W)` in degrees of rotation matrices `(..., 3, 3)`
    (the inverse of `uvw_to_matrix`), V in [-90, 90] degrees."""
    return -matrix_to_abc(rotation.swapaxes(-1, -2))


__all__ = [
    "abc_to_matrix",
    "matrix_to_abc",
    "matrix_to_uvw",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "rotation_angle",
    "skew",
    "so3_exp",
    "uvw_to_matrix",
]
