"""NARX model artifacts: one JSON file, readable without torch.

Format ``soc-hil-narx`` version 1 (all floats written with Python's shortest round-trip repr, so
weights read back bit-for-bit)::

    {
      "format": "soc-hil-narx", "format_version": 1,
      "architecture": {"layout", "inputs", "input_delays", "output_delays", "hidden",
                       "activation": "tanh", "average_window", "sample_period_s"},
      "scaling": {"input_min": [..], "input_max": [..],      # per input series, mapminmax
                  "output_min": f, "output_max": f},          # SOC fraction
      "weights": {"W1": [[..]] (hidden × regressors), "b1": [..], "W2": [..], "b2": f},
      "training": {...},          # data hash, seed, method, metrics, command (informative)
      "checksum_sha256": "..."    # sha256 of the canonical JSON of architecture+scaling+weights
    }

Format version 2 adds what the model was trained on, inside the checksummed part::

      "trained_on": {"level": "cell" | "pack", "capacity_Ah": f, "voltage_range_V": [lo, hi]},

and may set ``architecture.current_input`` (``"sample"``, the default, or ``"dt-weighted"``, see
``nodes.estimator.narx``). A version-1 file is a model of the 48 V pack (25 Ah) with the
current entering as sampled. The writer uses version 1 for exactly such models (so their
bytes and checksums do not change) and version 2 for every other one.

The model id is ``layout<N>:<first 8 hex digits of the checksum>`` (``layout<N>-cell:…`` for a
cell-level model).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from nodes.estimator.narx import NarxArchitecture, NarxModel

__all__ = [
    "ArtifactError",
    "FORMAT",
    "FORMAT_VERSION",
    "model_to_dict",
    "model_from_dict",
    "save_model",
    "load_model",
    "checksum",
]

FORMAT = "soc-hil-narx"
FORMAT_VERSION = 2
#: versions this runtime reads
READ_VERSIONS = (1, 2)
LEVELS = ("cell", "pack")


class ArtifactError(ValueError):
    """A model artifact that is corrupt, of another format or inconsistent with itself."""


def _version(model: NarxModel) -> int:
    return 1 if model.trained_on is None and model.arch.current_input == "sample" else 2


def _core(model: NarxModel) -> dict:
    extra = {} if _version(model) == 1 else {"trained_on": _trained_on(model)}
    return {
        "architecture": model.arch.to_dict(),
        "scaling": {
            "input_min": model.x_min.tolist(),
            "input_max": model.x_max.tolist(),
            "output_min": model.y_min,
            "output_max": model.y_max,
        },
        "weights": {
            "W1": model.W1.tolist(),
            "b1": model.b1.tolist(),
            "W2": model.W2.tolist(),
            "b2": model.b2,
        },
        **extra,
    }


def _trained_on(model: NarxModel) -> dict:
    """The ``trained_on`` block of ``model`` (a pack model's default when it has none)."""
    if model.trained_on is not None:
        return model.trained_on
    j = model.arch.inputs.index("voltage_V")
    return {
        "level": "pack",
        "capacity_Ah": 25.0,
        "voltage_range_V": [float(model.x_min[j]), float(model.x_max[j])],
    }


def _check_trained_on(d) -> dict:
    if not isinstance(d, dict):
        raise ValueError("trained_on must be an object")
    level = d.get("level")
    if level not in LEVELS:
        raise ValueError(f"trained_on.level must be one of {LEVELS}, got {level!r}")
    cap = d.get("capacity_Ah")
    if not (isinstance(cap, int | float) and not isinstance(cap, bool) and cap > 0):
        raise ValueError(f"trained_on.capacity_Ah must be a positive number, got {cap!r}")
    vr = d.get("voltage_range_V")
    if not (isinstance(vr, list) and len(vr) == 2 and all(isinstance(x, int | float) for x in vr)):
        raise ValueError(f"trained_on.voltage_range_V must be [lo, hi], got {vr!r}")
    return {"level": level, "capacity_Ah": float(cap), "voltage_range_V": [float(x) for x in vr]}


def checksum(core: dict) -> str:
    """sha256 hex of the canonical JSON of the behaviour-defining part of an artifact."""
    text = json.dumps(core, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def model_to_dict(model: NarxModel) -> dict:
    core = _core(model)
    return {
        "format": FORMAT,
        "format_version": _version(model),
        **core,
        "training": model.training,
        "checksum_sha256": checksum(core),
    }


def model_from_dict(d: dict, source: str = "artifact") -> NarxModel:
    """Validate and build a model; ``ArtifactError`` naming ``source`` and the problem."""
    if not isinstance(d, dict):
        raise ArtifactError(f"{source}: not a JSON object")
    if d.get("format") != FORMAT:
        raise ArtifactError(f"{source}: format is {d.get('format')!r}, expected {FORMAT!r}")
    version = d.get("format_version")
    if version not in READ_VERSIONS or isinstance(version, bool):
        raise ArtifactError(
            f"{source}: format_version {version!r} is not supported "
            f"(this runtime reads {', '.join(map(str, READ_VERSIONS))})"
        )
    try:
        keys = ("architecture", "scaling", "weights") + (("trained_on",) if version >= 2 else ())
        core = {k: d[k] for k in keys}
        arch = NarxArchitecture.from_dict(core["architecture"])
        s, w = core["scaling"], core["weights"]
        model = NarxModel(
            arch=arch,
            x_min=s["input_min"],
            x_max=s["input_max"],
            y_min=s["output_min"],
            y_max=s["output_max"],
            W1=w["W1"],
            b1=w["b1"],
            W2=w["W2"],
            b2=w["b2"],
            training=d.get("training", {}),
            trained_on=_check_trained_on(core["trained_on"]) if version >= 2 else None,
        )
        if version == 1 and arch.current_input != "sample":
            raise ValueError("current_input needs format_version 2")
    except KeyError as exc:
        raise ArtifactError(f"{source}: missing key {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f"{source}: {exc}") from None
    want = d.get("checksum_sha256")
    got = checksum(core)
    if want != got:
        raise ArtifactError(
            f"{source}: checksum mismatch (stored {str(want)[:12]}…, computed {got[:12]}…): "
            "the file is corrupt or was edited"
        )
    model.checksum = got
    return model


def save_model(model: NarxModel, path) -> Path:
    """Write ``model`` as JSON to ``path``; returns the path. Sets ``model.checksum``."""
    path = Path(path)
    d = model_to_dict(model)
    model.checksum = d["checksum_sha256"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(d, indent=1, allow_nan=False) + "\n")
    return path


def load_model(path) -> NarxModel:
    """Read an artifact written by :func:`save_model` (``FileNotFoundError``, ``ArtifactError``).

    ``path``: a file path or an ``importlib.resources`` traversable (shipped artifacts).
    """
    if not hasattr(path, "read_text"):
        path = Path(path)
    text = path.read_text()
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ArtifactError(f"{path}: not valid JSON ({exc})") from None
    return model_from_dict(d, source=str(path))
