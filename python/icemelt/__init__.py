"""icemelt from Python: run scenes, read every field as numpy, checkpoint and resume.

A scene run from Python is the same simulation the ``icemelt`` CLI runs and writes the same
files into the same run directory (``out/<scene name>`` unless told otherwise). Units are SI
throughout (m, s, K, kg, J). See docs/python.md.

    >>> import icemelt
    >>> sim = icemelt.Simulation(icemelt.load_scene(set={"frames": 30}), threads=2)
    >>> sim.run(out="out/notebook")
    >>> sim.fields["temperature"].max()
"""

from __future__ import annotations

import json
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import IcemeltError, InputError, RunError
from .stage import FACES, PARTICLES, Field, Param, Stage, StageInfo, register_stage
from . import usd

__all__ = [
    "IcemeltError",
    "InputError",
    "RunError",
    "Scene",
    "Simulation",
    "Lattice",
    "FieldSpec",
    "load_scene",
    "resume",
    "compare",
    "study",
    "Comparison",
    "StudyResult",
    "__version__",
    "__git_revision__",
    "Stage",
    "StageInfo",
    "Param",
    "Field",
    "register_stage",
    "FACES",
    "PARTICLES",
]

__version__, __git_revision__ = _native.build_info()

PathLike = Union[str, "os.PathLike[str]"]


def _ron(value: Any) -> str:
    """A Python value as RON text: a str is taken as RON already (as ``--set`` takes it)."""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        inner = ", ".join(_ron(v) for v in value)
        return f"[{inner}]" if isinstance(value, list) else f"({inner})"
    raise InputError(
        f"set: cannot write {type(value).__name__} {value!r} as RON; give the RON text as a str"
    )


def _overrides(set: Union[Mapping[str, Any], Iterable[str], None]) -> list:
    if set is None:
        return []
    if isinstance(set, str):
        return [set]
    if isinstance(set, Mapping):
        return [f"{k}={_ron(v)}" for k, v in set.items()]
    return [str(s) for s in set]


@dataclass(frozen=True)
class Scene:
    """A validated scene: a RON file (or the built-in default) and its ``--set`` overrides."""

    path: Optional[str]
    overrides: tuple
    name: str
    frames: int
    frame_time: float
    file: str
    resolved: str

    def __repr__(self) -> str:
        return f"Scene({self.name!r}, {self.frames} frames x {self.frame_time} s, from {self.file})"


def load_scene(
    path: Optional[PathLike] = None, set: Union[Mapping[str, Any], Iterable[str], None] = None
) -> Scene:
    """Loads and checks a scene, as ``icemelt check``: ``path`` None is the built-in default
    scene. ``set`` overrides values, as ``--set``: ``{"frames": 10, "stages.Voxelize.cell":
    "Size(0.002)"}`` (a str is RON text) or a list of ``"key=value"`` strings. A bad scene
    raises :class:`InputError` naming the file, line or field."""
    overrides = _overrides(set)
    p = None if path is None else os.fspath(path)
    name, frames, frame_time, file, resolved = _native.check_scene(p, overrides)
    return Scene(p, tuple(overrides), name, frames, frame_time, file, resolved)


@dataclass(frozen=True)
class FieldSpec:
    """A particle field's declaration."""

    name: str
    kind: str  # "f32", "vec3" or "u32"
    unit: str  # SI unit, "-" for dimensionless
    doc: str


