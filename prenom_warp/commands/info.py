"""``prenom info``: versions and the devices Warp and torch can use."""

from __future__ import annotations

import argparse
import json

NAME = "info"
HELP = "print versions and available devices (CPU, CUDA) as JSON"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    del parser  # no options


def run(args: argparse.Namespace) -> int:
    import torch

    from .. import __version__
    from ..ops._common import warp

    wp = warp()
    info = {
        "prenom_warp": __version__,
        "torch": torch.__version__,
        "warp": wp.__version__,
        "torch_cuda": torch.cuda.is_available(),
        "warp_devices": [str(d) for d in wp.get_devices()],
        "cuda_devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())],
    }
    print(json.dumps(info, indent=2))
    return 0
