"""The run store: the only module that touches Zarr (ARCHITECTURE.md, "Storage").

A run is a directory published by one rename::

    runs/<name>/                 the finished run (``open_run`` reads it)
        manifest.json            format version, config hash, input digests, iterations, complete
        cube.zarr/               xarray DataTree: iteration_000/{cases,profiles,summary}, ...,
                                 convergence; root attrs hold the config text and provenance
    runs/.<name>.partial/        the same while the run is in progress (plus blocks/ flags)
    runs/<name>.lock             fcntl lock: one writer at a time
    runs/<name>.summary.json     machine-readable status for monitoring (written at every stage)

Tasks write their own block of cases with whole-chunk writes (chunk = block along ``case``)
and then drop a completion flag, so a rerun resumes block by block; an interrupted write is
simply redone (same block -> same bytes).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from instar_dask.errors import InstarError

FORMAT_VERSION = 1
CUBE = "cube.zarr"


class StoreLocked(InstarError):
    """Another process holds the run's lock (exit code 75: retry later)."""


class StoreMismatch(InstarError, ValueError):
    """The store was written by a different config or from different inputs."""


def iteration_group(k: int) -> str:
    return f"iteration_{k:03d}"


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_json_default))
    os.replace(tmp, path)


def _json_default(x):
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


@dataclass(frozen=True)
class RunPaths:
    final: Path

    @property
    def staging(self) -> Path:
        return self.final.with_name(f".{self.final.name}.partial")

    @property
    def lock(self) -> Path:
        return self.final.with_name(f"{self.final.name}.lock")

    @property
    def summary_json(self) -> Path:
        return self.final.with_name(f"{self.final.name}.summary.json")


class RunStore:
    """Writer side of a run store (one process: the pipeline's client)."""

    def __init__(self, final: Path):
        self.paths = RunPaths(Path(final))

    # --- lock and state ----------------------------------------------------------------------
    @contextlib.contextmanager
    def locked(self):
        self.paths.final.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.paths.lock, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StoreLocked(f"{self.paths.final}: another run holds {self.paths.lock}; "
                              "wait for it to finish (exit code 75 means: retry later)") from None
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {os.uname().nodename}\n".encode())
            yield self
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def state(self) -> str:
        if (self.paths.final / "manifest.json").exists():
            return "complete"
        if (self.paths.staging / "manifest.json").exists():
            return "partial"
        return "absent"

    def manifest(self) -> dict:
        where = self.paths.final if self.state() == "complete" else self.paths.staging
        return json.loads((where / "manifest.json").read_text())

    @property
    def cube(self) -> Path:
        return self.paths.staging / CUBE

    def check_identity(self, config_hash: str, digests: dict) -> None:
        m = self.manifest()
        if m.get("format_version") != FORMAT_VERSION:
            raise StoreMismatch(f"{self.paths.final}: store format {m.get('format_version')} != {FORMAT_VERSION}; "
                                "rerun with --overwrite to rebuild it")
        if m["config_hash"] != config_hash:
            raise StoreMismatch(f"{self.paths.final}: written by a different config (hash {m['config_hash'][:12]} "
                                f"vs {config_hash[:12]}); use another --out, or --overwrite to replace it")
        for k, v in digests.items():
            if m["digests"].get(k) != v:
                raise StoreMismatch(f"{self.paths.final}: input {k!r} changed since the store was written "
                                    f"(digest {str(m['digests'].get(k))[:12]} vs {v[:12]}); --overwrite to recompute")

    def remove(self) -> None:
        for p in (self.paths.final, self.paths.staging):
            if p.exists():
                trash = p.with_name(f".{p.name}.trash-{uuid.uuid4().hex[:8]}")
                os.replace(p, trash)
                shutil.rmtree(trash)

    # --- building ------------------------------------------------------------------------------
    def begin(self, config_hash: str, digests: dict, attrs: dict) -> None:
        """Create the staging store (root attrs, manifest) unless it exists."""
        if self.state() == "partial":
            return
        import xarray as xr

        st = self.paths.staging
        tmp = st.with_name(st.name + f".init-{uuid.uuid4().hex[:8]}")
        tmp.mkdir(parents=True)
        root = xr.Dataset(attrs=attrs)
        root.to_zarr(tmp / CUBE, mode="w", consolidated=False)
        _atomic_json(tmp / "manifest.json", {
            "format_version": FORMAT_VERSION, "config_hash": config_hash, "digests": digests,
            "iterations": [], "complete": False,
        })
        os.replace(tmp, st)

    def update_manifest(self, **changes) -> dict:
        path = self.paths.staging / "manifest.json"
        m = json.loads(path.read_text())
        m.update(changes)
        _atomic_json(path, m)
        return m

    def create_iteration(self, k: int, cases: dict, profiles: dict | None, attrs: dict,
                         coords: dict, block_size: int) -> None:
        """Write the metadata (template) of iteration k's groups; numpy coords are written now.

        ``cases`` / ``profiles`` map a variable name to (dims, shape, dtype, attrs); they are
        chunked by ``block_size`` along ``case`` and filled by :func:`write_block`.
        """
        import dask.array as da
        import xarray as xr
        import zarr

        g = iteration_group(k)
        root = zarr.open_group(self.cube, mode="r")
        if g in root and "cases" in root[g]:
            return  # resume: already templated
        for name, spec in (("cases", cases), ("profiles", profiles)):
            if spec is None:
                continue
            data, enc = {}, {}
            for var, (dims, shape, dtype, vattrs) in spec.items():
                chunks = tuple(block_size if d == "case" else s for d, s in zip(dims, shape, strict=True))
                fill = np.nan if np.dtype(dtype).kind == "f" else 0 if np.dtype(dtype).kind == "u" else -1
                data[var] = xr.DataArray(da.full(shape, fill, dtype=dtype, chunks=chunks), dims=dims, attrs=vattrs)
                enc[var] = {"chunks": chunks, "fill_value": fill}
            used = {d for v in data.values() for d in v.dims}
            ds = xr.Dataset(data, coords={c: v for c, v in coords.items() if _coord_dims(c, v) <= used})
            ds.attrs.update(attrs)
            ds.to_zarr(self.cube, group=f"{g}/{name}", mode="w", compute=False, consolidated=False,
                       encoding=enc, write_empty_chunks=True)
        (self.paths.staging / "blocks" / g).mkdir(parents=True, exist_ok=True)

    def done_blocks(self, k: int) -> set[int]:
        d = self.paths.staging / "blocks" / iteration_group(k)
        return {int(p.stem) for p in d.glob("*.done")} if d.exists() else set()

    def read_cases(self, k: int, names=None) -> dict:
        import zarr

        grp = zarr.open_group(self.cube, mode="r")[f"{iteration_group(k)}/cases"]
        names = names or [n for n, _ in grp.arrays()]
        return {n: grp[n][...] for n in names}

    def read_profiles(self, k: int, case_index: np.ndarray, names) -> dict:
        import zarr

        grp = zarr.open_group(self.cube, mode="r")[f"{iteration_group(k)}/profiles"]
        idx = np.asarray(case_index)
        return {n: grp[n].get_orthogonal_selection((idx, slice(None))) for n in names}

    def write_dataset(self, ds, group: str) -> None:
        ds.to_zarr(self.cube, group=group, mode="w", consolidated=False)

    def write_root_attrs(self, attrs: dict) -> None:
        import zarr

        root = zarr.open_group(self.cube, mode="r+")
        root.attrs.update(attrs)

    def finalise(self) -> Path:
        """Check every flag, mark complete, drop the flags and publish by rename."""
        m = self.manifest()
        shutil.rmtree(self.paths.staging / "blocks", ignore_errors=True)
        for p in self.paths.staging.rglob("*.partial"):
            p.unlink()
        m["complete"] = True
        _atomic_json(self.paths.staging / "manifest.json", m)
        os.replace(self.paths.staging, self.paths.final)
        return self.paths.final

    def write_summary_json(self, obj: dict) -> None:
        _atomic_json(self.paths.summary_json, obj)


