"""Object reconstruction tasks for meta-learning and architecture search.

A task (paper, Sec. III-A) is what is needed to reconstruct one object given
its pose and size: RGB-D views with instance masks and camera poses, split
into training and test views, plus the ground truth (mesh, pose, size). As in
the paper and the authors' code: 640x480 images, vertical field of view
42.5 deg, 25-50 training and 5-11 test views, cameras uniformly on a sphere
of radius 1.1-2.5 x the object's largest dimension looking at its centre,
the object's size around its category mean (+-10% scale).

Tasks are generated on the fly (:func:`make_task`, :func:`iter_tasks`) or
cached on disk (:func:`save_task`, :func:`load_task`; format in
docs/shapes.md: JSON + compressed npz read with ``allow_pickle=False`` + PLY).

Generalisation across shape families: :class:`FamilyShapes` is a shape
source of chosen procedural families (``data.shapes.FAMILIES``), and
:func:`leave_one_family_out` / :func:`family_folds` say which families a
prior meta-learns on and which one its test tasks come from (never one of
the former).
"""

from __future__ import annotations

import json
import pathlib
import time
import zlib
from dataclasses import asdict, dataclass, field
from typing import Iterator, Optional

import numpy as np

from prenom_warp.base.configs import check_known_keys
from prenom_warp.base.errors import DatasetError, InputTypeError, InputValueError
from prenom_warp.base.frames import CameraIntrinsics, RGBDFrame, check_rigid_transform
from .shapes import FAMILIES, ShapeSource, category_spec, check_family
from .render import (
    RaycastRenderer,
    RenderObject,
    SensorNoise,
    add_sensor_noise,
    detections_from_mask,
    intrinsics_from_fov,
    look_at,
)

__all__ = [
    "TaskConfig",
    "ReconstructionTask",
    "make_task",
    "iter_tasks",
    "sphere_camera_poses",
    "save_task",
    "load_task",
    "TASK_FORMAT",
    "TASK_FORMAT_VERSION",
    "FamilyShapes",
    "FamilySplit",
    "leave_one_family_out",
    "family_folds",
]

TASK_FORMAT = "prenom_warp.task"
TASK_FORMAT_VERSION = 1
_INSTANCE_ID = 1  # the task's object in its instance masks


