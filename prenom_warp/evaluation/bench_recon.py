"""``prenom bench-recon``: the paper's Table I and Table IV on the synthetic six-scene suite.

Scenes: :func:`prenom_warp.data.scenes.generate_benchmark_suite` (S0-S5, 4-7
objects of the nine categories, shapes from the test splits), generated into
``OUT/suite`` unless an existing suite folder is given. Each run of a scene
is repeated with ``n_seeds`` seeds (``seed, seed + 1, ...``) that seed the
mapper (association subsets, fields, rays); the scenes and the evaluation
samples stay fixed, so the spread over seeds is the training's.

**Table I** (paper Table I, "comparison with prior-free methods"): the
mapper (:class:`prenom_warp.mapping.Mapper`) runs every scene twice per seed
at the same per-object training budget (``iterations`` and/or ``seconds``),
and a classical peer runs once per scene:

- ``prenom``: priors on. An object of a category with a prior is
  canonicalised and its NeRF starts from the prior: its architecture, its
  meta-learned parameters, CDF sampling from its density grid. An object
  without a prior gets the default architecture, a random initialisation
  and uniform sampling (the mapper's fallback, ``sampling_without_prior``).
- ``prior_free``: priors off: every object gets the default
  :class:`~prenom_warp.core.field.NeRFArchitecture`, a random initialisation and
  uniform stratified sampling.
- ``tsdf``: per-object TSDF fusion (open3d, :mod:`.tsdf_peer`) of the same
  frames, masks and poses, the dataset's instance ids trusted. It has no
  seed (no random draw), so it runs once per scene and its spread over
  seeds is not defined. Left out, with a note, when open3d cannot be
  imported and ``tsdf`` is ``"auto"``.

The mapper runs in one of two modes (``mapper``):

- ``online`` (the default): the mapper exactly as ``prenom map SCENE``
  runs it by default (frames streamed, ``frame_iterations`` of training per
  frame, every object topped up to the budget at the end), with only the
  budget, rays, mesh resolution, seed and priors of the table set, as
  ``prenom map --iterations/--seconds --rays --mesh-resolution --seed
  [--priors DIR | --no-priors]`` sets them (:func:`mapper_config`; the
  tables record that command line).
- ``offline``: ``offline=True`` (every frame associated first, then every
  object trained to the budget), CDF sampling for ``prenom`` and uniform for
  ``prior_free``, the trainer seeded by the run's seed, ICP on numpy unless
  ``icp_backend`` says otherwise.

Generated suites take the sensor, segmenter and pose error presets of
:mod:`prenom_warp.data.sensors` (``sensor``, ``masks``, ``poses``; the
scenes' geometry, shapes and orbits are the same for every preset), so the
three methods can be compared under noise; the ground truth stays exact.

The mapped (or fused) objects are evaluated with
:func:`prenom_warp.evaluation.evaluate.evaluate_objects` (matching, vMAP crop,
metrics of :mod:`prenom_warp.core.metrics`), the same call for every method.

**Table IV** (paper Table IV, ablation): the upper bound with *ground-truth*
object states (no association or canonicalisation error): per ground-truth
object, its views (the frames where it is detected, at most ``max_views``,
evenly spaced) train a NeRF for the fixed budget in four settings, each
component switched on in turn (:data:`ABLATION_ROWS`): baseline (default
architecture, random initialisation, uniform sampling), + architecture
optimisation (the prior's architecture), + meta-learning (the prior's
parameters), + probabilistic sampling (CDF from the prior's grid). For a
category without a prior every row *is* the baseline, and for a prior whose
architecture is the default one the architecture row is; such repeated
settings are trained once and reported as the same result (noted in the
table).

Aggregation (both tables): per seed, the mean of each metric over the objects
that have a surface (an object without a mesh, or with nothing inside its
crop box, is counted as ``failed`` and left out of the means; a missed
object, in Table I, as ``missed``); per scene the mean over that scene's
objects, and "average per object" the mean over all objects of all scenes;
then the mean and the standard deviation (ddof = 1) of those per-seed values
over the seeds (the ``tsdf`` peer: its one run per scene).

Outputs (each written atomically): ``OUT/table_i.json``, ``OUT/table_i.md``,
``OUT/table_iv.json``, ``OUT/table_iv.md``, with the budget, the device, the
commit, the seeds, the mapper mode, the noise presets, the priors used and
the wall time.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib
import sys
import time
import warnings
from typing import Any, Callable, Optional, Sequence

import numpy as np

from prenom_warp.base.configs import check_known_keys
from prenom_warp.base.errors import InputTypeError, InputValueError, PrenomError

__all__ = [
    "BenchReconConfig",
    "SMALL",
    "SUITE_SCENES",
    "METRICS",
    "TABLE_I_METHODS",
    "MAPPER_METHODS",
    "MAPPER_MODES",
    "ABLATION_ROWS",
    "mapper_config",
    "map_command",
    "table_i_methods",
    "AblationRow",
    "prepare_suite",
    "run_table_i",
    "run_table_iv",
    "run_bench_recon",
    "table_i_markdown",
    "table_iv_markdown",
    "TABLE_I_JSON",
    "TABLE_I_MD",
    "TABLE_IV_JSON",
    "TABLE_IV_MD",
]

SUITE_SCENES = tuple(f"s{k}" for k in range(6))
TABLE_I_JSON, TABLE_I_MD = "table_i.json", "table_i.md"
TABLE_IV_JSON, TABLE_IV_MD = "table_iv.json", "table_iv.md"
_TABLES = ("i", "iv")

# Reported metrics (keys of metrics.reconstruction_metrics), label, decimals.
METRICS = (
    ("chamfer_cm", "CD (cm)", 3),
    ("accuracy_cm", "acc. (cm)", 3),
    ("completion_cm", "comp. (cm)", 3),
    ("completion_ratio_0.4cm", "CR < 0.4 cm", 3),
    ("completion_ratio_1cm", "CR < 1 cm", 3),
)
_METRIC_KEYS = tuple(key for key, _, _ in METRICS)

TABLE_I_METHODS = {
    "prenom": "PRENOM (priors: architecture, meta-learned init., CDF sampling; default arch., random init., uniform for categories without)",
    "prior_free": "prior-free (default architecture, random init., uniform sampling)",
    "tsdf": "TSDF fusion (open3d VoxelBlockGrid, per object, dataset instance ids trusted; one run per scene, no seed)",
}
# The methods that run the mapper (once per seed); the others run once per scene.
MAPPER_METHODS = ("prenom", "prior_free")
MAPPER_MODES = ("online", "offline")
_TSDF_MODES = ("auto", "on", "off")


@dataclasses.dataclass(frozen=True)
class AblationRow:
    """One Table IV row: which prior components are on (cumulative, as in the paper)."""

    name: str
    label: str
    architecture: bool
    meta_learning: bool
    probabilistic_sampling: bool


ABLATION_ROWS = (
    AblationRow("baseline", "baseline (default arch., random init., uniform)", False, False, False),
    AblationRow("architecture", "+ architecture optimisation", True, False, False),
    AblationRow("meta_learning", "+ meta-learning", True, True, False),
    AblationRow("probabilistic_sampling", "+ probabilistic sampling", True, True, True),
)


def _is_int(value, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


_NO_NOISE = {"sensor": "ideal", "masks": "ideal", "poses": "exact"}


@dataclasses.dataclass(frozen=True)
class BenchReconConfig:
    """Settings of a bench-recon run; defaults are paper-size (Cube Diorama images).

    Attributes:
        scenes: which scenes of the suite to run (subset of s0 .. s5).
        n_seeds, seed: runs per scene, seeded ``seed .. seed + n_seeds - 1``.
        tables: which tables to make ("i", "iv").
        suite_dir: an existing suite folder (scene folders ``s0`` ...) to use
            instead of generating one into ``OUT/suite``.
        suite_seed: seed of the generated suite (its scenes and shapes).
        n_frames, width, height, shape_instances: the generated scenes (the
            focal length scales the real room's 888.9 px at 640 wide).
        iterations, seconds: the per-object training budget (an object stops
            at whichever comes first; at least one must be set).
        n_rays: rays per training step (paper: 4096).
        max_views: Table IV: views per object, evenly spaced over the frames
            where it is detected.
        mesh_resolution, mesh_threshold: marching cubes (raw density).
        eval_samples: surface samples per mesh of the evaluation.
        icp_backend: the canonicalisation's ICP; None: the mode's default
            (online: the mapper's own, as ``prenom map``; offline: "numpy",
            so that its numbers do not depend on whether open3d is installed).
        mapper: Table I's mapper mode, "online" (as ``prenom map`` runs it
            by default) or "offline" (module docstring).
        sensor, masks, poses: error presets of the generated suite
            (:data:`prenom_warp.data.sensors.SENSOR_PRESETS`, ``MASK_PRESETS``,
            ``POSE_PRESETS``); a given ``suite_dir`` is used as written, so
            they must stay at "ideal", "ideal", "exact" with it.
        tsdf: Table I's TSDF peer: "auto" (when open3d can be imported), "on"
            (an error without open3d) or "off".
        tsdf_voxel_size: the peer's voxel (metres; its other settings are
            :class:`~prenom_warp.evaluation.tsdf_peer.TSDFConfig`'s defaults).
    """

    scenes: tuple = SUITE_SCENES
    n_seeds: int = 3
    seed: int = 0
    tables: tuple = _TABLES
    suite_dir: Optional[str] = None
    suite_seed: int = 0
    n_frames: int = 100
    width: int = 640
    height: int = 480
    shape_instances: int = 200
    iterations: Optional[int] = 500
    seconds: Optional[float] = None
    n_rays: int = 4096
    max_views: int = 64
    mesh_resolution: int = 128
    mesh_threshold: float = 2.0
    eval_samples: int = 200_000
    icp_backend: Optional[str] = None
    mapper: str = "online"
    sensor: str = "ideal"
    masks: str = "ideal"
    poses: str = "exact"
    tsdf: str = "auto"
    tsdf_voxel_size: float = 0.003

    def __post_init__(self):
        for name in ("scenes", "tables"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (list, tuple)):
                raise InputTypeError(f"bench-recon {name}: expected a list, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        if not self.scenes or len(set(self.scenes)) != len(self.scenes) or not set(self.scenes) <= set(SUITE_SCENES):
            raise InputValueError(f"bench-recon scenes: expected distinct names from {list(SUITE_SCENES)}, got {list(self.scenes)}")
        if not self.tables or not set(self.tables) <= set(_TABLES):
            raise InputValueError(f"bench-recon tables: expected a non-empty subset of {list(_TABLES)}, got {list(self.tables)}")
        for name, low in (("n_seeds", 1), ("seed", 0), ("suite_seed", 0), ("n_frames", 1), ("width", 16), ("height", 16),
                          ("shape_instances", 20), ("n_rays", 1), ("max_views", 1), ("mesh_resolution", 8), ("eval_samples", 100)):
            if not _is_int(getattr(self, name), low):
                raise InputValueError(f"bench-recon {name}: expected an integer >= {low}, got {getattr(self, name)!r}")
        if self.iterations is None and self.seconds is None:
            raise InputValueError("bench-recon budget: give iterations, seconds, or both (per object)")
        if self.iterations is not None and not _is_int(self.iterations, 1):
            raise InputValueError(f"bench-recon iterations: expected None or an integer >= 1, got {self.iterations!r}")
        if self.seconds is not None and (isinstance(self.seconds, bool) or not isinstance(self.seconds, (int, float)) or not self.seconds > 0):
            raise InputValueError(f"bench-recon seconds: expected None or a number > 0, got {self.seconds!r}")
        if isinstance(self.mesh_threshold, bool) or not isinstance(self.mesh_threshold, (int, float)) or not self.mesh_threshold > 0:
            raise InputValueError(f"bench-recon mesh_threshold: expected a number > 0, got {self.mesh_threshold!r}")
        if self.icp_backend not in (None, "numpy", "open3d", "torch", "auto"):
            raise InputValueError(f"bench-recon icp_backend: expected null, numpy, open3d, torch or auto, got {self.icp_backend!r}")
        if self.mapper not in MAPPER_MODES:
            raise InputValueError(f"bench-recon mapper: expected one of {list(MAPPER_MODES)}, got {self.mapper!r}")
        if self.tsdf not in _TSDF_MODES:
            raise InputValueError(f"bench-recon tsdf: expected one of {list(_TSDF_MODES)}, got {self.tsdf!r}")
        if (isinstance(self.tsdf_voxel_size, bool) or not isinstance(self.tsdf_voxel_size, (int, float))
                or not 0 < self.tsdf_voxel_size < 1):
            raise InputValueError(f"bench-recon tsdf_voxel_size: expected metres in (0, 1), got {self.tsdf_voxel_size!r}")
        if self.suite_dir is not None and not isinstance(self.suite_dir, str):
            object.__setattr__(self, "suite_dir", str(self.suite_dir))
        self._check_noise()

    def _check_noise(self) -> None:
        from prenom_warp.data.sensors import MASK_PRESETS, POSE_PRESETS, SENSOR_PRESETS

        for name, presets in (("sensor", SENSOR_PRESETS), ("masks", MASK_PRESETS), ("poses", POSE_PRESETS)):
            if getattr(self, name) not in presets:
                raise InputValueError(f"bench-recon {name}: unknown preset {getattr(self, name)!r}; expected one of {', '.join(sorted(presets))}")
        if self.suite_dir is not None and self.noise != _NO_NOISE:
            raise InputValueError(f"bench-recon: the noise presets {self.noise} apply to a generated suite; "
                                  f"--suite {self.suite_dir} is used as written (generate it with python -m prenom_warp.data.scenes "
                                  "--sensor/--masks/--poses instead)")

    @property
    def noise(self) -> dict:
        """The suite's error presets: {"sensor", "masks", "poses"}."""
        return {"sensor": self.sensor, "masks": self.masks, "poses": self.poses}

    @property
    def seeds(self) -> list[int]:
        return [self.seed + k for k in range(self.n_seeds)]

    @property
    def budget(self) -> dict:
        """The per-object training budget, for the tables."""
        return {"iterations": self.iterations, "seconds": self.seconds, "n_rays": self.n_rays}

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["scenes"], data["tables"] = list(self.scenes), list(self.tables)
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "BenchReconConfig":
        if not isinstance(data, dict):
            raise InputTypeError(f"bench-recon config: expected a mapping, got {type(data).__name__}")
        check_known_keys("bench-recon config", data, cls)
        return cls(**data)


