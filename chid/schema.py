"""The CHID push-pair HDF5 schema: fields, dtypes, units, version, validation.

One file holds N pairs as stacked arrays with the pair index first. Image fields are chunked
one pair per chunk and compressed losslessly (Blosc: Zstd with byte shuffle); per-pair scalars
are chunked in blocks. The table :data:`FIELDS` is the schema; ``docs/schema.md`` is generated from
it (``python docs/generate.py``). Only this module calls h5py to open files: every reader goes
through :func:`open_pairs`, which refuses foreign formats and versions.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
from dataclasses import dataclass
from typing import Iterator

import h5py
import hdf5plugin
import numpy as np

FORMAT = "chid-push-pairs"
# 2: every object's footprint lies on the mapped table (chid.config.PhysicsConfig.footprint_margin);
# 1: an object's origin did, and some pairs hold objects partly off the map. Both read alike.
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
DEPTH_SCALE_M = 1e-4      # depth maps are uint16 in units of 0.1 mm
# Blosc (Zstd, byte shuffle) is lossless, a little smaller than gzip-4 here and decodes ~4x faster
# (bench/storage.py). Readers need the filter: ``import hdf5plugin`` in Python, or
# HDF5_PLUGIN_PATH=$(python -c "import hdf5plugin; print(hdf5plugin.PLUGIN_PATH)") for h5dump.
COMPRESSION = dict(hdf5plugin.Blosc(cname="zstd", clevel=3, shuffle=hdf5plugin.Blosc.SHUFFLE))
BLOSC_FILTER_ID = hdf5plugin.BLOSC_ID
SCALAR_CHUNK = 4096


class SchemaError(ValueError):
    """A file or an array does not follow the CHID schema."""


@dataclass(frozen=True)
class Field:
    name: str
    dtype: str
    shape: tuple[str, ...]  # trailing dims: "S" = map size, "M" = max objects, or a number
    units: str
    frame: str
    doc: str

    @property
    def image(self) -> bool:
        return "S" in self.shape

    def concrete_shape(self, size: int, max_objects: int) -> tuple[int, ...]:
        return tuple(size if d == "S" else max_objects if d == "M" else int(d) for d in self.shape)


_MAPS = [
    ("depth", "uint16", ("S", "S"), f"{DEPTH_SCALE_M} m (attr scale_m)", "robot, top-down",
     "depth-state-map: height above the table"),
    ("color", "uint8", ("S", "S", "3"), "RGB", "robot, top-down", "color-state-map"),
    ("seg", "uint8", ("S", "S"), "object index", "robot, top-down",
     "0 = table, i + 1 = the scene's i-th object"),
]
FIELDS: tuple[Field, ...] = tuple(
    [Field(f"{when}/{n}", d, s, u, fr, f"{doc}, {when} the push") for when in ("before", "after")
     for n, d, s, u, fr, doc in _MAPS]
    + [
        Field("label", "uint8", (), "-", "-", "1 = separation, 0 = aggregation (chid.separation)"),
        Field("push/start", "float32", ("2",), "m", "robot", "pusher start (x, y)"),
        Field("push/direction", "uint8", (), "index", "robot",
              "0..15, heading k * 22.5 deg from +x towards +y"),
        Field("push/length", "float32", (), "m", "-", "pusher travel"),
        Field("push/target", "uint8", (), "object index", "-", "0-based object the push started beside"),
        Field("separation/before", "float32", (), "-", "-", "separation score S in [0, 1] before"),
        Field("separation/after", "float32", (), "-", "-", "separation score S in [0, 1] after"),
        Field("separation/out_of_workspace", "uint8", (), "bool", "-",
              "1 if an object left the workspace (label is then 0)"),
        Field("objects/kind", "int16", ("M",), "kind index", "-",
              "index into root attr kinds; -1 = no object"),
        Field("objects/pose_before", "float32", ("M", "7"), "m, quaternion xyzw", "robot",
              "object poses before; NaN = no object"),
        Field("objects/pose_after", "float32", ("M", "7"), "m, quaternion xyzw", "robot",
              "object poses after; NaN = no object"),
        Field("objects/clearance_before", "float32", ("M",), "m", "-",
              "distance to the nearest other object, capped; NaN = no object"),
        Field("objects/clearance_after", "float32", ("M",), "m", "-",
              "distance to the nearest other object, capped; NaN = no object"),
        Field("scene/id", "int64", (), "-", "-", "scene index, unique in the file"),
        Field("scene/seed", "uint64", (), "-", "-", "seed that rebuilds the scene and its pushes"),
        Field("scene/push_index", "uint8", (), "-", "-", "position of the push in its scene's chain"),
        Field("scene/num_objects", "uint8", (), "-", "-", "n objects in the scene"),
        Field("scene/difficulty", "uint8", (), "-", "-", "0 = easy, 1 = difficult"),
    ])
FIELD_BY_NAME = {f.name: f for f in FIELDS}
ROOT_ATTRS = ("format", "schema_version", "split", "config", "workspace", "kinds", "max_objects",
              "num_pairs")
# Optional root attribute (additive, schema version 1 unchanged): JSON {field: SHA-256 hex} of each
# dataset's stored chunks, written by the merge (chid.generate) and checked by chid-validate.
CHECKSUMS_ATTR = "checksums"
# Optional root attribute (additive): JSON {package: version} of the software that simulated the
# pairs. A scene rebuilt from its seed matches the file only with the same physics engine.
SOFTWARE_ATTR = "software"
SOFTWARE = ("chid-toolkit", "numpy", "pybullet", "trimesh", "h5py", "hdf5plugin")
ROOT_ATTR_DOCS = {
    "format": f"always {FORMAT!r}",
    "schema_version": f"{SCHEMA_VERSION} (1: objects may reach off the map; both are read); "
                      f"readers refuse other versions",
    "split": "train or test: which object kinds the scenes draw from",
    "config": "JSON of the generator config (chid.generate.GenerateConfig), enough to regenerate the file",
    "workspace": "JSON of the workspace (bounds in m, map size, camera)",
    "kinds": "JSON list of object-kind names, indexed by objects/kind",
    "max_objects": "M, the padded object dimension",
    "num_pairs": "N",
    "stats": "JSON of the generator's counts: pairs, scenes, rejected scenes and pushes, blocked starts",
    SOFTWARE_ATTR: "optional (files made before it existed lack it): JSON {package: version} of "
                   "Python and the packages that simulated and wrote the pairs; where shards of "
                   "one file were made with different versions, the versions joined by ', '",
    CHECKSUMS_ATTR: "optional (files merged before it existed lack it; chid.schema.add_checksums adds "
                    "it): JSON {field: SHA-256 of the dataset's stored chunks, in chunk order}",
    "policy_record": "optional, only in files written by policy-record (docs/policy.md): JSON "
                     "{command, config} of the recording",
}


def validate_arrays(arrays: dict, size: int, max_objects: int, n: int | None = None) -> int:
    """Check a dict of stacked arrays against the schema; return N. Lists every problem at once."""
    problems = []
    missing = sorted(set(FIELD_BY_NAME) - set(arrays))
    extra = sorted(set(arrays) - set(FIELD_BY_NAME))
    if missing:
        problems.append(f"missing fields: {', '.join(missing)}")
    if extra:
        problems.append(f"unknown fields: {', '.join(extra)}")
    for name in sorted(set(arrays) & set(FIELD_BY_NAME)):
        f, a = FIELD_BY_NAME[name], arrays[name]
        if n is None:
            n = a.shape[0] if a.ndim else 0
        want = (n, *f.concrete_shape(size, max_objects))
        if a.dtype != np.dtype(f.dtype):
            problems.append(f"{name}: dtype {a.dtype}, expected {f.dtype}")
        if a.shape != want:
            problems.append(f"{name}: shape {a.shape}, expected {want}")
    if problems:
        raise SchemaError("; ".join(problems))
    return n or 0


def create_file(path, *, n: int, size: int, max_objects: int, split: str, config_json: str,
                workspace_json: str, kinds: list[str], extra_attrs: dict | None = None) -> h5py.File:
    """Create an empty schema-conforming file for N pairs (datasets allocated, not filled);
    ``path`` is a file name or a binary file object (:func:`chid.generate.pairs_image`)."""
    f = h5py.File(path, "w", track_order=True)
    for fld in FIELDS:
        shape = (n, *fld.concrete_shape(size, max_objects))
        chunks = (1, *shape[1:]) if fld.image else (min(max(n, 1), SCALAR_CHUNK), *shape[1:])
        ds = f.create_dataset(fld.name, shape=shape, dtype=fld.dtype, chunks=chunks,
                              track_times=False, **COMPRESSION)
        ds.attrs["units"], ds.attrs["frame"], ds.attrs["doc"] = fld.units, fld.frame, fld.doc
        if fld.name.endswith("/depth"):
            ds.attrs["scale_m"] = DEPTH_SCALE_M
    f.attrs.update({"format": FORMAT, "schema_version": SCHEMA_VERSION, "split": split,
                    "config": config_json, "workspace": workspace_json,
                    "kinds": json.dumps(kinds), "max_objects": max_objects, "num_pairs": n,
                    **(extra_attrs or {})})
    return f


def software_versions() -> dict[str, str]:
    """{package: version} of Python and :data:`SOFTWARE` as installed ("not installed" if not)."""
    from importlib import metadata

    versions = {"python": platform.python_version()}
    for name in SOFTWARE:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def merge_software(records: list[dict]) -> dict[str, str]:
    """One {package: version} for a file from its shards' records: each package's distinct
    versions, sorted and joined by ', ' (one version when the shards agree)."""
    names = list(dict.fromkeys(k for r in records for k in r))
    return {k: ", ".join(sorted({r[k] for r in records if k in r})) for k in names}


def depth_to_units(depth_m: np.ndarray) -> np.ndarray:
    """Heights in meters -> stored uint16 (0.1 mm steps, 6.5 m range)."""
    return np.round(np.clip(depth_m, 0.0, 6.5) / DEPTH_SCALE_M).astype(np.uint16)


def open_pairs(path: str | os.PathLike) -> h5py.File:
    """Open a CHID file read-only after checking that it is one, of this schema version, complete.

    Raises :class:`SchemaError` with a sentence saying what is wrong.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise SchemaError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SchemaError(f"{path}: not a readable HDF5 file (truncated or foreign?): {e}") from None
    try:
        if f.attrs.get("format") != FORMAT:
            raise SchemaError(f"{path}: not a CHID push-pair file (format attribute "
                              f"{f.attrs.get('format')!r}, expected {FORMAT!r})")
        version = int(f.attrs.get("schema_version", -1))
        if version not in READABLE_VERSIONS:
            raise SchemaError(f"{path}: schema version {version}, this chid reads versions "
                              f"{', '.join(map(str, READABLE_VERSIONS))}; regenerate it or use a "
                              f"matching chid release")
        missing = [a for a in ROOT_ATTRS if a not in f.attrs]
        if missing:
            raise SchemaError(f"{path}: missing root attributes {missing}")
        n, size, m = int(f.attrs["num_pairs"]), None, int(f.attrs["max_objects"])
        size = json.loads(f.attrs["workspace"])["size"]
        problems = []
        for fld in FIELDS:
            if fld.name not in f:
                problems.append(f"missing dataset {fld.name}")
                continue
            ds, want = f[fld.name], (n, *fld.concrete_shape(size, m))
            if ds.shape != want or ds.dtype != np.dtype(fld.dtype):
                problems.append(f"{fld.name}: {ds.dtype}{ds.shape}, expected {fld.dtype}{want}")
        if problems:
            raise SchemaError(f"{path}: " + "; ".join(problems))
    except SchemaError:
        f.close()
        raise
    except (OSError, KeyError, ValueError) as e:
        f.close()
        raise SchemaError(f"{path}: damaged CHID file: {e}") from None
    return f


