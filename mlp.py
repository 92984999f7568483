"""A hand-written ReLU MLP with Adam, in NumPy (the function approximator of Sec. 4.1).

"Following [TD3], for the Q-network, R-network, and their target networks, we used a
two-layer feed-forward neural network with 400, 300 neurons in each hidden layer.
ReLU activation functions are applied after each layer except for the final output.
The neural networks are optimized with Adam with a fixed learning rate of 1e-3 ...
Target networks are updated after each TD-update with rate tau = 5e-3."

All parameters of a network live in one flat array (`net.flat`); `net.params` are
views `[W1, b1, W2, b2, ...]` into it, `W` shaped `(fan_in, fan_out)`. The gradients
live likewise in `net.grad`. Adam and the Polyak update then run on one array each.
"""
import io
import math
import os
import zipfile
import zlib

import numpy as np


class MLP:
    """y = W_L relu(... relu(x W_1 + b_1) ...) + b_L, initialised like torch.nn.Linear."""

    def __init__(self, sizes, rng, dtype=np.float32):
        widths = list(sizes) if np.iterable(sizes) else []
        # Integers only: int(2.7) would silently make a layer of width 2.
        if len(widths) < 2 or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool)
                                      and n >= 1 for n in widths):
            raise ValueError(f"MLP sizes must be at least two positive integer layer widths, "
                             f"got {sizes}")
        self.sizes = tuple(int(n) for n in widths)
        shapes = []
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:]):
            shapes += [(fan_in, fan_out), (fan_out,)]
        self._bind(np.empty(sum(int(np.prod(s)) for s in shapes), dtype), shapes)
        # torch.nn.Linear: weight and bias both ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        for k, p in enumerate(self.params):
            bound = 1.0 / np.sqrt(self.sizes[k // 2])
            p[...] = rng.uniform(-bound, bound, size=p.shape)

    def _bind(self, flat, shapes, grad=None):
        """Make `params` and `grads` views of the flat arrays `flat` and `grad` (new zeros
        if None)."""
        self.flat, self.grad = flat, (np.zeros_like(flat) if grad is None else grad)
        self.params, self.grads, offset = [], [], 0
        for shape in shapes:
            n = int(np.prod(shape))
            self.params.append(self.flat[offset:offset + n].reshape(shape))
            self.grads.append(self.grad[offset:offset + n].reshape(shape))
            offset += n

    @property
    def dtype(self):
        return self.flat.dtype

    def __call__(self, x):
        """Inference: the output for a batch `x` of shape (B, sizes[0])."""
        return self.forward(x)[0]

    def forward(self, x):
        """Output and cache: the cache holds the input of every layer (post-ReLU)."""
        h = np.asarray(x, self.dtype)
        cache = [h]
        layers = list(zip(self.params[0::2], self.params[1::2]))
        for W, b in layers[:-1]:
            h = h @ W
            h += b                       # h = relu(h W + b), in place on the new h W
            np.maximum(h, 0, out=h)
            cache.append(h)
        W, b = layers[-1]
        return h @ W + b, cache

    def backward(self, cache, dy, input_grad=False):
        """Gradients of sum(y * dy) for the batch in `cache`, aligned with `params`.

        dW_l = h_{l-1}^T dh_l,  db_l = sum_rows dh_l,  dh_{l-1} = (dh_l W_l^T) * 1[h_{l-1} > 0].
        The returned arrays are views into `self.grad` (overwritten by the next call).
        With `input_grad=True` also returns dL/dx.
        """
        dh = np.asarray(dy, self.dtype)
        for layer in range(len(cache) - 1, -1, -1):
            h, W = cache[layer], self.params[2 * layer]
            dW, db = self.grads[2 * layer], self.grads[2 * layer + 1]
            np.matmul(h.T, dh, out=dW)   # dW_l = h_{l-1}^T dh_l, into the flat gradient
            np.sum(dh, axis=0, out=db)   # db_l = sum_rows dh_l
            if layer > 0 or input_grad:
                dh = dh @ W.T
                if layer > 0:
                    dh *= h > 0
        return (self.grads, dh) if input_grad else self.grads

    def copy(self):
        """A new network with the same sizes and a copy of the parameters (theta' <- theta)."""
        other = MLP.__new__(MLP)
        other.sizes = self.sizes
        other._bind(self.flat.copy(), [p.shape for p in self.params])
        return other


def join(nets):
    """Rebind the parameters and gradients of `nets` as views into one new flat array
    each, returned as (flat, grad); the values are kept. One Adam step and one Polyak
    update then serve all of them (the agent's Q and R), as a few large NumPy operations."""
    flat = np.concatenate([net.flat for net in nets])
    grad = np.zeros_like(flat)
    offset = 0
    for net in nets:
        n = net.flat.size
        net._bind(flat[offset:offset + n], [p.shape for p in net.params], grad[offset:offset + n])
        offset += n
    return flat, grad


def polyak(target, source, tau):
    """theta' <- tau * theta + (1 - tau) * theta', in place on the flat array `target`."""
    target *= 1.0 - tau
    target += tau * source


class Adam:
    """Adam exactly as torch.optim.Adam (no weight decay, no amsgrad), on flat arrays:

    m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2,
    m_hat = m / (1 - b1^t),   v_hat = v / (1 - b2^t),   p <- p - lr m_hat / (sqrt(v_hat) + eps),

    computed as torch does, p -= (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    """

    def __init__(self, params, lr=1e-3, betas=(0.9, 0.999), eps=1e-8, flush_every=100):
        self.params = list(params)
        self.lr, (self.b1, self.b2), self.eps = lr, betas, eps
        self.m = [np.zeros_like(p) for p in self.params]
        self.v = [np.zeros_like(p) for p in self.params]
        self._tmp = [np.empty_like(p) for p in self.params]  # scratch: no allocation per step
        self.t, self.flush_every = 0, flush_every

    def step(self, grads):
        self.t += 1
        lr_hat = self.lr / (1.0 - self.b1 ** self.t)        # lr m_hat = lr_hat m
        sqrt_c2 = math.sqrt(1.0 - self.b2 ** self.t)        # sqrt(v_hat) = sqrt(v) / sqrt_c2
        for p, g, m, v, tmp in zip(self.params, grads, self.m, self.v, self._tmp):
            m *= self.b1
            m += np.multiply(g, 1.0 - self.b1, out=tmp)               # m <- b1 m + (1 - b1) g
            v *= self.b2
            v += np.multiply(np.square(g, out=tmp), 1.0 - self.b2, out=tmp)  # v <- b2 v + (1 - b2) g^2
            if self.flush_every and self.t % self.flush_every == 0:
                _flush_subnormals((m, v), tmp)
            denominator = np.sqrt(v, out=tmp)
            denominator /= sqrt_c2      # a Python float: float32 arrays stay float32 (NEP 50)
            denominator += self.eps                                      # sqrt(v_hat) + eps
            p -= np.multiply(np.divide(m, denominator, out=tmp), lr_hat, out=tmp)


def _flush_subnormals(arrays, tmp):
    """Set entries below the smallest normal float to zero, in place. The moments of
    parameters whose gradient stays zero (dead ReLU units) decay geometrically into
    float32 subnormals, which the CPU processes about 100 times more slowly. A moment that
    small moves its parameter by at most lr * 1.2e-38 / eps (about 1e-33) and changes
    sqrt(v) + eps by a relative 1e-11: no result changes beyond float32 resolution."""
    for x in arrays:
        np.copyto(x, 0, where=np.abs(x, out=tmp) < np.finfo(x.dtype).tiny)


def _npz(path):
    path = os.fspath(path)
    return path if path.endswith(".npz") else path + ".npz"


def atomic_write(path, data):
    """Write `data` (bytes or str) to `path` through a temporary file in the same folder
    and os.replace: a kill at any moment leaves the old file or the new one, never a
    truncated one."""
    path = os.fspath(path)
    tmp = f"{path}.{os.getpid()}.tmp"  # one writer per process; not matched by *.npz
    try:
        with open(tmp, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())  # the content is on disk before the name points to it
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def save(path, **items):
    """Save networks (sizes and parameters) and plain arrays by name to one `.npz` file,
    crash-safe (`atomic_write`)."""
    arrays = {}
    for name, item in items.items():
        if "/" in name:
            raise ValueError(f"cannot save {name!r}: names must not contain '/'")
        if isinstance(item, MLP):
            arrays[f"{name}/sizes"] = np.array(item.sizes)
            arrays[f"{name}/flat"] = item.flat
        else:
            arrays[name] = np.asarray(item)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write(_npz(path), buffer.getvalue())


def load(path):
    """Load what `save` wrote, as a dict name -> MLP (networks) or ndarray (arrays).

    A file that is not such an .npz (damaged, truncated, another format, a network whose
    parameters do not fit its sizes) raises one ValueError naming the file and the fault;
    a missing file, the OSError."""
    path = _npz(path)
    with open(path, "rb") as f:
        zipped = f.read(2) == b"PK"
    if not zipfile.is_zipfile(path):  # e.g. cut short by a kill: the zip index is at the end
        raise ValueError(f"{path}: " + ("truncated or damaged .npz file" if zipped else
                                        "not an .npz file"))
    try:
        with np.load(path) as data:
            arrays = {key: data[key] for key in data.files}
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, NotImplementedError,
            RuntimeError) as e:  # what zipfile and NumPy raise on damaged content
        raise ValueError(f"{path}: damaged .npz file ({e})") from None
    items = {}
    for key, value in arrays.items():
        name, slash, field = key.partition("/")
        if not slash:
            items[name] = value
        elif field == "sizes":
            if f"{name}/flat" not in arrays:
                raise ValueError(f"{path}: network {name!r} has sizes but no parameters")
            items[name] = _network(path, name, value, arrays[f"{name}/flat"])
        elif field != "flat" or f"{name}/sizes" not in arrays:
            raise ValueError(f"{path}: entry {key!r} belongs to no saved network")
    return items


def _network(path, name, sizes, flat):
    """The MLP of `sizes` with the parameters `flat`, or a ValueError saying why not."""
    if sizes.ndim != 1 or sizes.dtype.kind not in "iu" or flat.ndim != 1 or flat.dtype.kind != "f":
        raise ValueError(f"{path}: network {name!r}: sizes {sizes.dtype}{list(sizes.shape)} and "
                         f"parameters {flat.dtype}{list(flat.shape)} are not a saved network's")
    try:
        net = MLP(sizes.tolist(), np.random.default_rng(0), dtype=flat.dtype)
    except ValueError as e:
        raise ValueError(f"{path}: network {name!r}: {e}") from None
    if net.flat.size != flat.size:
        raise ValueError(f"{path}: network {name!r} of sizes {net.sizes} needs {net.flat.size} "
                         f"parameters, the file has {flat.size}")
    net.flat[...] = flat
    return net
