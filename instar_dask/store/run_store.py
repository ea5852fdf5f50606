"""The run store: the only module that reads or writes a run's Zarr cube (ARCHITECTURE.md).

A run is a directory published by one rename::

    runs/<name>/                  the finished run (``open_run`` reads it)
        manifest.json             kind, format version, identity, inputs, provenance,
                                  iterations, and a record (size, digest) of every file of the cube
        cube.zarr/                xarray DataTree: iteration_000/{cases,profiles,summary,...},
                                  ..., convergence; root attrs hold the config text and provenance
        report/                   the report (``instar-dask report``)
    runs/.<name>.partial/         the same while the run is in progress (plus blocks/ flags)
    runs/<name>.lock              fcntl lock: one writer at a time
    runs/<name>.summary.json      machine-readable status for monitoring

Tasks write their own block of cases with whole-chunk writes (chunk = block along ``case``),
digest the chunk files they wrote, and drop a completion flag holding those records; when an
iteration is complete its records move into the manifest. Every file the client writes is
recorded too. So a store damaged after the fact is detected: :meth:`RunStore.check_structure`
(cheap: every recorded file present with its size) runs whenever a run is opened, and
:meth:`RunStore.verify` (every digest) on resume and in ``instar-dask verify``.

Safety rules: only a directory proven to be a run store of ours is ever removed or replaced
(:func:`store_kind`); ``--overwrite`` builds the new run aside and swaps it in by rename, and the
old one is deleted only after the new one is published.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from instar_dask.errors import EXIT_DAMAGED, EXIT_INPUTS_CHANGED, EXIT_LOCKED, InstarError

FORMAT_VERSION = 2
KIND = "instar_dask run store"
CUBE = "cube.zarr"
MANIFEST = "manifest.json"
# what a run directory may hold; anything else there is a user's file and is never deleted
RUN_ENTRIES = {MANIFEST, CUBE, "report", "export", "blocks"}


class StoreLocked(InstarError):
    """Another process holds the run's lock (exit code 75: retry later)."""

    exit_code = EXIT_LOCKED


class StoreMismatch(InstarError, ValueError):
    """The store was written by a different config (or is not a run store of ours)."""


class InputsChanged(StoreMismatch):
    """The run's inputs, code or package data changed since it was written."""

    exit_code = EXIT_INPUTS_CHANGED


class StoreDamaged(InstarError):
    """Files of a run store are missing, truncated or altered (``damage`` lists them)."""

    exit_code = EXIT_DAMAGED

    def __init__(self, message: str, damage: list | None = None):
        super().__init__(message)
        self.damage = damage or []


def iteration_group(k: int) -> str:
    return f"iteration_{k:03d}"


# --- small helpers -------------------------------------------------------------------------------


def _json_default(x):
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def atomic_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (temporary file beside it, then rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_json_default))
    os.replace(tmp, path)