def stored_chunks(ds: h5py.Dataset) -> Iterator[tuple[tuple[int, ...], int, bytes]]:
    """(chunk offset, filter mask, stored bytes) of each allocated chunk of ``ds``, in chunk order.

    The bytes are the chunk as stored (compressed): nothing is decompressed.
    """
    dsid = ds.id
    offsets = []
    if hasattr(dsid, "chunk_iter"):  # one pass over the chunk index (h5py 3.8+, HDF5 1.12.3+)
        dsid.chunk_iter(lambda info: offsets.append(info.chunk_offset))
    else:  # get_chunk_info(i) walks the index from the start: quadratic, for old libraries only
        offsets = [dsid.get_chunk_info(i).chunk_offset for i in range(dsid.get_num_chunks())]
    for offset in sorted(offsets):
        mask, data = dsid.read_direct_chunk(offset)
        yield offset, mask, data


def dataset_checksum(ds: h5py.Dataset, chunk_digests: list[bytes] | None = None) -> str:
    """SHA-256 hex digest of a dataset's stored chunks (offset, filter mask and bytes), in order.

    With a list ``chunk_digests``, also appends a 16-byte digest of each chunk's bytes to it (one
    per pair for the map fields: equal maps have equal stored chunks).
    """
    h = hashlib.sha256()
    for offset, mask, data in stored_chunks(ds):
        h.update(json.dumps([list(offset), mask]).encode())
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
        if chunk_digests is not None:
            chunk_digests.append(hashlib.blake2b(data, digest_size=16).digest())
    return h.hexdigest()


