"""The field's MLP with one thread per sample (no tiles, no shared memory).

The field's MLP (ObjectField: ReLU hidden layers of one width, no biases, a
linear output layer; tiny-cuda-nn's FullyFusedMLP layout) is small: the
shipped priors' networks are 16 or 32 wide with 1 to 3 hidden layers, the
default one 64 wide with one. As torch layers each layer is a GEMM over all
samples whose output makes a round trip through global memory, with a ReLU
kernel after it and a threshold kernel in the backward: for the default
network and 131072 samples, 33 MB written and read back several times a
step. Here a thread takes one sample and runs the whole network in
registers: every thread of a warp reads the same weight at the same time,
one broadcast load from L1 for 32 multiply-adds.

- Forward: ``out[k, i] = W_out relu(... relu(W_0 x_i))``; only the outputs
  are written.
- Backward: the thread recomputes its activations, then its cotangents
  down the layers, ``D_L = (W_out^T g) * [A_L > 0]``,
  ``D_l = (W_l^T D_{l+1}) * [A_l > 0]``, and ``dx = W_0^T D_1``. The weight
  gradients are sums over all samples (``dW_out = G^T A_L^T``, ``dW_l =
  D_{l+1} A_l^T``, ``dW_0 = D_1 X^T``): a reduction a thread cannot do
  alone, and what a GEMM does well, so the kernel stores each layer's
  activations ``A`` and cotangents ``D`` feature-major (coalesced: the
  threads of a warp write consecutive samples) and the op
  (prenom_warp/ops/sample_mlp.py) hands them to torch.mm.

The network's shape is compiled in (register arrays need constant sizes):
:func:`sample_mlp_kernels` builds the two kernels of one shape, each shape
its own Warp module (compiled once per shape and device, then cached on
disk like every other kernel). The per-sample work is native C++ (a
``wp.func_native`` snippet) so that the loops are plain ``#pragma unroll``
loops over register arrays: the same source compiles for the CPU and CUDA.

Layouts (K objects trained together; one object is K = 1):

- ``xT`` (K, n_in, n) float32: the features feature-major (the hash
  encoding's output buffer, no copy); any strides.
- ``w0`` (K, width, n_in), ``w1``/``w2`` (K, width, width), ``wout``
  (K, n_out, width): torch's ``Linear.weight`` (out, in) stacked over
  objects, each object's matrix contiguous; ``w1``/``w2`` are not read
  when the network has fewer hidden layers (pass any float array).
- ``out`` and ``grad_out`` (K, n, n_out), ``grad_x`` (K, n, n_in):
  point-major (what the activations and the hash encoding's backward read).
- ``acts`` and ``deltas`` (K, n_hidden, width, n): the activations after
  the ReLU and the cotangents before it.
"""

from __future__ import annotations

import functools

import warp as wp

__all__ = ["MAX_HIDDEN_LAYERS", "MAX_REGISTER_FLOATS", "register_floats", "sample_mlp_kernels"]

MAX_HIDDEN_LAYERS = 3

# Floats a thread keeps in registers at once (see register_floats): above
# this the arrays spill to local memory and torch's layers are the better
# choice. 256 takes every shipped prior's shape and the default 64 x 1 one.
MAX_REGISTER_FLOATS = 256


def register_floats(n_in: int, width: int, n_hidden: int, n_out: int = 4) -> int:
    """Floats one backward thread holds at once, at most: the input, the
    activations of every hidden layer but the last (streamed), a cotangent
    and an accumulator, the output cotangent."""
    return n_in + (n_hidden - 1) * width + 2 * max(n_in, width) + n_out


def _dot(name: str, weights: str, row: str, n: int, vector: str) -> str:
    """C++ for ``float name = sum_c weights[row * n + c] * vector[c]``, summed in order c = 0..n-1."""
    return (
        f"float {name} = 0.0f;\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n}; ++c) {name} = fmaf({weights}[({row}) * {n} + c], {vector}[c], {name});\n"
    )


def _dot_column(name: str, weights: str, column: str, n_rows: int, n_columns: int, vector: str) -> str:
    """C++ for ``float name = sum_r weights[r * n_columns + column] * vector[r]`` (a column of the matrix)."""
    return (
        f"float {name} = 0.0f;\n"
        "#pragma unroll\n"
        f"for (int r = 0; r < {n_rows}; ++r) {name} = fmaf({weights}[r * {n_columns} + ({column})], {vector}[r], {name});\n"
    )


