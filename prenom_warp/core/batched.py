"""Training several object NeRFs of one architecture together.

:class:`BatchedTrainer` steps K objects with one hash-encoding launch for all
K x n_rays x n_samples points (each object reads and writes its own row of
the stacked tables, :func:`~prenom_warp.ops.hash_encoding.hash_grid_encode_batched`),
one batched matmul per MLP layer, one backward through both and one Adam
step over the stacked parameters; per object only its fused ray-batch launch
and its fused loss (forward and backward). On CUDA the whole batched step is
captured in one CUDA graph, like ObjectTrainer's. Design, RNG and limits:
docs/batched.md.

Each object keeps what makes it an object: its ObjectTrainer (views, pixel
pool, state, density grid, config, seed and step counter). The batch takes
the trainers' parameters and Adam state over while it trains and writes them
back with :meth:`BatchedTrainer.sync`, so every object's ObjectField is
available for mesh extraction or the mapper at any time
(:meth:`BatchedTrainer.field`).

Equivalence: a batched step of K objects computes what K separate
``ObjectTrainer.step()`` calls compute -- the same rays, samples and
background colours (``ObjectTrainer.sample_rays`` of each object: its own
seed and counter-based streams), the same losses (the same fused
``render_loss`` per object) and the same Adam update (Adam is elementwise,
so one Adam over stacked tensors is K Adams) -- up to float32 rounding of the
batched matmuls.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import torch

from prenom_warp.base.errors import InputTypeError, InputValueError
from .field import MAX_LOG_DENSITY, ObjectField
from prenom_warp.ops.field_activation import field_activation
from prenom_warp.ops.hash_encoding import HashGridConfig
from prenom_warp.ops.mlp import mlp_kind
from prenom_warp.ops.sample_mlp import sample_mlp_forward_batched
from .optim import adam_like
from .rays import ObjectState
from .trainer import ObjectTrainer, StepCapture, TrainerConfig, TrainingView, training_ops

__all__ = ["StackedFields", "BatchedTrainer", "batch_by_architecture", "batched_linear"]

# TrainerConfig fields that must agree inside a batch: they fix the shapes of
# the batched tensors or the Adam hyper-parameters of the stacked optimizer.
# The seed (and the lambdas, applied per object) may differ.
_SHARED_CONFIG = (
    "n_rays", "n_samples", "n_coarse", "sampling", "grid_resolution", "grid_refresh_every", "cdf_eps", "cdf_uniform_mix",
    "adam_betas", "adam_eps", "cuda_graph",
)  # fmt: skip


class StackedFields(torch.nn.Module):
    """K ObjectFields of one architecture as stacked parameters.

    Attributes:
        tables: (K, n_params) float32 hash tables, row k object k's.
        weights: per MLP layer a (K, n_out, n_in) float32 weight (no biases,
            as ObjectField), applied with a batched matmul.
    Parameter order (``parameters()``) mirrors ObjectField's: tables, then
    the layers, so row k of each, flattened, is ``field_k.flat_parameters()``.
    """

    def __init__(self, fields: Sequence[ObjectField]):
        super().__init__()
        fields = list(fields)
        if not fields or not all(isinstance(f, ObjectField) for f in fields):
            raise InputTypeError("fields: expected a non-empty sequence of ObjectField")
        self.architecture = fields[0].architecture
        if any(f.architecture != self.architecture for f in fields):
            raise InputValueError("fields: all fields of a batch need the same architecture (see batch_by_architecture)")
        if len({f.device for f in fields}) != 1 or len({f.use_reference for f in fields}) != 1:
            raise InputValueError("fields: all fields of a batch need the same device and use_reference")
        self.config: HashGridConfig = self.architecture.hash_grid_config()
        self.use_reference = fields[0].use_reference
        stack = lambda tensors: torch.nn.Parameter(torch.stack([t.detach() for t in tensors]).contiguous())  # noqa: E731
        self.tables = stack([f.encoding.params for f in fields])
        self.weights = torch.nn.ParameterList(
            stack([f.layers[i].weight for f in fields]) for i in range(len(fields[0].layers))
        )

    @property
    def n_objects(self) -> int:
        return self.tables.shape[0]

    def _encode(self, points: torch.Tensor) -> torch.Tensor:
        if self.use_reference:
            from prenom_warp.reference.hash_encoding import hash_grid_encode_batched
        else:
            from prenom_warp.ops.hash_encoding import hash_grid_encode_batched
        return hash_grid_encode_batched(points, self.tables, self.config)

    def raw_outputs(self, points: torch.Tensor) -> torch.Tensor:
        """(K, n_points, 3) float32 -> (K, n_points, 4) MLP outputs before activation
        (the Warp MLP kernels that ObjectField would run, ops.mlp.mlp_kind, for
        all K objects at once; else the batched torch layers)."""
        h = self._encode(points)
        arch = self.architecture
        kind = "torch" if self.use_reference else mlp_kind(h.device, h.shape[-1], arch.n_neurons, arch.n_hidden_layers)
        if kind == "per_sample":
            return sample_mlp_forward_batched(h, list(self.weights))
        for weight in self.weights[:-1]:
            h = torch.relu(batched_linear(h, weight))
        return batched_linear(h, self.weights[-1])

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, n_points, 3) -> rgb (K, n_points, 3) in (0, 1), sigma (K, n_points) > 0
        (ObjectField.forward's activations, object by object)."""
        raw = self.raw_outputs(points).contiguous()
        if self.use_reference:
            from prenom_warp.reference.field_activation import field_activation as twin

            return twin(raw, MAX_LOG_DENSITY)
        return field_activation(raw, MAX_LOG_DENSITY)

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """(K, n_points, 3) -> (K, n_points) density only."""
        return _density(self.raw_outputs(points))

    @torch.no_grad()
    def write_to(self, k: int, field: ObjectField) -> None:
        """Copy object k's parameters into ``field`` (same architecture)."""
        for target, source in zip(field.parameters(), self.parameters()):
            target.copy_(source[k].view_as(target))


