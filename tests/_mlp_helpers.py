"""Inputs and gradients shared by the MLP kernels' tests (tests/test_mlp.py, tests/test_sample_mlp.py)."""

from __future__ import annotations

import torch


def mlp_weights(n_in, width, n_hidden, generator, lead=(), n_out=4):
    """Per layer a (*lead, out, in) weight that requires grad, scaled like Xavier
    so activations stay O(1) through the layers."""
    widths = [n_in] + [width] * n_hidden + [n_out]
    return [
        (torch.randn(*lead, o, i, generator=generator) * (2.0 / (i + o)) ** 0.5).requires_grad_()
        for i, o in zip(widths[:-1], widths[1:])
    ]


def grads(out, inputs, cotangent):
    return torch.autograd.grad(out, inputs, cotangent)