# Outer loops whose body reads register arrays only at the inner loops'
# constant indices are unrolled this far (independent dot products to
# interleave), not fully: full unrolling of the default network's 64 x 32
# loops tripled NVRTC's compile time for no fewer instructions.
_STREAM_UNROLL = 4


def _layer_inputs(layer: int, n_in: int, width: int) -> tuple[str, int, str]:
    """(input vector, its length, weight pointer) of hidden layer ``layer``."""
    return ("x", n_in, "W0") if layer == 0 else (f"a{layer - 1}", width, f"W{layer}")


def _prologue(n_in: int, width: int, n_hidden: int, store_acts: bool) -> str:
    """Object k's weight pointers, sample i's input ``x`` and the activations
    ``a0 .. a{H-2}`` of every hidden layer but the last (register arrays; the
    last layer is streamed by the caller), stored to ``acts`` if asked."""
    code = ["const float* W0 = &wp::index(w0, k, 0, 0);\n", "const float* WO = &wp::index(wout, k, 0, 0);\n"]
    code += [f"const float* W{layer} = &wp::index(w{layer}, k, 0, 0);\n" for layer in range(1, n_hidden)]
    code.append(
        f"float x[{n_in}];\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_in}; ++c) x[c] = wp::index(xT, k, c, i);\n"
    )
    for layer in range(n_hidden - 1):
        source, n_source, weights = _layer_inputs(layer, n_in, width)
        store = f"wp::index(acts, k, {layer}, j, i) = a{layer}[j];\n" if store_acts else ""
        code.append(
            f"float a{layer}[{width}];\n"
            "#pragma unroll\n"
            f"for (int j = 0; j < {width}; ++j) {{\n"
            + _dot("s", weights, "j", n_source, source)
            + f"a{layer}[j] = s > 0.0f ? s : 0.0f;\n"
            + store
            + "}\n"
        )
    return "".join(code)


def _forward_snippet(n_in: int, width: int, n_hidden: int, n_out: int) -> str:
    source, n_source, weights = _layer_inputs(n_hidden - 1, n_in, width)
    return (
        _prologue(n_in, width, n_hidden, store_acts=False)
        + f"float o[{n_out}];\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_out}; ++c) o[c] = 0.0f;\n"
        # The last hidden layer one unit at a time, each added into the outputs.
        f"#pragma unroll {_STREAM_UNROLL}\n"
        f"for (int j = 0; j < {width}; ++j) {{\n"
        + _dot("s", weights, "j", n_source, source)
        + "const float a = s > 0.0f ? s : 0.0f;\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_out}; ++c) o[c] = fmaf(WO[c * {width} + j], a, o[c]);\n"
        "}\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_out}; ++c) wp::index(out, k, i, c) = o[c];\n"
    )


def _backward_snippet(n_in: int, width: int, n_hidden: int, n_out: int) -> str:
    last = n_hidden - 1
    source, n_source, weights = _layer_inputs(last, n_in, width)
    code = [
        _prologue(n_in, width, n_hidden, store_acts=True),
        f"float g[{n_out}];\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_out}; ++c) g[c] = wp::index(grad_out, k, i, c);\n",
        # acc{l}: W_l^T d_l, the cotangent of hidden layer l's input (acc0: of x).
        f"float acc{last}[{n_source}];\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_source}; ++c) acc{last}[c] = 0.0f;\n",
        # The last hidden layer one unit j at a time: its activation, its
        # cotangent d_j = [a_j > 0] (W_out^T g)_j, and d_j's share of its acc.
        f"#pragma unroll {_STREAM_UNROLL}\n"
        f"for (int j = 0; j < {width}; ++j) {{\n"
        + _dot("s", weights, "j", n_source, source)
        + f"wp::index(acts, k, {last}, j, i) = s > 0.0f ? s : 0.0f;\n"
        + _dot_column("t", "WO", "j", n_out, width, "g")
        + "const float d = s > 0.0f ? t : 0.0f;\n"
        f"wp::index(deltas, k, {last}, j, i) = d;\n"
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_source}; ++c) acc{last}[c] = fmaf({weights}[j * {n_source} + c], d, acc{last}[c]);\n"
        "}\n",
    ]
    for layer in range(last - 1, -1, -1):
        # Layer `layer`'s cotangent d from acc{layer + 1}, then acc{layer} = W_layer^T d.
        _, n_below, below_weights = _layer_inputs(layer, n_in, width)
        code.append(
            f"float d{layer}[{width}];\n"
            "#pragma unroll\n"
            f"for (int j = 0; j < {width}; ++j) {{\n"
            f"d{layer}[j] = a{layer}[j] > 0.0f ? acc{layer + 1}[j] : 0.0f;\n"
            f"wp::index(deltas, k, {layer}, j, i) = d{layer}[j];\n"
            "}\n"
            f"float acc{layer}[{n_below}];\n"
            "#pragma unroll\n"
            f"for (int c = 0; c < {n_below}; ++c) {{\n"
            + _dot_column("s", below_weights, "c", width, n_below, f"d{layer}")
            + f"acc{layer}[c] = s;\n"
            "}\n"
        )
    code.append(
        "#pragma unroll\n"
        f"for (int c = 0; c < {n_in}; ++c) wp::index(grad_x, k, i, c) = acc0[c];\n"
    )
    return "".join(code)