class _BatchedLinear(torch.autograd.Function):
    """inputs (K, n, n_in) @ weight (K, n_out, n_in)^T, each object's weight gradient its own GEMM.

    Each weight gradient sums all n = n_rays x n_samples rows (131072 at
    4096 x 32) into a small (n_out, n_in) matrix. torch.bmm's own backward
    does that for all K objects in one strided-batched GEMM, which cuBLAS may
    run with one thread block per output tile and object, so one block reduces
    every row: a K >= 2 step then costs far more than K separate steps. One
    torch.mm per object is the very GEMM of a single object's nn.Linear
    backward (same cuBLAS heuristics, which split the long reduction over
    many blocks) and the same summation order, so a batched step computes
    what K separate steps compute; one bmm over row chunks times about the
    same but sums in another order (BENCHMARKS.md, "Alternatives measured").
    """

    @staticmethod
    def forward(ctx, inputs, weight):
        ctx.save_for_backward(inputs, weight)
        return torch.bmm(inputs, weight.transpose(1, 2))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        inputs, weight = ctx.saved_tensors
        grad_inputs = torch.bmm(grad_out, weight) if ctx.needs_input_grad[0] else None
        grad_weight = None
        if ctx.needs_input_grad[1]:
            grad_weight = torch.stack([torch.mm(g.t(), x) for g, x in zip(grad_out.unbind(0), inputs.unbind(0))])
        return grad_inputs, grad_weight


