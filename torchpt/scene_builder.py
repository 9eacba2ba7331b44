"""The scene builder: checks what loaders and user code add, then packs it into a :class:`Scene`.

Cubes and meshes become world-space triangles with one AABB per object (for culling),
or, when one mesh is placed several times, one object-space copy and its instances;
spheres stay analytic, as a unit sphere of radius 0.5 under an affine transform (so
non-uniform scale gives an ellipsoid, as in the ``.txt`` format).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch

from torchpt.camera import Camera
from torchpt.environment import Environment
from torchpt.geometry.primitives import (UNIT_CUBE_UVS, Instances, Spheres, TriangleObjects, Triangles,
                                         corner_normals, instance_bounds, unit_cube, valid_triangles)
from torchpt.geometry.tangents import corner_tangents, vertex_tangents
from torchpt.geometry.transforms import affine_inverse, transform_normals, transform_points
from torchpt.materials.registry import (COLUMNS, FLOAT32_MAX, KIND_NAMES, MAX_RADIANCE, TEXTURE_COLUMNS, material_row,
                                        parse_radiance, too_bright)
from torchpt.materials.table import MaterialTable
from torchpt.scene import Scene
from torchpt.limits import DEFAULT_LIMITS, Limits
from torchpt.textures import (DATA_SLOTS, MODES, SLOT_MAX, SLOTS, ImageValueError, TextureSet, check_image, clamp_to_slot,
                              load_texture)


def _pack(chunks: list[dict[str, Any]], any_normals: bool, any_uvs: bool) -> dict[str, torch.Tensor | None]:
    """Chunks (per mesh: corners (F, 3, 3), normals, uvs, tangents, material) concatenated in
    float32, with per-chunk ranges and boxes; normals and uvs filled in where a chunk lacks them."""
    verts, norms, uvs, tans, mats, objs, counts, bmin, bmax = [], [], [], [], [], [], [], [], []
    for k, c in enumerate(chunks):
        cv = c["vertices"]
        verts.append(cv)
        if any_normals:
            norms.append(corner_normals(cv) if c["normals"] is None else c["normals"])
        if any_uvs:
            uvs.append(c["uvs"] if c["uvs"] is not None else torch.zeros(cv.shape[0], 3, 2, dtype=torch.float64))
            tans.append(c["tangents"] if c["tangents"] is not None
                        else torch.zeros(cv.shape[0], 3, 4, dtype=torch.float64))
        mats.append(c["material"])
        objs.append(torch.full((cv.shape[0],), k, dtype=torch.int64))
        counts.append(cv.shape[0])
        bmin.append(cv.reshape(-1, 3).amin(0))
        bmax.append(cv.reshape(-1, 3).amax(0))
    count = torch.tensor(counts)
    return {"vertices": torch.cat(verts).float(), "normals": torch.cat(norms).float() if any_normals else None,
            "uvs": torch.cat(uvs).float() if any_uvs else None, "tangents": torch.cat(tans).float() if any_uvs else None,
            "material": torch.cat(mats), "object": torch.cat(objs), "start": torch.cumsum(count, 0) - count,
            "count": count, "bbox_min": torch.stack(bmin).float(), "bbox_max": torch.stack(bmax).float()}



def _matrix(to_world: Any, where: str) -> torch.Tensor:
    """``to_world`` as a finite (4, 4) float64 affine matrix (its last row ignored and set
    to [0, 0, 0, 1]), or a ValueError naming ``where``."""
    try:
        m = torch.as_tensor(to_world, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{where}: to_world must be a finite (4, 4) matrix, got {to_world!r}") from None
    if tuple(m.shape) != (4, 4):
        raise ValueError(f"{where}: to_world must be a finite (4, 4) matrix, got shape {tuple(m.shape)}")
    if not bool(torch.isfinite(m).all()):
        raise ValueError(f"{where}: to_world must be a finite (4, 4) matrix, got non-finite entries {m.tolist()}")
    if not bool((m.abs() <= FLOAT32_MAX).all()):  # the scene is built in float32
        raise ValueError(f"{where}: to_world has entries beyond float32's range (at most {FLOAT32_MAX:.4g}): "
                         f"{m.tolist()}")
    # The maps are affine: the last row is not read (``eye(4) * 0.5`` scales by 0.5), and
    # setting it keeps a row of zeros from making the sphere's inverse singular.
    m = m.clone()
    m[3] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    return m


def _rows(x: Any, cols: int, what: str, where: str, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``x`` as (N, cols): accepts (..., cols) or a flat array of a multiple of ``cols`` values."""
    try:
        t = torch.as_tensor(x, dtype=dtype)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{where}: {what} must be an (N, {cols}) array, got {type(x).__name__}") from None
    if (t.ndim >= 2 and t.shape[-1] == cols) or (t.ndim == 1 and t.numel() % cols == 0):
        return t.reshape(-1, cols)
    raise ValueError(f"{where}: {what} must be an (N, {cols}) array, got shape {tuple(t.shape)}")