# A tiny CPU size: one scene, small images, a few iterations (a smoke run, not a benchmark).
SMALL = BenchReconConfig(
    scenes=("s0",), n_seeds=2, n_frames=12, width=96, height=72, shape_instances=40, iterations=30, n_rays=256,
    max_views=8, mesh_resolution=32, eval_samples=5000,
)


# --------------------------------------------------------------------------- scenes and priors


def _scene_config(config: BenchReconConfig):
    from prenom_warp.data.scenes import SceneConfig, noise_models

    return SceneConfig(
        n_frames=config.n_frames, width=config.width, height=config.height, focal=SceneConfig.focal * config.width / 640.0,
        cx=(config.width - 1) / 2.0, cy=(config.height - 1) / 2.0, shape_instances=config.shape_instances,
        **noise_models(config.sensor, config.masks, config.poses),
    )


def prepare_suite(config: BenchReconConfig, out: pathlib.Path, device: str = "cpu") -> dict[str, pathlib.Path]:
    """The scene folders of ``config.scenes``: from ``config.suite_dir``, or the suite generated into ``out/suite``.

    All six scenes are generated even for a subset: the suite's random
    stream draws them in order, so S2 is the same scene whichever are run.
    The noise presets (``config.sensor``, ``masks``, ``poses``) draw from
    streams of their own: the geometry is the same under every preset.
    """
    from prenom_warp.data.scenes import generate_benchmark_suite

    if config.suite_dir is not None:
        root = pathlib.Path(config.suite_dir)
    else:
        root = out / "suite"
        generate_benchmark_suite(root, seed=config.suite_seed, device=device, config=_scene_config(config))
    folders = {name: root / name for name in config.scenes}
    for name, folder in folders.items():
        if not (folder / "transforms.json").is_file():
            raise InputValueError(f"{root}: no scene {name} (expected {folder / 'transforms.json'})")
    return folders


