"""OpenVDB volumes: a small writer of our own for the documented ``.vdb`` stream format.

Why our own: the OpenVDB project publishes no maintained pip writer (pyopenvdb wheels are
dead), ``xuvdb`` writes .vdb but pulls in a 105 MB kernel compiler (245 MB installed, and
it prints a banner when imported), and ``tinyvdb`` only edits a file it was given.  The
subset written here is small: float grids, the standard 5-4-3 tree, a ScaleTranslate map,
no tiles, mask (and optionally zlib) compression.  docs/exports.md has the comparison
numbers; the tests read every file back with tinyvdb and, where it is installed, Blender.

The stream (OpenVDB ``io/Archive.cc``, ``tree/RootNode.h``, ``InternalNode.h``,
``LeafNode.h``, ``io/Compression.h``, ``math/Maps.h``; little-endian throughout):

* header: i64 magic ``0x56444220``, u32 file version 224, u32 library major and minor,
  u8 "has grid offsets", a 36-character UUID; then the file's (empty) metadata map and the
  i32 grid count;
* per grid: descriptor (name, tree type, instance parent; three i64 offsets: grid start,
  buffers start, grid end), u32 compression flags, the grid's metadata map, the transform
  (``ScaleTranslateMap``: translation, scale, voxel size, 1/scale, 1/scale^2, 1/(2 scale)),
  the topology (buffer count, background, root tiles and children; each internal node's
  child mask, value mask and compressed values; each leaf's value mask), then each leaf's
  value mask again and its compressed values;
* tables and masks inside a node are indexed ``n = (x << 2L) + (y << L) + z`` (z fastest);
  masks are u64 words, bit ``n`` of the node at bit ``n % 64`` of word ``n // 64``;
* compressed values (file version >= 222): a metadata byte (0: every inactive value is
  the background, so only the active values follow), then the active values; with zlib
  (``COMPRESS_ZIP``) those are preceded by their i64 compressed size (negative: stored raw).

Index space is the voxel index of :class:`~flamecli.render.volume.VolumeGrid`: voxel
``(i, j, k)`` (x, y, z) has index coordinate ``(i, j, k)`` and its centre at
``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel`` metres, which is the VDB convention of
voxel centres at integer index coordinates with a translation of ``origin + voxel / 2``.
"""
from __future__ import annotations

import hashlib
import io
import struct
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import Exporter

MAGIC = 0x56444220
FILE_VERSION = 224  # OPENVDB_FILE_VERSION_MULTIPASS_IO and earlier features
LIBRARY_VERSION = (10, 0)  # the library version the stream claims; readers only check the file version

COMPRESS_NONE = 0x0
COMPRESS_ZIP = 0x1
COMPRESS_ACTIVE_MASK = 0x2
COMPRESSIONS = {"zip": COMPRESS_ZIP | COMPRESS_ACTIVE_MASK, "none": COMPRESS_ACTIVE_MASK}
#: zlib level (OpenVDB's own ZIP_COMPRESSION_LEVEL is Z_DEFAULT_COMPRESSION = 6)
ZIP_LEVEL = 6

# log2 of the node sizes of the standard tree, bottom up: leaf 8^3, internal 16^3, 32^3
LEAF_LOG2, INT1_LOG2, INT2_LOG2 = 3, 4, 5
LEAF_DIM = 1 << LEAF_LOG2  # 8 voxels
INT1_DIM = LEAF_DIM << INT1_LOG2  # 128 voxels
INT2_DIM = INT1_DIM << INT2_LOG2  # 4096 voxels
NO_MASK_OR_INACTIVE_VALS = 0  # the compressed-values metadata byte we write

FOG_VOLUME = "fog volume"
UNKNOWN_CLASS = "unknown"


