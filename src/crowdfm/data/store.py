"""On-disk format of the expert dataset: HDF5 shards plus a JSON manifest.

    root/
      manifest.json        {"format": 1, "schema": {...}, "shards": [{"name", "num_samples", "sha256"}], "meta": {...}}
      shard_00000.h5       one HDF5 file per shard: one dataset per field, first axis = sample
      shard_00001.h5 ...

Why HDF5 (h5py): a shard is a handful of fixed-shape numeric arrays, which HDF5 stores chunked and compressed
(gzip + shuffle: the float32 observations shrink ~3x) with random access by row, which a map-style
``torch.utils.data.Dataset`` needs; one file per shard keeps every file small enough to write atomically and to
verify by checksum, so a killed job loses at most the shard it was writing; h5py is mature, well kept, and
reads the files without any project code (``h5dump``, pandas, MATLAB).

Durability: a shard is written to ``NAME.tmp``, fsynced and renamed over ``NAME`` with ``os.replace``, then the
manifest is rewritten the same way. A shard that is not in the manifest does not exist for readers. On load the
manifest's sha256 of each shard is checked (``verify=False`` skips it); a missing, truncated or corrupted shard
raises ``DataError`` naming the shard.

Per sample (shapes without the leading sample axis; M = `max_modes`, n + 1 = 11 coefficients):
the ``Observation`` fields, ``expert_coeffs (M, 2, n+1)`` (ego frame, best first), ``expert_mask (M,)``,
``expert_costs (M,)``, ``expert_residuals (M,)`` (padding rows are zero with mask False), and provenance
``world`` (str), ``seed`` (the episode seed), ``step`` (control step in the episode), ``executor`` (what drove
the robot: "expert", "noisy", "dwa", ...).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from crowdfm.errors import DataError
from crowdfm.io import file_sha256, remove_stale_temporaries, write_json_atomic  # noqa: F401 (file_sha256 is API)
from crowdfm.observation import NUM_PEDS, NUM_POINTS, Observation
from crowdfm.trajectory import DEFAULT_BASIS

FORMAT_VERSION = 1
MAX_MODES = 8
"""default number M of expert trajectories stored per sample (fewer are masked)"""
MANIFEST = "manifest.json"
STRING_FIELDS = ("world", "executor")
OBSERVATION_FIELDS = ("points", "points_mask", "peds", "peds_mask", "heading", "subgoal", "goal", "velocity", "acceleration")


def make_schema(num_points: int = NUM_POINTS, num_peds: int = NUM_PEDS, max_modes: int = MAX_MODES, num_coeffs: int = 11) -> dict[str, tuple[tuple[int, ...], str]]:
    """Field name -> (per-sample shape, dtype name). Strings have dtype "str"."""
    vec = ((2,), "float32")
    return {
        "points": ((num_points, 2), "float32"),
        "points_mask": ((num_points,), "bool"),
        "peds": ((num_peds, 4), "float32"),
        "peds_mask": ((num_peds,), "bool"),
        "heading": vec,
        "subgoal": vec,
        "goal": vec,
        "velocity": vec,
        "acceleration": vec,
        "expert_coeffs": ((max_modes, 2, num_coeffs), "float32"),
        "expert_mask": ((max_modes,), "bool"),
        "expert_costs": ((max_modes,), "float32"),
        "expert_residuals": ((max_modes,), "float32"),
        "world": ((), "str"),
        "seed": ((), "int64"),
        "step": ((), "int32"),
        "executor": ((), "str"),
    }


@dataclass
class ExpertSample:
    """One labelled state: what the robot saw and the expert's best distinct trajectories there."""

    observation: Observation
    """the planner input at this state (ego frame)"""
    coeffs: np.ndarray
    """(K, 2, n+1) the K >= 1 best distinct collision-free expert trajectories, best first, ego frame"""
    costs: np.ndarray
    """(K,) their expert costs"""
    residuals: np.ndarray
    """(K,) their projection residuals"""
    world: str
    """world name (scenario and crowd size)"""
    seed: int
    """episode seed"""
    step: int
    """control step within the episode"""
    executor: str = "expert"
    """what chose the executed action in this episode"""

    def __post_init__(self):
        self.coeffs = np.asarray(self.coeffs, np.float32)
        self.costs = np.asarray(self.costs, np.float32).reshape(-1)
        self.residuals = np.asarray(self.residuals, np.float32).reshape(-1)
        k = self.coeffs.shape[0] if self.coeffs.ndim == 3 else -1
        if self.coeffs.ndim != 3 or self.coeffs.shape[1] != 2 or k < 1:
            raise DataError(f"ExpertSample.coeffs must have shape (K >= 1, 2, n+1), got {self.coeffs.shape}")
        for name in ("costs", "residuals"):
            if getattr(self, name).shape != (k,):
                raise DataError(f"ExpertSample.{name} must have shape ({k},), got {getattr(self, name).shape}")
        for name in ("coeffs", "costs", "residuals"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DataError(f"ExpertSample.{name} must be finite, got {getattr(self, name).ravel()[:6].tolist()}")

    def record(self, max_modes: int = MAX_MODES) -> dict[str, np.ndarray]:
        """The sample as one row of every schema field (expert sets padded to `max_modes`)."""
        k = self.coeffs.shape[0]
        if k > max_modes:
            raise DataError(f"ExpertSample.coeffs holds {k} modes, more than max_modes={max_modes}")
        coeffs = np.zeros((max_modes, *self.coeffs.shape[1:]), np.float32)  # (M, 2, n+1)
        coeffs[:k] = self.coeffs

        def pad(v: np.ndarray) -> np.ndarray:  # (K,) -> (M,)
            return np.concatenate([v, np.zeros(max_modes - k, np.float32)])

        row = {name: np.asarray(v) for name, v in self.observation.as_dict().items()}
        row.update(
            expert_coeffs=coeffs,
            expert_mask=np.arange(max_modes) < k,
            expert_costs=pad(self.costs),
            expert_residuals=pad(self.residuals),
            world=np.asarray(self.world),
            seed=np.asarray(self.seed, np.int64),
            step=np.asarray(self.step, np.int32),
            executor=np.asarray(self.executor),
        )
        return row

    @classmethod
    def from_columns(cls, columns: dict[str, np.ndarray], index: int) -> "ExpertSample":
        """Row `index` of a shard's columns back as a sample (padding modes dropped)."""
        mask = np.asarray(columns["expert_mask"][index], bool)
        return cls(
            observation=Observation.from_dict({k: columns[k][index] for k in OBSERVATION_FIELDS}),
            coeffs=columns["expert_coeffs"][index][mask],
            costs=columns["expert_costs"][index][mask],
            residuals=columns["expert_residuals"][index][mask],
            world=str(columns["world"][index]),
            seed=int(columns["seed"][index]),
            step=int(columns["step"][index]),
            executor=str(columns["executor"][index]),
        )


def synthetic_sample(rng: np.random.Generator, world: str = "synthetic", seed: int = 0, step: int = 0,
                     num_modes: int | None = None) -> ExpertSample:
    """A random but well-formed sample (straight-line expert modes) for tests and examples."""
    obs = Observation.empty()
    n_pts, n_peds = int(rng.integers(0, NUM_POINTS + 1)), int(rng.integers(0, NUM_PEDS + 1))
    obs.points[:n_pts] = rng.uniform(-5, 5, (n_pts, 2))
    obs.points_mask[:n_pts] = True
    obs.peds[:n_peds] = rng.uniform(-4, 4, (n_peds, 4))
    obs.peds_mask[:n_peds] = True
    angle = rng.uniform(-np.pi, np.pi)
    obs.heading[:] = np.cos(angle), np.sin(angle)
    obs.subgoal[:] = 3 * obs.heading
    obs.velocity[0] = rng.uniform(0, 1)
    k = int(rng.integers(1, MAX_MODES + 1)) if num_modes is None else num_modes
    speeds = rng.uniform(0.1, 1.0, k)
    angles = rng.uniform(-1, 1, k)
    coeffs = np.stack([DEFAULT_BASIS.straight_line(np.zeros(2), s * np.array([np.cos(a), np.sin(a)])) for s, a in zip(speeds, angles)])
    return ExpertSample(obs, coeffs, np.sort(rng.uniform(0, 5, k)), rng.uniform(0, 0.1, k), world, seed, step,
                        executor=str(rng.choice(["expert", "noisy", "dwa"])))


def stack_samples(samples: list[ExpertSample], max_modes: int = MAX_MODES) -> dict[str, np.ndarray]:
    """Samples -> columns: field -> (S, *shape) array (strings as numpy str arrays)."""
    if not samples:
        raise DataError("stack_samples needs at least one sample, got an empty list")
    rows = [s.record(max_modes) for s in samples]
    return {name: np.stack([r[name] for r in rows]) for name in rows[0]}


def schema_of(columns: dict[str, np.ndarray]) -> dict[str, tuple[tuple[int, ...], str]]:
    """The schema that `columns` (field -> (S, *shape)) have."""
    return {
        name: (tuple(int(d) for d in arr.shape[1:]), "str" if arr.dtype.kind in "USO" else arr.dtype.name)
        for name, arr in columns.items()
    }


def _fsync_replace(tmp: Path, final: Path) -> None:
    """Flush `tmp` to disk and atomically rename it to `final` (then flush the directory entry)."""
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    dir_fd = os.open(final.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_shard(path: Path, columns: dict[str, np.ndarray]) -> str:
    """Write columns (field -> (S, *shape)) as one HDF5 shard, atomically. Returns the file's sha256."""
    path = Path(path)
    sizes = {name: len(arr) for name, arr in columns.items()}
    if len(set(sizes.values())) != 1 or 0 in sizes.values():
        raise DataError(f"shard {path.name}: every field needs the same non-zero number of samples, got {sizes}")
    n = next(iter(sizes.values()))
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT_VERSION
        f.attrs["num_samples"] = n
        for name, arr in columns.items():
            if arr.dtype.kind in "USO":
                f.create_dataset(name, data=arr.astype(object), dtype=h5py.string_dtype("utf-8"))
            else:
                chunks = (min(n, 512), *arr.shape[1:])
                f.create_dataset(name, data=arr, chunks=chunks, compression="gzip", compression_opts=4, shuffle=True)
    digest = file_sha256(tmp)
    _fsync_replace(tmp, path)
    return digest


def _read_field(ds: h5py.Dataset) -> np.ndarray:
    return np.asarray(ds.asstr()[()], dtype=str) if h5py.check_string_dtype(ds.dtype) else ds[()]


def read_shard(path: Path, sha256: str | None = None, fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Read a shard whole (or only `fields`) into memory: field -> (S, *shape); strings as numpy str arrays.

    `sha256` given: verify the file against it first. Any failure raises DataError naming the shard."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"shard {path.name} is missing from {path.parent}")
    if sha256 is not None and (actual := file_sha256(path)) != sha256:
        raise DataError(f"shard {path.name} is corrupted: sha256 {actual[:16]}... does not match the manifest's {sha256[:16]}...")
    try:
        with h5py.File(path, "r") as f:
            names = tuple(f.keys()) if fields is None else fields
            out = {name: _read_field(f[name]) for name in names if name in f}
    except OSError as e:
        raise DataError(f"shard {path.name} is unreadable (truncated or corrupted): {e}") from e
    if missing := [n for n in names if n not in out]:
        raise DataError(f"shard {path.name} lacks fields {missing}")
    return out


@dataclass(frozen=True)
class ShardInfo:
    """A shard as the manifest lists it."""

    name: str
    """file name inside the dataset folder"""
    num_samples: int
    """number of samples in the shard"""
    sha256: str
    """hex sha256 of the file"""


class ShardStore:
    """A dataset folder: append shards, list them, load them (verified against the manifest).

    `meta` (JSON-able) is kept in the manifest: the generator records its configuration there."""

    def __init__(self, root: str | Path, schema: dict | None = None):
        self.root = Path(root)
        path = self.root / MANIFEST
        if path.is_file():
            try:
                manifest = json.loads(path.read_text())
                self.schema = {k: (tuple(v[0]), v[1]) for k, v in manifest["schema"].items()}
                self.shards = [ShardInfo(**s) for s in manifest["shards"]]
                self.meta = manifest.get("meta", {})
            except (json.JSONDecodeError, KeyError, TypeError, IndexError) as e:
                raise DataError(f"manifest {path} is malformed: {e!r}") from e
            if schema is not None and self._normalise(schema) != self.schema:
                raise DataError(f"dataset {self.root}: schema {self._normalise(schema)} does not match the manifest's {self.schema}")
        elif schema is not None:
            self.root.mkdir(parents=True, exist_ok=True)
            self.schema, self.shards, self.meta = self._normalise(schema), [], {}
        else:
            raise DataError(f"{self.root} is not a dataset: {MANIFEST} not found")

    @staticmethod
    def _normalise(schema: dict) -> dict[str, tuple[tuple[int, ...], str]]:
        return {k: (tuple(int(d) for d in v[0]), str(v[1])) for k, v in schema.items()}

    @property
    def num_samples(self) -> int:
        return sum(s.num_samples for s in self.shards)

    def save_manifest(self) -> None:
        manifest = {
            "format": FORMAT_VERSION,
            "schema": {k: [list(v[0]), v[1]] for k, v in self.schema.items()},
            "shards": [vars(s) for s in self.shards],
            "num_samples": self.num_samples,
            "meta": self.meta,
        }
        write_json_atomic(self.root / MANIFEST, manifest, indent=1, fsync=True)

    def append(self, columns: dict[str, np.ndarray], name: str | None = None) -> ShardInfo:
        """Write `columns` as a new shard (default name shard_NNNNN.h5) and record it in the manifest."""
        got = schema_of(columns)
        if got != self.schema:
            diff = {k: (got.get(k), self.schema.get(k)) for k in set(got) | set(self.schema) if got.get(k) != self.schema.get(k)}
            raise DataError(f"dataset {self.root}: fields (got, expected) {diff} do not match the schema")
        name = name or f"shard_{len(self.shards):05d}.h5"
        if any(s.name == name for s in self.shards):
            raise DataError(f"dataset {self.root} already has a shard named {name}")
        digest = write_shard(self.root / name, columns)
        info = ShardInfo(name, len(columns["world"]), digest)
        self.shards.append(info)
        self.save_manifest()
        return info

    def load(self, shard: ShardInfo, verify: bool = True, fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """A shard's columns (all fields, or `fields`); checks the checksum (`verify`), count and shapes."""
        cols = read_shard(self.root / shard.name, shard.sha256 if verify else None, fields)
        for name, arr in cols.items():
            shape, dtype = self.schema.get(name, (None, None))
            if len(arr) != shard.num_samples or tuple(arr.shape[1:]) != shape:
                raise DataError(
                    f"shard {shard.name}: field {name} has shape {arr.shape}, expected ({shard.num_samples}, *{shape})"
                )
        return cols

    def remove_stale_temporaries(self) -> list[str]:
        """Delete the temporary files left by killed writers (crowdfm.io.remove_stale_temporaries); returns
        their names."""
        return remove_stale_temporaries(self.root)
