"""Run every benchmark and write one JSON per benchmark into OUT_DIR.

    bash benchmarks/run_all.sh OUT_DIR                        # everything, CUDA
    bash benchmarks/run_all.sh --only train_step,kernels OUT_DIR
    bash benchmarks/run_all.sh --quick --device cpu --only host_overhead OUT_DIR
    bash benchmarks/run_all.sh --list

Set-up first, as a normal install does: the tree is copied (so that no stale
build folder of the checkout is packaged), built and installed with
``pip install --no-deps --no-build-isolation --target WORK/site``, which
compiles the package's bytecode; the benchmarks then import that copy
(PYTHONPATH; the checkout is taken off it), never the checkout. Where the
interpreter finds no bytecode for the modules a run imports (a read-only
site-packages, PYTHONDONTWRITEBYTECODE), every process would compile torch
and the rest again and pay seconds of start-up a normal install does not:
then they are compiled once into WORK/pycache (PYTHONPYCACHEPREFIX) and
every benchmark reads them there. Dependencies are not installed (an offline
machine has them, warp-lang from ../shared/device/stage-warp.sh).

Then each benchmark runs in its own process with its standard arguments
(``--quick``: small sizes, for checking the runner itself), its output in
OUT_DIR/<name>.json and its log in OUT_DIR/logs/<name>.log. A benchmark that
fails, times out or lacks its input is recorded and the next one runs.
OUT_DIR/index.json names the card, commit, torch and warp versions, the
set-up, and each benchmark's commands, exit status and wall time; it is
rewritten after every benchmark, so a run cut short keeps what it finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time
from typing import Callable, Optional

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_ROOM = ROOT.parent / "shared" / "datasets" / "cube_diorama" / "room"
# Not copied into the build's source tree: outputs, environments, results, staging folders.
COPY_IGNORE = shutil.ignore_patterns(".git", ".venv", "build", "results", "out", "__pycache__", "*.egg-info",
                                     ".pytest_cache", ".hypothesis", ".wp*", ".whl", ".room*")  # fmt: skip
# What a benchmark run imports: its bytecode is what start-up times depend on.
IMPORTED_MODULES = ["prenom_warp", "prenom_warp.apps.cli", "prenom_warp.mapping", "prenom_warp.core.trainer",
                    "prenom_warp.core.batched", "prenom_warp.priors.meta_learning", "prenom_warp.evaluation.evaluate",
                    "prenom_warp.search", "prenom_warp.core.mesh", "torch", "torch.optim", "torch._dynamo", "numpy",
                    "scipy.stats", "scipy.spatial", "scipy.sparse.csgraph", "scipy.optimize", "cv2", "skimage.measure",
                    "trimesh", "pymoo", "warp", "safetensors", "PIL.Image", "yaml", "tqdm"]  # fmt: skip


@dataclasses.dataclass
class Context:
    """What a benchmark's commands are built from."""

    python: str
    prenom: list  # the command that runs the CLI
    device: str
    quick: bool
    out: pathlib.Path
    room: pathlib.Path

    def script(self, name: str, *args) -> list:
        return [self.python, str(HERE / name), *map(str, args)]

    def json(self, name: str) -> pathlib.Path:
        return self.out / f"{name}.json"

    def folder(self, name: str) -> pathlib.Path:
        return self.out / name


@dataclasses.dataclass
class Benchmark:
    """One benchmark: ``commands(ctx)`` gives the command lines (lists; a list of
    lists runs side by side), ``collect(ctx)`` the JSON document where the
    commands do not write OUT_DIR/<name>.json themselves."""

    name: str
    what: str
    commands: Callable[[Context], list]
    timeout_s: int = 600
    cuda_only: bool = False
    needs_room: bool = False
    collect: Optional[Callable[[Context], dict]] = None


def _quick(ctx: Context, *args) -> list:
    return list(map(str, args)) if ctx.quick else []