@dataclass(frozen=True)
class TaskConfig:
    """How tasks are rendered; the defaults are the paper's / authors' values.

    Attributes:
        width, height: image size in pixels (paper: 640x480).
        vertical_fov_deg: vertical field of view (authors' code: 42.5).
        n_train_views, n_test_views: inclusive ranges of view counts
            (authors' code: 25-50 training, 5-11 test views).
        radius_factor: camera distance range as multiples of the object's
            largest box dimension (authors' code: 1.1-2.5).
        scale_jitter: the object's box diagonal is the category's mean
            diagonal times U(1 - j, 1 + j) (paper: +-10%).
        noise: optional sensor noise on the rendered views.
    """

    width: int = 640
    height: int = 480
    vertical_fov_deg: float = 42.5
    n_train_views: tuple[int, int] = (25, 50)
    n_test_views: tuple[int, int] = (5, 11)
    radius_factor: tuple[float, float] = (1.1, 2.5)
    scale_jitter: float = 0.1
    noise: Optional[SensorNoise] = None

    @classmethod
    def small(cls, width: int = 80, height: int = 60, n_train_views=(6, 10), n_test_views=(2, 3), **kwargs) -> "TaskConfig":
        """A CPU-sized variant (tests, CPU meta-learning); the FoV is unchanged."""
        return cls(width=width, height=height, n_train_views=tuple(n_train_views), n_test_views=tuple(n_test_views), **kwargs)

    def __post_init__(self):
        for name in ("n_train_views", "n_test_views", "radius_factor"):
            lo, hi = getattr(self, name)
            if lo > hi or lo <= 0:
                raise InputValueError(f"TaskConfig.{name}: expected 0 < lo <= hi, got {(lo, hi)}")
        if self.radius_factor[0] < 1.0:
            # Closer than the largest dimension could put the camera inside the box.
            raise InputValueError(f"TaskConfig.radius_factor must be >= 1, got {self.radius_factor}")
        if not 0.0 <= self.scale_jitter < 1.0:
            raise InputValueError(f"TaskConfig.scale_jitter must be in [0, 1), got {self.scale_jitter}")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return intrinsics_from_fov(self.width, self.height, self.vertical_fov_deg)

    def to_dict(self) -> dict:
        """JSON-safe dict (tuples as lists); :meth:`from_dict` reads it back."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: dict) -> "TaskConfig":
        """The config of a JSON/YAML dict; unknown keys are an InputValueError."""
        data = dict(data)
        check_known_keys("tasks", data, cls)
        for key in ("n_train_views", "n_test_views", "radius_factor"):
            if key in data:
                data[key] = tuple(data[key])
        if data.get("noise") is not None:
            data["noise"] = SensorNoise(**data["noise"])
        return cls(**data)


@dataclass
class ReconstructionTask:
    """One object's reconstruction task.

    Attributes:
        category, instance_id: which shape (``instance_id`` of its source).
        seed: the task's seed (size, views, noise).
        mesh: ground-truth ``trimesh.Trimesh`` in the object frame (metres).
        T_world_object: (4, 4) object-to-world pose.
        size: (3,) full box extents in metres along the object axes.
        intrinsics: the views' camera.
        train_views, test_views: :class:`~prenom_warp.base.frames.RGBDFrame` lists;
            the object has instance id 1 and label ``category``.
    """

    category: str
    instance_id: str
    seed: int
    mesh: object
    T_world_object: np.ndarray
    size: np.ndarray
    intrinsics: CameraIntrinsics
    train_views: list = field(default_factory=list)
    test_views: list = field(default_factory=list)

    @property
    def views(self) -> list:
        return list(self.train_views) + list(self.test_views)


def sphere_camera_poses(center, radius_range, n_views: int, rng: np.random.Generator) -> np.ndarray:
    """(n_views, 4, 4) camera-to-world poses uniform on a sphere shell, looking at ``center``.

    Directions are uniform on the unit sphere (normalised Gaussians), radii
    uniform in ``radius_range`` (metres); the image "up" is world +z.
    """
    directions = rng.standard_normal((n_views, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.uniform(radius_range[0], radius_range[1], n_views)
    center = np.asarray(center, dtype=np.float64)
    return np.stack([look_at(center + r * d, center) for r, d in zip(radii, directions)])


class _Stages:
    """Wall time per stage into ``timings`` (seconds, added up); a no-op when it is None.

    The Warp device is synchronised at the end of each stage so that
    asynchronous device work is charged to the stage that queued it.
    """

    def __init__(self, timings: Optional[dict], device: str):
        self.timings, self.device, self._name, self._t0 = timings, device, None, 0.0

    def __call__(self, name: str) -> "_Stages":
        self._name = name
        return self

    def __enter__(self):
        self._t0 = time.perf_counter()

    def __exit__(self, *exc):
        if self.timings is not None:
            if not str(self.device).startswith("cpu"):
                from prenom_warp.ops.common import warp

                warp().synchronize_device(self.device)  # an initialised runtime (warp() inits it)
            self.timings[self._name] = self.timings.get(self._name, 0.0) + time.perf_counter() - self._t0


def make_task(
    source,
    instance_id: str,
    seed: int = 0,
    config: TaskConfig = TaskConfig(),
    device: str = "cpu",
    T_world_object: Optional[np.ndarray] = None,
    timings: Optional[dict] = None,
) -> ReconstructionTask:
    """Render one task of ``source``'s instance ``instance_id``.

    Args:
        source: a :class:`~prenom_warp.data.shapes.ShapeSource`.
        seed: draws the size factor, the view counts, the cameras and the noise.
        config: image size, FoV, view counts, camera distances, noise.
        device: Warp device of the renderer ("cpu", "cuda", ...).
        T_world_object: object pose (default identity: the world is the object frame).
        timings: if a dict, receives the seconds of each stage ("shape", "cameras",
            "bvh", "raycast", "noise", "frames"; docs/performance_tasks.md).
    """
    stage = _Stages(timings, device)
    rng = np.random.default_rng([int(seed), 0x7A5C])
    with stage("shape"):  # generated on first use, then a cached copy
        mesh = source.mesh(instance_id)
        factor = rng.uniform(1.0 - config.scale_jitter, 1.0 + config.scale_jitter)
        mesh.apply_scale(source.spec.mean_diagonal * factor / float(np.linalg.norm(mesh.extents)))
        size = np.asarray(mesh.extents, dtype=np.float64)
    with stage("cameras"):
        T = np.eye(4) if T_world_object is None else check_rigid_transform(T_world_object, "T_world_object")
        n_train = int(rng.integers(config.n_train_views[0], config.n_train_views[1] + 1))
        n_test = int(rng.integers(config.n_test_views[0], config.n_test_views[1] + 1))
        largest = float(size.max())
        radius = (config.radius_factor[0] * largest, config.radius_factor[1] * largest)
        poses = sphere_camera_poses(T[:3, 3], radius, n_train + n_test, rng)
        noise_seed = int(rng.integers(2**31))
    with stage("bvh"):
        renderer = RaycastRenderer([RenderObject(mesh, T, _INSTANCE_ID, source.category)], device=device)
    with stage("raycast"):
        result = renderer.render(config.intrinsics, poses, face_index=False)
    with stage("noise"):
        if config.noise is not None:
            add_sensor_noise(result, config.noise, noise_seed, intrinsics=config.intrinsics)
    with stage("frames"):
        frames = renderer.frames(result, config.intrinsics, poses)
    return ReconstructionTask(
        category=source.category,
        instance_id=instance_id,
        seed=int(seed),
        mesh=mesh,
        T_world_object=T,
        size=size,
        intrinsics=config.intrinsics,
        train_views=frames[:n_train],
        test_views=frames[n_train:],
    )


def iter_tasks(
    source,
    n_tasks: int,
    split: str = "train",
    seed: int = 0,
    config: TaskConfig = TaskConfig(),
    device: str = "cpu",
    split_seed: int = 0,
) -> Iterator[ReconstructionTask]:
    """``n_tasks`` tasks on instances of ``split`` drawn uniformly (with replacement).

    Task ``k`` has seed ``(seed, k)`` folded into one int, so the stream is
    reproducible and a task does not depend on the ones before it.
    """
    ids = source.split(split, seed=split_seed)
    if not ids:
        raise InputValueError(f"{source.category}: split {split!r} is empty")
    pick = np.random.default_rng([int(seed), 0x51E7])
    for k in range(int(n_tasks)):
        instance = ids[int(pick.integers(len(ids)))]
        task_seed = int(np.random.default_rng([int(seed), k]).integers(2**31))
        yield make_task(source, instance, task_seed, config, device)


# ---- on-disk cache -----------------------------------------------------------------------------

_VIEW_DTYPES = {
    "rgb": np.uint8,
    "depth": np.float32,
    "instance_mask": np.int32,
    "T_world_camera": np.float64,
    "is_test": np.bool_,
}


def save_task(task: ReconstructionTask, folder) -> pathlib.Path:
    """Write ``task`` to ``folder`` (created): task.json, views.npz, mesh.ply.

    RGB is stored as uint8 (rounded), depth as float32 metres, masks as
    int32; training views first, then test views (``is_test``). The folder
    is staged beside ``folder`` and renamed into place at the end
    (:func:`prenom_warp.base.checkpoint.atomic_folder`; an existing one is
    replaced), so a crash never leaves a half-written cache under its name.
    """
    from prenom_warp.base.checkpoint import atomic_folder

    with atomic_folder(folder) as stage:
        _write_task(task, stage)
    return pathlib.Path(folder)


def _write_task(task: ReconstructionTask, folder: pathlib.Path) -> None:
    views = task.views
    np.savez_compressed(
        folder / "views.npz",
        rgb=np.stack([np.round(np.clip(v.rgb, 0, 1) * 255).astype(np.uint8) for v in views]),
        depth=np.stack([v.depth.astype(np.float32) for v in views]),
        instance_mask=np.stack([v.instance_mask.astype(np.int32) for v in views]),
        T_world_camera=np.stack([np.asarray(v.T_world_camera, dtype=np.float64) for v in views]),
        is_test=np.array([False] * len(task.train_views) + [True] * len(task.test_views)),
    )
    task.mesh.export(folder / "mesh.ply")
    meta = {
        "format": TASK_FORMAT,
        "version": TASK_FORMAT_VERSION,
        "category": task.category,
        "instance_id": task.instance_id,
        "seed": task.seed,
        "size": [float(s) for s in task.size],
        "T_world_object": np.asarray(task.T_world_object, dtype=np.float64).tolist(),
        "intrinsics": asdict(task.intrinsics),
        "n_train_views": len(task.train_views),
        "n_test_views": len(task.test_views),
        "instance_id_in_masks": _INSTANCE_ID,
        "files": {"views": "views.npz", "mesh": "mesh.ply"},
    }
    (folder / "task.json").write_text(json.dumps(meta, indent=1))


def _read_meta(folder: pathlib.Path) -> dict:
    path = folder / "task.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot read task metadata ({exc})") from exc
    if meta.get("format") != TASK_FORMAT or meta.get("version") != TASK_FORMAT_VERSION:
        raise DatasetError(f"{path}: not a {TASK_FORMAT} v{TASK_FORMAT_VERSION} file")
    required = ("category", "instance_id", "seed", "size", "T_world_object", "intrinsics", "n_train_views", "n_test_views")
    missing = [k for k in required if k not in meta]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing}")
    return meta


def _read_views(path: pathlib.Path, n_views: int, h: int, w: int) -> dict:
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot read views ({exc})") from exc
    shapes = {"rgb": (n_views, h, w, 3), "depth": (n_views, h, w), "instance_mask": (n_views, h, w),
              "T_world_camera": (n_views, 4, 4), "is_test": (n_views,)}
    for key, dtype in _VIEW_DTYPES.items():
        if key not in arrays:
            raise DatasetError(f"{path}: missing array {key!r}")
        if arrays[key].dtype != dtype or arrays[key].shape != shapes[key]:
            raise DatasetError(
                f"{path}: {key} must be {np.dtype(dtype)} {shapes[key]}, got {arrays[key].dtype} {arrays[key].shape}"
            )
    if not np.all(np.isfinite(arrays["depth"])) or np.any(arrays["depth"] < 0):
        raise DatasetError(f"{path}: depth must be finite and >= 0 metres")
    return arrays


def load_task(folder) -> ReconstructionTask:
    """Read a task written by :func:`save_task`; DatasetError if anything is inconsistent."""
    import trimesh

    folder = pathlib.Path(folder)
    meta = _read_meta(folder)
    try:
        intr = CameraIntrinsics(**meta["intrinsics"])
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{folder / 'task.json'}: bad intrinsics ({exc})") from exc
    n_train, n_test = int(meta["n_train_views"]), int(meta["n_test_views"])
    arrays = _read_views(folder / meta.get("files", {}).get("views", "views.npz"), n_train + n_test, intr.height, intr.width)
    if arrays["is_test"].tolist() != [False] * n_train + [True] * n_test:
        raise DatasetError(f"{folder}: is_test does not match n_train_views/n_test_views")
    try:
        T_wo = check_rigid_transform(meta["T_world_object"], "T_world_object")
        frames = []
        for i in range(n_train + n_test):
            mask = arrays["instance_mask"][i]
            frames.append(
                RGBDFrame(
                    rgb=arrays["rgb"][i].astype(np.float32) / 255.0,
                    depth=arrays["depth"][i],
                    T_world_camera=check_rigid_transform(arrays["T_world_camera"][i], f"T_world_camera[{i}]"),
                    intrinsics=intr,
                    instance_mask=mask,
                    detections=detections_from_mask(mask, {_INSTANCE_ID: meta["category"]}),
                    index=i,
                ).validate(f"{folder} view {i}")
            )
    except (InputValueError, InputTypeError) as exc:
        raise DatasetError(f"{folder}: {exc}") from exc
    mesh_path = folder / meta.get("files", {}).get("mesh", "mesh.ply")
    try:
        mesh = trimesh.load(mesh_path, force="mesh")
    except Exception as exc:  # trimesh raises many types for broken files
        raise DatasetError(f"{mesh_path}: cannot load mesh ({exc})") from exc
    return ReconstructionTask(
        category=meta["category"],
        instance_id=meta["instance_id"],
        seed=int(meta["seed"]),
        mesh=mesh,
        T_world_object=T_wo,
        size=np.asarray(meta["size"], dtype=np.float64),
        intrinsics=intr,
        train_views=frames[:n_train],
        test_views=frames[n_train:],
    )


# ---- shape families: sources and leave-one-family-out splits -----------------------------------


class FamilyShapes(ShapeSource):
    """``n_per_family`` procedural instances of each of ``families`` of one category.

    Instance ``"{category}_{family}_{i:04d}"`` is
    ``make_shape(category, seed=(seed, category index, crc32(family), i), detail, family)``:
    the family is in the id, and an instance does not depend on which other
    families the source holds. ``split("train"/"test")`` is the seeded 95/5
    split of all the source's instances (:func:`~prenom_warp.data.shapes.split_instances`);
    the meshes are not cached on disk (ProceduralShapes' cache is for the
    classic family).
    """

    def __init__(self, category: str, families, n_per_family: int = 50, seed: int = 0, detail: float = 1.0,
                 cache_size: int = 16):
        category_spec(category)
        if isinstance(families, str):
            families = (families,)
        families = tuple(check_family(category, f) for f in families)
        if not families or len(set(families)) != len(families):
            raise InputValueError(f"{category}: families must be distinct and at least one, got {families}")
        if not isinstance(n_per_family, int) or n_per_family < 1:
            raise InputValueError(f"n_per_family must be an integer >= 1, got {n_per_family!r}")
        if detail <= 0:
            raise InputValueError(f"detail must be > 0, got {detail}")
        self.families, self.n_per_family, self.seed, self.detail = families, n_per_family, int(seed), float(detail)
        self._spec_of = {f"{category}_{f}_{i:04d}": (f, i) for f in families for i in range(n_per_family)}
        super().__init__(category, list(self._spec_of), cache_size)

    def family_of(self, instance_id: str) -> str:
        """The family of one of this source's instances."""
        if instance_id not in self._spec_of:
            raise InputValueError(f"{self.category}: unknown instance id {instance_id!r}")
        return self._spec_of[instance_id][0]

    def _load(self, instance_id: str):
        from .shapes import make_shape

        family, i = self._spec_of[instance_id]
        seed = [self.seed, self.spec.index, zlib.crc32(family.encode()), i]
        return make_shape(self.category, seed=seed, detail=self.detail, family=family)


