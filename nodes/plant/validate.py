"""Drive the plant with a measured file's current and compare it with what the cell did.

The plant (``nodes.plant.pack``) starts from the file's first state: SOC from the reference
(clipped into 0..1, see ``nodes.dataset``), the first measured temperature, and an ambient of
``--ambient-C`` (default: the first measured temperature: the test starts from rest in its
chamber). Each sample's current is held over the step that ends at its time stamp (the file's
own, irregular steps). A cell-level file drives the pack at equal I/Q (pack current = cell
current x pack capacity / cell capacity) and the pack voltage is compared per cell (/ n_series);
a pack-level file is compared as it is. Reports the voltage RMSE and max |error| and the
temperature RMSE and max |error| (from the second row on: the first is the starting state),
and draws measured vs model voltage and temperature.

  soc-hil validate-plant --data ../shared/data/lg_hg2/drive_cycles/25degC/551_US06_processed.csv
  soc-hil validate-plant --data FILE --json --figure us06.png
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from nodes.datainput import add_data_args
from nodes.dataset import Dataset

__all__ = ["validate_plant", "configure", "run"]


def validate_plant(ds: Dataset, params=None, ambient_C: float | None = None) -> dict:
    """Errors of the plant against the measured ``ds`` (keys ``voltage_rmse_V``,
    ``voltage_max_V``, ``temperature_rmse_C``, ``temperature_max_C``, ``samples``, ...) and, under
    ``"series"``, arrays of shape (n,): ``time_s``, ``voltage_V``/``model_voltage_V`` and
    ``temperature_C``/``model_temperature_C`` at the file's level (cell or pack)."""
    from nodes.plant.pack import PackModel, default_pack_params

    params = params or default_pack_params()
    cell = ds.level == "cell"
    scale_I = params.capacity_Ah / params.cell_capacity_Ah if cell else 1.0
    scale_V = 1.0 / params.n_series if cell else 1.0
    soc0 = min(max(float(ds.soc[0]), 0.0), 1.0)
    t0 = float(ds.temperature_C[0])
    amb = t0 if ambient_C is None else float(ambient_C)
    pack = PackModel(params, soc0, t0, amb)
    n = ds.n
    v_model = np.empty(n)
    t_model = np.empty(n)
    soc_model = np.empty(n)
    # row 0 is the starting state, at rest: the model's open-circuit voltage
    v_model[0], t_model[0], soc_model[0] = pack.open_circuit_voltage_V, t0, soc0
    # the current that flowed: a dataset CSV's sensor reading (current_A) carries the sensor's
    # offset and gain, which would drift the model away; in a measured file both are the same
    cur = (ds.current_true_A * scale_I).tolist()
    steps = np.diff(ds.time_s).tolist()
    advance = pack._advance  # inputs are checked finite by the reader; steps > 0 likewise
    for k in range(1, n):
        v, s, temp, _vrc, _f = advance(cur[k], steps[k - 1])
        v_model[k], soc_model[k], t_model[k] = v, s, temp
    v_model *= scale_V
    # scored from row 1: row 0 is the starting state, before the model has stepped
    dv = (v_model - ds.voltage_V)[1:]
    dt = (t_model - ds.temperature_C)[1:]
    return {
        "data": ds.name,
        "level": ds.level,
        "samples": n,
        "duration_s": float(ds.time_s[-1] - ds.time_s[0]),
        "ambient_C": amb,
        "voltage_rmse_V": math.sqrt(float(np.mean(dv * dv))),
        "voltage_max_V": float(np.max(np.abs(dv))),
        "temperature_rmse_C": math.sqrt(float(np.mean(dt * dt))),
        "temperature_max_C": float(np.max(np.abs(dt))),
        "soc_end_error": float(soc_model[-1] - ds.soc[-1]),
        "series": {
            "time_s": ds.time_s,
            "voltage_V": ds.voltage_V,
            "model_voltage_V": v_model,
            "temperature_C": ds.temperature_C,
            "model_temperature_C": t_model,
        },
    }


