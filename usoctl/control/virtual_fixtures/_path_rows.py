"""The compiled rows of :class:`~.points.CompiledPointFixtures` on a curved path (numba, no
allocation)."""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def rows_kernel(
    coords, grads, offsets, index, axis, sign, const, jacobian, margins, gradient
):  # pragma: no cover - compiled
    """margins_i = s_i xi_a(p_k) + c_i; gradient_i = s_i (g^T J_v + (r_k x g)^T J_w)."""
    n = jacobian.shape[1]
    for i in range(index.shape[0]):
        k, a, s = index[i], axis[i], sign[i]
        margins[i] = s * coords[k, a] + const[i]
        g0, g1, g2 = grads[k, a, 0], grads[k, a, 1], grads[k, a, 2]
        r0, r1, r2 = offsets[k, 0], offsets[k, 1], offsets[k, 2]
        c0 = r1 * g2 - r2 * g1
        c1 = r2 * g0 - r0 * g2
        c2 = r0 * g1 - r1 * g0
        for j in range(n):
            gradient[i, j] = s * (
                g0 * jacobian[0, j]
                + g1 * jacobian[1, j]
                + g2 * jacobian[2, j]
                + c0 * jacobian[3, j]
                + c1 * jacobian[4, j]
                + c2 * jacobian[5, j]
            )
