"""Bad input gets a clear error (issue 12), for the parts that exist today.

Each case of the issue's list: missing or unreadable files, colour/depth
size mismatch, NaN/inf or non-rigid poses, a depth scale that makes every
depth zero or absurd, empty or all-foreground masks (these read), unknown
labels (skipped with a warning), intrinsics that do not match the image, and
the frame vocabulary's own checks (CameraIntrinsics, check_rigid_transform,
RGBDFrame.validate). Each must raise the documented PrenomError subclass,
with a message that names the argument or the file and says what was
expected; never another exception type or a silent wrong result.

Kernel inputs of the wrong dtype, device, shape or layout are covered by
tests/test_kernel_properties.py and not repeated here. Random corruptions of
the dataset fixtures are in tests/test_dataset_properties.py; the
regression tests of the bugs those properties found are here, next to the
named case they belong to.
"""

from __future__ import annotations

import contextlib
import re

import numpy as np
import pytest

from prenom_warp.errors import InputTypeError, InputValueError, PrenomError
from prenom_warp.frames import CameraIntrinsics

K = dict(fx=15.0, fy=15.0, cx=7.5, cy=5.5, width=16, height=12)


@contextlib.contextmanager
def raises(error_type: type, *names: str):
    """Expect ``error_type`` (a PrenomError) whose message contains every one of ``names``."""
    assert issubclass(error_type, PrenomError)
    with pytest.raises(error_type) as info:
        yield info
    message = str(info.value)
    for name in names:
        assert name in message, f"the message does not name {name!r}: {message!r}"


# --- intrinsics -----------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [("fx", "15"), ("fy", None), ("cx", [7.5]), ("cy", 1j), ("fx", True), ("width", 16.0), ("height", "12"), ("width", None), ("height", False)],
)
def test_intrinsics_of_the_wrong_type(field, value):
    # Regression: strings, None and complex numbers failed inside numpy with a
    # TypeError naming no field; a float or bool image size was accepted.
    with raises(InputTypeError, f"intrinsics.{field}"):
        CameraIntrinsics(**{**K, field: value})


@pytest.mark.parametrize(
    "field, value, name",
    [("fx", 0.0, "focal lengths"), ("fy", -1.0, "focal lengths"), ("cx", np.nan, "intrinsics.cx"), ("fy", np.inf, "intrinsics.fy"),
     ("fx", 10**400, "intrinsics.fx"), ("width", 0, "image size"), ("height", -12, "image size")],
)  # fmt: skip
def test_intrinsics_of_a_wrong_value(field, value, name):
    with raises(InputValueError, name):
        CameraIntrinsics(**{**K, field: value})


def test_intrinsics_accept_numpy_numbers():
    k = CameraIntrinsics(np.float32(15), np.float64(15), np.float64(7.5), 5, np.int64(16), np.int32(12))
    assert k.K[0, 0] == 15.0 and (k.width, k.height) == (16, 12)


@pytest.mark.parametrize("factor", [0.0, -0.5, np.nan, np.inf, "2", None])
def test_intrinsics_scaled_by_a_bad_factor(factor):
    # Regression: NaN failed in int(round(...)) with a bare ValueError.
    with raises(InputValueError, "factor"):
        CameraIntrinsics(**K).scaled(factor)
