"""The export formats, in one table: each file suffix a command may write, what it holds, and its writer. Every
command that writes a whole floor (``export``, ``reconstruct --out``, ``assemble``) checks its ``--out`` here and
writes through :func:`parkingtwin.tiles.build.export_store`, which asks this table. A new format is one entry and its
writer, in this file."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from parkingtwin.errors import InputError

__all__ = ["FORMATS", "ExportFormat", "export_format", "formats_help"]


@dataclass(frozen=True)
class ExportFormat:
    """``suffix`` (lower case, with the dot), ``what`` it holds (for the help), and ``write(store, out, texel_m,
    mode, progress, parts) -> dict`` (at least ``path`` and ``bytes``)."""

    suffix: str
    what: str
    write: Callable[..., dict]


def _write_glb(store, out: Path, texel_m, mode, progress: bool, parts: dict | None) -> dict:
    from .build import whole_floor_glb

    return whole_floor_glb(store, out, texel_m, mode, progress, parts)


def _write_ply(store, out: Path, texel_m, mode, progress: bool, parts: dict | None) -> dict:
    from .build import assemble
    from .export import write_ply

    m = assemble(store)
    return {"path": str(out), "bytes": write_ply(m, out), "vertices": len(m.vertices), "faces": len(m.faces)}


FORMATS: dict[str, ExportFormat] = {f.suffix: f for f in (
    ExportFormat(".glb", "glTF binary, y-up, textured: fused colours where seen, the map's drawing elsewhere",
                 _write_glb),
    ExportFormat(".ply", "PLY, z-up, the mesh with a colour per surface", _write_ply),
)}


def export_format(out: str | Path) -> ExportFormat:
    """The format of an output file by its suffix; InputError naming the file and the formats there are."""
    suffix = Path(out).suffix.lower()
    if suffix not in FORMATS:
        names = " or ".join(f"FILE{s}" for s in FORMATS)
        raise InputError(out, f"unknown export format {suffix or '(no suffix)'!r}", f"give {names}")
    return FORMATS[suffix]


def formats_help() -> str:
    """``FILE.glb (glTF binary, ...) or FILE.ply (...)`` for a flag's help."""
    return " or ".join(f"FILE{f.suffix} ({f.what})" for f in FORMATS.values())
