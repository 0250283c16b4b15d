"""Object initialisation: a ready object's state, prior, field and trainer, and the yaw re-check.

A ready object (:meth:`.MappedObject.ready`) gets its coarse 9-DoF state from
its fused cloud and keyframe line segments (:mod:`.object_state`), is
canonicalised when its category has a prior (:mod:`.canonicalisation`), and
gets an :class:`~prenom_warp.core.trainer.ObjectTrainer` whose field starts
from the prior's architecture and parameters (CDF sampling from the prior
grid), or the default architecture with a random initialisation.

As the object's viewpoint range grows, its yaw is swept again
(``canonicalisation.recheck_every_deg``): a sweep over a partial cloud can
pick the wrong peak. A change beyond what ICP corrects restarts the object's
training from its prior with the new state.

Priors come from :func:`prenom_warp.priors.find_prior` when that module is
present; without it (or with ``use_priors=False``) every object uses the
default architecture and a random initialisation, as the paper does for
categories without a prior.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch

from prenom_warp.core.field import NeRFArchitecture, ObjectField
from prenom_warp.core.rays import ObjectState
from prenom_warp.core.trainer import ObjectTrainer, TrainerConfig
from prenom_warp.core.warmup import start_warmup
from prenom_warp.data.shapes import CATEGORIES
from .canonicalisation import canonicalise
from .config import MapperConfig, MapperWarning
from .mapped_object import MappedObject
from .object_state import StateConfig, coarse_state, snap_to_support

__all__ = ["ObjectInitialiser", "lookup_prior"]


def lookup_prior(category: str, search_paths: Sequence = ()) -> Any:
    """The category's prior from :mod:`prenom_warp.priors`, or None (no module yet, or no prior)."""
    try:
        from prenom_warp.priors import find_prior
    except ImportError:
        return None
    return find_prior(category, list(search_paths) or None)


def _symmetric(category: str, prior) -> bool:
    if prior is not None:
        return bool(prior.symmetric)
    spec = CATEGORIES.get(category)
    return bool(spec and spec.rotationally_symmetric)


