"""SOC estimators for the rig: NARX runtime (numpy only), coulomb counting and an EKF.

Every estimator has ``name``, ``model_id``, ``reset(initial_soc)`` and
``step(current_A, voltage_V, temperature_C, dt_s) -> soc``. This package imports neither torch
nor the plant: its models come from its own files (``nodes/estimator/models/``).
"""

from __future__ import annotations

from pathlib import Path

from nodes.estimator.base import Estimator, run_offline
from nodes.paths import SHIPPED_MODELS

__all__ = ["Estimator", "make_estimator", "run_offline", "SHIPPED", "ESTIMATOR_SPECS"]

#: names of the shipped artifacts
SHIPPED = SHIPPED_MODELS
#: every built-in estimator name (besides artifact paths)
ESTIMATOR_SPECS = (*SHIPPED, "coulomb", "ekf")


def make_estimator(spec: str, level: str = "pack") -> Estimator:
    """Build a fresh estimator (call ``reset`` before ``step``); it has a ``level`` attribute,
    "cell" or "pack", the level of the data it runs on.

    ``spec``: ``"coulomb"`` (the nominal capacity: 25 Ah pack, 3 Ah cell), ``"ekf"`` (its own
    parameters, scaled to ``level``), a shipped artifact name (:data:`SHIPPED`) or the path of a
    NARX artifact (``.json``), whose level is its own (``level`` is then ignored: the caller
    checks it). Raises ``FileNotFoundError`` for a missing file, ``ValueError``
    (``ArtifactError``) for an unknown name or a bad artifact.
    """
    spec = str(spec)
    if spec == "coulomb":
        from nodes.estimator.coulomb import CoulombEstimator

        return CoulombEstimator(level=level)
    if spec == "ekf":
        from nodes.estimator.ekf import EkfEstimator

        return EkfEstimator(level=level)
    from nodes import paths
    from nodes.estimator.artifact import load_model
    from nodes.estimator.narx import NarxEstimator

    if spec in SHIPPED:
        return NarxEstimator(load_model(paths.model_file(spec)))
    path = Path(spec)
    if path.exists():
        return NarxEstimator(load_model(path))
    if path.suffix or "/" in spec:
        raise FileNotFoundError(f"model artifact not found: {spec}")
    raise ValueError(
        f"unknown estimator {spec!r}: expected {', '.join(map(repr, ESTIMATOR_SPECS))} "
        "or the path of a model artifact"
    )
