"""A fully fused MLP: every layer of a block of samples in one kernel (Warp tiles).

The field's MLP (ObjectField: ReLU hidden layers, no biases, a linear output
layer, tiny-cuda-nn's FullyFusedMLP layout) is small: 16-128 neurons, 1-3
hidden layers. As separate torch layers each layer is a GEMM over all
n_points rows plus an elementwise ReLU, and each intermediate activation makes
a round trip through global memory; the backward adds the ReLU masks and one
GEMM per weight gradient. Here one CUDA block takes ``B`` samples and runs the
whole network on tiles in shared memory and registers (``wp.tile_matmul``):
the features are read once, only the outputs are written, and the backward
recomputes the (cheap) activations instead of storing them.

Layout, tiny-cuda-nn's column-major one: samples along the columns.

- ``xT`` (K, n_in, n) float32: the features of K objects, feature-major (the
  hash encoding's "feature_major" output buffer, no copy);
- ``w0`` (K, width, n_in), ``w1``/``w2`` (K, width, width), ``wout``
  (K, n_out, width): each object's weights as torch's ``Linear.weight``
  (out, in); ``w1``/``w2`` are unused (any (K, width, width) array) when the
  network has fewer hidden layers;
- ``out`` (K, n, n_out): the outputs before activation, point-major (what
  the activations and the renderer read as contiguous rows).

Forward per block of columns ``X`` (n_in, B): ``H_1 = relu(W_0 X)``,
``H_{l+1} = relu(W_l H_l)``, ``O = W_out H_L``.
Backward from ``G = dL/dO`` (n_out, B; read from the point-major cotangent): ``dW_out += G H_L^T``,
``D_L = (W_out^T G) * [H_L > 0]``, ``dW_l += D_{l+1} H_l^T``,
``D_l = (W_l^T D_{l+1}) * [H_l > 0]``, ``dW_0 += D_1 X^T``,
``dX = W_0^T D_1``, stored point-major ``(K, n, n_in)`` (what the hash
encoding's backward reads). Each block sums its share of every weight
gradient over its chunks and stores it, ``partial_*[k * n_blocks + block]``
(out, in); the op sums the shares over the blocks. Session 15's first
version added the shares with tile atomics into one matrix per object
instead: the training step took the same time (0.767 against 0.768 ms on an
H200), and without atomics the result is the same from run to run.
Every tile lives in the block's shared memory; prenom_warp.ops.mlp.
shared_memory_bytes gives the amount, and the op picks the block size from it.

Launch: ``dim=(K, n_blocks)`` with ``wp.launch_tiled(..., block_dim=threads)``;
block ``b`` walks ``chunks`` chunks of ``B`` columns, ``b``, ``b + n_blocks``,
... (the weights loaded once per block). Columns past ``n`` read as zero
(bounds-checked tile loads): their activations and cotangents are zero, so
they add nothing to the weight gradients, and their stores are dropped.
"""

from __future__ import annotations

import functools

import warp as wp

__all__ = ["MAX_HIDDEN_LAYERS", "fused_mlp_kernels"]

MAX_HIDDEN_LAYERS = 3

# Warp's own register-blocked tile GEMM, not cuBLASDx (libmathdx): for tiles
# this small Warp's notes say the scalar path can be the faster one, and it
# compiles in ~4 s a shape where cuBLASDx's LTO took 83 s and a 9.9 MB cubin
# (sm_90, one network shape, this project's 2-core CPU).
_OPTIONS = {"enable_mathdx_gemm": False}


@wp.func
def relu(x: float) -> float:
    return wp.max(x, 0.0)


@wp.func
def relu_backward(grad: float, activation: float) -> float:
    """The ReLU's cotangent from its output: grad where the unit was active."""
    return wp.where(activation > 0.0, grad, 0.0)