def file_digest(path: Path) -> str:
    """BLAKE2b-128 of a file's bytes (hex): the store's per-file digest."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_record(path: Path) -> list:
    """[size in bytes, digest] of a file."""
    return [os.path.getsize(path), file_digest(path)]


def digest_path(path: Path) -> str:
    """SHA-256 over a file, or over the sorted relative paths and bytes of a directory."""
    h = hashlib.sha256()
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StoreDamaged(f"{path}: the {what} is not valid JSON ({exc}); the store is damaged and its file "
                           "records are lost: rerun with --overwrite to rebuild it") from None


def store_kind(path: Path) -> str:
    """What ``path`` is: "absent", "empty" (an empty directory), "run" (a run store of ours,
    any format), or "foreign" (anything else: a file, a user's folder)."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return "absent"
    if not path.is_dir() or path.is_symlink():
        return "foreign"
    entries = {p.name for p in path.iterdir()}
    if not entries:
        return "empty"
    if MANIFEST in entries:
        try:
            m = json.loads((path / MANIFEST).read_text())
        except (OSError, ValueError):
            m = None
        if isinstance(m, dict) and (m.get("kind") == KIND or {"format_version", "config_hash", "digests"} <= set(m)):
            return "run"
    root = path / CUBE / "zarr.json"
    if root.exists():  # a run whose manifest is damaged: the cube's root attributes prove it
        try:
            attrs = json.loads(root.read_text()).get("attributes", {})
        except (OSError, ValueError):
            attrs = {}
        if str(attrs.get("source", "")).startswith("instar_dask") and "config_hash" in attrs:
            return "run"
    return "foreign"


def remove_run_dir(path: Path) -> None:
    """Delete a run directory of ours (refused for anything else, or if it holds user files)."""
    path = Path(path)
    kind = store_kind(path)
    if kind == "absent":
        return
    if kind == "empty":
        path.rmdir()
        return
    if kind != "run":
        raise StoreMismatch(f"{path} is not an instar_dask run store; refusing to delete it")
    extra = sorted({p.name for p in path.iterdir()} - RUN_ENTRIES)
    if extra:
        raise StoreMismatch(f"{path} holds files that a run does not write ({', '.join(extra[:5])}); "
                            "refusing to delete it: move them out first")
    shutil.rmtree(path)


@dataclass(frozen=True)
class RunPaths:
    final: Path
    build: Path | None = None  # where the run is built (default: the staging name beside final)

    @property
    def staging(self) -> Path:
        return self.build if self.build is not None else self.final.with_name(f".{self.final.name}.partial")

    @property
    def lock(self) -> Path:
        return self.final.with_name(f"{self.final.name}.lock")

    @property
    def summary_json(self) -> Path:
        return self.final.with_name(f"{self.final.name}.summary.json")

    def aside(self, tag: str) -> Path:
        return self.final.with_name(f".{self.final.name}.{tag}-{uuid.uuid4().hex[:8]}")


# --- damage --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Damage:
    """One damaged file of a store: its path in the cube, what is wrong, and who wrote it."""

    path: str  # relative to the cube
    problem: str  # "missing", "size", "digest", "unrecorded"
    expected: list | None
    found: list | None

    @property
    def producer(self) -> tuple:
        """("block", group, k_or_None, block) for a task-written chunk, else ("group", group)."""
        return producer_of(self.path)

    def describe(self) -> str:
        if self.problem == "missing":
            return f"{self.path}: missing (expected {self.expected[0]} bytes)"
        if self.problem == "size":
            return f"{self.path}: {self.found[0]} bytes, expected {self.expected[0]} (truncated or altered)"
        return f"{self.path}: content differs from its recorded digest"


# groups whose chunks along their first axis are written by block tasks: group -> its block dim
BLOCK_GROUPS = ("cases", "profiles")


def producer_of(relpath: str) -> tuple:
    """Which unit wrote the cube file ``relpath``: ("block", group, iteration or None, block)
    for a chunk a block task wrote (iteration cases/profiles, FADS rows), else ("group", group)
    for a file the client wrote (rebuilt as a whole group)."""
    parts = relpath.split("/")
    if "c" in parts[:-1]:  # a chunk file: <group...>/<array>/c/<i>/<j>...
        i = parts.index("c")
        group, array = "/".join(parts[: i - 1]), parts[i - 1]
        if array not in _COORDS:
            if group.startswith("iteration_") and group.split("/")[-1] in BLOCK_GROUPS:
                return ("block", group, int(group.split("/")[0].split("_")[1]), int(parts[i + 1]))
            if group == "fads/cases":
                return ("block", group, None, int(parts[i + 1]))
        return ("group", group)
    return ("group", "/".join(parts[:-1]))  # metadata: the array's or the group's own path


# coordinate arrays are written by the client with the template, never by a block task
_COORDS = {"case", "param", "param_units", "status_kind", "axis", "site_axis", "state10", "time", "fcase",
           "obs_time", "local", "global"}


# --- the store -----------------------------------------------------------------------------------


class RunStore:
    """Writer side of a run store (one process: the pipeline's client); also its checks."""

    def __init__(self, final: Path, *, staging: Path | None = None):
        self.paths = RunPaths(Path(final), None if staging is None else Path(staging))
        self.building = False  # True once this process builds (or resumes) the staging store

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
        """"complete", "partial" (staging in progress), "absent", or "foreign" (the output path
        holds something that is not a run of ours)."""
        kind = store_kind(self.paths.final)
        if kind == "foreign":
            return "foreign"
        if kind == "run":
            return "complete"
        st = store_kind(self.paths.staging)
        if st == "run":
            return "partial"
        if st == "foreign":
            return "foreign"
        return "absent"

    def check_usable(self, *, replacing: bool = False) -> None:
        """Refuse an output path that holds something that is not a run store of ours (and,
        when the run would replace it, a run of ours holding files a run does not write)."""
        for p in (self.paths.final, self.paths.staging):
            kind = store_kind(p)
            if kind == "foreign":
                what = "a file" if p.is_file() else "a directory that is not an instar_dask run store"
                raise StoreMismatch(f"--out {self.paths.final}: {p} exists and is {what}; nothing was "
                                    "written. Choose another --out (a run only ever replaces a run of its own)")
            extra = sorted({q.name for q in p.iterdir()} - RUN_ENTRIES) if replacing and kind == "run" else []
            if extra:
                raise StoreMismatch(f"--out {self.paths.final}: {p} holds files a run does not write "
                                    f"({', '.join(extra[:5])}); --overwrite would delete them: move them out first")

    @property
    def where(self) -> Path:
        """The directory holding the run being read: the staging store while this process
        builds it, else the published run if there is one, else the staging store."""
        if self.building:
            return self.paths.staging
        return self.paths.final if self.state() == "complete" else self.paths.staging

    def manifest(self) -> dict:
        return _read_json(self.where / MANIFEST, "manifest")

    @property
    def cube(self) -> Path:
        return self.where / CUBE

    @property
    def build_cube(self) -> Path:
        """The cube being built (the tasks write here)."""
        return self.paths.staging / CUBE

    @property
    def flag_root(self) -> Path:
        return self.paths.staging / "blocks"

    # --- building ------------------------------------------------------------------------------
    def begin(self, manifest: dict, attrs: dict) -> None:
        """Create the staging store (root attrs, manifest) unless a partial one exists."""
        self.building = True
        if (self.paths.staging / MANIFEST).exists():
            return
        import xarray as xr

        st = self.paths.staging
        tmp = st.with_name(st.name + f".init-{uuid.uuid4().hex[:8]}")
        tmp.mkdir(parents=True)
        xr.Dataset(attrs=attrs).to_zarr(tmp / CUBE, mode="w", consolidated=False)
        m = {"kind": KIND, "format_version": FORMAT_VERSION, "iterations": [], "complete": False,
             "files": {"zarr.json": file_record(tmp / CUBE / "zarr.json")}} | manifest
        atomic_json(tmp / MANIFEST, m)
        os.replace(tmp, st)

    def set_aside(self, path: Path) -> Path:
        """Move a run directory of ours out of the way (deleted after the next publish)."""
        if store_kind(path) not in ("run", "empty"):
            raise StoreMismatch(f"{path} is not an instar_dask run store; refusing to move it")
        dst = self.paths.aside("replaced")
        os.replace(path, dst)
        return dst

    def update_manifest(self, **changes) -> dict:
        path = self.paths.staging / MANIFEST
        m = _read_json(path, "manifest")
        files = changes.pop("files", None)
        if files is not None:
            m["files"] = m.get("files", {}) | files
        m.update(changes)
        atomic_json(path, m)
        return m

    def _records_under(self, group: str) -> dict:
        """Records of every file of ``group`` and of its ancestors' group metadata."""
        cube = self.paths.staging / CUBE
        base = cube / group
        out = {}
        if base.is_dir():
            for p in base.rglob("*"):
                if p.is_file():
                    out[p.relative_to(cube).as_posix()] = file_record(p)
        parts = group.split("/")
        for i in range(len(parts) + 1):
            meta = cube.joinpath(*parts[:i], "zarr.json")
            if meta.exists():
                out[meta.relative_to(cube).as_posix()] = file_record(meta)
        return out

    def _record_group(self, group: str, pending: dict | None) -> dict:
        """Record the files of ``group`` now (into ``pending`` when given, else the manifest),
        dropping the records of files the write removed."""
        recs = self._records_under(group)
        prefix = group + "/"
        if pending is not None:
            for key in [k for k in pending if k.startswith(prefix)]:
                del pending[key]
            pending.update(recs)
            return recs
        m = _read_json(self.paths.staging / MANIFEST, "manifest")
        files = {k: v for k, v in m.get("files", {}).items() if not k.startswith(prefix)} | recs
        m["files"] = files
        atomic_json(self.paths.staging / MANIFEST, m)
        return recs

    def template(self, group: str, ds, encoding: dict, *, pending: dict | None = None) -> None:
        """Write the metadata and coordinates of a dataset whose data variables are lazy
        fill-value arrays (dask), filled later by block tasks (:func:`write_rows`)."""
        ds.to_zarr(self.paths.staging / CUBE, group=group, mode="w", compute=False, consolidated=False,
                   encoding=encoding, write_empty_chunks=True)
        self._record_group(group, pending)

    def write_dataset(self, ds, group: str, *, mode: str = "w", pending: dict | None = None) -> None:
        """Write an in-memory Dataset as ``group`` and record its files."""
        ds.to_zarr(self.paths.staging / CUBE, group=group, mode=mode, consolidated=False)
        self._record_group(group, pending)

    def write_root_attrs(self, attrs: dict) -> None:
        import zarr

        cube = self.paths.staging / CUBE
        zarr.open_group(cube, mode="r+").attrs.update(attrs)
        self.update_manifest(files={"zarr.json": file_record(cube / "zarr.json")})

    def has_group(self, group: str) -> bool:
        return (self.cube / group / "zarr.json").exists()

    def flag_dir(self, k: int) -> Path:
        return self.flag_root / iteration_group(k)

    def done_blocks(self, k: int) -> dict[int, dict]:
        """Flagged blocks of iteration k (staging): block -> the file records its task wrote."""
        d = self.flag_dir(k)
        if not d.exists():
            return {}
        out = {}
        for p in sorted(d.glob("*.done")):
            try:
                out[int(p.stem)] = json.loads(p.read_text())["files"]
            except (ValueError, KeyError):
                p.unlink()  # an unreadable flag: the block is simply redone
        return out

    def forget_block(self, k: int, block: int) -> None:
        (self.flag_dir(k) / f"{block:06d}.done").unlink(missing_ok=True)

    # --- reading (client side) -----------------------------------------------------------------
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

    def read_dataset(self, group: str, isel: dict | None = None):
        """A group as an in-memory xarray Dataset; ``isel`` (dim -> indexer) selects before
        anything is read (``{"case": slice(0, 0)}``: the variables, coordinates and attributes
        of a profiles group without its cases)."""
        import xarray as xr

        with xr.open_zarr(self.cube, group=group, consolidated=False, chunks=None) as ds:
            return (ds.isel(isel) if isel else ds).load()

    # --- publishing ----------------------------------------------------------------------------
    def finalise(self, replaced: list[Path] = ()) -> Path:
        """Check every record, mark complete, drop the flags, publish by rename (swapping out an
        older run of ours at the same path), then delete what the new run replaces."""
        for p in (self.paths.staging / CUBE).rglob("*.partial"):  # zarr's temporary files of killed writes
            p.unlink()
        damage = self.verify(full=False)
        if damage:
            raise StoreDamaged(_damage_message(self.paths.staging, damage), damage)
        m = self.manifest()
        shutil.rmtree(self.flag_root, ignore_errors=True)
        m["complete"] = True
        m.pop("replaces", None)
        atomic_json(self.paths.staging / MANIFEST, m)
        old = None
        kind = store_kind(self.paths.final)
        if kind in ("run", "empty"):
            old = self.paths.aside("replaced")
            os.replace(self.paths.final, old)
        elif kind == "foreign":
            raise StoreMismatch(f"{self.paths.final} appeared during the run and is not a run store; "
                                f"the new run stays in {self.paths.staging}")
        os.replace(self.paths.staging, self.paths.final)
        for p in [old, *replaced]:
            if p is not None and Path(p).exists():
                remove_run_dir(Path(p))
        return self.paths.final

    def write_summary_json(self, obj: dict) -> None:
        atomic_json(self.paths.summary_json, obj)

    # --- checks ----------------------------------------------------------------------------------
    def records(self) -> dict:
        """Every file record of the store: the manifest's and the current iteration's flags'."""
        m = self.manifest()
        recs = dict(m.get("files", {}))
        if self.where == self.paths.staging and self.flag_root.exists():
            for d in self.flag_root.iterdir():
                k = int(d.name.split("_")[1])
                for files in self.done_blocks(k).values():
                    recs.update(files)
        return recs

    def verify(self, *, full: bool = True, only: tuple[str, ...] = ()) -> list[Damage]:
        """Damaged files of the store: missing or resized (always), altered (``full``: every
        digest). ``only``: restrict the digest check to files under these groups."""
        cube = self.cube
        out = []
        exact, under = set(only), tuple(g + "/" for g in only)
        for rel, (size, digest) in sorted(self.records().items()):
            p = cube / rel
            try:
                st = os.stat(p)
            except FileNotFoundError:
                out.append(Damage(rel, "missing", [size, digest], None))
                continue
            if st.st_size != size:
                out.append(Damage(rel, "size", [size, digest], [st.st_size, None]))
                continue
            if full and (not only or rel in exact or rel.startswith(under)):
                d = file_digest(p)
                if d != digest:
                    out.append(Damage(rel, "digest", [size, digest], [size, d]))
        return out

    def check_structure(self) -> None:
        """Raise :class:`StoreDamaged` unless every recorded file is present with its size."""
        damage = self.verify(full=False)
        if damage:
            raise StoreDamaged(_damage_message(self.where, damage), damage)


def _damage_message(where: Path, damage: list[Damage]) -> str:
    blocks = sorted({(d.producer[1], d.producer[3]) for d in damage if d.producer[0] == "block"})
    groups = sorted({d.producer[1] or "(root)" for d in damage if d.producer[0] == "group"})
    lines = [f"{where}: the run store is damaged ({len(damage)} file(s)):"]
    lines += [f"  {d.describe()}" for d in damage[:8]]
    if len(damage) > 8:
        lines.append(f"  ... and {len(damage) - 8} more")
    if blocks:
        lines.append("  damaged blocks: " + ", ".join(f"{g} block {b}" for g, b in blocks[:10]))
    if groups:
        lines.append("  damaged groups: " + ", ".join(groups[:10]))
    lines.append("  fix: `instar-dask run CONFIG --repair` recomputes what can be rebuilt bit for bit and "
                 "checks it against the recorded digests; or rerun with --overwrite")
    return "\n".join(lines)


def damage_message(where: Path, damage: list[Damage]) -> str:
    return _damage_message(where, damage)


# --- worker side -------------------------------------------------------------------------------


def write_rows(cube: str | Path, group: str, start: int, data: dict) -> dict:
    """Worker side: rows [start, start + n) of each ``group/<key>`` array (whole chunks only;
    all arrays written concurrently through zarr's public async API). Returns the records
    {path in the cube: [size, digest]} of the chunk files written."""
    import zarr

    # every chunk written, even one equal to the fill value, so that a missing chunk file
    # always means damage (zarr skips such chunks by default)
    with zarr.config.set({"array.write_empty_chunks": True}):
        return asyncio.run(_write_rows(str(cube), group, start, data))


async def _write_rows(cube: str, g: str, start: int, data: dict) -> dict:
    import zarr.api.asynchronous as za

    root = await za.open_group(cube, mode="r+")

    async def one(key, arr):
        a = await root.getitem(f"{g}/{key}")
        await a.setitem(slice(start, start + arr.shape[0]), arr)
        return a

    arrays = await asyncio.gather(*(one(key, arr) for key, arr in data.items()))
    recs = {}
    for (key, arr), a in zip(data.items(), arrays, strict=True):
        cs = a.metadata.chunk_grid.chunk_shape
        first, last = start // cs[0], -(-(start + arr.shape[0]) // cs[0])
        rest = [range(-(-s // c)) for s, c in zip(a.shape[1:], cs[1:], strict=True)]
        for idx in np.ndindex(last - first, *[len(r) for r in rest]):
            coords = (first + idx[0],) + tuple(idx[1:])
            rel = f"{g}/{key}/{a.metadata.encode_chunk_key(coords)}"
            recs[rel] = file_record(Path(cube) / rel)
    return recs


def write_flag(flag_dir: str | Path, block: int, files: dict) -> None:
    """Worker side: a block's completion flag, holding the records of the files it wrote
    (atomic: a flag is either absent or whole)."""
    atomic_json(Path(flag_dir) / f"{block:06d}.done", {"block": block, "files": files})


def write_dataset_atomic(ds, path, *, overwrite: bool = False, kind_ok=None) -> Path:
    """Write a Dataset to a new Zarr store at ``path`` (staged beside it, then swapped in).

    An existing ``path`` is replaced only with ``overwrite`` and when ``kind_ok(path)`` (a
    predicate proving it is ours) holds; it is deleted only after the new store is in place."""
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
        if kind_ok is not None and not kind_ok(path):
            raise StoreMismatch(f"{path} exists and is not an instar_dask output of this kind; refusing to "
                                "replace it: choose another --out")
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    old = path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:8]}")
    try:
        ds.to_zarr(tmp, mode="w", consolidated=False)
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    if old.exists():
        shutil.rmtree(old) if old.is_dir() else old.unlink()
    return path


def zarr_attrs(path: Path) -> dict | None:
    """The root attributes of a Zarr (v3) store at ``path``, or None if it is not one."""
    try:
        return json.loads((Path(path) / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError, AttributeError):
        return None


# --- readers -----------------------------------------------------------------------------------


def resolve_run(path) -> tuple[RunStore, Path]:
    """The store of a run path (a run directory, its staging name, or its cube.zarr) and the
    cube to read."""
    p = Path(path)
    if p.name == CUBE:
        p = p.parent
    if p.name.startswith(".") and p.name.endswith(".partial"):
        p = p.with_name(p.name[1:-len(".partial")])
    store = RunStore(p)
    state = store.state()
    if state in ("absent", "foreign"):
        raise FileNotFoundError(f"{path}: no run store here (expected {Path(path) / MANIFEST} and "
                                f"{Path(path) / CUBE})")
    return store, store.cube


def _group_paths(cube: Path, skip: tuple[str, ...]) -> list[str]:
    """Paths of the cube's groups ("" for the root), those matching a ``skip`` pattern (fnmatch)
    and their subgroups left out; only group directories are walked (never the chunks)."""
    from fnmatch import fnmatch

    out, todo = [], [""]
    while todo:
        rel = todo.pop()
        out.append(rel)
        for d in sorted((cube / rel).iterdir()):
            sub = f"{rel}/{d.name}" if rel else d.name
            meta = d / "zarr.json"
            if d.is_dir() and meta.is_file() and not any(fnmatch(sub, pat) for pat in skip) \
                    and json.loads(meta.read_text()).get("node_type") == "group":
                todo.append(sub)
    return sorted(out)


def open_run(path, *, check: bool = True, skip: tuple[str, ...] = (), **xarray_kwargs):
    """The run at ``path`` (a run directory or its cube.zarr) as an :class:`xarray.DataTree`
    (lazy). ``check``: first make sure every recorded file is present with its size (cheap);
    ``instar-dask verify`` checks the digests. ``skip``: groups left out of the tree, as fnmatch
    patterns of their paths (``("iteration_*/profiles",)``); the others are opened one by one,
    which is much faster than the whole tree when the skipped groups are large. Other keyword
    arguments go to :func:`xarray.open_datatree` (e.g. ``chunks={}`` for dask-backed arrays)."""
    import xarray as xr

    store, cube = resolve_run(path)
    if check:
        store.check_structure()
    try:
        if not skip:
            return xr.open_datatree(cube, engine="zarr", consolidated=False, **xarray_kwargs)
        return xr.DataTree.from_dict({"/" + g: xr.open_dataset(cube, group=g or None, engine="zarr",
                                                               consolidated=False, **xarray_kwargs)
                                      for g in _group_paths(cube, skip)})
    except (OSError, ValueError, KeyError) as exc:
        raise StoreDamaged(f"{cube}: cannot be opened as a Zarr store ({type(exc).__name__}: {exc}); "
                           "the store is damaged: `instar-dask verify` names what, --overwrite rebuilds it") from None


__all__ = ["FORMAT_VERSION", "KIND", "CUBE", "MANIFEST", "RUN_ENTRIES", "StoreLocked", "StoreMismatch", "InputsChanged", "StoreDamaged", "iteration_group", "atomic_json", "file_digest", "file_record", "digest_path", "store_kind", "remove_run_dir", "RunPaths", "Damage", "BLOCK_GROUPS", "producer_of", "RunStore", "damage_message", "write_rows", "write_flag", "write_dataset_atomic", "zarr_attrs", "resolve_run", "open_run"]