def _read(path: pathlib.Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _map_commands(name: str, extra: list) -> Callable[[Context], list]:
    def commands(ctx: Context) -> list:
        run = ctx.folder(name)
        small = _quick(ctx, "--max-frames", 6, "--iterations", 5, "--frame-iterations", 2, "--rays", 256,
                       "--mesh-resolution", 32)  # fmt: skip
        return [
            [*ctx.prenom, "map", str(ctx.room), "--format", "cube-diorama", "--device", ctx.device, *extra, *small,
             "--out", str(run)],
            [*ctx.prenom, "eval", str(run), "--gt", str(ctx.room), "--device", ctx.device, "--out", str(run) + "_eval"],
        ]  # fmt: skip

    return commands


def _map_collect(name: str) -> Callable[[Context], dict]:
    def collect(ctx: Context) -> dict:
        run = _read(ctx.folder(name) / "run.json") or {}
        return {"benchmark": name, "timings": run.get("timings"), "device": run.get("device"),
                "versions": run.get("versions"), "frames": run.get("frames"), "argv": run.get("argv"),
                "pose_evaluation": run.get("evaluation"), "skipped": run.get("skipped"),
                "eval": _read(pathlib.Path(str(ctx.folder(name)) + "_eval") / "eval.json")}  # fmt: skip

    return collect


def _files_collect(name: str, files: list) -> Callable[[Context], dict]:
    """The JSON files a command wrote into OUT_DIR/<name>/, in one document."""

    def collect(ctx: Context) -> dict:
        return {"benchmark": name, "folder": str(ctx.folder(name)),
                "files": {f: _read(ctx.folder(name) / f) for f in files}}  # fmt: skip

    return collect


# Categories of the priors' evaluation, in groups that run side by side (quality, not timing).
PRIOR_GROUPS = (("display", "laptop", "chair"), ("mug", "ball", "keyboard"), ("mouse", "book", "plant"))


def _eval_priors(ctx: Context) -> list:
    if ctx.quick:
        # --mode shipped: this benchmark scores the shipped priors (eval_priors' default, lofo, meta-learns its own).
        return [ctx.script("eval_priors.py", "--mode", "shipped", "--device", ctx.device, "--preset", "cpu", "--categories", "mug",
                           "--n-test-tasks", 1, "--budgets", 5, 10, "--out", ctx.folder("eval_priors"))]  # fmt: skip
    parts = [ctx.folder("eval_priors") / f"part{k}" for k in range(len(PRIOR_GROUPS))]
    side_by_side = [ctx.script("eval_priors.py", "--mode", "shipped", "--device", ctx.device, "--n-test-tasks", 3, "--mesh-prior-fill",
                               "--categories", *group, "--out", part) for group, part in zip(PRIOR_GROUPS, parts)]  # fmt: skip
    return [side_by_side, ctx.script("eval_priors.py", "--merge", *parts, "--out", ctx.folder("eval_priors"))]


def _script(name: str, what: str, script: str, quick: list, full: tuple = (), **kwargs) -> Benchmark:
    """A benchmark script that writes OUT_DIR/<name>.json itself (``--out``): its
    standard arguments ``full``, or ``quick`` with --quick."""

    def commands(c: Context) -> list:
        return [c.script(script, "--device", c.device, "--out", c.json(name), *(quick if c.quick else full))]

    return Benchmark(name, what, commands, **kwargs)


BENCHMARKS = [
    _script("train_step", "one training iteration: Warp (eager, CUDA graph) vs the all-twin step", "bench_train_step.py",
            ["--n-rays", 256, "--repeats", 2, "--warmup", 1]),
    _script("kernels", "every kernel op vs its torch twin, forward and backward", "bench_kernels.py",
            ["--quick", "--repeats", 2]),
    _script("batched", "K objects in one batched step vs K separate steps", "bench_batched.py",
            ["--quick", "--repeats", 2, "--warmup", 1]),
    _script("mlp", "the fields' per-sample MLP vs its twin, per network shape", "bench_mlp.py",
            ["--rows", 2048, "--objects", 1, "--repeats", 2, "--warmup", 1]),
    _script("hash_backward", "hash encoding backward and forward on training-like points, batched encoding",
            "bench_hash_backward.py", ["--quick", "--repeats", 2]),
    _script("host_overhead", "host cost of one standalone op call vs its twin", "bench_host_overhead.py",
            ["--repeats", 5, "--warmup", 2]),
    _script("profile_train_step", "torch.profiler breakdown of one training step", "profile_train_step.py",
            ["--steps", 2, "--n-rays", 256]),
    _script("kernel_attributes", "registers, spills and shared memory of the step's CUDA kernels", "kernel_attributes.py",
            ["--shapes", "64x1"], cuda_only=True),
    _script("tasks", "reconstruction-task generation per stage", "bench_tasks.py",
            ["--tasks", 1, "--size", 80, 60, "--views", 4], ("--tasks", 5)),
    Benchmark("map_room", "the Cube Diorama room mapped online at the defaults, evaluated",
              _map_commands("map_room", []), needs_room=True, collect=_map_collect("map_room")),
    Benchmark("map_room_offline", "the room mapped offline (all frames associated, then each object trained)",
              _map_commands("map_room_offline", ["--offline"]), needs_room=True, collect=_map_collect("map_room_offline")),
    Benchmark("profile_mapping", "the room's non-training mapping time per stage, fresh processes",
              lambda c: [c.script("profile_mapping.py", "--device", c.device, "--scene", c.room, "--out", c.json("profile_mapping"),
                                  "--repeats", *((1, "--max-frames", 6) if c.quick else (2,)))], needs_room=True),
    _script("recon_single_object", "one synthetic object from 30 RGB-D views: Chamfer distance per iteration count",
            "recon_single_object.py", ["--small"]),
    _script("line_of_sight", "one object at a time: the line-of-sight term against the paper's loss",
            "line_of_sight.py", ["--categories", "mug", "--sensors", "ideal", "--iterations", 20, "--rays", 256,
                                 "--width", 64, "--height", 48],
            ("--categories", "mug,laptop,book,display,chair", "--margins", "paper,default")),  # fmt: skip
    _script("tracking", "camera tracking (torch backend): frames per second, ATE and RPE", "bench_tracking.py",
            ["--sequences", "orbit", "--scale", 0.25, "--orbit-frames", 12, "--backends", "torch"],
            ("--sequences", "suite,orbit", "--backends", "torch")),  # fmt: skip
    Benchmark("eval_priors", "the shipped priors vs random initialisation on held-out shapes",
              _eval_priors, collect=_files_collect("eval_priors", ["eval_priors.json"])),
    Benchmark("eval_canonicalisation", "canonical-yaw accuracy of the prior sweep + ICP on held-out shapes",
              lambda c: [c.script("eval_canonicalisation.py", "--device", c.device, "--scores", "clipped", "--hypotheses", 4,
                                  "--out", c.folder("eval_canonicalisation"),
                                  *(["--categories", "mug", "--instances", "1", "--arcs", "360", "--views", "4", "--width",
                                     "80", "--height", "60"] if c.quick else ["--instances", "10"]))],
              collect=_files_collect("eval_canonicalisation", ["eval_canonicalisation.json"])),  # fmt: skip
    Benchmark("search_arch", "architecture search for the mug (GA, Pareto set, knee)",
              lambda c: [[*c.prenom, "search-arch", "--category", "mug", "--device", c.device, "--workers", "0", "--out",
                          str(c.folder("search_arch")), "--quiet",
                          *(["--preset", "tiny", "--population", "2", "--generations", "1"] if c.quick else [
                              "--preset", "paper", "--config", str(HERE / "configs" / "search_gpu.json"),
                              "--population", "4", "--generations", "2"])]],
              collect=_files_collect("search_arch", ["pareto.json", "chosen_architecture.json"])),  # fmt: skip
    Benchmark("bench_recon", "the paper's Table I and Table IV on the synthetic suite (scenes s0, s1)",
              lambda c: [[*c.prenom, "bench-recon", "--device", c.device, "--out", str(c.folder("bench_recon")),
                          *(["--small"] if c.quick else ["--scenes", "s0,s1", "--seeds", "3", "--iterations", "120",
                                                         "--frames", "50", "--width", "320", "--height", "240",
                                                         "--eval-samples", "50000"])]],
              collect=_files_collect("bench_recon", ["table_i.json", "table_iv.json"])),  # fmt: skip
]
BY_NAME = {b.name: b for b in BENCHMARKS}


def child_env(site: Optional[pathlib.Path], commit: str, pycache: Optional[pathlib.Path]) -> dict:
    """The benchmarks' environment: the installed copy first on the path, the checkout off it."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", BENCHMARK_COMMIT=commit)
    keep = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and pathlib.Path(p).resolve() != ROOT]
    if site is not None:
        keep.insert(0, str(site))
    env["PYTHONPATH"] = os.pathsep.join(keep)
    env.setdefault("WARP_CACHE_PATH", str(ROOT / "build" / "warp-cache"))
    if pycache is not None:
        # Bytecode read from (and, for modules compiled on first use, written to) the prefix.
        env["PYTHONPYCACHEPREFIX"] = str(pycache)
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _run(cmd: list, log, env: dict, cwd: pathlib.Path) -> int:
    """A set-up step, its output into ``log``."""
    log.write(f"$ {' '.join(map(str, cmd))}\n")
    log.flush()
    return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=cwd).returncode


def install(python: str, work: pathlib.Path, log) -> dict:
    """Build the tree and install it into work/site as pip installs a package (bytecode compiled)."""
    start = time.perf_counter()
    src, site = work / "src", work / "site"
    for folder in (src, site):
        shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(ROOT, src, ignore=COPY_IGNORE)
    cmd = [python, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-input", "--disable-pip-version-check",
           "--target", str(site), str(src)]  # fmt: skip
    rc = _run(cmd, log, dict(os.environ), work)
    shutil.rmtree(src, ignore_errors=True)
    return {"mode": "pip install --target", "site": str(site), "command": cmd, "rc": rc,
            "seconds": time.perf_counter() - start}  # fmt: skip


_PROBE = r"""
import importlib, importlib.util, json, os, sys
names = json.loads(sys.argv[1])
skipped = {}
for name in names:
    try:
        importlib.import_module(name)
    except Exception as error:  # an optional library this machine lacks
        skipped[name] = f"{type(error).__name__}: {error}"[:200]
files = sorted({m.__file__ for m in list(sys.modules.values())
                if getattr(m, "__file__", None) and m.__file__.endswith(".py") and os.path.isabs(m.__file__)})
missing = [f for f in files if not os.path.exists(importlib.util.cache_from_source(f))]
import torch, prenom_warp
try:
    import warp
    warp_version = warp.__version__
except ImportError:
    warp_version = None
cuda = torch.cuda.is_available()
print(json.dumps({
    "files": files, "missing_bytecode": missing, "skipped_imports": skipped,
    "dont_write_bytecode": bool(sys.flags.dont_write_bytecode), "pycache_prefix": sys.pycache_prefix,
    "python": sys.version.split()[0], "torch": torch.__version__, "warp": warp_version,
    "prenom_warp": os.path.dirname(prenom_warp.__file__), "cuda": cuda,
    "card": torch.cuda.get_device_name(0) if cuda else None,
}))
"""


def probe(python: str, env: dict, cwd: pathlib.Path) -> dict:
    """Import what a run imports in a fresh process; versions, card and bytecode state."""
    out = subprocess.run([python, "-c", _PROBE, json.dumps(IMPORTED_MODULES)], env=env, cwd=cwd,
                         capture_output=True, text=True)  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"the installed package does not import:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def compile_bytecode(python: str, env: dict, files: list, pycache: pathlib.Path, work: pathlib.Path, log) -> dict:
    """Compile ``files`` into ``pycache`` (read back through PYTHONPYCACHEPREFIX)."""
    start = time.perf_counter()
    listing = work / "imported-files.txt"
    listing.write_text("\n".join(files) + "\n")
    env = dict(env, PYTHONPYCACHEPREFIX=str(pycache))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    rc = _run([python, "-m", "compileall", "-q", "-j", "0", "-i", str(listing)], log, env, work)
    return {"pycache_prefix": str(pycache), "files": len(files), "rc": rc, "seconds": time.perf_counter() - start}


def pack(out: pathlib.Path, path: pathlib.Path) -> None:
    """OUT_DIR as one .tar.gz, written beside and then moved into place (no half-written file)."""
    import tarfile

    tmp = path.with_name(path.name + ".tmp")
    skip = {path.name, tmp.name}  # the pack itself, where it lies inside OUT_DIR

    def keep(info):
        name = os.path.basename(info.name)
        return None if name in skip or name.endswith(".safetensors") else info  # checkpoints: large, not figures

    with tarfile.open(tmp, "w:gz") as tar:
        tar.add(out, arcname=out.name, filter=keep)
    os.replace(tmp, path)


def driver_info() -> Optional[str]:
    """The card, driver and memory as nvidia-smi names them (None without it)."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def git_commit(given: Optional[str]) -> str:
    if given:
        return given
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        if not out.stdout.strip():
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True)
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