def file_checksums(f: h5py.File) -> dict[str, str]:
    """{field: :func:`dataset_checksum`} for every schema field of an open CHID file."""
    return {fld.name: dataset_checksum(f[fld.name]) for fld in FIELDS}


def add_checksums(path) -> dict[str, str]:
    """Store :func:`file_checksums` as the root attribute ``checksums`` of a complete CHID file
    (a path, or a file object holding one, as :func:`chid.generate.merge_shards` builds it).

    This is the last step of every merge (:func:`chid.generate.merge_shards`); applied to a file
    merged before checksums existed it gives the attribute a fresh merge would have given.
    """
    if isinstance(path, (str, os.PathLike)):
        open_pairs(path).close()
    with h5py.File(path, "r+") as f:
        sums = file_checksums(f)
        f.attrs[CHECKSUMS_ATTR] = json.dumps(sums, sort_keys=True)
    return sums


def schema_markdown() -> str:
    """The schema table as Markdown (docs/schema.md, written by docs/generate.py)."""
    rows = ["| field | dtype | shape | units | frame | meaning |", "|---|---|---|---|---|---|"]
    for f in FIELDS:
        shape = "(N" + "".join(f", {d}" for d in f.shape) + ")"
        rows.append(f"| `{f.name}` | {f.dtype} | {shape} | {f.units} | {f.frame} | {f.doc} |")
    return "\n".join(rows) + "\n"


def root_attrs_markdown() -> str:
    """The root attributes as a Markdown table (the second half of docs/schema.md)."""
    rows = ["| attribute | meaning |", "|---|---|"]
    rows += [f"| `{name}` | {doc} |" for name, doc in ROOT_ATTR_DOCS.items()]
    return "\n".join(rows) + "\n"
