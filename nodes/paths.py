"""Where soc-hil finds what it ships and where it writes: the one module that owns paths.

Shipped files are package data, read through ``importlib.resources`` (so they are found from an
installed wheel as well as from a checkout). What a run writes goes to the current folder:
``./data`` for generated datasets, ``./recordings`` for run folders.
"""

from __future__ import annotations

import os
import time
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

__all__ = [
    "SHIPPED_MODELS",
    "cycle_file",
    "data_dir",
    "ekf_params_file",
    "model_file",
    "new_run_dir",
    "recordings_dir",
    "cell_model_file",
]

#: names of the shipped NARX artifacts (``nodes/estimator/models/<name>.json``)
SHIPPED_MODELS = ("layout1", "layout2", "lg_hg2_layout1", "lg_hg2_layout2")

_MODELS = "nodes.estimator.models"  # package of the shipped artifacts and the EKF parameters
_PLANT_DATA = "nodes.plant.data"  # package of the cell tables and drive cycles

EKF_PARAMS = "ekf_cell.json"
CELL_MODEL = "cell_model.json"


def _resource(package: str, name: str) -> Traversable:
    return resources.files(package).joinpath(name)


def model_file(name: str) -> Traversable:
    """The shipped NARX artifact ``name`` (one of :data:`SHIPPED_MODELS`)."""
    if name not in SHIPPED_MODELS:
        raise ValueError(f"no shipped model {name!r}; shipped: {', '.join(SHIPPED_MODELS)}")
    return _resource(_MODELS, f"{name}.json")


def ekf_params_file() -> Traversable:
    """The EKF's own cell parameters (identified by ``python -m training.identify_ekf``)."""
    return _resource(_MODELS, EKF_PARAMS)


def cell_model_file() -> Traversable:
    """The plant's identified cell model (written by ``python -m nodes.plant.identify``)."""
    return _resource(_PLANT_DATA, CELL_MODEL)


def cycle_file(name: str) -> Traversable:
    """The shipped drive cycle ``name`` (CSV, 1 Hz)."""
    return _resource(_PLANT_DATA, f"{name}.csv")


def data_dir() -> Path:
    """Default folder of generated datasets: ``./data``."""
    return Path("data")


def recordings_dir() -> Path:
    """Default folder of run folders: ``./recordings``."""
    return Path("recordings")


def estimator_state_dir() -> Path:
    """Default folder of the estimator's stored per-rig state:
    ``$XDG_STATE_HOME/soc-hil/estimator`` (``~/.local/state/soc-hil/estimator``)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "soc-hil" / "estimator"


def new_run_dir(root: Path | None = None) -> Path:
    """A new run folder name ``<root>/<date-time>`` (not created)."""
    return Path(root or recordings_dir()) / time.strftime("%Y%m%d-%H%M%S")