def run_benchmark(bench: Benchmark, ctx: Context, env: dict, timeout: Optional[int], logs: pathlib.Path) -> dict:
    record = {"name": bench.name, "what": bench.what, "json": str(ctx.json(bench.name)), "log": str(logs / f"{bench.name}.log")}
    if bench.cuda_only and ctx.device == "cpu":
        return dict(record, status="skipped", reason="needs a CUDA device", commands=[], rc=None, wall_s=0.0)
    if bench.needs_room and not (ctx.room / "transforms.json").is_file():
        reason = f"no Cube Diorama room at {ctx.room} (--room)"
        _write_failure(ctx, bench, "failed", None, [], [reason])
        return dict(record, status="failed", reason=reason, commands=[], rc=None, wall_s=0.0)
    commands = bench.commands(ctx)
    limit = timeout or bench.timeout_s
    ctx.json(bench.name).unlink(missing_ok=True)  # a stale file must not pass for this run's
    start = time.perf_counter()
    steps = []
    with open(logs / f"{bench.name}.log", "w") as log:
        rc = 0
        for step in commands:
            if time.perf_counter() - start >= limit:
                rc = 124  # the earlier steps used up the time
                break
            side_by_side = step if step and isinstance(step[0], list) else [step]
            steps.append(side_by_side)
            log.write("".join(f"$ {' '.join(map(str, c))}\n" for c in side_by_side))
            log.flush()
            # Side by side: one log each (joined into the benchmark's log after), one time limit for all.
            parts = [open(logs / f"{bench.name}.part{k}.log", "w") for k in range(len(side_by_side))] \
                if len(side_by_side) > 1 else [log]  # fmt: skip
            procs = [subprocess.Popen(c, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ctx.out / "logs")
                     for c, f in zip(side_by_side, parts)]  # fmt: skip
            rc = 0
            for proc in procs:
                try:
                    code = proc.wait(timeout=max(1.0, limit - (time.perf_counter() - start)))
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    code = 124
                rc = rc or code
            if len(parts) > 1:
                for k, f in enumerate(parts):
                    f.close()
                    log.write(f"--- part {k} ---\n{(logs / f'{bench.name}.part{k}.log').read_text()}")
                    (logs / f"{bench.name}.part{k}.log").unlink()
            if rc != 0:
                break
        if rc == 124:
            log.write(f"\n[run_all] timed out after {limit:.0f} s\n")
    wall = time.perf_counter() - start
    if bench.collect is not None and rc == 0:
        from _timing import write_json

        write_json(str(ctx.json(bench.name)), dict(bench.collect(ctx), wall_s=wall, commands=steps))
    status = "ok" if rc == 0 and ctx.json(bench.name).is_file() else ("timed out" if rc == 124 else "failed")
    if rc == 0 and status == "failed":
        record["reason"] = f"exit 0 but no {ctx.json(bench.name).name}"
    if status != "ok" and not ctx.json(bench.name).is_file():
        _write_failure(ctx, bench, status, rc, steps, (logs / f"{bench.name}.log").read_text().splitlines()[-30:])
    return dict(record, status=status, rc=rc, wall_s=wall, commands=steps)