class ObjectInitialiser:
    """Initialises the mapper's objects and re-checks their canonical yaw (module docstring).

    Args:
        config: the mapper's settings.
        device: torch device of the fields and the canonicalisation.
        prior_lookup: ``category -> prior or None`` (default: :func:`lookup_prior`
            over ``config.prior_paths``).
        warm_up: start the first training step's one-time work on a
            background thread now (``MapperConfig.warm_up``); the first
            initialisation waits for it.
    """

    def __init__(self, config: MapperConfig, device: torch.device, prior_lookup: Optional[Callable[[str], Any]] = None,
                 warm_up: bool = False):
        self.config = config
        self.device = device
        self._prior_lookup = prior_lookup or (lambda category: lookup_prior(category, config.prior_paths))
        self._priors: dict[str, Any] = {}
        self._warmup = start_warmup(device) if warm_up else None

    def wait_for_warm_up(self) -> None:
        """Block until the background warm-up (if any) is done; a no-op after the first time."""
        if self._warmup is not None:
            self._warmup.wait()  # before this thread's first Warp launch (warmup.py)

    def prior(self, category: str):
        """The (cached) prior of a category, or None."""
        if not self.config.use_priors:
            return None
        if category not in self._priors:
            prior = self._priors[category] = self._prior_lookup(category)
            if prior is None:  # once per category: the lookup is cached
                unknown = "" if category in CATEGORIES else " (unknown category)"
                warnings.warn(
                    f"no prior for category {category!r}{unknown}: its objects get the default architecture "
                    "and a random initialisation",
                    MapperWarning,
                    stacklevel=3,
                )
        return self._priors[category]

    def object_points(self, obj: MappedObject, state_config: StateConfig) -> tuple[np.ndarray, Optional[tuple[float, float]]]:
        """The object's fused cloud and its support (height along up, margin; ``Track.support``) or None."""
        return obj.track.points(), obj.track.support(state_config.up, self.config.association.support_max_tilt_deg)

    def initialise(self, obj: MappedObject, reason: str, step: int, state_config: StateConfig) -> None:
        """Coarse state, canonicalisation (with a prior), field and trainer of a ready object.

        ``reason`` ("ready", "end of sequence") and ``step`` (the frame it happens at) go into its info.
        """
        self.wait_for_warm_up()
        cfg = self.config
        points, support = self.object_points(obj, state_config)
        state, coarse = coarse_state(points, [k.lines for k in obj.keyframes], state_config, support)
        prior = self.prior(obj.category)
        info = dict(
            ready=reason,
            ready_step=step,
            coarse=coarse,
            symmetric=_symmetric(obj.category, prior),
            initialisation=self._initialisation(prior),
        )
        if prior is not None:
            result = canonicalise(points, state, prior, cfg.canonicalisation, state_config, self.device,
                                  views=[k.view for k in obj.keyframes])
            state = snap_to_support(result.state, support, state_config)  # the sweep refits the box to the cut cloud
            info["canonicalisation"] = dict(result.info(), viewpoint_range_deg=obj.track.viewpoint_range(state_config.up))
        obj.prior, obj.info = prior, info
        self.start_training(obj, state)

    def start_training(self, obj: MappedObject, state: ObjectState) -> None:
        """Set the object's state and give it a fresh field (its prior's, else random) and trainer."""
        obj.state = state
        obj.track.box = (state.T_world_object, state.size)
        field = self.make_field(obj.prior, obj.id)
        grid = None if obj.prior is None else torch.as_tensor(np.asarray(obj.prior.density_grid), dtype=torch.float32)
        obj.trainer = ObjectTrainer(field, [k.view for k in obj.keyframes], self.nerf_state(state),
                                    self.trainer_config(obj.id, obj.prior is not None), density_grid=grid)
        obj.pending_views = []  # every keyframe is in the new trainer

    # ---- re-checking the canonical yaw ----------------------------------------------------

    def recheck_range(self, obj: MappedObject, state_config: StateConfig) -> Optional[float]:
        """The object's viewpoint range (degrees) if it grew enough to sweep its yaw again, else None."""
        cfg = self.config.canonicalisation
        canon = obj.info.get("canonicalisation")
        if not obj.initialised or cfg.recheck_every_deg <= 0 or not isinstance(canon, dict) or not canon.get("yaw_search"):
            return None
        last = canon.get("viewpoint_range_deg")  # absent in checkpoints of older runs: no re-check
        if last is None or last >= cfg.recheck_until_deg:
            return None
        grown = obj.track.viewpoint_range(state_config.up)
        return grown if grown >= last + cfg.recheck_every_deg else None

    def recheck_yaw(self, obj: MappedObject, viewpoint_range_deg: float, step: int, state_config: StateConfig) -> None:
        """Canonicalise again from the grown cloud; restart the object's training if its yaw moved.

        A yaw change within ``canonicalisation.max_yaw_deg`` (what the ICP
        step may correct) keeps the state and the training done. A larger
        one means the first sweep picked a wrong peak: the object gets the
        new state and starts again from its prior, with all its keyframes
        (its iterations so far are dropped, so it still gets its full budget).
        The event, at frame ``step``, is appended to ``obj.info["yaw_rechecks"]``.
        """
        cfg = self.config
        points, support = self.object_points(obj, state_config)
        coarse, _ = coarse_state(points, [k.lines for k in obj.keyframes], state_config, support)
        result = canonicalise(points, coarse, obj.prior, cfg.canonicalisation, state_config, self.device,
                              views=[k.view for k in obj.keyframes])
        previous = obj.info["canonicalisation"]
        change = float((result.yaw_deg - previous["yaw_deg"] + 180.0) % 360.0 - 180.0)
        restart = abs(change) > cfg.canonicalisation.max_yaw_deg
        event = dict(
            step=step,
            viewpoint_range_deg=viewpoint_range_deg,
            previous_yaw_deg=previous["yaw_deg"],
            yaw_deg=result.yaw_deg,
            change_deg=change,
            restarted=restart,
            discarded_iterations=obj.iterations if restart else 0,
        )
        checks = list(obj.info.get("yaw_rechecks", [])) + [event]
        if restart:
            obj.info["canonicalisation"] = dict(result.info(), viewpoint_range_deg=viewpoint_range_deg)
            self.start_training(obj, snap_to_support(result.state, support, state_config))
            obj.iterations, obj.train_seconds = 0, 0.0
        else:
            obj.info["canonicalisation"] = dict(previous, viewpoint_range_deg=viewpoint_range_deg)
        obj.info["yaw_rechecks"] = checks

    # ---- an object's field and trainer settings -------------------------------------------

    def trainer_config(self, object_id: int, with_prior: bool = True) -> TrainerConfig:
        """The TrainerConfig of one object: the mapper's, with a seed of its own
        (and uniform sampling without a prior, ``sampling_without_prior``)."""
        cfg = self.config
        config = dataclasses.replace(cfg.trainer, seed=cfg.trainer.seed + cfg.seed * 1000 + object_id)
        if not with_prior and cfg.sampling_without_prior == "uniform":
            config = dataclasses.replace(config, sampling="uniform")
        return config

    def make_field(self, prior, object_id: int) -> ObjectField:
        """A fresh field for an object: the prior's architecture and parameters, else the default
        architecture with a random initialisation seeded by the mapper's seed and the object's id."""
        if prior is None:
            return ObjectField(NeRFArchitecture(), device=self.device, seed=self.config.seed * 1000 + object_id)
        if hasattr(prior, "make_field"):
            return prior.make_field(self.device)
        field = ObjectField(prior.architecture, device=self.device)
        field.load_flat_parameters(torch.as_tensor(prior.parameters))
        return field

    def nerf_state(self, state: ObjectState) -> ObjectState:
        """The NeRF's box: the state's, enlarged by ``nerf_padding``."""
        return ObjectState(state.T_world_object, state.size * (1.0 + self.config.nerf_padding))

    def _initialisation(self, prior) -> str:
        """How the object's field starts, for objects.json (a random start says why)."""
        if prior is not None:
            return "prior"
        return "random: no prior for this category" if self.config.use_priors else "random: priors off"
