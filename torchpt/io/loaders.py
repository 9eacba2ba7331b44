"""``load_scene``: one entry point for every scene source.

A builtin name (``cornell``, ``cornell-spheres``; see :func:`list_builtin_scenes`)
or a file path, dispatched by suffix through :data:`LOADERS`. New formats register
with :func:`register_loader`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from torchpt.errors import SceneError
from torchpt.limits import DEFAULT_LIMITS, Limits
from torchpt.scene import Scene

#: A loader takes the file's path and the resource limits it must keep within.
Loader = Callable[[Path, Limits], Scene]


def _txt(path: Path, limits: Limits) -> Scene:
    from torchpt.io.txt_scene import load_txt_scene
    return load_txt_scene(path, limits)


def _yaml(path: Path, limits: Limits) -> Scene:
    from torchpt.io.yaml_scene import load_yaml_scene
    return load_yaml_scene(path, limits)


#: File suffix (lower case, with the dot) -> loader taking a path.
LOADERS: dict[str, Loader] = {".txt": _txt, ".yaml": _yaml, ".yml": _yaml}

#: The folder of the scenes shipped with the package (package data ``io/builtin/*``).
BUILTIN_DIR = Path(__file__).resolve().parent / "builtin"


def register_loader(suffix: str, loader: Loader) -> None:
    """Make :func:`load_scene` read files ending in ``suffix`` (e.g. ``".gltf"``) with
    ``loader(path, limits)`` (``limits``: a :class:`~torchpt.limits.Limits`)."""
    LOADERS[suffix.lower() if suffix.startswith(".") else "." + suffix.lower()] = loader


def _builtins() -> dict[str, Path]:
    if not BUILTIN_DIR.is_dir():
        return {}
    return {p.stem: p for p in sorted(BUILTIN_DIR.iterdir()) if p.is_file() and p.suffix.lower() in LOADERS}


def list_builtin_scenes() -> list[str]:
    """Names accepted by :func:`load_scene` besides file paths, sorted."""
    return sorted(_builtins())


def load_scene(path_or_name: str | Path, limits: Limits | None = None) -> Scene:
    """Load a scene from a builtin name or a file (``.txt``, ``.yaml``, ``.yml``).

    A ``str`` that names a builtin scene loads it; anything else is a path. ``limits``
    bounds what the file may ask for (default :data:`~torchpt.limits.DEFAULT_LIMITS`;
    a render config's ``render.limits``). Raises :class:`SceneError` for a missing file,
    an unknown suffix or an unknown builtin name, and for any problem inside the file.
    """
    limits = (limits or DEFAULT_LIMITS).validate()
    builtins = _builtins()
    if isinstance(path_or_name, str) and path_or_name in builtins:
        return LOADERS[builtins[path_or_name].suffix.lower()](builtins[path_or_name], limits)
    path = Path(path_or_name)
    known_names = ", ".join(sorted(builtins)) or "none"
    if not path.exists():
        if isinstance(path_or_name, str) and not path.suffix and len(path.parts) == 1:
            raise SceneError(f"unknown builtin scene {path_or_name!r}; builtin scenes: {known_names} "
                             f"(or give a path to a {', '.join(LOADERS)} file)")
        raise SceneError(f"scene file not found (builtin scenes: {known_names})", path)
    if not path.is_file():
        raise SceneError("not a file", path)
    loader = LOADERS.get(path.suffix.lower())
    if loader is None:
        raise SceneError(f"unknown scene file type {path.suffix or '(no suffix)'!r}; "
                         f"known: {', '.join(LOADERS)}", path)
    return loader(path, limits)
