"""OpenSim in and out: the calibrated leg as a working ``.osim`` model, checked against myocal.

* :mod:`myocal.osim.export`: the eight-muscle leg (published, a leg TOML or a fit.json) written as
  a planar OpenSim model whose muscles (DeGrooteFregly2016Muscle, Millard2012EquilibriumMuscle
  or Thelen2003Muscle) carry the fitted parameters, with muscle--tendon lengths and moment arms
  equal to myocal's (``FunctionBasedPath`` with polynomial length functions), and a sidecar
  ``export.json`` with every mapping of a curve and its error.
* :mod:`myocal.osim.verify`: the maximal isometric moments of the six tasks computed by OpenSim
  (``Model.equilibrateMuscles``) and by myocal at exactly the same activations.

OpenSim's Python wheel and CasADi cannot share a process, so every OpenSim call runs in a
subprocess, :mod:`myocal.osim.worker`, which imports neither myocal nor CasADi; requests and
responses are JSON files.  OpenSim is an optional dependency: ``pip install 'myocal[opensim]'``.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from ..errors import BuildError, InputError

WORKER = Path(__file__).with_name("worker.py")
#: seconds one worker request may take (the moments of a few thousand points take seconds)
TIMEOUT_S = 900


def available() -> bool:
    """Whether the ``opensim`` package is installed (it is not imported here)."""
    return importlib.util.find_spec("opensim") is not None


def run(command: str, request: dict, timeout: float = TIMEOUT_S) -> dict:
    """Run one ``command`` of the OpenSim worker in a subprocess and return its response.

    Raises :class:`~myocal.errors.InputError` (naming the model) if the request names what the
    model does not have or the file is no OpenSim model, and :class:`~myocal.errors.BuildError`
    naming the command if OpenSim is missing, the worker fails, or it runs past ``timeout`` seconds.
    """
    if not available():
        raise BuildError("the OpenSim interface needs the opensim package (OpenSim 4.6): "
                         "pip install 'myocal[opensim]'")
    with tempfile.TemporaryDirectory(prefix="myocal-osim-") as folder:
        req, resp = Path(folder) / "request.json", Path(folder) / "response.json"
        req.write_text(json.dumps({"command": command, **request}), encoding="utf-8")
        try:
            done = subprocess.run([sys.executable, "-I", str(WORKER), str(req), str(resp)], capture_output=True,
                                  text=True, timeout=timeout, cwd=folder)
        except subprocess.TimeoutExpired:
            raise BuildError(f"OpenSim {command}: no answer within {timeout:.0f} s") from None
        if done.returncode != 0 or not resp.is_file():
            tail = "\n".join((done.stderr or "").strip().splitlines()[-8:])
            raise BuildError(f"OpenSim {command}: the worker exited with status {done.returncode}:\n{tail}")
        response = json.loads(resp.read_text(encoding="utf-8"))
    if not response.get("ok"):
        if response.get("input_error"):
            raise InputError(request.get("model", command), response.get("error"))
        raise BuildError(f"OpenSim {command} failed: {response.get('error')}")
    return response


__all__ = ["available", "run", "WORKER"]