def _priors(categories: Sequence[str], prior_paths: Sequence[str]) -> dict:
    """category -> its prior or None (the mapper's lookup, so both tables see the same priors)."""
    from prenom_warp.mapping import lookup_prior

    return {c: lookup_prior(c, prior_paths) for c in sorted(set(categories))}


def _prior_facts(priors: dict) -> dict:
    from prenom_warp.core.field import NeRFArchitecture

    facts = {}
    for category, prior in priors.items():
        if prior is None:
            facts[category] = {"prior": False}
        else:
            facts[category] = {
                "prior": True,
                "default_architecture": prior.architecture == NeRFArchitecture(),
                "architecture": prior.architecture.to_dict(),
                "n_parameters": int(prior.n_parameters),
                "provenance_commit": prior.provenance.get("git_commit"),
            }
    return facts


# --------------------------------------------------------------------------- aggregation


def _mean_std(values: Sequence[Optional[float]]) -> dict:
    """{"mean", "std" (ddof = 1; None for one value), "n"} of the non-None values."""
    use = [float(v) for v in values if v is not None]
    if not use:
        return {"mean": None, "std": None, "n": 0}
    std = float(np.std(use, ddof=1)) if len(use) > 1 else None
    return {"mean": float(np.mean(use)), "std": std, "n": len(use)}


def _object_means(rows: Sequence[dict]) -> dict:
    """Mean of each metric over the rows with a surface (None where none has one)."""
    good = [r for r in rows if r.get("chamfer_cm") is not None]
    return {k: (float(np.mean([r[k] for r in good])) if good else None) for k in _METRIC_KEYS}


def _over_seeds(rows: Sequence[dict], seeds: Sequence[int]) -> dict:
    """Per metric, mean and std over the seeds of the per-seed object means; plus counts."""
    per_seed = [_object_means([r for r in rows if r["seed"] == s]) for s in seeds]
    out = {k: _mean_std([m[k] for m in per_seed]) for k in _METRIC_KEYS}
    out["n_objects"] = len(rows)
    out["n_failed"] = sum(1 for r in rows if r.get("chamfer_cm") is None)
    return out


# --------------------------------------------------------------------------- Table I


_ROW_KEYS = ("id", "category", "ground_truth", "prior", "surface_note") + _METRIC_KEYS


def _eval_config(config: BenchReconConfig):
    from .evaluate import EvalConfig

    # Fixed evaluation seed: the same surface samples for every run and method.
    return EvalConfig(n_samples=config.eval_samples, n_emd=None, seed=0)


