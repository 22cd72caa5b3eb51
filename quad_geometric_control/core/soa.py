"""Structure-of-arrays algebra for the batch kernels of core/laws/ and the fleet.

Layout: a vector field over N vehicles is a (3, N) array and a matrix field a (3, 3, N)
array, so that every component is one contiguous (N,) row and the algebra is written out
component-wise (a handful of numpy calls per formula, no Python loop over vehicles, no
batched ``np.linalg`` calls, whose per-matrix overhead dominates at 3×3).

The hot kernels write into 64-byte-aligned scratch (:class:`Scratch`) with ``out=``:
numpy's own allocations are aligned to 16 bytes only, and an elementwise operation whose
output is not 64-byte aligned runs at about half speed on AVX2 machines (stores split
across cache lines; docs/performance.md, Batch core).
"""
from __future__ import annotations

import numpy as np

__all__ = ['diagonal_of', 'dot', 'cross', 'cross_into', 'matTmat', 'aligned_empty', 'Scratch',
           'principal_angle_soa', 'rotation_log_soa']


def diagonal_of(M, name: str, form: str) -> np.ndarray:
    """The (3,) diagonal of a constant 3×3 gain or inertia ``M`` for a fast or batch form,
    which take diagonal matrices only (every configuration gives diagonal ones): the
    products with the off-diagonal zeros are left out. ValueError naming ``name`` otherwise
    (the reference forms take any matrix)."""
    M = np.asarray(M, dtype=float)
    if M.shape != (3, 3) or np.count_nonzero(M - np.diag(np.diag(M))):
        raise ValueError(f'{form}: {name} must be a diagonal 3x3 matrix (the reference form '
                         f'takes any), got {M.tolist()}')
    return np.diag(M).copy()


def dot(a, b):
    """a·b per vehicle, (3, N) × (3, N) → (N,). einsum's fused loops are 2–5× faster here
    than the written-out sums (one pass, no temporaries; measured in docs/performance.md)."""
    return np.einsum('in,in->n', a, b)


def cross(a, b):
    """a × b per vehicle, (3, N) (either may be (3, 1))."""
    out = np.empty((3, max(a.shape[1], b.shape[1])))
    np.subtract(a[1] * b[2], a[2] * b[1], out=out[0])
    np.subtract(a[2] * b[0], a[0] * b[2], out=out[1])
    np.subtract(a[0] * b[1], a[1] * b[0], out=out[2])
    return out


def cross_into(a, b, out, t):
    """a × b into out (3, N), t an (N,) scratch row; as :func:`cross`, bit for bit."""
    np.multiply(a[1], b[2], out=out[0])
    out[0] -= np.multiply(a[2], b[1], out=t)
    np.multiply(a[2], b[0], out=out[1])
    out[1] -= np.multiply(a[0], b[2], out=t)
    np.multiply(a[0], b[1], out=out[2])
    out[2] -= np.multiply(a[1], b[0], out=t)
    return out


def matTmat(A, B):
    """(Aᵀ B)_ij = Σ_k A_ki B_kj for (3, 3, N) fields."""
    return np.einsum('kin,kjn->ijn', A, B)


def aligned_empty(lead, n):
    """Empty, C-contiguous float64 array of shape lead + (n,) that starts on a 64-byte
    boundary (so does every (n,) row when n is a multiple of 8, e.g. blocks of 10⁴)."""
    count = n
    for d in lead:
        count *= d
    buf = np.empty(count + 8)
    off = (-buf.ctypes.data % 64) // 8
    return buf[off:off + count].reshape(tuple(lead) + (n,))