def batched_linear(inputs: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Each object's bias-free linear layer: (K, n, n_in), (K, n_out, n_in) -> (K, n, n_out).

    ``torch.bmm(inputs, weight.transpose(1, 2))``; the input gradient is the
    plain batched product, the weight gradient one GEMM per object (see
    :class:`_BatchedLinear` for why).
    """
    return _BatchedLinear.apply(inputs, weight)


def _density(raw: torch.Tensor) -> torch.Tensor:
    # ObjectField's activation: exp of the clamped log-density (field.py).
    return torch.exp(torch.clamp(raw[..., 3], max=MAX_LOG_DENSITY))


# The keys of ObjectTrainer.step's result, in the order of its values.
_LOSS_KEYS = ("loss", "colour", "depth", "density", "hit_fraction")


class BatchedTrainer:
    """Trains the objects of several ObjectTrainers together, one architecture.

    Args:
        trainers: ObjectTrainers of fields with one architecture, device and
            ``use_reference``, configs agreeing on everything but the seed and
            the loss weights, all at the same iteration with the same Adam
            step count. The batch takes over their parameters, Adam states,
            generators and counters; :meth:`sync` writes the parameters and
            Adam states back, after which each trainer can go on alone.

    Attributes:
        capture: the :class:`~prenom_warp.core.trainer.StepCapture` of the
            batched step (its CUDA graph), apart from the trainers' own.
    """

    def __init__(self, trainers: Sequence[ObjectTrainer]):
        trainers = list(trainers)
        if not trainers or not all(isinstance(t, ObjectTrainer) for t in trainers):
            raise InputTypeError("trainers: expected a non-empty sequence of ObjectTrainer")
        if len({id(t) for t in trainers}) != len(trainers):
            raise InputValueError("trainers: the same trainer appears twice")
        _check_compatible(trainers)
        self.trainers = trainers
        self.device = trainers[0].device
        self.config = trainers[0].config
        self.fields = StackedFields([t.field for t in trainers])
        # The trainers' kind of Adam with their options, over the stacked tensors.
        self.optimizer = adam_like(trainers[0].optimizer, self.fields.parameters())
        _stack_adam_state(trainers, self.optimizer, list(self.fields.parameters()))
        # ObjectTrainer's capture recipe: it needs eager_step, optimizer,
        # device and trainers (their step counters), which a batch has.
        self.capture = StepCapture("batched step")
        self._graph_inputs: tuple = ()

    @classmethod
    def from_fields(
        cls,
        fields: Sequence[ObjectField],
        views: Sequence[Sequence[TrainingView]],
        states: Sequence[ObjectState],
        configs: TrainerConfig | Sequence[TrainerConfig] = TrainerConfig(),
        density_grids: Optional[Sequence[Optional[torch.Tensor]]] = None,
    ) -> "BatchedTrainer":
        """A batch of fresh ObjectTrainers (object k: ``fields[k]``, ``views[k]``, ``states[k]``, ``configs[k]``).

        ``configs`` may be one TrainerConfig for all objects (then object k
        uses its seed plus k, so the objects do not draw the same rays).
        """
        fields, views, states = list(fields), list(views), list(states)
        if not len(fields) == len(views) == len(states):
            raise InputValueError(f"fields, views, states: expected one each per object, got {len(fields)}, {len(views)}, {len(states)}")
        if isinstance(configs, TrainerConfig):
            configs = [dataclasses.replace(configs, seed=configs.seed + k) for k in range(len(fields))]
        grids = list(density_grids) if density_grids is not None else [None] * len(fields)
        if len(configs) != len(fields) or len(grids) != len(fields):
            raise InputValueError("configs, density_grids: expected one per object")
        return cls([ObjectTrainer(*args) for args in zip(fields, views, states, configs, grids)])

    @property
    def n_objects(self) -> int:
        return len(self.trainers)

    # ---- one iteration ------------------------------------------------------

    @property
    def iteration(self) -> int:
        """The objects' common iteration count (setting it sets every trainer's)."""
        return self.trainers[0].iteration

    @iteration.setter
    def iteration(self, value: int) -> None:
        for trainer in self.trainers:
            trainer.iteration = value

    def eager_step(self) -> torch.Tensor:
        """The device work of one batched step, run eagerly: sample, encode,
        render, loss, backward, Adam, advance the counters; no host sync.
        What a CUDA graph captures; :meth:`step` adds the host's part (the
        iteration count, the grid refreshes) and is what training calls.

        Per object: its own ray batch (ObjectTrainer.sample_rays: its pool,
        seed, step counter and density grid; one launch) and its own loss
        (the fused render_loss of a single-object step, on its rows of the
        batched network outputs). Batched: the encoding, the MLP, the
        backward through both and Adam.

        Returns (K, 5) float32, row k object k's [loss, colour, depth, density, hit_fraction].
        """
        cfg = self.config
        K, n, s = self.n_objects, cfg.n_rays, cfg.n_samples
        rays = [trainer.sample_rays() for trainer in self.trainers]
        rgb, sigma = self.fields(torch.stack([r.points for r in rays]).view(K, n * s, 3))
        # unbind: each object's rows as contiguous views, whose backward is one stack.
        sigmas, rgbs = sigma.view(K, n, s).unbind(0), rgb.view(K, n, s, 3).unbind(0)
        render_loss = training_ops(self.fields.use_reference).render_loss
        losses = torch.stack([
            render_loss(r.t, r.delta, sigmas[k], rgbs[k], r.background, r.rgb, r.depth, r.is_object, r.hit, r.n_hit,
                        trainer.lambda_depth, trainer.lambda_density, trainer.config.free_space_margin,
                        trainer.config.free_space_margin_per_m2)
            for k, (r, trainer) in enumerate(zip(rays, self.trainers))
        ])  # fmt: skip
        self.optimizer.zero_grad(set_to_none=True)
        # Object k's parameters reach only loss k: the sum's gradient is each object's own.
        losses[:, 0].sum().backward()
        self.optimizer.step()
        for trainer in self.trainers:
            trainer.step_counter += 1  # the device counter ObjectTrainer.eager_step advances
        hit_fraction = torch.cat([r.n_hit for r in rays]) / n
        return torch.cat([losses.detach(), hit_fraction[:, None]], dim=1)

    def _captured_inputs(self) -> tuple:
        """The identity of every tensor a captured step reads by address
        (pools, ray maps, grids): a trainer's add_views or set_state replaces them."""
        return tuple(
            id(x) for t in self.trainers for x in (t.pool.uv, t.ray_linear, t.ray_origin, t.density_grid)
        )

    def _graph_step(self) -> torch.Tensor:
        if self.capture.graph is not None and self._graph_inputs != self._captured_inputs():
            self.capture.invalidate()  # new pools or maps: capture again
        if self.capture.graph is None:
            self._graph_inputs = self._captured_inputs()
        return self.capture.step(self)

    def step(self) -> dict:
        """One iteration of every object; returns the losses as detached (K,)
        device tensors (``loss``, ``colour``, ``depth``, ``density``,
        ``hit_fraction``), entry k what object k's ObjectTrainer.step returns."""
        use_graph = self.capture.usable(self.device, self.config, self.fields.use_reference)
        values = self._graph_step() if use_graph else self.eager_step()
        self._finish_iteration()
        return dict(zip(_LOSS_KEYS, values.unbind(1)))

    def _finish_iteration(self) -> None:
        """Advance the iteration and refresh the grids when due."""
        self.iteration += 1
        cfg = self.config
        if cfg.sampling == "cdf" and cfg.grid_refresh_every and self.iteration % cfg.grid_refresh_every == 0:
            self.refresh_density_grids()

    @torch.no_grad()
    def refresh_density_grids(self, chunk: int = 1 << 18) -> torch.Tensor:
        """Recompute every object's sampling grid from its density (as
        ObjectTrainer.refresh_density_grid); returns them (K, R, R, R)."""
        from prenom_warp.ops.density_grid import density_grid_points

        R = self.config.grid_resolution
        points = density_grid_points(R, self.device)
        per_launch = max(1, chunk // self.n_objects)  # bound the encoding's memory like field_density_grid
        values = [
            self.fields.density(points[i : i + per_launch].expand(self.n_objects, -1, -1).contiguous())
            for i in range(0, points.shape[0], per_launch)
        ]
        grids = torch.cat(values, dim=1).view(self.n_objects, R, R, R)
        for k, trainer in enumerate(self.trainers):
            # In place, as ObjectTrainer.refresh_density_grid: a captured step reads the grid by address.
            if trainer.density_grid is not None and trainer.density_grid.shape == grids[k].shape:
                trainer.density_grid.copy_(grids[k])
            else:
                trainer.density_grid = grids[k].contiguous()
                self.capture.invalidate()
        return grids

    # ---- the objects' own fields --------------------------------------------

    def sync(self) -> None:
        """Write every object's parameters and Adam state back to its ObjectTrainer and field."""
        stacked = list(self.fields.parameters())
        for k, trainer in enumerate(self.trainers):
            self.fields.write_to(k, trainer.field)
            for own, param in zip(trainer.field.parameters(), stacked):
                state = self.optimizer.state.get(param)
                if not state:
                    continue
                handed = {
                    "step": state["step"],
                    "exp_avg": state["exp_avg"][k].view_as(own),
                    "exp_avg_sq": state["exp_avg_sq"][k].view_as(own),
                }
                mine = trainer.optimizer.state.get(own)
                if mine and all(key in mine and mine[key].shape == v.shape and mine[key].device == v.device
                                for key, v in handed.items()):
                    # In place: a CUDA graph the trainer captured before the batch
                    # updates these very tensors, and so stays valid.
                    with torch.no_grad():
                        for key, value in handed.items():
                            mine[key].copy_(value)
                else:
                    trainer.optimizer.state[own] = {key: value.clone() for key, value in handed.items()}
                    trainer.capture.invalidate()  # a captured step would update the old tensors: capture again

    def field(self, k: int) -> ObjectField:
        """Object k's ObjectField (its trainer's), holding the batch's current
        parameters of object k (its Adam state is handed back by :meth:`sync`)."""
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < self.n_objects:
            raise InputValueError(f"k: expected an object index in [0, {self.n_objects}), got {k!r}")
        self.fields.write_to(k, self.trainers[k].field)
        return self.trainers[k].field

    def train(self, iterations: int) -> dict:
        """Run ``iterations`` steps, then :meth:`sync`; returns the last losses as (K,) CPU tensors."""
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
            raise InputValueError(f"iterations: expected an integer >= 0, got {iterations!r}")
        last: dict = {}
        for _ in range(iterations):
            last = self.step()
        self.sync()
        return {key: value.cpu() for key, value in last.items()}


def _check_compatible(trainers: Sequence[ObjectTrainer]) -> None:
    first = trainers[0]
    for i, trainer in enumerate(trainers[1:], start=1):
        if trainer.field.architecture != first.field.architecture:
            raise InputValueError(f"trainers[{i}]: another architecture than trainers[0] (see batch_by_architecture)")
        for name in _SHARED_CONFIG:
            if getattr(trainer.config, name) != getattr(first.config, name):
                raise InputValueError(f"trainers[{i}]: config.{name} differs from trainers[0]'s; a batch shares it")
        if trainer.learning_rate != first.learning_rate:
            raise InputValueError(f"trainers[{i}]: learning rate differs from trainers[0]'s; a batch shares one Adam")
        if trainer.iteration != first.iteration:
            raise InputValueError(f"trainers[{i}]: at iteration {trainer.iteration}, trainers[0] at {first.iteration}")
        if trainer.device != first.device or trainer.field.use_reference != first.field.use_reference:
            raise InputValueError(f"trainers[{i}]: another device or use_reference than trainers[0]")


def _stack_adam_state(trainers, optimizer, stacked: list) -> None:
    """Carry the trainers' Adam moments over into the stacked optimizer (all
    fresh, or all at the same Adam step)."""
    per_trainer = [[t.optimizer.state.get(p) for p in t.field.parameters()] for t in trainers]
    fresh = [all(not s for s in states) for states in per_trainer]
    if all(fresh):
        return
    steps = {float(states[0]["step"]) for states in per_trainer if states[0]}
    if any(fresh) or len(steps) != 1:
        raise InputValueError("trainers: their Adam states differ in step count; batch trainers at the same Adam step")
    for j, param in enumerate(stacked):
        states = [states[j] for states in per_trainer]
        optimizer.state[param] = {
            "step": states[0]["step"].clone(),
            "exp_avg": torch.stack([s["exp_avg"] for s in states]).view_as(param).clone(),
            "exp_avg_sq": torch.stack([s["exp_avg_sq"] for s in states]).view_as(param).clone(),
        }


def _group_key(trainer: ObjectTrainer) -> tuple:
    cfg = trainer.config
    shared = tuple(getattr(cfg, name) for name in _SHARED_CONFIG)
    return (trainer.field.architecture, shared, trainer.learning_rate, trainer.iteration, str(trainer.device), trainer.field.use_reference)


def batch_by_architecture(trainers: Sequence[ObjectTrainer]) -> list[BatchedTrainer]:
    """Group trainers that can share a batch (architecture, shared config,
    iteration, device) into BatchedTrainers, in order of first appearance."""
    groups: dict = {}
    for trainer in trainers:
        if not isinstance(trainer, ObjectTrainer):
            raise InputTypeError(f"trainers: expected ObjectTrainer objects, got {type(trainer).__name__}")
        groups.setdefault(_group_key(trainer), []).append(trainer)
    return [BatchedTrainer(group) for group in groups.values()]