@dataclass(frozen=True)
class Lattice:
    """The voxel lattice: ``dims`` cells along x, y, z of edge ``spacing`` (m) from ``origin``
    (m, the minimum corner), and each particle's linear cell ``x + nx * (y + ny * z)``
    (``NO_CELL`` off the lattice; a read-only view, no copy)."""

    dims: tuple
    origin: tuple
    spacing: float
    cells: np.ndarray

    def ijk(self) -> np.ndarray:
        """Each particle's cell as (i, j, k), -1 off the lattice (a new array)."""
        c = self.cells.astype(np.int64)
        nx, ny, _ = self.dims
        out = np.stack([c % nx, (c // nx) % ny, c // (nx * ny)], axis=1)
        out[self.cells == NO_CELL] = -1
        return out


NO_CELL = _native.no_cell()


def _backend(backend: Optional[str]) -> None:
    _native.use_backend(backend)


def _threads(threads: Optional[int]) -> int:
    return int(threads) if threads is not None else (os.cpu_count() or 1)


class Fields(Mapping):
    """Every particle field of a simulation as read-only numpy arrays, by name. A view costs
    no copy; one kept across a step keeps the values of the frame it was taken at."""

    def __init__(self, native):
        self._native = native
        self._names = [s[0] for s in native.field_specs()]

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "id":
            return self._native.ids()
        return self._native.field(name)

    def __iter__(self):
        return iter(self._names + ["id"])

    def __len__(self) -> int:
        return len(self._names) + 1

    def __repr__(self) -> str:
        return f"Fields({', '.join(self)})"


class Simulation:
    """A scene ready to run, with its own worker threads.

    ``threads``: worker threads (default: all cores; results are identical on any count).
    ``backend``: "auto", "cpu" or "gpu", chosen once per process (default: the choice made
    before, else the CLI's default, the CPU).
    ``plugins``: plugin libraries to load first, as ``--plugin``.
    ``out``: the run directory (default ``out/<scene name>``, as the CLI), claimed at the first
    step: a directory holding files no icemelt run wrote is refused, never overwritten.
    ``checkpoint_every``: write a checkpoint every N frames, as ``--checkpoint-every``.
    """

    def __init__(
        self,
        scene: Union[Scene, PathLike, None] = None,
        threads: Optional[int] = None,
        backend: Optional[str] = None,
        plugins: Sequence[str] = (),
        out: Optional[PathLike] = None,
        checkpoint_every: int = 0,
        _native_sim=None,
    ):
        if _native_sim is not None:
            self.scene = None
            self._native = _native_sim
            self._out = None
            return
        if plugins:
            _native.load_plugins([os.fspath(p) for p in plugins])
        _backend(backend)
        if scene is None or not isinstance(scene, Scene):
            scene = load_scene(scene)
        self.scene = scene
        self._native = _native.Simulation(scene.path, list(scene.overrides), _threads(threads))
        self._native.set_checkpoint_every(int(checkpoint_every))
        self._out = None if out is None else os.fspath(out)

    # -- running ---------------------------------------------------------------------------

    def start(self, out: Optional[PathLike] = None) -> Path:
        """Claims the run directory and writes the frame-0 files (the first step does this)."""
        if self._native.out is None:
            target = os.fspath(out) if out is not None else self._out
            if target is None:
                target = os.fspath(self._native.default_out())
            self._native.start(target)
        elif out is not None and Path(out).resolve() != Path(self._native.out).resolve():
            raise InputError(
                f"out: this run already writes into {self._native.out}; a run has one run directory"
            )
        return Path(self._native.out)

    def step(self, frames: int = 1) -> Dict[str, float]:
        """Simulates ``frames`` frames; returns the last frame's diagnostics. The last frame of
        the scene finishes the run (``timings.json``)."""
        if frames < 1:
            raise InputError(f"frames: must be at least 1; got {frames}")
        left = self.frames - self.frame
        if frames > left and not self.finished:
            raise InputError(
                f"frames: {frames} asked, {left} of the scene's {self.frames} left; set frames in load_scene for a longer run"
            )
        self.start()
        record: Dict[str, float] = {}
        for _ in range(frames):
            record = self._native.step()
        return record

    def run(self, out: Optional[PathLike] = None) -> Dict[str, Any]:
        """Runs every remaining frame into the run directory (as ``icemelt run``); returns
        the run's timings (``timings.json`` as a dict)."""
        self.start(out)
        while not self._native.finished:
            self._native.step()
        return self.summary()

    def checkpoint(self, path: Optional[PathLike] = None) -> Path:
        """Writes the run's whole state to ``checkpoint.bin`` in its run directory (a
        checkpoint belongs to its run: a resume checks the run's scene and manifest), and
        returns its path. ``path``, if given, must be the run directory or that file."""
        if path is not None:
            p = Path(path)
            target = p.parent if p.name == "checkpoint.bin" else p
            if self._native.out is None:
                # Not started yet: the run starts in that directory.
                self.start(target)
            run = Path(self._native.out).resolve()
            if target.resolve() != run:
                raise InputError(
                    f"checkpoint: {path} is not this run's directory ({run}); a checkpoint is written into its run directory"
                )
        self.start()
        return Path(self._native.checkpoint())

    # -- state -----------------------------------------------------------------------------

    @property
    def frame(self) -> int:
        """Frames simulated."""
        return self._native.frame

    @property
    def frames(self) -> int:
        """Frames of the scene."""
        return self._native.frames

    @property
    def time(self) -> float:
        """Simulated (motion) time, s."""
        return self._native.time

    @property
    def finished(self) -> bool:
        return self._native.finished

    @property
    def out(self) -> Optional[Path]:
        """The run directory, once started."""
        o = self._native.out
        return None if o is None else Path(o)

    @property
    def particles(self) -> int:
        return self._native.particles

    @property
    def threads(self) -> int:
        return self._native.threads

    @property
    def field_specs(self) -> Dict[str, FieldSpec]:
        return {s[0]: FieldSpec(*s) for s in self._native.field_specs()}

    @property
    def fields(self) -> Fields:
        """Every field as a read-only numpy view (no copy), plus ``"id"``."""
        return Fields(self._native)

    @property
    def lattice(self) -> Optional[Lattice]:
        g = self._native.lattice_geometry()
        if g is None:
            return None
        dims, origin, spacing = g
        return Lattice(tuple(dims), tuple(origin), spacing, self._native.cells())

    @property
    def diagnostics(self) -> Dict[str, np.ndarray]:
        """The report so far as numpy columns (frame 0 first; NaN where a frame did not
        report a value): ``pandas.DataFrame(sim.diagnostics)`` works."""
        columns, rows = self._native.diagnostics()
        table = np.full((len(rows), len(columns)), np.nan)
        for i, r in enumerate(rows):
            for j, v in enumerate(r):
                if v is not None:
                    table[i, j] = v
        return {c: table[:, j].copy() for j, c in enumerate(columns)}

    def summary(self) -> Dict[str, Any]:
        """The run's timings so far (what ``timings.json`` holds)."""
        return json.loads(self._native.summary_json())

    def __repr__(self) -> str:
        return (
            f"Simulation({self._native.scene_name!r}, frame {self.frame}/{self.frames}, "
            f"{self.particles} particles, {self.threads} threads)"
        )


def resume(
    path: PathLike,
    threads: Optional[int] = None,
    backend: Optional[str] = None,
    plugins: Sequence[str] = (),
) -> Simulation:
    """Reopens a run at its checkpoint (``icemelt run --resume``): ``path`` is the run
    directory (or its ``checkpoint.bin``). A damaged or changed checkpoint raises
    :class:`InputError` and restores nothing."""
    if plugins:
        _native.load_plugins([os.fspath(p) for p in plugins])
    _backend(backend)
    p = Path(path)
    if p.name == "checkpoint.bin":
        p = p.parent
    native = _native.Simulation.resume(os.fspath(p), _threads(threads))
    return Simulation(_native_sim=native)


@dataclass(frozen=True)
class Comparison:
    """Two or more scenes run with one seed (``icemelt compare``): ``sides``, in the order given
    (labelled A, B, C, ...), each with its physics (``sides[0]["physics"]``: water born at the
    floor, largest frame loss, ...), timing and per-frame ``series``; and the report directory
    (``compare.md``, ``compare.json``, ``compare.png``). ``a`` and ``b`` are the first two."""

    sides: List[Dict[str, Any]]
    out: Path

    @property
    def a(self) -> Dict[str, Any]:
        return self.sides[0]

    @property
    def b(self) -> Dict[str, Any]:
        return self.sides[1]

    def side(self, which: Union[str, int]) -> Dict[str, Any]:
        """A side by its label ("a", "B", ...) or its index."""
        if isinstance(which, str):
            if len(which) != 1 or not which.isalpha():
                raise KeyError(f"side {which!r}: a label is one letter, a, b, c, ...")
            which = ord(which.lower()) - ord("a")
        if not 0 <= which < len(self.sides):
            raise KeyError(f"side {which}: this comparison has {len(self.sides)} sides")
        return self.sides[which]

    def series(self, side: Union[str, int], key: str) -> np.ndarray:
        """One quantity of a side's per-frame samples (frame 0 first), as numpy."""
        s = self.side(side)["series"]
        return np.array([np.nan if r.get(key) is None else r[key] for r in s], dtype=float)


def compare(
    *scenes: PathLike,
    out: Optional[PathLike] = None,
    set: Union[Mapping[str, Any], Iterable[str], None] = None,
    frames: Optional[int] = None,
    seed: Optional[int] = None,
    threads: Optional[int] = None,
) -> Comparison:
    """Runs two or more scenes with one seed and writes the report, as ``icemelt compare A B
    [C ...]`` (default ``out/compare/<a>_vs_<b>[_vs_<c>...]``)."""
    if len(scenes) < 2:
        raise ValueError(f"compare takes at least 2 scenes, got {len(scenes)}")
    overrides = _overrides(set)
    if frames is not None:
        overrides.append(f"frames={int(frames)}")
    if out is None:
        out = Path("out/compare") / "_vs_".join(Path(p).stem for p in scenes)
    text = _native.compare([os.fspath(p) for p in scenes], os.fspath(out), overrides, seed, _threads(threads))
    d = json.loads(text)
    return Comparison(d["sides"], Path(out))


@dataclass(frozen=True)
class StudyResult:
    """A sweep's results (``icemelt study``): one dict per point with its knob ``values``,
    ``error``, ``ms_per_frame``, ``stage_ms``, ``particles`` and whether it is on the Pareto
    front; ``out`` holds ``study.json``, ``.csv``, ``.md`` and ``.png``."""

    name: str
    study: Dict[str, Any]
    points: list
    out: Path

    def table(self) -> Dict[str, np.ndarray]:
        """Error, ms per frame and Pareto flag per point, as numpy columns."""
        return {
            "error": np.array([p["error"] for p in self.points], dtype=float),
            "ms_per_frame": np.array([p["ms_per_frame"] for p in self.points], dtype=float),
            "pareto": np.array([p["pareto"] for p in self.points], dtype=bool),
        }

    def pareto(self) -> list:
        """The points no other point beats in both error and time."""
        return [p for p in self.points if p["pareto"]]


def study(
    path: PathLike,
    out: Optional[PathLike] = None,
    jobs: int = 1,
    threads: Optional[int] = None,
    shard: Optional[str] = None,
) -> StudyResult:
    """Runs a study file (a sweep of knobs, error against time), as ``icemelt study``; ``shard``
    is ``"i/n"`` as ``--shard``."""
    text, where = _native.study(
        os.fspath(path), None if out is None else os.fspath(out), shard, int(jobs), _threads(threads)
    )
    d = json.loads(text)
    points = []
    for r in d["results"]:
        p = dict(r)
        p["values"] = dict(r["point"]["values"])
        p["index"] = r["point"]["index"]
        del p["point"]
        points.append(p)
    return StudyResult(d["study"]["name"], d["study"], points, Path(where))