@functools.lru_cache(maxsize=None)
def sample_mlp_kernels(n_in: int, width: int, n_hidden: int, n_out: int):
    """(forward, backward) kernels for one network shape, launched with ``dim=(K, n)``."""
    if not 1 <= n_hidden <= MAX_HIDDEN_LAYERS:
        raise ValueError(f"n_hidden: expected 1 to {MAX_HIDDEN_LAYERS} hidden layers, got {n_hidden}")
    N_IN, W, H, O = int(n_in), int(width), int(n_hidden), int(n_out)
    if min(N_IN, W, O) < 1:
        raise ValueError(f"layer sizes: expected positive sizes, got n_in={N_IN}, width={W}, n_out={O}")
    # One Warp module per shape holding both passes: one compilation, not two.
    module = f"prenom_sample_mlp_{N_IN}_{W}_{H}_{O}"

    def forward_sample(
        xT: wp.array3d(dtype=float),
        w0: wp.array3d(dtype=float),
        w1: wp.array3d(dtype=float),
        w2: wp.array3d(dtype=float),
        wout: wp.array3d(dtype=float),
        out: wp.array3d(dtype=float),
        k: int,
        i: int,
    ): ...

    def backward_sample(
        xT: wp.array3d(dtype=float),
        w0: wp.array3d(dtype=float),
        w1: wp.array3d(dtype=float),
        w2: wp.array3d(dtype=float),
        wout: wp.array3d(dtype=float),
        grad_out: wp.array3d(dtype=float),
        grad_x: wp.array3d(dtype=float),
        acts: wp.array4d(dtype=float),
        deltas: wp.array4d(dtype=float),
        k: int,
        i: int,
    ): ...

    # A native function belongs to the Warp module named by its Python
    # function's __module__: this shape's module, so that each shape's
    # snippets are compiled (and hashed for the kernel cache) with its kernels.
    forward_sample.__module__ = backward_sample.__module__ = module
    forward_native = wp.func_native(_forward_snippet(N_IN, W, H, O))(forward_sample)
    backward_native = wp.func_native(_backward_snippet(N_IN, W, H, O))(backward_sample)

    @wp.kernel(module=module, enable_backward=False)
    def sample_mlp_forward(
        xT: wp.array3d(dtype=float),
        w0: wp.array3d(dtype=float),
        w1: wp.array3d(dtype=float),
        w2: wp.array3d(dtype=float),
        wout: wp.array3d(dtype=float),
        out: wp.array3d(dtype=float),
    ):
        k, i = wp.tid()
        forward_native(xT, w0, w1, w2, wout, out, k, i)

    @wp.kernel(module=module, enable_backward=False)
    def sample_mlp_backward(
        xT: wp.array3d(dtype=float),
        w0: wp.array3d(dtype=float),
        w1: wp.array3d(dtype=float),
        w2: wp.array3d(dtype=float),
        wout: wp.array3d(dtype=float),
        grad_out: wp.array3d(dtype=float),
        grad_x: wp.array3d(dtype=float),
        acts: wp.array4d(dtype=float),
        deltas: wp.array4d(dtype=float),
    ):
        k, i = wp.tid()
        backward_native(xT, w0, w1, w2, wout, grad_out, grad_x, acts, deltas, k, i)

    return sample_mlp_forward, sample_mlp_backward
