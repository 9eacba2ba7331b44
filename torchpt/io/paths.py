"""Resolving the file paths that scene files mention (meshes, textures, images)."""

from __future__ import annotations

from pathlib import Path


def resolve_asset(raw: str, scene_dir: Path, bare_name_fallback: bool) -> tuple[Path | None, list[Path]]:
    """Find the file a scene refers to as ``raw``.

    Relative paths are taken from ``scene_dir`` (the scene file's folder). With
    ``bare_name_fallback`` (the ``.txt`` format's rule for ``../scenes/<file>``), a
    path that does not exist is retried as its bare file name next to the scene file.
    Returns ``(found or None, paths tried)``.
    """
    p = Path(raw).expanduser()
    first = p if p.is_absolute() else scene_dir / p
    tried = [first]
    if first.is_file():
        return first, tried
    if bare_name_fallback and p.name:
        second = scene_dir / p.name
        if second != first:
            tried.append(second)
            if second.is_file():
                return second, tried
    return None, tried