class Scratch:
    """Named, 64-byte-aligned work arrays of one block of vehicles, allocated on first use
    and reused every step: ``ws.s('x')`` (n,), ``ws.v('x')`` (3, n), ``ws.m('x')`` (3, 3, n).
    A name is one buffer: whatever is written there is valid until the name is reused.
    The kernels of one block share one Scratch; each kernel's names are its own (prefixed)
    unless a value is handed on.

    The buffers are carved out of a few large slabs (mmap-sized), not allocated one by
    one: ~80 kB arrays that live for the whole run in the middle of malloc's heap make
    glibc trim and re-fault the heap top under the step's own temporaries (~700 instead
    of ~250 minor page faults per step at N = 10⁴, +0.5 ms)."""

    __slots__ = ('n', '_b', '_slab', '_used')
    _SLAB_ROWS = 96  # (n,) rows per slab

    def __init__(self, n: int):
        self.n, self._b, self._slab, self._used = n, {}, None, 0

    def _new(self, name, lead):
        rows = 1
        for d in lead:
            rows *= d
        step = -(-self.n // 8) * 8  # keep every buffer's start 64-byte aligned
        need = (rows - 1) * self.n + step if rows > 1 else step
        need = -(-need // 8) * 8
        if self._slab is None or self._used + need > self._slab.size:
            self._slab = aligned_empty((), max(need, self._SLAB_ROWS * step))
            self._used = 0
        b = self._slab[self._used:self._used + rows * self.n].reshape(tuple(lead) + (self.n,))
        self._used += need
        self._b[name] = b
        return b

    def s(self, name):
        b = self._b.get(name)
        return b if b is not None else self._new(name, ())

    def v(self, name):
        b = self._b.get(name)
        return b if b is not None else self._new(name, (3,))

    def m(self, name):
        b = self._b.get(name)
        return b if b is not None else self._new(name, (3, 3))


def principal_angle_soa(Q):
    """Φ (N,) rad of a (3,3,N) field: atan2(‖(Q − Qᵀ)^∨‖/2, (tr Q − 1)/2).

    Accurate in absolute terms at every angle (the sine from the skew part near 0, the
    cosine near π), like so3.principal_angle.
    """
    sx = Q[2, 1] - Q[1, 2]
    sy = Q[0, 2] - Q[2, 0]
    sz = Q[1, 0] - Q[0, 1]
    return np.arctan2(0.5 * np.sqrt(sx * sx + sy * sy + sz * sz),
                      0.5 * (Q[0, 0] + Q[1, 1] + Q[2, 2] - 1.0))


def rotation_log_soa(R):
    """Rotation vectors (3, N) of a (3,3,N) field, via Shepperd's quaternion (so3.log_so3)."""
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    if np.all((tr >= r00) & (tr >= r11) & (tr >= r22)):
        # every rotation below ~120° (consecutive R_d in eq. 45 always): case 0 only,
        # the same operations as the general path's first case
        d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
        s = 2.0 * np.sqrt(np.maximum(1.0 + tr, 0.0))
        q = np.empty((4,) + tr.shape)
        q[0] = 0.25 * s
        np.divide(d21, s, out=q[1])
        np.divide(d02, s, out=q[2])
        np.divide(d10, s, out=q[3])
        q /= np.sqrt(np.sum(q * q, axis=0))
        sv = np.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
        small = sv < 1e-12
        k = np.where(small, 2.0 / q[0], 2.0 * np.arctan2(sv, q[0]) / np.where(small, 1.0, sv))
        return k * q[1:]
    case = np.where((tr >= r00) & (tr >= r11) & (tr >= r22), 0,
                    np.where((r00 >= r11) & (r00 >= r22), 1, np.where(r11 >= r22, 2, 3)))
    d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s01, s02, s12 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    diag = np.select([case == 0, case == 1, case == 2],
                     [1.0 + tr, 1.0 + r00 - r11 - r22, 1.0 + r11 - r00 - r22],
                     1.0 + r22 - r00 - r11)
    s = 2.0 * np.sqrt(np.maximum(diag, 0.0))
    q = np.empty((4,) + tr.shape)
    q[0] = np.select([case == 0, case == 1, case == 2], [0.25 * s, d21 / s, d02 / s], d10 / s)
    q[1] = np.select([case == 0, case == 1, case == 2], [d21 / s, 0.25 * s, s01 / s], s02 / s)
    q[2] = np.select([case == 0, case == 1, case == 2], [d02 / s, s01 / s, 0.25 * s], s12 / s)
    q[3] = np.select([case == 0, case == 1, case == 2], [d10 / s, s02 / s, s12 / s], 0.25 * s)
    q *= np.where(q[0] < 0.0, -1.0, 1.0)
    q /= np.sqrt(np.sum(q * q, axis=0))
    sv = np.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    small = sv < 1e-12
    k = np.where(small, 2.0 / q[0], 2.0 * np.arctan2(sv, q[0]) / np.where(small, 1.0, sv))
    return k * q[1:]