@dataclass
class FloatGrid:
    """One float grid: dense ``values`` over an index box starting at index ``(0, 0, 0)``,
    indexed ``[x, y, z]`` (``[x, y, z, 3]`` for a vector grid, e.g. ``velocity``); only
    voxels where ``active`` is true are stored (the rest are the background, 0)."""

    name: str
    values: np.ndarray
    active: np.ndarray
    grid_class: str = UNKNOWN_CLASS
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.values = np.asarray(self.values, dtype=np.float32)
        self.active = np.asarray(self.active, dtype=bool)
        vector = self.values.ndim == 4 and self.values.shape[3] == 3
        if self.active.ndim != 3 or self.values.shape[:3] != self.active.shape or \
                not (self.values.ndim == 3 or vector):
            raise ValueError(f"grid {self.name!r}: values {self.values.shape} and active "
                             f"{self.active.shape} must be the same 3-D shape (values may add an axis of 3)")

    @property
    def components(self) -> int:
        return 3 if self.values.ndim == 4 else 1

    @property
    def tree_type(self) -> str:
        return "Tree_vec3s_5_4_3" if self.components == 3 else "Tree_float_5_4_3"

    @property
    def active_voxel_count(self) -> int:
        return int(self.active.sum())


# --------------------------------------------------------------------------- stream pieces
def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _meta_value(value: Any) -> tuple[str, bytes]:
    if isinstance(value, str):
        return "string", value.encode("utf-8")
    if isinstance(value, bool):
        return "bool", struct.pack("<?", value)
    if isinstance(value, (int, np.integer)):
        return "int64", struct.pack("<q", int(value))
    if isinstance(value, (float, np.floating)):
        return "double", struct.pack("<d", float(value))
    arr = np.asarray(value)
    if arr.shape == (3,) and arr.dtype.kind in "iu":
        return "vec3i", arr.astype("<i4").tobytes()
    if arr.shape == (3,) and arr.dtype.kind == "f":
        return "vec3d", arr.astype("<f8").tobytes()
    raise TypeError(f"VDB metadata value {value!r} ({type(value).__name__}) is not a string, "
                    f"bool, int, float or 3-vector")


def _meta_map(items: dict[str, Any]) -> bytes:
    out = [struct.pack("<I", len(items))]
    for key, value in items.items():
        type_name, payload = _meta_value(value)
        out += [_string(key), _string(type_name), struct.pack("<I", len(payload)), payload]
    return b"".join(out)


def _mask_bytes(bits: np.ndarray) -> bytes:
    """A node mask: bit n at bit n % 64 of u64 word n // 64 (little-endian words)."""
    return np.packbits(bits.reshape(-1), bitorder="little").tobytes()


def _values_block(values: np.ndarray, compression: int) -> bytes:
    """Compressed values with metadata 0 (inactive values are the background): the active
    values, zlib-framed when ``COMPRESS_ZIP`` (i64 size, negative: raw)."""
    raw = np.ascontiguousarray(values, dtype="<f4").tobytes()
    head = bytes([NO_MASK_OR_INACTIVE_VALS])
    if not compression & COMPRESS_ZIP:
        return head + raw
    if raw:
        packed = zlib.compress(raw, ZIP_LEVEL)
        if len(packed) < len(raw):
            return head + struct.pack("<q", len(packed)) + packed
    return head + struct.pack("<q", -len(raw)) + raw