def map_command(config: BenchReconConfig, method: str, seed: int, device: str, prior_paths: Sequence[str] = ()) -> list[str]:
    """The ``prenom map`` flags (after ``SCENE --out OUT``) whose config :func:`mapper_config` builds in online mode.

    A per-object budget of both iterations and seconds has no single
    ``prenom map`` flag (they are exclusive there): both are listed, and
    ``prenom map`` takes them from ``--config`` (``iterations``, ``seconds``);
    so do several prior folders (``prior_paths``; ``--priors`` takes one).
    """
    if method not in MAPPER_METHODS:
        raise InputValueError(f"map_command: expected one of {list(MAPPER_METHODS)}, got {method!r}")
    argv = ["--device", str(device)]
    if config.iterations is not None:
        argv += ["--iterations", str(config.iterations)]
    if config.seconds is not None:
        argv += ["--seconds", repr(float(config.seconds))]
    argv += ["--rays", str(config.n_rays), "--mesh-resolution", str(config.mesh_resolution), "--seed", str(seed)]
    if method == "prior_free":
        argv.append("--no-priors")
    elif len(prior_paths) == 1:
        argv += ["--priors", str(prior_paths[0])]
    return argv


def mapper_config(config: BenchReconConfig, method: str, seed: int, device: str, prior_paths: Sequence[str] = ()):
    """The MapperConfig of one Table I run of ``method`` ("prenom" or "prior_free") in ``config.mapper`` mode.

    Online: ``MapperConfig()`` (the defaults ``prenom map`` starts from)
    with only the keys that ``prenom map``'s flags of :func:`map_command` set
    (``iterations``, ``seconds``, ``trainer.n_rays``, ``mesh_resolution``,
    ``seed``, ``use_priors``, ``prior_paths``, ``device``), plus
    ``mesh_threshold`` and ``canonicalisation.icp_backend`` where the bench
    config sets them (``prenom map --config`` sets those). A test parses
    :func:`map_command` with ``prenom map``'s own parser and compares.
    Offline: module docstring.
    """
    from prenom_warp.mapping import MapperConfig

    if method not in MAPPER_METHODS:
        raise InputValueError(f"mapper_config: expected one of {list(MAPPER_METHODS)}, got {method!r}")
    with_priors = method == "prenom"
    base = MapperConfig()
    paths = tuple(str(p) for p in prior_paths)
    if config.mapper == "online":
        changes = dict(
            device=device, use_priors=with_priors, prior_paths=paths if with_priors else (),
            iterations=config.iterations, seconds=config.seconds, mesh_resolution=config.mesh_resolution, seed=seed,
            trainer=dataclasses.replace(base.trainer, n_rays=config.n_rays),
        )
        if float(config.mesh_threshold) != base.mesh_threshold:
            changes["mesh_threshold"] = float(config.mesh_threshold)
        if config.icp_backend is not None:
            changes["canonicalisation"] = dataclasses.replace(base.canonicalisation, icp_backend=config.icp_backend)
        return dataclasses.replace(base, **changes)
    return dataclasses.replace(
        base,
        canonicalisation=dataclasses.replace(base.canonicalisation, icp_backend=config.icp_backend or "numpy"),
        trainer=dataclasses.replace(base.trainer, n_rays=config.n_rays, sampling="cdf" if with_priors else "uniform", seed=seed),
        device=device, use_priors=with_priors, prior_paths=paths, offline=True,
        iterations=config.iterations, seconds=config.seconds,
        mesh_resolution=config.mesh_resolution, mesh_threshold=float(config.mesh_threshold), seed=seed,
    )


def _map_once(scene_dir: pathlib.Path, mapper_config, truths, eval_config, notes: set) -> dict:
    """Map one scene (every frame through ``process_frame``, then ``finish``, as ``prenom map``) and evaluate it."""
    from prenom_warp.data.datasets import open_sequence
    from .evaluate import evaluate_objects
    from prenom_warp.mapping import Mapper, MapperWarning

    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MapperWarning)
        mapper = Mapper(mapper_config)
        for frame in open_sequence(scene_dir):
            mapper.process_frame(frame)
        objects = mapper.finish()
    seconds = time.perf_counter() - start
    notes.update(str(w.message) for w in caught if issubclass(w.category, MapperWarning))
    records = [o.record() for o in objects]
    result = evaluate_objects(records, [o.mesh for o in objects], truths, eval_config)
    return {
        "seconds": seconds,
        "mapper_timings": dict(mapper.timings),
        "iterations": [int(o.iterations) for o in objects],
        "n_mapped": len(records),
        "n_missed": len(result["missed"]),
        "n_spurious": len(result["spurious"]),
        "objects": [{k: row.get(k) for k in _ROW_KEYS} for row in result["objects"]],
    }


def _tsdf_once(scene_dir: pathlib.Path, config: BenchReconConfig, truths, eval_config) -> dict:
    """The TSDF peer on one scene, evaluated as a mapper run; returns the run's record."""
    from .evaluate import evaluate_objects
    from .tsdf_peer import TSDFConfig, run_tsdf_peer

    start = time.perf_counter()
    peer = run_tsdf_peer(scene_dir, TSDFConfig(voxel_size=float(config.tsdf_voxel_size)))
    seconds = time.perf_counter() - start
    result = evaluate_objects(peer["records"], peer["meshes"], truths, eval_config)
    return {
        "seconds": seconds,
        "n_mapped": len(peer["records"]),
        "n_missed": len(result["missed"]),
        "n_spurious": len(result["spurious"]),
        "n_without_mesh": sum(1 for o in peer["objects"] if o.mesh is None),
        "objects": [{k: row.get(k) for k in _ROW_KEYS} for row in result["objects"]],
    }


def table_i_methods(config: BenchReconConfig) -> list[str]:
    """The Table I methods a run of ``config`` makes: the mapper's two, and ``tsdf`` unless off (or auto without open3d)."""
    from .tsdf_peer import open3d_available

    methods = list(MAPPER_METHODS)
    if config.tsdf == "on" or (config.tsdf == "auto" and open3d_available()):
        methods.append("tsdf")
    return methods


