"""What every command does with its options: parameters from the TOML file with the flags on top, the compute device,
and the one way a result is printed (``--json``: one JSON object; else lines for a person).

Shared by the core CLI (``parkingtwin.cli``) and the service's commands, so neither imports the other for it.
"""

from __future__ import annotations

import argparse
import json

from .checks import check_params
from .errors import InputError
from .params import ColourMode, Params, load_params, with_overrides

__all__ = ["FLAG_PARAMS", "COLOUR_MODES", "add_colour_mode_flag", "add_json_flag", "add_params_flag", "emit",
           "params_from_args", "pick_device"]

# (section, key) <- the flag that sets it (on top of the file's value)
FLAG_PARAMS = {("map", "profile"): "--profile", ("map", "level"): "--level", ("map", "units"): "--units",
               ("map", "metres_per_unit"): "--metres-per-unit", ("map", "slot_width_m"): "--slot-width",
               ("map", "bbox"): "--bbox", ("map", "around_parking_m"): "--around-parking",
               ("geometry", "voxel_m"): "--voxel", ("geometry", "floor_texel_m"): "--floor-texel",
               ("dataset", "camera_height_m"): "--camera-height", ("dataset", "level_camera"): "--level-camera",
               ("fusion", "max_width_px"): "--max-width", ("fusion", "colour_mode"): "--colour-mode",
               ("tiles", "size_m"): "--tile-size"}


def params_from_args(args: argparse.Namespace) -> Params:
    """The parameter file's values (or the defaults), the flags on top, every value checked (exit 2 names it)."""
    source = getattr(args, "params", None)
    p = load_params(source)
    given = {}
    for (section, key), flag in FLAG_PARAMS.items():
        value = getattr(args, flag[2:].replace("-", "_"), None)
        if flag == "--level-camera":
            value = True if value else None
        if value is not None:
            given[(section, key)] = flag
            p = with_overrides(p, section, **{key: value})
    return check_params(p, source or "the defaults", given)


def pick_device(name: str) -> str:
    """``auto`` (CUDA when there is one, else the CPU), ``cpu`` or ``cuda`` (refused where there is none)."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device", "CUDA is not available on this machine", "use --device cpu or auto")
    return name


def emit(args: argparse.Namespace, result: dict, lines: list[str] | str) -> None:
    """``result`` as one JSON line with ``--json``, else ``lines`` for a person."""
    if getattr(args, "json", False):
        print(json.dumps(result), flush=True)
    else:
        print(lines if isinstance(lines, str) else "\n".join(lines), flush=True)


COLOUR_MODES = {ColourMode.A: "sRGB average", ColourMode.B: "LAB average",
                ColourMode.C: "LAB, flattened L*, seams smoothed (the paper's)"}


def _colour_mode(text: str) -> ColourMode | str:
    """A flag's text as a :class:`ColourMode`; anything else as given, for argparse's "invalid choice" error."""
    return ColourMode(text) if text in ColourMode.__members__ else text


def add_colour_mode_flag(p: argparse.ArgumentParser, *aliases: str) -> None:
    """``--colour-mode A|B|C``, the paper's three colour configurations, on top of ``[fusion] colour_mode``
    (:func:`params_from_args`; ``aliases``: the older spellings a command still takes, e.g. ``--config``)."""
    p.add_argument("--colour-mode", *aliases, dest="colour_mode", type=_colour_mode, choices=list(COLOUR_MODES),
                   help="colour configuration: " + "; ".join(f"{k}: {v}" for k, v in COLOUR_MODES.items())
                        + " (default: [fusion] colour_mode, C)")


def add_json_flag(p: argparse.ArgumentParser) -> None:
    """``--json``: results as JSON on stdout (:func:`emit`)."""
    p.add_argument("--json", action="store_true", help="print one JSON object per result on stdout")


def add_params_flag(p: argparse.ArgumentParser, what: str = "TOML parameter file") -> None:
    """``--params FILE``: the parameter file (:func:`params_from_args`)."""
    p.add_argument("--params", help=what)
