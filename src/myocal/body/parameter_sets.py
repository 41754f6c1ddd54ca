"""Parameter sets of the eight-muscle leg, by name: the registry a problem file or the CLI names.

* ``published``: gait2dc_par.xls (van den Bogert; BioMAC-Sim-Toolbox), the file shipped
  in ``myocal/body/data/leg8_gait2dc.toml``;
* ``theoretical``: the 1998 paper's morphology-only model, every width 0.54 (van den
  Bogert, Gerritsen & Cole 1998, J Electromyogr Kinesiol 8:119-124);
* any other value: the path of a leg TOML file (format in :func:`myocal.body.leg.load_leg`).

To add a named set, add an entry to :data:`BUILTIN`.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .architecture import theoretical_leg
from .leg import Leg, load_leg

#: name -> function building the leg at its reference height
BUILTIN = {
    "published": load_leg,
    "theoretical": lambda: theoretical_leg(load_leg()),
}
BUILTIN_PARAMETER_SETS = tuple(BUILTIN)


def parameter_set(name_or_path: str) -> tuple[str, Leg]:
    """``(name, leg)`` of a built-in set or of a leg TOML file."""
    if name_or_path in BUILTIN:
        return name_or_path, BUILTIN[name_or_path]()
    path = Path(name_or_path)
    if not path.is_file():
        raise InputError(path, f"no such parameter file; expected {' or '.join(BUILTIN)} or a leg TOML file")
    return path.stem, load_leg(path)


__all__ = ["BUILTIN", "BUILTIN_PARAMETER_SETS", "parameter_set"]