def _write_failure(ctx: Context, bench: Benchmark, status: str, rc: Optional[int], steps: list, tail: list) -> None:
    """OUT_DIR/<name>.json for a benchmark that gave no figures: why (its log's tail)."""
    from _timing import write_json

    write_json(str(ctx.json(bench.name)), {"benchmark": bench.name, "failed": True, "status": status, "rc": rc,
                                           "commands": steps, "log_tail": tail})  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", nargs="?", type=pathlib.Path, help="output folder (one JSON per benchmark, index.json)")
    parser.add_argument("--device", default="cuda", help="the benchmarks' device (default cuda)")
    parser.add_argument("--quick", action="store_true", help="small sizes: a check of the runner, not figures")
    parser.add_argument("--only", type=lambda v: [n for n in v.split(",") if n], default=None, metavar="NAME[,NAME]",
                        help="run these benchmarks only (--list names them)")  # fmt: skip
    parser.add_argument("--skip", type=lambda v: [n for n in v.split(",") if n], default=[], metavar="NAME[,NAME]",
                        help="run all but these")
    parser.add_argument("--list", action="store_true", help="print the benchmarks and their commands, run nothing")
    parser.add_argument("--room", type=pathlib.Path, default=DEFAULT_ROOM,
                        help="Cube Diorama room folder for the mapping benchmarks (default ../shared/datasets/cube_diorama/room)")
    parser.add_argument("--work", type=pathlib.Path, default=ROOT / "build" / "bench-work",
                        help="the installed copy (site/), compiled bytecode (pycache/) (default build/bench-work)")
    parser.add_argument("--no-install", action="store_true",
                        help="import prenom_warp as this interpreter finds it (an existing install) instead of installing")
    parser.add_argument("--reuse-install", action="store_true", help="keep WORK/site from an earlier run of this tree")
    parser.add_argument("--commit", default=None, help="the commit to record (default: git's; a copy without git: unknown)")
    parser.add_argument("--timeout", type=int, default=None, help="seconds per benchmark (default: each one's own limit)")
    parser.add_argument("--pack", type=pathlib.Path, default=None, metavar="FILE.tar.gz",
                        help="after every benchmark, OUT_DIR packed into this one file (a machine that returns few files;"
                             " a run cut short keeps what it finished)")
    args = parser.parse_args(argv)

    names = args.only if args.only is not None else [b.name for b in BENCHMARKS]
    unknown = [n for n in names + args.skip if n not in BY_NAME]
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BY_NAME)}")
    selected = [BY_NAME[n] for n in names if n not in args.skip]
    python = sys.executable
    if args.list:
        ctx = Context(python, ["prenom"], args.device, args.quick, args.out or pathlib.Path("OUT"), args.room)
        for bench in selected:
            print(f"{bench.name}: {bench.what}" + (" (CUDA only)" if bench.cuda_only else ""))
            for step in bench.commands(ctx):
                for cmd in step if step and isinstance(step[0], list) else [step]:
                    print("    " + " ".join(map(str, cmd)))
        return 0
    if args.out is None:
        parser.error("OUT_DIR is required")

    out = args.out.resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    commit = git_commit(args.commit)
    index = {"commit": commit, "card": None, "torch": None, "warp": None, "python": None, "device": args.device,
             "quick": args.quick, "room": str(args.room), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}  # fmt: skip
    index_path = out / "index.json"
    sys.path.insert(0, str(HERE))
    from _timing import write_json

    with open(logs / "setup.log", "w") as log:
        site = None
        if not args.no_install:
            site = work / "site"
            if args.reuse_install and (site / "prenom_warp").is_dir():
                index["install"] = {"mode": "reused", "site": str(site)}
            else:
                index["install"] = install(python, work, log)
                if index["install"]["rc"] != 0:
                    write_json(str(index_path), index)
                    print("run_all: pip install failed (logs/setup.log)", file=sys.stderr)
                    return 2
        else:
            index["install"] = {"mode": "none: the interpreter's own prenom_warp"}
        env = child_env(site, commit, None)
        info = probe(python, env, logs)
        if site is not None and not info["prenom_warp"].startswith(str(site)):
            write_json(str(index_path), dict(index, probe=info))
            print(f"run_all: prenom_warp imports from {info['prenom_warp']}, not the installed copy", file=sys.stderr)
            return 2
        bytecode = {"missing_before": len(info["missing_bytecode"]), "imported_files": len(info["files"]),
                    "dont_write_bytecode": info["dont_write_bytecode"]}  # fmt: skip
        # A normal install has bytecode for (nearly) everything; a few files may lack it harmlessly.
        # (The probe wrote what it could: what is missing now cannot be written where it belongs.)
        if len(info["missing_bytecode"]) > 0.05 * len(info["files"]):
            pycache = work / "pycache"
            bytecode.update(compile_bytecode(python, env, info["files"], pycache, work, log))
            env = child_env(site, commit, pycache)
    index.update(card=info["card"] or "CPU", nvidia_smi=driver_info(), torch=info["torch"], warp=info["warp"], python=info["python"],
                 prenom_warp=info["prenom_warp"], bytecode=bytecode, skipped_imports=info["skipped_imports"])  # fmt: skip
    if args.device.startswith("cuda") and not info["cuda"]:
        print("run_all: torch sees no CUDA device; the CUDA benchmarks will fail (--device cpu?)", file=sys.stderr)
    prenom = [str(site / "bin" / "prenom")] if site is not None and (site / "bin" / "prenom").is_file() else \
        [python, "-m", "prenom_warp.apps.cli"]  # fmt: skip
    ctx = Context(python, prenom, args.device, args.quick, out, args.room.resolve())
    index["benchmarks"] = []
    write_json(str(index_path), index)
    for bench in selected:
        print(f"[run_all] {bench.name} ...", flush=True)
        record = run_benchmark(bench, ctx, env, args.timeout, logs)
        index["benchmarks"].append(record)
        write_json(str(index_path), index)
        if args.pack is not None:
            pack(out, args.pack.resolve())
        print(f"[run_all] {bench.name}: {record['status']} in {record['wall_s']:.1f} s"
              + (f" ({record['reason']})" if record.get("reason") else ""), flush=True)  # fmt: skip
    failed = [r["name"] for r in index["benchmarks"] if r["status"] not in ("ok", "skipped")]
    print(f"[run_all] wrote {index_path}; " + (f"failed: {', '.join(failed)}" if failed else "all ok"))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
