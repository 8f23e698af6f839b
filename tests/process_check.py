"""What a running process has loaded, read from /proc (for the lean-service checks)."""

from __future__ import annotations

from pathlib import Path

#: Packages the live service must not load: the study's (torch, scipy, matplotlib) and the
#: smoothers' (gtsam). Each brings compiled libraries, so a loaded one shows in the maps.
HEAVY = ("torch", "scipy", "matplotlib", "gtsam")


def heavy_libraries(pid: int) -> set[str]:
    """The :data:`HEAVY` packages with a file mapped into process ``pid`` (Linux /proc)."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    found = set()
    for line in maps.splitlines():
        parts = line.split(maxsplit=5)
        path = parts[5] if len(parts) == 6 else ""  # anonymous mappings have no path
        for pkg in HEAVY:
            if f"/{pkg}/" in path or f"/{pkg}.libs/" in path or f"/{pkg}-" in path:
                found.add(pkg)
    return found