@functools.lru_cache(maxsize=None)
def fused_mlp_kernels(n_in: int, width: int, n_hidden: int, n_out: int, block: int):
    """(forward, backward) kernels for one network shape and ``block`` samples per block.

    Each shape gets its own Warp module (compiled once per shape and device,
    then cached on disk like every other kernel).
    """
    if not 1 <= n_hidden <= MAX_HIDDEN_LAYERS:
        raise ValueError(f"n_hidden: expected 1 to {MAX_HIDDEN_LAYERS} hidden layers, got {n_hidden}")
    N_IN, W, H, O, B = int(n_in), int(width), int(n_hidden), int(n_out), int(block)
    # One Warp module per shape holding both passes: one compilation, not two.
    module = f"prenom_fused_mlp_{N_IN}_{W}_{H}_{O}_{B}"
    wp.set_module_options(_OPTIONS, module=module)

    @wp.kernel(module=module)
    def fused_mlp_forward(
        xT: wp.array3d(dtype=float),
        w0: wp.array3d(dtype=float),
        w1: wp.array3d(dtype=float),
        w2: wp.array3d(dtype=float),
        wout: wp.array3d(dtype=float),
        out: wp.array3d(dtype=float),
        n_blocks: int,
        chunks: int,
    ):
        k, block_index, _lane = wp.tid()
        a0 = wp.tile_load(w0[k], shape=(W, N_IN))
        a_out = wp.tile_load(wout[k], shape=(O, W))
        if wp.static(H >= 2):
            a1 = wp.tile_load(w1[k], shape=(W, W))
        if wp.static(H >= 3):
            a2 = wp.tile_load(w2[k], shape=(W, W))
        for chunk in range(chunks):
            # Grid-stride over chunks of B samples: the weights are loaded once per block.
            start = (block_index + chunk * n_blocks) * B
            x = wp.tile_load(xT[k], shape=(N_IN, B), offset=(0, start))
            h = wp.tile_map(relu, wp.tile_matmul(a0, x))
            if wp.static(H >= 2):
                h = wp.tile_map(relu, wp.tile_matmul(a1, h))
            if wp.static(H >= 3):
                h = wp.tile_map(relu, wp.tile_matmul(a2, h))
            o = wp.tile_matmul(a_out, h)
            wp.tile_store(out[k], wp.tile_transpose(o), offset=(start, 0))

    @wp.kernel(module=module)
    def fused_mlp_backward(
        xT: wp.array3d(dtype=float),
        w0: wp.array3d(dtype=float),
        w1: wp.array3d(dtype=float),
        w2: wp.array3d(dtype=float),
        wout: wp.array3d(dtype=float),
        grad_out: wp.array3d(dtype=float),
        grad_x: wp.array3d(dtype=float),
        n_blocks: int,
        chunks: int,
        partial_w0: wp.array3d(dtype=float),
        partial_w1: wp.array3d(dtype=float),
        partial_w2: wp.array3d(dtype=float),
        partial_wout: wp.array3d(dtype=float),
    ):
        k, block_index, _lane = wp.tid()
        slot = k * n_blocks + block_index  # this block's row of the partial weight gradients
        a0 = wp.tile_load(w0[k], shape=(W, N_IN))
        a_out = wp.tile_load(wout[k], shape=(O, W))
        # The block's share of each weight gradient, summed over its chunks.
        share_w0 = wp.tile_zeros(shape=(W, N_IN), dtype=float, storage="shared")
        share_wout = wp.tile_zeros(shape=(O, W), dtype=float, storage="shared")
        if wp.static(H >= 2):
            a1 = wp.tile_load(w1[k], shape=(W, W))
            share_w1 = wp.tile_zeros(shape=(W, W), dtype=float, storage="shared")
        if wp.static(H >= 3):
            a2 = wp.tile_load(w2[k], shape=(W, W))
            share_w2 = wp.tile_zeros(shape=(W, W), dtype=float, storage="shared")
        for chunk in range(chunks):
            start = (block_index + chunk * n_blocks) * B
            x = wp.tile_load(xT[k], shape=(N_IN, B), offset=(0, start))
            # Recompute the activations (cheaper than storing n_points x width each).
            h0 = wp.tile_map(relu, wp.tile_matmul(a0, x))
            h_last = h0
            if wp.static(H >= 2):
                h1 = wp.tile_map(relu, wp.tile_matmul(a1, h0))
                h_last = h1
            if wp.static(H >= 3):
                h2 = wp.tile_map(relu, wp.tile_matmul(a2, h1))
                h_last = h2
            g = wp.tile_transpose(wp.tile_load(grad_out[k], shape=(B, O), offset=(start, 0)))
            wp.tile_matmul(g, wp.tile_transpose(h_last), share_wout)
            d = wp.tile_map(relu_backward, wp.tile_matmul(wp.tile_transpose(a_out), g), h_last)
            if wp.static(H >= 3):
                wp.tile_matmul(d, wp.tile_transpose(h1), share_w2)
                d = wp.tile_map(relu_backward, wp.tile_matmul(wp.tile_transpose(a2), d), h1)
            if wp.static(H >= 2):
                wp.tile_matmul(d, wp.tile_transpose(h0), share_w1)
                d = wp.tile_map(relu_backward, wp.tile_matmul(wp.tile_transpose(a1), d), h0)
            wp.tile_matmul(d, wp.tile_transpose(x), share_w0)
            dx = wp.tile_matmul(wp.tile_transpose(a0), d)
            wp.tile_store(grad_x[k], wp.tile_transpose(dx), offset=(start, 0))
        wp.tile_store(partial_wout[slot], share_wout)
        wp.tile_store(partial_w0[slot], share_w0)
        if wp.static(H >= 2):
            wp.tile_store(partial_w1[slot], share_w1)
        if wp.static(H >= 3):
            wp.tile_store(partial_w2[slot], share_w2)

    return fused_mlp_forward, fused_mlp_backward