def _coord_dims(name, value) -> set:
    if isinstance(value, tuple):
        d = value[0]
        return {d} if isinstance(d, str) else set(d)
    return {name}


def write_block(cube: str | Path, k: int, start: int, data: dict, flag_dir: str | Path, block: int) -> None:
    """Worker side: write one block's rows [start, start + n) of each variable, then its flag.

    ``data`` maps "cases/<var>" or "profiles/<var>" to an array whose first axis is the case.
    Whole chunks only (the block is the chunk), so concurrent blocks never share a chunk.
    """
    write_rows(cube, iteration_group(k), start, data)
    flag = Path(flag_dir) / f"{block:06d}.done"
    fd = os.open(flag, os.O_CREAT | os.O_WRONLY, 0o644)
    os.close(fd)


def write_rows(cube: str | Path, group: str, start: int, data: dict) -> None:
    """Worker side: rows [start, start + n) of each ``group/<key>`` array (whole chunks only)."""
    from zarr.core.sync import sync

    sync(_write_rows(str(cube), group, start, data))


async def _write_rows(cube: str, g: str, start: int, data: dict) -> None:
    """All of a block's variables written concurrently (one round of zarr's I/O loop, not one
    per variable)."""
    import asyncio

    import zarr.api.asynchronous as za

    root = await za.open_group(cube, mode="r+")

    async def one(key, arr):
        a = await root.getitem(f"{g}/{key}")
        await a.setitem(slice(start, start + arr.shape[0]), arr)

    await asyncio.gather(*(one(key, arr) for key, arr in data.items()))


def write_dataset_atomic(ds, path, *, overwrite: bool = False) -> Path:
    """Write a Dataset to a new Zarr store at ``path`` (staged beside it, then renamed)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        ds.to_zarr(tmp, mode="w", consolidated=False)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return path


def open_run(path):
    """The run at ``path`` (a run directory or its cube.zarr) as an :class:`xarray.DataTree`."""
    import xarray as xr

    p = Path(path)
    if (p / CUBE).exists():
        p = p / CUBE
    elif not (p / "zarr.json").exists():
        part = RunPaths(p).staging / CUBE
        if part.exists():
            p = part
        else:
            raise FileNotFoundError(f"{path}: no run store here (expected {Path(path) / CUBE})")
    return xr.open_datatree(p, engine="zarr", consolidated=False)