class SceneBuilder:
    """Collects materials, objects and the camera, then packs them into a :class:`Scene`.

    Methods raise ``ValueError`` on bad values; loaders attach file and line. ``limits``
    (a :class:`~torchpt.limits.Limits`, default the defaults) bounds the texture files
    it reads (their size from the header, before decoding).
    """

    def __init__(self, name: str = "scene", source: str | None = None, instancing: bool = True,
                 limits: Limits | None = None) -> None:
        self.name = name
        self.limits = limits or DEFAULT_LIMITS
        self.instancing = bool(instancing)  # False: every mesh is flattened, whatever its instance_key
        self._shared: dict[Any, dict[str, Any]] = {}  # instance_key -> the mesh's arrays (first use)
        self.source = source
        self.camera = Camera()
        self.spp = 16
        self.max_depth = 8
        self.background = None  # an Environment, or None (see the property)
        self.textures = TextureSet()
        self._texture_ids: dict[tuple, int] = {}
        self._materials: list[dict[str, Any]] = []
        self._material_names: list[str] = []
        self._tri_chunks: list[dict[str, Any]] = []
        self._spheres: list[tuple[torch.Tensor, int]] = []
        self.dropped_triangles = 0

    @property
    def background(self) -> Any:
        """The environment (a :class:`torchpt.environment.Environment`), or None for black.

        Accepts an ``Environment``, ``None``, or a constant colour (3 values or one grey
        value, a sequence or tensor), which becomes ``Environment.constant(colour)``. An
        image must be wrapped with ``Environment.from_image``.
        """
        return self._background

    @background.setter
    def background(self, value: Any) -> None:
        if value is None or isinstance(value, Environment):
            self._background = value
            return
        accepted = ("an Environment (Environment.constant(rgb) or Environment.from_image(image)), "
                    "None, or a constant colour of 3 numbers")
        is_color = isinstance(value, (int, float, list, tuple, torch.Tensor)) and not isinstance(value, bool)
        if isinstance(value, torch.Tensor) and value.ndim > 1:
            is_color = False
        if not is_color:
            shape = f" of shape {tuple(value.shape)}" if isinstance(value, torch.Tensor) else ""
            raise TypeError(f"background must be {accepted}, got {type(value).__name__}{shape}")
        try:
            self._background = Environment.constant(value)
        except (TypeError, RuntimeError) as e:
            raise TypeError(f"background must be {accepted}, got {value!r}") from e

    # -- materials ---------------------------------------------------------------------------
    def add_material(self, type_name: str, name: str | None = None, **params: Any) -> int:
        """Add a material of a registered type; returns its id (ids count from 0)."""
        self._materials.append(material_row(type_name, params))
        self._material_names.append(name or f"material{len(self._materials) - 1}")
        return len(self._materials) - 1

    def add_texture(self, source: Any, slot: str = "base_color", mode: str = "wrap",
                    label: str | None = None) -> int:
        """A texture from a file path or the bytes of an encoded image (decoded per
        ``slot``: colours from sRGB, data maps linear; see ``torchpt.textures``), or an
        (H, W, 3) tensor or array: floats are linear values, uint8 an 8-bit image decoded
        like an 8-bit file; returns its id. ``label`` names the source (bytes and
        tensors have no path). The same source (path or label) in the same slot kind and
        mode is loaded once; an unlabelled tensor is always added."""
        if slot not in SLOTS:
            raise ValueError(f"unknown texture slot {slot!r}; known: {', '.join(SLOTS)}")
        if mode not in MODES:
            raise ValueError(f"texture mode must be one of {MODES}, got {mode!r}")
        if isinstance(source, (bytes, bytearray)) and label is None:
            raise ValueError("a texture given as bytes needs a label")
        srgb = slot not in DATA_SLOTS
        what = f"{slot} texture {label if label is not None else '<tensor>'}"
        key = (label if label is not None else str(source), srgb, mode)
        in_code = isinstance(source, (torch.Tensor, np.ndarray))
        if in_code:
            if label is None:
                return self.textures.add(check_image(source, what, srgb=srgb).float(), "<tensor>", mode, True)
            key = (label, "tensor", srgb, mode)
        if key not in self._texture_ids:
            if in_code:
                image, is_float = check_image(source, what, srgb=srgb).float(), True
            else:
                image, is_float = load_texture(source, srgb=srgb, limits=self.limits)
                image = check_image(image, f"{slot} texture {key[0]}")
            self._texture_ids[key] = self.textures.add(image, key[0], mode, is_float)
        tid = self._texture_ids[key]
        top = SLOT_MAX.get(slot)
        if top is not None and not in_code:
            # A file's texels held to the slot's range (a float file may hold 1e38); the
            # same file in an unbounded slot (emission) keeps its values.
            bounded = key + (top,)
            if bounded not in self._texture_ids:
                image = self.textures.images[tid]
                clamped = clamp_to_slot(image, slot, f"{slot} texture {key[0]}")
                self._texture_ids[bounded] = tid if clamped is image else self.textures.add(
                    clamped, key[0], mode, self.textures.is_float[tid])
            tid = self._texture_ids[bounded]
        return tid

    def set_texture(self, material: int, slot: str, source: Any, mode: str = "wrap",
                    label: str | None = None) -> int:
        """Give material ``material`` a texture in ``slot`` (base_color, normal,
        roughness_metallic, emission); returns the texture id. ``source`` and ``label``
        as for :meth:`add_texture`."""
        self._check_material(material)
        if slot not in TEXTURE_COLUMNS:
            raise ValueError(f"unknown texture slot {slot!r}; known: {', '.join(TEXTURE_COLUMNS)}")
        tid = self.add_texture(source, slot, mode, label)
        if slot == "emission":
            self._check_emitted(self._materials[material]["emission"], tid)
        self._materials[material][TEXTURE_COLUMNS[slot]] = tid
        return tid

    def set_emission(self, material: int, rgb) -> None:
        """Make material ``material`` emissive (any type; emitters use their own ``emission``)."""
        self._check_material(material)
        emission = parse_radiance(rgb)
        self._check_emitted(emission, self._materials[material][TEXTURE_COLUMNS["emission"]])
        self._materials[material]["emission"] = emission

    def _check_emitted(self, emission, tid: int) -> None:
        """Emission x the brightest texel of emissive texture ``tid`` (-1: none) must stay
        within MAX_RADIANCE, as emission alone must."""
        if tid < 0:
            return
        peak = float(self.textures.images[tid].detach().amax()) * max(float(x) for x in emission)
        if not peak <= MAX_RADIANCE:
            raise ImageValueError(too_bright(f"emission texture {self.textures.paths[tid]}: its brightest texel "
                                             f"times the emission is {peak:g}"))

    @property
    def num_materials(self) -> int:
        return len(self._materials)

    def _check_material(self, material: int) -> None:
        if not 0 <= int(material) < len(self._materials):
            raise ValueError(f"material id {material} is not defined "
                             f"({len(self._materials)} material(s) so far)")

    # -- geometry ----------------------------------------------------------------------------
    def add_sphere(self, to_world: torch.Tensor, material: int) -> None:
        """A sphere of radius 0.5 at the origin, mapped by the (4, 4) object-to-world matrix."""
        self._check_material(material)
        m = _matrix(to_world, "add_sphere")
        if abs(float(torch.linalg.det(m[:3, :3]))) < 1e-300:
            raise ValueError("sphere transform is singular (a zero scale?)")
        if not bool((torch.linalg.inv(m).abs() <= FLOAT32_MAX).all()):  # its float32 inverse would be inf
            raise ValueError("sphere transform is singular in float32 (a scale below about 3e-39?)")
        self._spheres.append((m, int(material)))

    def add_cube(self, to_world: torch.Tensor, material: int, name: str = "cube") -> None:
        """The unit cube from -0.5 to 0.5 on each axis, mapped by ``to_world`` (4, 4)."""
        m = _matrix(to_world, "add_cube")
        if abs(float(torch.linalg.det(m[:3, :3]))) < 1e-300:
            raise ValueError("cube transform is singular (a zero scale?)")
        v, f = unit_cube()
        self.add_mesh(v, f, to_world, material, uvs_per_corner=UNIT_CUBE_UVS, name=name)

    def add_mesh(self, vertices: torch.Tensor, faces: torch.Tensor, to_world: torch.Tensor | None,
                 material: int | torch.Tensor, normals: torch.Tensor | None = None,
                 uvs: torch.Tensor | None = None, uvs_per_corner: torch.Tensor | None = None,
                 name: str = "mesh", tangents: torch.Tensor | None = None, instance_key: Any = None) -> int:
        """Add an indexed triangle mesh: vertices (V, 3), faces (F, 3) int.

        ``normals`` (V, 3) and ``uvs`` (V, 2) are optional per-vertex attributes;
        ``uvs_per_corner`` (F, 3, 2) overrides ``uvs``. ``tangents`` (V, 4) are the
        file's own tangent frames (xyz, bitangent sign; glTF ``TANGENT``), used with
        ``uvs`` wherever they are finite; elsewhere tangents are computed from the UVs.
        Non-finite normals fall back to the face normal. ``material`` is one id or
        (F,) ids. Degenerate faces (zero area or non-finite vertices) are dropped and
        counted in ``dropped_triangles``. Returns the number of triangles kept.

        ``instance_key`` (any hashable) names the mesh's geometry: calls with the same key
        must pass the same arrays (only ``to_world``, ``material`` and ``name`` may differ;
        the first call's arrays are kept). :meth:`build` then stores the mesh once, in
        object space, and places it by instances, when at least two of its uses are
        non-emissive and share the first use's face materials or each give one material
        (see :meth:`build`); every other use is flattened into world-space triangles as
        without a key. ``SceneBuilder(instancing=False)`` ignores keys.
        """
        self._check_mesh(vertices, faces, to_world, material, normals, uvs, uvs_per_corner, name, tangents)
        if instance_key is None or not self.instancing:
            chunk, _ = self._mesh_chunk(vertices, faces, to_world, material, normals, uvs, uvs_per_corner, name,
                                        tangents)
            if chunk is not None:
                self._tri_chunks.append(chunk)
            return 0 if chunk is None else int(chunk["material"].shape[0])
        if instance_key not in self._shared:
            v = torch.as_tensor(vertices, dtype=torch.float64).reshape(-1, 3)
            f = torch.as_tensor(faces, dtype=torch.int64).reshape(-1, 3)
            if f.numel() and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
                raise ValueError(f"face indices out of range for {v.shape[0]} vertices")
            self._shared[instance_key] = {
                "vertices": v, "faces": f, "normals": normals, "uvs": uvs, "uvs_per_corner": uvs_per_corner,
                "tangents": tangents, "material": material, "kept": int(valid_triangles(v[f]).sum())}
        shared = self._shared[instance_key]
        mat = torch.as_tensor(material, dtype=torch.int64)
        for mid in set(mat.reshape(-1).tolist()):
            self._check_material(mid)
        m = torch.eye(4, dtype=torch.float64) if to_world is None else _matrix(to_world, f"add_mesh {name!r}")
        self._tri_chunks.append({"use": instance_key, "to_world": m, "material": material, "name": name})
        return shared["kept"]

    def _check_mesh(self, vertices, faces, to_world, material, normals, uvs, uvs_per_corner, name,
                    tangents) -> None:
        """Shapes, counts and ids of :meth:`add_mesh`'s arguments, each checked at the call."""
        where = f"add_mesh {name!r}"
        v = _rows(vertices, 3, "vertices", where)
        try:
            fr = torch.as_tensor(faces)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{where}: faces must be an (F, 3) integer array, got {type(faces).__name__}") from None
        if fr.is_floating_point() or fr.is_complex() or fr.dtype == torch.bool:
            if fr.dtype == torch.bool or fr.is_complex() or not bool((fr == fr.round()).all()):
                raise ValueError(f"{where}: faces must be an (F, 3) integer array, got dtype {fr.dtype}")
        f = _rows(fr, 3, "faces", where, torch.int64)
        if f.numel() and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
            raise ValueError(f"{where}: face indices out of range: they must lie in [0, {v.shape[0]}) for {v.shape[0]} vertices, "
                             f"got [{int(f.min())}, {int(f.max())}]")
        if to_world is not None:
            _matrix(to_world, where)
        F, V = int(f.shape[0]), int(v.shape[0])
        try:
            mat = torch.as_tensor(material)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{where}: material must be one id or (F,) ids, got {material!r}") from None
        if mat.is_floating_point() or mat.dtype == torch.bool or mat.is_complex():
            raise ValueError(f"{where}: material must be integer id(s), got dtype {mat.dtype}")
        if mat.ndim > 0 and mat.numel() != F:
            raise ValueError(f"{where}: material must be one id or (F,) = ({F},) ids, got shape {tuple(mat.shape)}")
        for mid in set(mat.reshape(-1).tolist()):
            self._check_material(mid)
        for arr, cols, what in ((normals, 3, "normals"), (uvs, 2, "uvs"), (tangents, 4, "tangents")):
            if arr is not None:
                rows = _rows(arr, cols, what, where)
                if rows.shape[0] != V:
                    raise ValueError(f"{where}: {what} must be (V, {cols}) = ({V}, {cols}) for {V} vertices, "
                                     f"got shape {tuple(torch.as_tensor(arr).shape)}")
        if uvs_per_corner is not None:
            try:
                upc = torch.as_tensor(uvs_per_corner, dtype=torch.float64)
            except (TypeError, ValueError, RuntimeError):
                raise ValueError(f"{where}: uvs_per_corner must be an (F, 3, 2) array, "
                                 f"got {type(uvs_per_corner).__name__}") from None
            if upc.numel() != F * 6 or upc.shape[-1] != 2:
                raise ValueError(f"{where}: uvs_per_corner must be (F, 3, 2) = ({F}, 3, 2) for {F} faces, "
                                 f"got shape {tuple(upc.shape)}")

    def _mesh_chunk(self, vertices, faces, to_world, material, normals=None, uvs=None, uvs_per_corner=None,
                    name="mesh", tangents=None) -> tuple[dict[str, Any] | None, int]:
        """The packed triangles of one mesh under ``to_world`` (None: object space), and the
        number of degenerate faces dropped (also added to ``dropped_triangles``)."""
        v = torch.as_tensor(vertices, dtype=torch.float64).reshape(-1, 3)
        f = torch.as_tensor(faces, dtype=torch.int64).reshape(-1, 3)
        if f.numel() and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
            raise ValueError(f"face indices out of range for {v.shape[0]} vertices")
        m = torch.eye(4, dtype=torch.float64) if to_world is None else torch.as_tensor(to_world, dtype=torch.float64)
        vw = transform_points(m, v)
        corners = vw[f]  # (F, 3, 3)
        mat = torch.as_tensor(material, dtype=torch.int64)
        mat = mat.expand(f.shape[0]).clone() if mat.ndim == 0 else mat.reshape(-1)
        for mid in set(mat.tolist()):
            self._check_material(mid)
        keep = valid_triangles(corners)
        n_corner = None
        if normals is not None:
            n = torch.as_tensor(normals, dtype=torch.float64).reshape(-1, 3)
            if n.shape[0] != v.shape[0]:
                raise ValueError(f"{n.shape[0]} vertex normals for {v.shape[0]} vertices")
            n_corner = transform_normals(m, n)[f]
            bad_n = ~torch.isfinite(n_corner).all(dim=(1, 2)) | (n_corner.norm(dim=-1) < 0.5).any(dim=1)
            if bool(bad_n.any()):  # fall back to the face normal for broken vertex normals
                gn = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
                gn = gn / gn.norm(dim=-1, keepdim=True).clamp_min(1e-300)
                n_corner = torch.where(bad_n[:, None, None], gn[:, None, :].expand(-1, 3, -1), n_corner)
        uv_corner = None
        if uvs_per_corner is not None:
            uv_corner = torch.as_tensor(uvs_per_corner, dtype=torch.float64).reshape(-1, 3, 2)
        elif uvs is not None:
            uv = torch.as_tensor(uvs, dtype=torch.float64).reshape(-1, 2)
            if uv.shape[0] != v.shape[0]:
                raise ValueError(f"{uv.shape[0]} UVs for {v.shape[0]} vertices")
            uv_corner = uv[f]
        tan_corner = None
        if uv_corner is not None:
            if n_corner is not None and uvs_per_corner is None:
                n_v = transform_normals(m, torch.as_tensor(normals, dtype=torch.float64).reshape(-1, 3))
                # A vertex without a normal (NaN: a part of the file had none) gets a zero one,
                # so its tangent is still the UV gradient rather than NaN.
                n_v = torch.nan_to_num(n_v / n_v.norm(dim=-1, keepdim=True).clamp_min(1e-30), nan=0.0)
                tan_corner = vertex_tangents(vw, f, n_v, torch.as_tensor(uvs, dtype=torch.float64).reshape(-1, 2))[f]
            else:
                gn = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
                gn = gn / gn.norm(dim=-1, keepdim=True).clamp_min(1e-300)
                n_c = n_corner if n_corner is not None else gn[:, None, :].expand(-1, 3, -1)
                tan_corner = corner_tangents(corners, n_c, uv_corner)
            if tangents is not None and uvs_per_corner is None:
                tan_corner = self._file_tangents(tangents, m, f, v.shape[0], tan_corner)
            tan_corner = torch.nan_to_num(tan_corner)
        dropped = int((~keep).sum())
        self.dropped_triangles += dropped
        if dropped:
            warnings.warn(f"{name}: dropped {dropped} degenerate triangle(s) (zero area or non-finite)")
        if not bool(keep.any()):
            return None, dropped
        return {
            "vertices": corners[keep], "normals": None if n_corner is None else n_corner[keep],
            "uvs": None if uv_corner is None else uv_corner[keep], "material": mat[keep], "name": name,
            "tangents": None if tan_corner is None else tan_corner[keep]}, dropped

    @staticmethod
    def _file_tangents(tangents: torch.Tensor, m: torch.Tensor, f: torch.Tensor, num_vertices: int,
                       computed: torch.Tensor) -> torch.Tensor:
        """Per-corner (F, 3, 4) world tangents from the file's (V, 4), ``computed`` where they are unusable."""
        tv = torch.as_tensor(tangents, dtype=torch.float64).reshape(-1, 4)
        if tv.shape[0] != num_vertices:
            raise ValueError(f"{tv.shape[0]} tangents for {num_vertices} vertices")
        lin = m[:3, :3]
        # Tangents are directions in the surface: they map with the matrix itself (not the
        # inverse transpose). A mirroring map flips the frame's handedness, so the sign too.
        t = tv[:, :3] @ lin.T
        length = t.norm(dim=-1, keepdim=True)
        sign = torch.where(tv[:, 3:] < 0, -1.0, 1.0).to(t.dtype) * torch.sign(torch.linalg.det(lin))
        ok = (torch.isfinite(t).all(-1) & (length[:, 0] > 0) & torch.isfinite(tv[:, 3]))[f]
        world = torch.cat([t / length.clamp_min(1e-300), sign], -1)[f]
        return torch.where(ok[..., None], world, computed)

    # -- packing ------------------------------------------------------------------------------
    def build(self) -> Scene:
        if not self._materials:
            raise ValueError("the scene defines no materials")
        rows = self._materials
        t = lambda key: torch.tensor([r[key] for r in rows], dtype=torch.float32)  # noqa: E731
        ti = lambda key: torch.tensor([r[key] for r in rows], dtype=torch.int64)  # noqa: E731
        materials = MaterialTable(kind=torch.tensor([r["kind"] for r in rows], dtype=torch.int64),
                                  **{k: t(k) for k in COLUMNS}, **{c: ti(c) for c in TEXTURE_COLUMNS.values()},
                                  names=list(self._material_names))
        dropped_before = self.dropped_triangles  # build() may run again: count drops per build
        chunks, inst = self._resolve_uses()
        blas = [c for c in inst["meshes"]] if inst else []
        any_normals = any(c["normals"] is not None for c in chunks + blas)
        any_uvs = any(c["uvs"] is not None for c in chunks + blas)
        triangles = objects = instances = None
        if chunks:
            p = _pack(chunks, any_normals, any_uvs)
            triangles = Triangles(vertices=p["vertices"], normals=p["normals"], uvs=p["uvs"],
                                  material=p["material"], object=p["object"], tangents=p["tangents"])
            objects = TriangleObjects(start=p["start"], count=p["count"], bbox_min=p["bbox_min"],
                                      bbox_max=p["bbox_max"], names=[c["name"] for c in chunks])
        if blas:
            p = _pack(blas, any_normals, any_uvs)
            tw = torch.stack([m[:3, :] for m in inst["to_world"]])
            mesh = torch.tensor(inst["mesh"], dtype=torch.int64)
            counts = p["count"][mesh]
            lo, hi = instance_bounds(p["vertices"], p["start"], p["count"], mesh, tw)
            instances = Instances(vertices=p["vertices"], normals=p["normals"], uvs=p["uvs"], tangents=p["tangents"],
                                  face_material=p["material"], start=p["start"], count=p["count"],
                                  to_world=tw.float(), to_object=affine_inverse(tw).float(),
                                  mesh=mesh, material=torch.tensor(inst["material"], dtype=torch.int64),
                                  offset=torch.cumsum(counts, 0) - counts, bbox_min=lo.float(), bbox_max=hi.float(),
                                  names=inst["names"])
        spheres = None
        if self._spheres:
            to_world = torch.stack([m[:3, :] for m, _ in self._spheres])
            to_object = affine_inverse(to_world)
            spheres = Spheres(to_world=to_world.float(), to_object=to_object.float(),
                              material=torch.tensor([mid for _, mid in self._spheres], dtype=torch.int64))
        if triangles is None and spheres is None and instances is None:
            raise ValueError("the scene has no objects")
        info: dict[str, Any] = {"dropped_triangles": self.dropped_triangles}
        if instances is not None:
            info["instances"] = {"meshes": instances.num_meshes, "instances": len(instances),
                                 "triangles_stored": len(instances.face_material),
                                 "triangles_placed": instances.num_prims, "names": list(instances.names)}
        self.dropped_triangles = dropped_before
        return Scene(name=self.name, camera=self.camera, materials=materials, triangles=triangles,
                     objects=objects, spheres=spheres, spp=int(self.spp), max_depth=int(self.max_depth),
                     source=self.source, background=self.background, info=info,
                     textures=self.textures if len(self.textures) else None, instances=instances)

    def _emissive(self, mid: int) -> bool:
        r = self._materials[mid]
        return any(float(x) > 0 for x in r["emission"]) or r[TEXTURE_COLUMNS["emission"]] >= 0 \
            or KIND_NAMES[r["kind"]] == "emitter"

    def _resolve_uses(self) -> tuple[list[dict[str, Any]], dict[str, list] | None]:
        """World-space chunks in order (keyed uses that are not instanced flattened in place) and
        the instances: bottom-level meshes, and per instance its map, mesh, material and name.

        A keyed mesh is instanced when at least two of its uses qualify: not emissive (light
        sampling reads world-space emitter triangles) and either the first use's face
        materials or one material id (which then replaces them). The rest are flattened.
        """
        uses: dict[Any, list[int]] = {}
        for i, c in enumerate(self._tri_chunks):
            if "use" in c:
                uses.setdefault(c["use"], []).append(i)
        out: list[dict[str, Any] | None] = list(self._tri_chunks)
        inst: dict[str, list] = {"meshes": [], "to_world": [], "mesh": [], "material": [], "names": []}
        placed: list[tuple[int, int, int]] = []  # (use, mesh, material override)
        for key, idx in uses.items():
            sh = self._shared[key]
            first = torch.as_tensor(sh["material"], dtype=torch.int64)
            ok = []
            for i in idx:
                mat = torch.as_tensor(self._tri_chunks[i]["material"], dtype=torch.int64)
                same = mat.ndim == 0 or (mat.shape == first.shape and bool((mat == first).all()))
                if same and not any(self._emissive(m) for m in set(mat.reshape(-1).tolist())):
                    ok.append(i)
            if len(ok) >= 2:
                chunk, dropped = self._mesh_chunk(sh["vertices"], sh["faces"], None, first if first.ndim else
                                                  first.expand(sh["faces"].shape[0]), sh["normals"], sh["uvs"],
                                                  sh["uvs_per_corner"], self._tri_chunks[ok[0]]["name"], sh["tangents"])
                self.dropped_triangles += dropped * (len(ok) - 1)
                if chunk is not None:
                    inst["meshes"].append(chunk)
                    for i in ok:
                        mat = torch.as_tensor(self._tri_chunks[i]["material"], dtype=torch.int64)
                        placed.append((i, len(inst["meshes"]) - 1, int(mat) if mat.ndim == 0 else -1))
                for i in ok:
                    out[i] = None
            for i in idx:
                if len(ok) >= 2 and i in ok:
                    continue
                c = self._tri_chunks[i]
                out[i], _ = self._mesh_chunk(sh["vertices"], sh["faces"], c["to_world"], c["material"], sh["normals"],
                                             sh["uvs"], sh["uvs_per_corner"], c["name"], sh["tangents"])
        for i, mesh, mat in sorted(placed):  # instances in the order of the scene's objects
            inst["to_world"].append(self._tri_chunks[i]["to_world"])
            inst["mesh"].append(mesh)
            inst["material"].append(mat)
            inst["names"].append(self._tri_chunks[i]["name"])
        return [c for c in out if c is not None], (inst if inst["meshes"] else None)