def run_table_i(
    config: BenchReconConfig, scenes: dict, device: str, prior_paths: Sequence[str] = (), progress: Optional[Callable] = None
) -> dict:
    """Table I (module docstring): the mapper's methods on every scene and seed, the peer once per scene; its JSON body."""
    from .evaluate import load_ground_truth

    eval_config = _eval_config(config)
    methods_run = table_i_methods(config)
    runs, notes = [], set()
    if "tsdf" not in methods_run and config.tsdf == "auto":
        notes.add("tsdf: open3d cannot be imported here; the TSDF peer is left out (tsdf: on makes that an error)")
    for name, folder in scenes.items():
        truths = load_ground_truth(folder, eval_config)
        for seed in config.seeds:
            for method in MAPPER_METHODS:
                run = _map_once(folder, mapper_config(config, method, seed, device, prior_paths), truths, eval_config, notes)
                run.update(scene=name, seed=seed, method=method, n_ground_truth=len(truths))
                runs.append(run)
                if progress is not None:
                    progress(f"table I {name} seed {seed} {method}")
        if "tsdf" in methods_run:
            # No random draw: one run per scene, filed under the first seed.
            run = _tsdf_once(folder, config, truths, eval_config)
            run.update(scene=name, seed=config.seeds[0], method="tsdf", n_ground_truth=len(truths))
            runs.append(run)
            if progress is not None:
                progress(f"table I {name} tsdf")
    methods = {}
    for method in methods_run:
        seeds = config.seeds if method in MAPPER_METHODS else config.seeds[:1]
        mine = [r for r in runs if r["method"] == method]
        rows = [dict(o, scene=r["scene"], seed=r["seed"]) for r in mine for o in r["objects"]]
        per_scene = {}
        for name in scenes:
            scene_runs = [r for r in mine if r["scene"] == name]
            summary = _over_seeds([o for o in rows if o["scene"] == name], seeds)
            summary.update(
                n_ground_truth=scene_runs[0]["n_ground_truth"],
                n_missed=sum(r["n_missed"] for r in scene_runs),
                n_spurious=sum(r["n_spurious"] for r in scene_runs),
                seconds=_mean_std([r["seconds"] for r in scene_runs]),
            )
            per_scene[name] = summary
        average = _over_seeds(rows, seeds)
        average.update(n_missed=sum(r["n_missed"] for r in mine), n_spurious=sum(r["n_spurious"] for r in mine))
        methods[method] = {"label": TABLE_I_METHODS[method], "runs_per_scene": len(seeds), "per_scene": per_scene,
                           "average_per_object": average}
    commands = {m: "prenom map SCENE --out OUT " + " ".join(map_command(config, m, config.seed, device, prior_paths))
                for m in MAPPER_METHODS} if config.mapper == "online" else None
    configs = {m: mapper_config(config, m, config.seed, device, prior_paths).to_dict() for m in MAPPER_METHODS}
    tsdf = None
    if "tsdf" in methods_run:
        from .tsdf_peer import TSDFConfig

        tsdf = TSDFConfig(voxel_size=float(config.tsdf_voxel_size)).to_dict()
    return {"methods": methods, "runs": runs, "notes": sorted(notes), "mapper": config.mapper,
            "map_commands": commands, "mapper_configs": configs, "tsdf_config": tsdf}


# --------------------------------------------------------------------------- Table IV


def _object_views(frames: Sequence, instance_id: int, max_views: int) -> list:
    """TrainingViews of one object: frames where it is detected, at most ``max_views`` evenly spaced."""
    from prenom_warp.core.trainer import TrainingView

    views = [TrainingView.from_frame(f, d) for f in frames for d in f.detections if d.instance_id == instance_id]
    if len(views) > max_views:
        views = [views[int(i)] for i in np.round(np.linspace(0, len(views) - 1, max_views))]
    return views


def _effective(row: AblationRow, prior) -> tuple:
    """The settings a row really trains with for one object (components need a prior)."""
    from prenom_warp.core.field import NeRFArchitecture

    if prior is None:
        return (False, False, False)
    architecture = row.architecture and prior.architecture != NeRFArchitecture()
    return (architecture, row.meta_learning, row.probabilistic_sampling)


def _train_and_score(setting: tuple, prior, views, truth, config: BenchReconConfig, seed: int, device: str, eval_config) -> dict:
    """Train one object's NeRF at ground-truth state in ``setting`` and evaluate its mesh."""
    import torch

    from .evaluate import evaluate_object
    from prenom_warp.core.field import NeRFArchitecture, ObjectField
    from prenom_warp.core.mesh import extract_mesh
    from prenom_warp.core.rays import ObjectState
    from prenom_warp.core.trainer import ObjectTrainer, TrainerConfig

    architecture, meta_learning, probabilistic = setting
    if meta_learning:
        field = prior.make_field(device)
    else:
        field = ObjectField(prior.architecture if architecture else NeRFArchitecture(), device=torch.device(device), seed=seed)
    grid = prior.density_grid_tensor(device) if probabilistic else None
    state = ObjectState(truth.T_world_object, truth.size)
    trainer_config = TrainerConfig(n_rays=config.n_rays, sampling="cdf" if probabilistic else "uniform", seed=seed)
    trainer = ObjectTrainer(field, views, state, trainer_config, density_grid=grid)
    trained = trainer.train(iterations=config.iterations, seconds=config.seconds)
    try:
        mesh = extract_mesh(field, config.mesh_resolution, float(config.mesh_threshold), state, world=True)
    except InputValueError:  # nothing crosses the threshold: no surface
        mesh = None
    record = dict(id=0, category=truth.category, T_world_object=truth.T_world_object, size=truth.size, prior=prior is not None)
    row = evaluate_object(record, mesh, truth, eval_config)
    out = {k: row.get(k) for k in ("surface_note",) + _METRIC_KEYS}
    out.update(iterations=int(trained["iterations"]), train_seconds=float(trained["seconds"]), n_parameters=int(field.n_parameters))
    return out


