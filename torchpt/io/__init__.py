"""Scene input: a loader per file type, each producing one :class:`~torchpt.scene.Scene`.

``load_scene(path_or_name)`` dispatches by suffix (``.txt``, ``.yaml``, ``.yml``) or
loads a builtin scene by name; ``load_mesh(path)`` reads one triangle mesh with its
materials (OBJ + MTL, glTF / GLB, PLY, STL, ...), and a :class:`MeshImporter` adds such
meshes to a ``SceneBuilder``. Formats are documented in ``docs/scenes.md``.
"""

from torchpt.io.imported import ImportedMaterial, MeshImporter, TextureRef
from torchpt.io.loaders import LOADERS, list_builtin_scenes, load_scene, register_loader
from torchpt.io.mesh import MeshData, load_mesh

__all__ = ["LOADERS", "ImportedMaterial", "MeshData", "MeshImporter", "TextureRef", "list_builtin_scenes",
           "load_mesh", "load_scene", "register_loader"]