@dataclass(frozen=True)
class FamilySplit:
    """Which families of ``category`` a prior meta-learns on and which its test tasks come from.

    Attributes:
        category: the category.
        train_families: the families of the meta-learning tasks.
        test_families: the held-out families (disjoint from ``train_families``).
    """

    category: str
    train_families: tuple
    test_families: tuple

    def __post_init__(self):
        for f in self.train_families + self.test_families:
            check_family(self.category, f)
        if not self.train_families or not self.test_families:
            raise InputValueError(f"{self.category}: a family split needs training and test families")
        if set(self.train_families) & set(self.test_families):
            raise InputValueError(f"{self.category}: families {sorted(set(self.train_families) & set(self.test_families))}"
                                  " are in both the training and the test families")

    @property
    def name(self) -> str:
        """``"<category>-without-<held-out families>"``: a file or folder name for the fold."""
        return f"{self.category}-without-{'+'.join(self.test_families)}"

    def sources(self, n_per_family: int = 50, seed: int = 0, detail: float = 1.0) -> tuple:
        """(training source, test source): :class:`FamilyShapes` of the two family sets."""
        return (FamilyShapes(self.category, self.train_families, n_per_family, seed, detail),
                FamilyShapes(self.category, self.test_families, n_per_family, seed, detail))

    def to_dict(self) -> dict:
        return {"category": self.category, "train_families": list(self.train_families),
                "test_families": list(self.test_families)}


def leave_one_family_out(category: str, held_out: Optional[str] = None) -> FamilySplit:
    """Meta-learn on all of ``category``'s families but ``held_out``, test on ``held_out``.

    ``held_out`` defaults to the category's last family in ``FAMILIES``
    (never the classic one, whose shapes the shipped priors and the scenes use).
    """
    families = FAMILIES[category_spec(category).name]
    held_out = families[-1] if held_out is None else check_family(category, held_out)
    return FamilySplit(category, tuple(f for f in families if f != held_out), (held_out,))


def family_folds(category: str) -> list:
    """One :func:`leave_one_family_out` split per family of ``category`` (each held out once)."""
    return [leave_one_family_out(category, f) for f in FAMILIES[category_spec(category).name]]