def run_table_iv(
    config: BenchReconConfig, scenes: dict, device: str, prior_paths: Sequence[str] = (), progress: Optional[Callable] = None
) -> dict:
    """Table IV (module docstring): the four rows per ground-truth object and seed; returns its JSON document body."""
    from prenom_warp.data.datasets import open_sequence
    from .evaluate import load_ground_truth

    eval_config = _eval_config(config)
    rows, priors, notes = [], {}, set()
    for name, folder in scenes.items():
        truths = load_ground_truth(folder, eval_config)
        priors.update(_priors([t.category for t in truths if t.category not in priors], prior_paths))
        sequence = open_sequence(folder)
        annotations, frames = sequence.annotations, list(sequence)  # truths are in annotation order
        for index, truth in enumerate(truths):
            views = _object_views(frames, int(annotations[index].instance_id), config.max_views)
            if not views:
                notes.add(f"{name}/{truth.name}: never detected, not in Table IV")
                continue
            prior = priors[truth.category]
            for seed in config.seeds:
                # The same field and ray seed in every row: a paired comparison.
                object_seed = seed * 1000 + index
                trained: dict = {}
                for row in ABLATION_ROWS:
                    setting = _effective(row, prior)
                    reused = setting in trained
                    if not reused:
                        trained[setting] = _train_and_score(setting, prior, views, truth, config, object_seed, device, eval_config)
                    rows.append(dict(trained[setting], row=row.name, scene=name, seed=seed, object=truth.name,
                                     category=truth.category, n_views=len(views), same_as_earlier_row=reused))
                if progress is not None:
                    progress(f"table IV {name} {truth.name} seed {seed}")
        del frames
    facts = _prior_facts(priors)
    for category, fact in facts.items():
        if not fact["prior"]:
            notes.add(f"{category}: no prior; every row is the baseline (default architecture, random init., uniform)")
        elif fact["default_architecture"]:
            notes.add(f"{category}: its prior uses the default architecture; the architecture row equals the baseline")
    table = {}
    for row in ABLATION_ROWS:
        mine = [r for r in rows if r["row"] == row.name]
        summary = _over_seeds(mine, config.seeds)
        summary["parameters_mb_fp32"] = float(np.mean([4e-6 * r["n_parameters"] for r in mine])) if mine else None
        summary["per_category"] = {c: _over_seeds([r for r in mine if r["category"] == c], config.seeds) for c in sorted(facts)}
        table[row.name] = dict(dataclasses.asdict(row), **summary)
    base = table[ABLATION_ROWS[0].name]["chamfer_cm"]["mean"]
    for entry in table.values():
        cd = entry["chamfer_cm"]["mean"]
        entry["chamfer_change_pct"] = None if cd is None or not base else 100.0 * (cd - base) / base
    return {"rows": table, "objects": rows, "priors": facts, "notes": sorted(notes)}



# --------------------------------------------------------------------------- Markdown


def _cell(stat: Optional[dict], digits: int = 3, spread: bool = True) -> str:
    """``mean ± std`` of a _mean_std dict ('-' where there is no value)."""
    if not stat or stat.get("mean") is None:
        return "-"
    text = f"{stat['mean']:.{digits}f}"
    if spread and stat.get("std") is not None:
        text += f" ± {stat['std']:.{digits}f}"
    return text


def _table(header: Sequence[str], body: Sequence[Sequence[str]], align: Optional[Sequence[str]] = None) -> list[str]:
    align = align or ["---"] + ["---:"] * (len(header) - 1)
    return ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"] + ["| " + " | ".join(row) + " |" for row in body]


def _provenance_line(doc: dict) -> str:
    b = doc["budget"]
    parts = []
    if b["iterations"] is not None:
        parts.append(f"{b['iterations']} iterations")
    if b["seconds"] is not None:
        parts.append(f"{b['seconds']:g} s")
    budget = " or ".join(parts) + f" of {b['n_rays']} rays per object" + (" (whichever comes first)" if len(parts) > 1 else "")
    return (f"Budget: {budget}. Seeds: {', '.join(map(str, doc['seeds']))}. Device: {doc['device']}. "
            f"Commit: `{doc['commit']}`. Wall time: {doc['wall_seconds']:.1f} s. Created {doc['created_utc']}.")


def _priors_section(facts: dict) -> list[str]:
    body = []
    for category, fact in facts.items():
        if not fact["prior"]:
            body.append([category, "no", "default (fallback)", "-"])
        else:
            arch = "default" if fact["default_architecture"] else ", ".join(f"{k}={v}" for k, v in fact["architecture"].items())
            body.append([category, "yes", arch, str(fact["n_parameters"])])
    return ["## Priors", ""] + _table(["category", "prior", "architecture", "parameters"], body, ["---", "---", "---", "---:"]) + [""]


def _notes_section(notes: Sequence[str]) -> list[str]:
    return (["## Notes", ""] + [f"- {n}" for n in notes] + [""]) if notes else []


def _noise_text(noise: Optional[dict]) -> str:
    if noise is None:
        return "Suite given (`--suite`): its sensor, segmenter and pose errors are whatever it was written with."
    return f"Suite errors: sensor `{noise['sensor']}`, masks `{noise['masks']}`, poses `{noise['poses']}`."