def _leaves(grid: FloatGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 8^3 leaves holding an active voxel: ``origins`` (n, 3) in index space, sorted as
    the tree visits them, their ``active`` masks and ``values`` (n, 512[, 3]), z fastest."""
    nx, ny, nz = grid.active.shape
    c = grid.components
    pad = [(0, (-s) % LEAF_DIM) for s in (nx, ny, nz)]
    act = np.pad(grid.active, pad)
    mask = grid.active if c == 1 else grid.active[..., None]
    val = np.pad(np.where(mask, grid.values, np.float32(0)), pad + [(0, 0)] * (c == 3))
    bx, by, bz = (s // LEAF_DIM for s in act.shape)
    shape6 = (bx, LEAF_DIM, by, LEAF_DIM, bz, LEAF_DIM)
    act = act.reshape(shape6).transpose(0, 2, 4, 1, 3, 5).reshape(bx * by * bz, LEAF_DIM ** 3)
    val = val.reshape(shape6 + (c,)).transpose(0, 2, 4, 1, 3, 5, 6).reshape(bx * by * bz, LEAF_DIM ** 3, c)
    if c == 1:
        val = val[..., 0]
    keep = act.any(axis=1)
    idx = np.argwhere(keep.reshape(bx, by, bz)) * LEAF_DIM  # C order: x, then y, then z
    # the tree's order: by top node, then by internal node, then by leaf, each (x, y, z)
    order = _tree_order(idx)
    return idx[order], act[keep][order], val[keep][order]


def _tree_order(origins: np.ndarray) -> np.ndarray:
    """Indices sorting leaf origins as a depth-first walk of the tree: by top node (x, y, z),
    then internal node, then leaf."""
    keys = []
    for dim in (INT2_DIM, INT1_DIM, LEAF_DIM):
        keys += [origins[:, 0] // dim, origins[:, 1] // dim, origins[:, 2] // dim]
    return np.lexsort(tuple(reversed(keys)))  # lexsort: the last key is the primary one


def _table_index(local: np.ndarray, log2: int) -> np.ndarray:
    return (local[:, 0] << (2 * log2)) + (local[:, 1] << log2) + local[:, 2]


def _grid_stream(grid: FloatGrid, voxel: float, translation: Sequence[float], compression: int,
                 base: int) -> tuple[bytes, int]:
    """One grid's bytes from the compression flags on, and the offset of its buffers
    (``base``: where the grid starts in the file)."""
    origins, active, values = _leaves(grid)
    n_active = int(active.sum())
    if n_active:
        hit = np.argwhere(grid.active)
        bbox_min, bbox_max = hit.min(axis=0), hit.max(axis=0)
    else:
        bbox_min, bbox_max = np.zeros(3, int), -np.ones(3, int)
    meta = {"class": grid.grid_class, "file_bbox_max": np.asarray(bbox_max, np.int32),
            "file_bbox_min": np.asarray(bbox_min, np.int32),
            "file_compression": "zip + active values" if compression & COMPRESS_ZIP else "active values",
            "file_voxel_count": n_active, "name": grid.name, **grid.metadata}
    v = float(voxel)
    t = np.asarray(translation, dtype="<f8")
    scale = np.full(3, v)
    parts = [struct.pack("<I", compression), _meta_map(meta), _string("ScaleTranslateMap"),
             t.tobytes(), scale.tobytes(), scale.tobytes(), (1 / scale).tobytes(),
             (1 / scale ** 2).tobytes(), (0.5 / scale).tobytes()]
    empty_internal = _values_block(np.zeros(0, np.float32), compression)  # no tiles: no values
    # topology: one buffer, background 0, no root tiles, then the nodes depth first
    top = origins // INT2_DIM * INT2_DIM
    mid = origins // INT1_DIM * INT1_DIM
    tops = np.unique(top, axis=0)  # sorted rows: x, then y, then z, the root's order
    background = struct.pack("<" + "f" * grid.components, *([0.0] * grid.components))
    parts.append(struct.pack("<i", 1) + background + struct.pack("<II", 0, len(tops)))
    n_top_table, n_mid_table = 1 << (3 * INT2_LOG2), 1 << (3 * INT1_LOG2)
    for t_origin in tops:
        in_top = np.flatnonzero((top == t_origin).all(axis=1))
        mids = np.unique(mid[in_top], axis=0)
        child = np.zeros(n_top_table, bool)
        child[_table_index((mids - t_origin) // INT1_DIM, INT2_LOG2)] = True
        parts += [t_origin.astype("<i4").tobytes(), _mask_bytes(child),
                  _mask_bytes(np.zeros(n_top_table, bool)), empty_internal]
        for m_origin in mids:
            in_mid = in_top[(mid[in_top] == m_origin).all(axis=1)]
            child = np.zeros(n_mid_table, bool)
            child[_table_index((origins[in_mid] - m_origin) // LEAF_DIM, INT1_LOG2)] = True
            parts += [_mask_bytes(child), _mask_bytes(np.zeros(n_mid_table, bool)), empty_internal]
            parts += [_mask_bytes(active[i]) for i in in_mid]
    head = b"".join(parts)
    buffers = b"".join(_mask_bytes(active[i]) + _values_block(values[i][active[i]], compression)
                       for i in range(len(origins)))
    return head + buffers, base + len(head)


def vdb_bytes(grids: Sequence[FloatGrid], voxel: float, translation: Sequence[float],
              compression: str = "zip") -> bytes:
    """A whole ``.vdb`` file holding ``grids``, all on one transform: index ``(i, j, k)`` is at
    ``translation + voxel * (i, j, k)`` metres."""
    if compression not in COMPRESSIONS:
        raise ValueError(f"VDB compression {compression!r}: expected one of {', '.join(COMPRESSIONS)}")
    names = [g.name for g in grids]
    if len(set(names)) != len(names):
        raise ValueError(f"VDB grid names must be unique: {names}")
    flags = COMPRESSIONS[compression]
    body = io.BytesIO()
    body.write(_meta_map({}))
    body.write(struct.pack("<i", len(grids)))
    header_len = 8 + 4 + 8 + 1 + 36
    for grid in grids:
        desc = _string(grid.name) + _string(grid.tree_type) + _string("")
        grid_pos = header_len + body.tell() + len(desc) + 24
        stream, block_pos = _grid_stream(grid, voxel, translation, flags, grid_pos)
        end_pos = grid_pos + len(stream)
        body.write(desc + struct.pack("<qqq", grid_pos, block_pos, end_pos) + stream)
    data = body.getvalue()
    # a UUID from the content: the same volume gives the same file, byte for byte
    file_id = str(uuid.UUID(bytes=hashlib.sha1(data).digest()[:16], version=5)).upper()
    head = struct.pack("<qIII", MAGIC, FILE_VERSION, *LIBRARY_VERSION) + b"\x01" + file_id.encode("ascii")
    assert len(head) == header_len
    return head + data


def write_vdb(path: str | Path, grids: Sequence[FloatGrid], voxel: float,
              translation: Sequence[float], compression: str = "zip") -> Path:
    """Write ``grids`` to ``path`` atomically (temporary name, then rename)."""
    from ..render.output import atomic_write

    data = vdb_bytes(grids, voxel, translation, compression)
    return atomic_write(path, lambda fh: fh.write(data))


# --------------------------------------------------------------------------- the exporter
def volume_grids(volume, t_cool: float, t_hot: float) -> list[FloatGrid]:
    """The renderer's own volume as VDB grids, active where its density is non-zero:

    * ``density``: the splatted SPH density relative to the rest density (a fog volume; the
      renderer's extinction is ``render.opacity`` times it, per metre);
    * ``flame``: the density-weighted normalised temperature ``t`` in [0, 1] that the colour
      ramp is looked up with (``rho t / rho`` of the volume);
    * ``temperature``: the same in kelvin, ``t_cool + t (t_hot - t_cool)``.
    """
    data = volume.data  # [z, y, x, (rho, rho t)]
    rho = np.ascontiguousarray(data[..., 0].transpose(2, 1, 0))  # -> [x, y, z]
    rhot = np.ascontiguousarray(data[..., 1].transpose(2, 1, 0))
    active = rho > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(active, np.clip(rhot / np.where(active, rho, 1), 0, 1), 0).astype(np.float32)
    kelvin = np.where(active, t_cool + t * (t_hot - t_cool), 0).astype(np.float32)
    units = {"density": "relative to the rest density", "flame": "normalised temperature in [0, 1]",
             "temperature": "kelvin"}
    return [FloatGrid("density", rho, active, FOG_VOLUME, {"flamecli_units": units["density"]}),
            FloatGrid("temperature", kelvin, active, UNKNOWN_CLASS, {"flamecli_units": units["temperature"]}),
            FloatGrid("flame", t, active, UNKNOWN_CLASS, {"flamecli_units": units["flame"]})]


class VdbExporter(Exporter):
    """``--export vdb``: one ``volume_NNNNN.vdb`` per frame, the renderer's own voxels."""

    name = "vdb"

    def __init__(self, compression: str = "zip", velocity: bool = True) -> None:
        if compression not in COMPRESSIONS:
            from ..config.params import BadInput

            raise BadInput(f"VDB compression {compression!r}: expected one of {', '.join(COMPRESSIONS)}")
        self.compression = compression
        self.velocity = bool(velocity)
        self.kept: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_settings(cls, settings: dict) -> "VdbExporter":
        velocity = settings.get("vdb_velocity")
        return cls(settings.get("vdb_compression") or "zip", True if velocity is None else velocity)

    def particles(self, index: int, frame_meta: dict, sim, context) -> list[dict]:
        """Keep the frame's positions and velocities (the render pass has neither) for the
        ``velocity`` grid; a state without velocities gets none."""
        v = getattr(sim.state, "v", None)
        if self.velocity and v is not None:
            self.kept[index] = (np.asarray(sim.state.x, np.float32).copy(), np.asarray(v, np.float32).copy())
            if not hasattr(self, "splat_args"):
                self.splat_args = dict(support_radius=float(sim.h),
                                       particle_mass=float(sim.params["particle_mass"]),
                                       rest_density=float(sim.params["rest_density"]))
        return []

    def begin(self, context) -> None:
        # voxel centres at integer index coordinates: translate by half a voxel
        self.translation = tuple(float(o) + 0.5 * context.grid.voxel for o in context.grid.origin)

    def frame(self, index: int, frame_meta: dict, image, volume, context) -> list[dict]:
        from . import frame_name

        name = frame_name("volume", index, "vdb")
        grids = volume_grids(volume, context.settings.t_cool, context.settings.t_hot)
        if index in self.kept:
            from .motion import voxel_velocity

            x, v = self.kept.pop(index)
            vel = voxel_velocity(context.grid, x, v, self.splat_args).transpose(2, 1, 0, 3)  # -> [x, y, z, 3]
            grids.append(FloatGrid("velocity", vel.astype(np.float32), grids[0].active, UNKNOWN_CLASS,
                                   {"flamecli_units": "m/s, density-weighted mean of the particles'"}))
        write_vdb(context.out / name, grids, context.grid.voxel, self.translation, self.compression)
        return [{"file": name, "format": "vdb", "channels": [g.name for g in grids],
                 "active_voxels": grids[0].active_voxel_count, "compression": self.compression}]

    def end(self, context) -> dict:
        return {"voxel_m": context.grid.voxel, "translation_m": list(self.translation),
                "index_to_world": "translation + voxel * (i, j, k) metres, y up (OpenVDB's and Houdini's "
                                  "convention; Blender is z up)",
                "shape_xyz": list(context.grid.shape), "compression": self.compression,
                "grids": {"density": "splatted SPH density / rest density (fog volume; extinction "
                                     "render.opacity * density per metre)",
                          "temperature": "density-weighted mean temperature, K",
                          "flame": "the same normalised to [0, 1] over render.t_cool..t_hot: the "
                                   "colour ramp's coordinate",
                          "velocity": "density-weighted mean particle velocity, m/s (vec3s; where the "
                                      "simulation has velocities)"}}