def figure(result: dict, path: Path) -> Path:
    """PNG of measured (black) vs model (red) voltage and temperature, and the voltage error."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    s = result["series"]
    t_min = (s["time_s"] - s["time_s"][0]) / 60.0
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True, dpi=110)
    unit = "cell" if result["level"] == "cell" else "pack"
    ax[0].plot(t_min, s["voltage_V"], "k", lw=0.8, label="measured")
    ax[0].plot(t_min, s["model_voltage_V"], "r", lw=0.8, label="plant model")
    ax[0].set_ylabel(f"{unit} voltage [V]")
    ax[0].legend(loc="upper right")
    ax[0].set_title(
        f"{result['data']}: voltage RMSE {1e3 * result['voltage_rmse_V']:.1f} mV, "
        f"temperature RMSE {result['temperature_rmse_C']:.2f} K"
    )
    ax[1].plot(t_min, 1e3 * (s["model_voltage_V"] - s["voltage_V"]), "r", lw=0.6)
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set_ylabel("model − measured [mV]")
    ax[2].plot(t_min, s["temperature_C"], "k", lw=0.8, label="measured")
    ax[2].plot(t_min, s["model_temperature_C"], "r", lw=0.8, label="plant model")
    ax[2].set_ylabel("cell temperature [°C]")
    ax[2].set_xlabel("time [min]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def configure(parser: argparse.ArgumentParser) -> None:
    from nodes.argtypes import existing_file, temperature_C

    parser.add_argument(
        "--data",
        type=existing_file,
        required=True,
        metavar="CSV",
        help="measured file (LG HG2 drive cycle) or a dataset CSV",
    )
    parser.add_argument(
        "--ambient-C",
        type=temperature_C,
        default=None,
        metavar="T",
        help="ambient (chamber) temperature [°C] (default: the first measured temperature)",
    )
    fig = parser.add_mutually_exclusive_group()
    fig.add_argument(
        "--figure",
        type=Path,
        default=None,
        metavar="PNG",
        help="where to draw measured vs model, a .png file (default: <data>_plant.png in "
        "the current folder; needs matplotlib)",
    )
    parser.add_argument(
        "--thermal",
        choices=("identified", "paper"),
        default="identified",
        help="thermal model: identified from the measured cell (default) or "
        "the paper's Table 1 (279 K/W, 2000 s)",
    )
    fig.add_argument("--no-figure", action="store_true", help="no figure")
    add_data_args(parser, sensor=False, scale=False)
    parser.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (voltage_rmse_V, voltage_max_V, "
        "temperature_rmse_C, samples, ...)",
    )


def figure_path(args: argparse.Namespace) -> Path | None:
    """Where the figure goes (None: --no-figure), checked before the work: a .png file in a
    folder that exists and may be written (``UserError`` naming --figure otherwise)."""
    from nodes.runtime import check_output_file

    if args.no_figure:
        return None
    path = args.figure or Path(f"{Path(args.data).stem}_plant.png")
    what = f"bad --figure {str(path)!r}" if args.figure else f"cannot write the figure {path}"
    hint = "" if args.figure else " (pass --figure PNG or --no-figure)"
    return check_output_file(path, what, suffix=".png", hint=hint)


def run(args: argparse.Namespace) -> int:
    import logging

    from nodes.datainput import read_data

    path = figure_path(args)
    ds = read_data(args, "soc-hil validate-plant")
    from nodes.plant.pack import default_pack_params

    params = default_pack_params(thermal=args.thermal)
    rest_A = (params.cell_capacity_Ah if ds.level == "cell" else params.capacity_Ah) / 20
    if abs(float(ds.current_true_A[0])) > rest_A:  # the model starts at rest (module doc)
        logging.getLogger(__name__).warning(
            "%s starts under load (%.3g A at its first row, over C/20): the model starts "
            "at rest there, so its first minutes read off (a file cut at a rest reads best; "
            "--ambient-C gives the chamber's temperature)",
            ds.name,
            float(ds.current_true_A[0]),
        )
    res = validate_plant(ds, params, ambient_C=args.ambient_C)
    series = res.pop("series")
    if path is not None:
        try:
            res["figure"] = str(figure({**res, "series": series}, path))
        except ImportError:
            logging.getLogger(__name__).warning("no figure: matplotlib is not installed")
    if args.json:
        print(json.dumps(res))
        return 0
    print(
        f"data         {args.data} ({res['samples']} samples, {res['level']} level, "
        f"{res['duration_s']:.0f} s)"
    )
    print(
        f"voltage      RMSE {1e3 * res['voltage_rmse_V']:.1f} mV, max "
        f"{1e3 * res['voltage_max_V']:.1f} mV"
    )
    print(
        f"temperature  RMSE {res['temperature_rmse_C']:.2f} K, max "
        f"{res['temperature_max_C']:.2f} K (ambient {res['ambient_C']:.2f} °C)"
    )
    print(f"SOC at end   model − reference {100 * res['soc_end_error']:+.2f} %")
    if "figure" in res:
        print(f"figure       {res['figure']}")
    return 0