def table_i_markdown(doc: dict) -> str:
    """Markdown of a Table I document (:func:`run_bench_recon`)."""
    methods, scenes = doc["methods"], doc["scenes"]
    mode = doc.get("mapper", "offline")
    mapper_text = ("Online mapper as `prenom map` runs it by default" if mode == "online" else "Offline mapper (`offline=True`)")
    peer_text = (" The `tsdf` peer fuses the same frames, masks and poses once per scene (no seed)." if "tsdf" in methods else "")
    lines = ["# Table I: PRENOM against its prior-free variant and TSDF fusion (synthetic suite)", "", _provenance_line(doc), "",
             f"{mapper_text}, the same per-object budget for both mapper methods; mean over the seeds of the per-seed means "
             f"over the matched objects with a surface.{peer_text} CD: Chamfer distance, CR: completion ratio. "
             f"{_noise_text(doc.get('noise'))}", "",
             "## Paper layout (CD in cm, CR < 0.4 cm; mean over seeds)", ""]
    header = ["Method"] + [f"{s.upper()} ({scenes[s]['n_objects']} obj.) {m}" for s in scenes for m in ("CD", "CR")]
    header += ["Average/obj. CD", "Average/obj. CR", "Time (s)"]
    body = []
    for method, entry in methods.items():
        row = [method]
        for s in scenes:
            stats = entry["per_scene"][s]
            row += [_cell(stats["chamfer_cm"], spread=False), _cell(stats["completion_ratio_0.4cm"], spread=False)]
        average = entry["average_per_object"]
        seconds = [entry["per_scene"][s]["seconds"]["mean"] for s in scenes]
        row += [_cell(average["chamfer_cm"], spread=False), _cell(average["completion_ratio_0.4cm"], spread=False),
                f"{np.mean(seconds):.1f}"]
        body.append(row)
    lines += _table(header, body) + ["", "Time: mean mapping time per scene (association, initialisation, training, meshing; "
                                     "`tsdf`: reading the frames, fusion and meshing).", ""]
    metric_header = [label for _, label, _ in METRICS]
    lines += ["## Per scene (mean ± std over seeds)", ""]
    body = []
    for s in scenes:
        for method, entry in methods.items():
            st = entry["per_scene"][s]
            runs = entry.get("runs_per_scene", len(doc["seeds"]))
            body.append([s.upper(), method, f"{st['n_objects']} / {st['n_ground_truth'] * runs}", str(st["n_failed"]),
                         str(st["n_missed"]), str(st["n_spurious"])] + [_cell(st[k], d) for k, _, d in METRICS] + [_cell(st["seconds"], 1)])
    lines += _table(["scene", "method", "matched / truth", "failed", "missed", "spurious"] + metric_header + ["time (s)"], body,
                    ["---", "---"] + ["---:"] * (len(metric_header) + 5)) + [""]
    lines += ["## Average per object (mean ± std over seeds)", ""]
    body = [[m, str(e["average_per_object"]["n_objects"]), str(e["average_per_object"]["n_failed"]), str(e["average_per_object"]["n_missed"])]
            + [_cell(e["average_per_object"][k], d) for k, _, d in METRICS] for m, e in methods.items()]
    lines += _table(["method", "objects", "failed", "missed"] + metric_header, body) + [""]
    change = doc.get("chamfer_change_pct")
    if change is not None:
        lines += [f"Average CD of `prenom` relative to `prior_free`: {change:+.1f} % (the paper: 21 % lower than the best "
                  "prior-free method).", ""]
    versus = doc.get("versus_tsdf")
    if versus:
        for method, ratios in versus.items():
            parts = [f"{label} {ratios[key]:.2f}x" for key, label in (("chamfer_cm", "CD"), ("accuracy_cm", "accuracy"),
                                                                      ("completion_cm", "completion")) if ratios[key] is not None]
            if parts:
                lines.append(f"- `{method}` against `tsdf` (average per object): " + ", ".join(parts))
        lines += [""]
    lines += ["Methods:", ""] + [f"- `{m}`: {e['label']}" for m, e in methods.items()] + [""]
    if doc.get("map_commands"):
        lines += ["Each mapper run maps as this command (`--seed`: the run's seed):", ""]
        lines += [f"- `{m}`: `{c}`" for m, c in doc["map_commands"].items()] + [""]
    if doc.get("tsdf_config"):
        t = doc["tsdf_config"]
        lines += [f"TSDF peer: {1000 * t['voxel_size']:g} mm voxels, truncation {t['trunc_voxels']:g} voxels, depth up to "
                  f"{t['max_depth']:g} m, voxels seen in fewer than {t['min_frames']} frames not meshed.", ""]
    return "\n".join(lines + _priors_section(doc["priors"]) + _notes_section(doc["notes"]))


def table_iv_markdown(doc: dict) -> str:
    """Markdown of a Table IV document (:func:`run_bench_recon`)."""
    rows = doc["rows"]
    check = lambda on: "yes" if on else "-"  # noqa: E731
    lines = ["# Table IV: ablation with ground-truth object states (synthetic suite)", "", _provenance_line(doc), "",
             f"Per ground-truth object: up to {doc['config']['max_views']} views (evenly spaced over the frames where it is "
             "detected), its ground-truth box, the fixed budget; components switched on one by one. Mean over the seeds of "
             f"the per-seed means over the objects with a surface. {_noise_text(doc.get('noise'))}", ""]
    metric_header = [label for _, label, _ in METRICS]
    body = []
    for row in ABLATION_ROWS:
        e = rows[row.name]
        change = "-" if e["chamfer_change_pct"] is None else f"{e['chamfer_change_pct']:+.1f} %"
        size = "-" if e["parameters_mb_fp32"] is None else f"{e['parameters_mb_fp32']:.2f}"
        body.append([row.label, check(row.architecture), check(row.meta_learning), check(row.probabilistic_sampling)]
                    + [_cell(e[k], d) for k, _, d in METRICS] + [change, size, str(e["n_objects"]), str(e["n_failed"])])
    lines += _table(["row", "AO", "ML", "PS"] + metric_header + ["CD change", "params (MB, fp32, mean per object)", "objects", "failed"], body,
                    ["---", "---", "---", "---"] + ["---:"] * (len(metric_header) + 4))
    lines += ["", "AO: architecture optimisation, ML: meta-learning, PS: probabilistic ray sampling (paper Table IV: "
              "28-33 % lower CD with all three).", "", "## CD (cm) per category (mean ± std over seeds)", ""]
    body = []
    for category, fact in doc["priors"].items():
        kind = "no prior: rows = baseline" if not fact["prior"] else ("default arch.: AO = baseline" if fact["default_architecture"] else "yes")
        body.append([category, kind] + [_cell(rows[r.name]["per_category"][category]["chamfer_cm"]) for r in ABLATION_ROWS])
    lines += _table(["category", "prior"] + [r.label for r in ABLATION_ROWS], body, ["---", "---"] + ["---:"] * len(ABLATION_ROWS)) + [""]
    return "\n".join(lines + _priors_section(doc["priors"]) + _notes_section(doc["notes"]))


# --------------------------------------------------------------------------- the run


