"""Parameter files: one vehicle's physical parameters as JSON (``torchsub fit`` writes them).

Every place that takes a named parameter set takes a file instead:
``envs.make(..., parameters=PATH)``, ``torchsub train --parameters PATH``,
``torchsub serve sitl-bridge --parameters PATH`` (and the SITL harness's bridge).

Format (``"format": "torchsub-parameters/1"``)::

    {"format": "torchsub-parameters/1",
     "model": "bluerov2_6dof",              # the model the values belong to
     "source": "free text: where they come from",
     "values": {"mass": 13.5, "added_mass": [6 floats], ...},
     "fit": {...}}                          # optional: torchsub fit's report (uncertainty, identifiability)

``values`` holds every key of :data:`KEYS` for the model, SI units as in its
module (``bluerov2_6dof``: kg, m³, kg·m², m, N·s/m, N·s²/m², dimensionless
``thrust_scale``; ``bluerov2_4dof``: the report's per-unit-mass coefficients
and its disturbance's mean and covariance). Loading checks the format, the
model, every key's presence and length, finiteness and sign, and names the
first thing wrong (:class:`ParameterFileError`, a ``ValueError``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

__all__ = ["FORMAT", "KEYS", "ParameterFileError", "load_parameter_file", "save_parameter_file", "is_parameter_file", "OPTIONAL"]

FORMAT = "torchsub-parameters/1"

#: per model: key -> (length (0: scalar), sign rule: "pos" > 0, "nonneg" >= 0, "any")
KEYS: dict[str, dict[str, tuple[int, str]]] = {
    "bluerov2_6dof": {
        "mass": (0, "pos"), "volume": (0, "pos"), "rho": (0, "pos"), "inertia": (3, "pos"), "cob": (3, "any"),
        "added_mass": (6, "nonneg"), "linear_damping": (6, "nonneg"), "quadratic_damping": (6, "nonneg"),
        "thrust_scale": (0, "pos"),
        # optional (OPTIONAL): files written before these existed were fitted with C_A whole and the frame's heights
        "added_mass_coriolis": (0, "nonneg"), "thruster_dz": (0, "any"),
    },
    "bluerov2_4dof": {
        # the report's signs: damping coefficients are negative accelerations per unit velocity
        "lin": (4, "any"), "quad": (4, "any"), "cross": (3, "any"), "gain": (4, "any"),
        "dist_mean": (4, "any"), "dist_cov": (16, "any"),
    },
}


#: per model: keys a file may omit -> the value it then means
OPTIONAL: dict[str, dict[str, float]] = {"bluerov2_6dof": {"added_mass_coriolis": 1.0, "thruster_dz": 0.0}}


class ParameterFileError(ValueError):
    """A parameter file that is missing, unreadable or not what the model needs."""


def is_parameter_file(name: str) -> bool:
    """Whether ``name`` is meant as a file (a path with a separator or a ``.json`` suffix), not a set's name."""
    return isinstance(name, (str, os.PathLike)) and (str(name).endswith(".json") or os.sep in str(name))


def _check(model: str, values: dict, where: str) -> dict:
    if not isinstance(values, dict):
        raise ParameterFileError(f"{where}: 'values' must be an object of parameter -> number or list")
    spec = KEYS[model]
    values = {**OPTIONAL.get(model, {}), **values}
    missing = sorted(set(spec) - set(values))
    if missing:
        raise ParameterFileError(f"{where}: {model} needs {missing} in 'values' (has {sorted(values)})")
    unknown = sorted(set(values) - set(spec))
    if unknown:
        raise ParameterFileError(f"{where}: unknown parameter(s) {unknown} for {model}; known: {sorted(spec)}")
    out = {}
    for key, (length, rule) in spec.items():
        v = values[key]
        flat = [v] if length == 0 else v
        if length == 0 and isinstance(v, list) or length and (not isinstance(v, list) or len(v) != length):
            raise ParameterFileError(f"{where}: {key} must be {'a number' if length == 0 else f'a list of {length} numbers'}, "
                                     f"got {v!r}")
        for x in flat:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ParameterFileError(f"{where}: {key} has a non-finite or non-numeric value {x!r}")
            if rule == "pos" and x <= 0 or rule == "nonneg" and x < 0:
                raise ParameterFileError(f"{where}: {key} must be {'> 0' if rule == 'pos' else '>= 0'}, got {x!r}")
        out[key] = float(v) if length == 0 else [float(x) for x in v]
    if model == "bluerov2_4dof":  # the covariance must be one (symmetric, positive definite)
        import torch

        cov = torch.tensor(out["dist_cov"], dtype=torch.float64).reshape(4, 4)
        if not torch.allclose(cov, cov.T, atol=1e-12) or bool((torch.linalg.eigvalsh(cov) <= 0).any()):
            raise ParameterFileError(f"{where}: dist_cov is not a symmetric positive-definite 4x4 matrix")
    return out


def load_parameter_file(path, model: str) -> dict:
    """The checked ``values`` of a parameter file for ``model`` (module docstring); :class:`ParameterFileError` else."""
    if model not in KEYS:
        raise ParameterFileError(f"no parameter files for model {model!r}; models: {sorted(KEYS)}")
    path = Path(path)
    if not path.is_file():
        raise ParameterFileError(f"parameter file {path} does not exist (write one with `torchsub fit`, "
                                 f"or name a parameter set)")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ParameterFileError(f"parameter file {path} is not readable JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ParameterFileError(f"{path}: not a torchsub parameter file (format {FORMAT!r} expected)")
    if doc.get("model") != model:
        raise ParameterFileError(f"{path}: parameters of model {doc.get('model')!r}, not {model!r}")
    return _check(model, doc.get("values"), str(path))


def save_parameter_file(path, model: str, values: dict, source: str, fit: dict | None = None) -> Path:
    """Write a parameter file atomically (a temporary file in the same folder, then a rename); returns the path."""
    if model not in KEYS:
        raise ParameterFileError(f"no parameter files for model {model!r}; models: {sorted(KEYS)}")
    path = Path(path)
    checked = _check(model, {k: v for k, v in values.items() if k in KEYS[model]}, str(path))
    doc = {"format": FORMAT, "model": model, "source": source, "values": checked, **({"fit": fit} if fit else {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, path)
    return path
