"""Resource limits on what an input may ask for, and the memory a process may still use.

A scene or config file is input a careless or hostile user may have written. The
readers refuse anything past these bounds with an error naming the file, the line and
the limit, before they allocate for it. Every bound is a field of :class:`Limits`, which
a render config overrides under ``render.limits`` (``--set render.limits.max_depth=4096``);
the table is in ``docs/ACCURACY.md`` §5.

This is a leaf module (it imports nothing of torchpt but the errors), so the readers,
the settings and the renderer all take their bounds from here.
"""

from __future__ import annotations

import os
import resource
from dataclasses import dataclass, fields

from torchpt.errors import ConfigError


@dataclass
class Limits:
    """Upper bounds on what a scene or config may ask for; each may be raised in the config.

    max_depth: ray segments per path (a scene's DEPTH / render.depth, render.max_depth).
        A closed mirror box at DEPTH 10**9 would never finish.
    max_resolution: pixels along either side of the image.
    max_texture_pixels: texels of one texture or background image (width x height), read
        from the file's header before its pixels are decoded.
    max_triangles: triangles of one mesh file, read from its header (STL, PLY, glTF
        accessors) or counted from its face statements (OBJ) before they are parsed.
    max_nesting: how deeply YAML lists and mappings may nest (``[[[...]]]``).
    max_yaml_nodes: YAML values in one file, every alias counted as the values it stands
        for (so a "billion laughs" of nested aliases is refused as it is read, as is a
        list of a million numbers).
    """

    max_depth: int = 1024
    max_resolution: int = 16384
    max_texture_pixels: int = 16384 * 16384
    max_triangles: int = 2**25
    max_nesting: int = 64
    max_yaml_nodes: int = 100_000

    def validate(self) -> "Limits":
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"limits.{f.name} must be a positive integer, got {v!r}")
        if self.max_nesting > 500:  # the YAML reader recurses once per level
            raise ConfigError(f"limits.max_nesting must be at most 500, got {self.max_nesting}")
        return self


#: The limits a reader uses when it is given none.
DEFAULT_LIMITS = Limits()


def over_limit(what: str, value: int, limit: int, key: str) -> str:
    """The message for ``what`` = ``value`` past ``limit`` (``key``: the Limits field)."""
    return (f"{what} is {value}, above the limit of {limit} (raise it with "
            f"--set render.limits.{key}=N, or render.limits.{key} in the render config)")


def host_memory_available() -> int | None:
    """Bytes this process may still allocate on the host: the least of the free RAM
    (``MemAvailable``), what the address-space limit (``RLIMIT_AS``) leaves above the
    process's present size, and what its cgroup's ``memory.max`` (v2) or
    ``memory.limit_in_bytes`` (v1) leaves above its present use. None when none is known."""
    known: list[int] = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    known.append(int(line.split()[1]) * 1024)
                    break
    except (OSError, ValueError, IndexError):
        try:
            known.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        known.append(max(0, soft - _address_space_used()))
    cgroup = _cgroup_headroom()
    if cgroup is not None:
        known.append(cgroup)
    return min(known) if known else None


def _address_space_used() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _cgroup_headroom() -> int | None:
    """``limit - usage`` of this process's cgroup, or None without a limit."""
    try:
        with open("/proc/self/cgroup") as f:
            entries = [line.strip().split(":", 2) for line in f if line.strip()]
    except OSError:
        return None
    for entry in entries:
        if len(entry) != 3:
            continue
        _, controllers, rel = entry
        if controllers == "":  # cgroup v2
            base = "/sys/fs/cgroup" + (rel if rel != "/" else "")
            limit, used = _read_int(base + "/memory.max"), _read_int(base + "/memory.current")
        elif "memory" in controllers.split(","):
            base = "/sys/fs/cgroup/memory" + (rel if rel != "/" else "")
            limit, used = _read_int(base + "/memory.limit_in_bytes"), _read_int(base + "/memory.usage_in_bytes")
            if limit is not None and limit >= 2**60:  # v1 writes "no limit" as a huge number
                limit = None
        else:
            continue
        if limit is not None:
            return max(0, limit - (used or 0))
    return None


def check_allocation(nbytes: int, what: str, source: str) -> None:
    """Raise :class:`~torchpt.errors.SceneError` when ``nbytes`` (what ``what`` from the file
    ``source`` will take once decoded) exceed the host memory this process may still use."""
    from torchpt.errors import SceneError

    free = host_memory_available()
    if free is not None and nbytes > free:
        raise SceneError(f"{what} needs {nbytes / 2**30:.1f} GiB once decoded, and this process may use "
                         f"{free / 2**30:.1f} GiB more (free memory, address-space limit and cgroup limit)", source)