def _write(out: pathlib.Path, json_name: str, md_name: str, doc: dict, markdown: Callable[[dict], str]) -> None:
    from prenom_warp.base.checkpoint import atomic_write_bytes

    atomic_write_bytes(out / json_name, (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode())
    atomic_write_bytes(out / md_name, markdown(doc).encode())


def _print_summary(docs: dict, out: pathlib.Path, stream=None) -> None:
    stream = stream or sys.stdout  # resolved at call time: sys.stdout may be redirected
    if "i" in docs:
        print(f"\nTable I ({docs['i']['mapper']} mapper), average per object (mean over seeds):", file=stream)
        for method, entry in docs["i"]["methods"].items():
            a = entry["average_per_object"]
            print(f"  {method:<11} CD {_cell(a['chamfer_cm'])} cm  CR<0.4cm {_cell(a['completion_ratio_0.4cm'])}  "
                  f"({a['n_objects']} objects, {a['n_failed']} failed, {a['n_missed']} missed)", file=stream)
        if docs["i"].get("chamfer_change_pct") is not None:
            print(f"  prenom vs prior_free CD: {docs['i']['chamfer_change_pct']:+.1f} % (paper: -21 %)", file=stream)
        for method, ratios in (docs["i"].get("versus_tsdf") or {}).items():
            if ratios["chamfer_cm"] is not None:
                print(f"  {method} vs tsdf CD: {ratios['chamfer_cm']:.2f}x", file=stream)
    if "iv" in docs:
        print("\nTable IV, ground-truth states (mean over seeds):", file=stream)
        for row in ABLATION_ROWS:
            e = docs["iv"]["rows"][row.name]
            change = "" if e["chamfer_change_pct"] is None else f" ({e['chamfer_change_pct']:+.1f} %)"
            print(f"  {row.label:<48} CD {_cell(e['chamfer_cm'])} cm{change}  CR<0.4cm {_cell(e['completion_ratio_0.4cm'])}", file=stream)
    wall = sum(d["wall_seconds"] for d in docs.values()) + next(iter(docs.values()))["suite_seconds"]
    print(f"\n{wall:.1f} s (suite included); wrote " + ", ".join(str(out / n) for t in docs for n in
                                              ((TABLE_I_JSON, TABLE_I_MD) if t == "i" else (TABLE_IV_JSON, TABLE_IV_MD))), file=stream)


def run_bench_recon(
    out,
    config: BenchReconConfig = BenchReconConfig(),
    device: str = "auto",
    prior_paths: Sequence = (),
    progress: bool = True,
) -> dict:
    """Make the tables of ``config.tables`` into ``out``; returns {"i": doc, "iv": doc} (those made).

    Args:
        out: output folder (created; the tables in it are replaced).
        config: :class:`BenchReconConfig` (:data:`SMALL` for a CPU smoke run).
        device: ``auto`` (CUDA when torch sees a GPU), ``cpu``, ``cuda`` or
            ``cuda:N`` (torch and Warp).
        prior_paths: folders searched for priors first (then
            ``$PRENOM_PRIOR_PATH`` and the shipped collection).
        progress: a tqdm bar on stderr and the summary on stdout.
    """
    import torch
    from tqdm import tqdm

    from prenom_warp.mapping.output import versions
    from prenom_warp.priors.training import device_description, git_commit

    if not isinstance(config, BenchReconConfig):
        raise InputTypeError(f"config: expected a BenchReconConfig, got {type(config).__name__}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if "i" in config.tables and config.tsdf == "on":
        from .tsdf_peer import open3d_available

        if not open3d_available():  # before hours of mapping, not after them
            raise PrenomError("bench-recon tsdf: on: the TSDF peer needs open3d, which cannot be imported here (pip install open3d, "
                              "or tsdf: auto / off)")
    prior_paths = tuple(str(p) for p in prior_paths)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    scenes = prepare_suite(config, out, device)
    suite_seconds = time.perf_counter() - start
    common = dict(suite_seconds=suite_seconds, config=config.to_dict(), budget=config.budget, seeds=config.seeds, device=device_description(torch.device(device)),
                  commit=git_commit(), command=list(sys.argv), prior_paths=list(prior_paths), versions=versions(),
                  suite=str(next(iter(scenes.values())).parent), noise=config.noise if config.suite_dir is None else None)
    n_objects = {s: len(json.loads((f / "transforms.json").read_text())["objects"]) for s, f in scenes.items()}
    per_scene_i = len(config.seeds) * len(MAPPER_METHODS) + ("tsdf" in table_i_methods(config))
    total = sum(n_objects.values()) * len(config.seeds) * ("iv" in config.tables) + len(scenes) * per_scene_i * ("i" in config.tables)
    docs = {}
    with tqdm(total=total, desc="bench-recon", unit="run", file=sys.stderr, disable=not progress) as bar:
        def step(text):
            bar.set_postfix_str(text)
            bar.update(1)

        if "i" in config.tables:
            table_start = time.perf_counter()
            body = run_table_i(config, scenes, device, prior_paths, step)
            categories = {c for f in scenes.values() for c in _scene_categories(f)}
            docs["i"] = _finish_table_i(dict(common, **body), scenes, n_objects, _prior_facts(_priors(categories, prior_paths)), table_start)
            _write(out, TABLE_I_JSON, TABLE_I_MD, docs["i"], table_i_markdown)
        if "iv" in config.tables:
            table_start = time.perf_counter()
            body = run_table_iv(config, scenes, device, prior_paths, step)
            docs["iv"] = dict(common, **body, scenes={s: {"n_objects": n} for s, n in n_objects.items()},
                              wall_seconds=time.perf_counter() - table_start, created_utc=_now())
            _write(out, TABLE_IV_JSON, TABLE_IV_MD, docs["iv"], table_iv_markdown)
    if progress:
        _print_summary(docs, out)
    return docs


def _scene_categories(folder: pathlib.Path) -> list[str]:
    return [o["category"] for o in json.loads((folder / "transforms.json").read_text())["objects"]]


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    return None if a is None or not b else float(a / b)


def _finish_table_i(doc: dict, scenes: dict, n_objects: dict, priors: dict, start: float) -> dict:
    methods = doc["methods"]
    with_prior = methods["prenom"]["average_per_object"]["chamfer_cm"]["mean"]
    without = methods["prior_free"]["average_per_object"]["chamfer_cm"]["mean"]
    versus = None
    if "tsdf" in methods:
        peer = methods["tsdf"]["average_per_object"]
        versus = {}
        for method in MAPPER_METHODS:
            mine = methods[method]["average_per_object"]
            versus[method] = {key: _ratio(mine[key]["mean"], peer[key]["mean"]) for key in ("chamfer_cm", "accuracy_cm", "completion_cm")}
    doc.update(
        scenes={s: {"n_objects": n, "categories": _scene_categories(scenes[s])} for s, n in n_objects.items()},
        priors=priors,
        chamfer_change_pct=None if with_prior is None or not without else 100.0 * (with_prior - without) / without,
        versus_tsdf=versus,
        wall_seconds=time.perf_counter() - start,
        created_utc=_now(),
    )
    return doc
