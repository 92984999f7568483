"""How far two float32 evaluations of the same network may differ by rounding alone.

BLAS kernels sum a product in different orders (and with or without fused multiply-add)
depending on the CPU, the kernel and the shape of the batch, so results computed on
arrays of different shapes are equal only up to rounding. The bound below holds for
every order of summation, so tests that compare such results hold on every kernel.

Higham, "Accuracy and Stability of Numerical Algorithms" (2002), Sec. 3.1: a sum of n
products computed in floating point, in any order and with or without FMA, differs from
the exact sum by at most gamma_n sum_k |a_k b_k|, gamma_n = n u / (1 - n u), u the unit
roundoff (2^-24 for float32). A layer y = h W + b (the bias one more term of the sum)
whose input carries an error e (|e| <= E elementwise) then has the error
    |y~ - y| <= |W|^T E + gamma_{n+1} (|W|^T (|h| + E) + |b|),
and ReLU, the clip to [0, gamma] and the min over members are 1-Lipschitz.
"""
import numpy as np

UNIT_ROUNDOFF = {np.dtype(np.float32): 2.0**-24, np.dtype(np.float64): 2.0**-53}


def gamma_n(n, dtype=np.float32):
    """gamma_n = n u / (1 - n u)."""
    u = UNIT_ROUNDOFF[np.dtype(dtype)] * n
    return u / (1 - u)


def forward_error_bound(net, x):
    """E with |net(x) computed - net(x) exact| <= E elementwise, for any summation order:
    two evaluations of net on the rows x (in batches of any shape) differ by at most 2E.
    The exact values are taken in float64 (its own rounding, 2^29 times finer, is far
    below E)."""
    h = np.asarray(x, np.float64)
    E = np.zeros_like(h)
    layers = list(zip(net.params[0::2], net.params[1::2]))
    for k, (W, b) in enumerate(layers):
        W, b = W.astype(np.float64), b.astype(np.float64)
        W_abs = np.abs(W)
        E = E @ W_abs + gamma_n(W.shape[0] + 1, net.dtype) * ((np.abs(h) + E) @ W_abs + np.abs(b))
        h = h @ W + b
        if k < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return E


def same_shape_forward_rows(nets, x, rows=None):
    """planner._forward_rows as a reference for the logic alone: every net on every row
    of x (the arithmetic of the all-pairs pre-plan, whatever the kernel), NaN outside
    `rows`. A planner that reads a pair it did not compute reads NaN."""
    outputs = [net(x) for net in nets]
    if rows is not None:
        for y in outputs:
            y[~rows] = np.nan
    return outputs
