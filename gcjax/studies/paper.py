"""``gcjax paper``: every study of the seed paper, its numbers in ``summary.json`` and its figures."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from .._contact import ContactLaw
from .. import _plot
from . import droptower, guide, materials, sweep

__all__ = ["run_paper"]


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items() if k not in ("lattice",)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def run_paper(out_dir="results/paper", *, layers: int = 50, progress=print, quick: bool = False) -> dict:
    """Run all studies (``quick``: 20 layers, smaller drop tower, no extent series — for tests)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    layers = 20 if quick else layers
    summary, timings = {}, {}
    start = time.perf_counter()

    def step(name):
        timings[name] = time.perf_counter() - start
        progress(f"[{time.perf_counter() - start:6.1f} s] {name}")

    step("sweeps of density and yield stress, 1D/2D/3D")
    table = sweep.sweeps((1, 2, 3), ("density", "yield"), layers=layers)
    for vary in ("density", "yield"):
        rows = [table[(dim, vary)] for dim in (1, 2, 3)]
        ratios = {f"{d}D/1D": float(np.mean(rows[d - 1]["speeds"] / rows[0]["speeds"])) for d in (2, 3)}
        spread = float(np.std([r["normalized_speeds"] for r in rows]) / np.mean([r["normalized_speeds"] for r in rows]))
        summary[f"sweep_{vary}"] = dict(rows={f"{r['dim']}D": {k: r[k] for k in ("values", "stiffness", "speeds",
                                                                                "normalized_speeds", "exponent",
                                                                                "exponent_error")} for r in rows},
                                        speed_ratios=ratios, normalized_spread=spread)
        _plot.plot_sweep(rows, out / f"fig3{'a' if vary == 'density' else 'b'}_{vary}.png", vary=vary)

    step("real materials 1D/2D/3D")
    real = materials.real_materials(layers=layers)
    summary["real_materials"] = {f"{d}D": {k: dict(speed=v["speed"], normalized_speed=v["normalized_speed"])
                                           for k, v in real[d].items()} for d in (1, 2, 3)}
    summary["real_materials"]["uniform_normalized_mean"] = real["uniform_normalized_mean"]
    summary["real_materials"]["uniform_normalized_spread"] = real["uniform_normalized_spread"]
    _plot.plot_real_materials(real, out / "fig3c_real_materials.png", normalized=False)
    _plot.plot_real_materials(real, out / "fig3d_real_materials_normalized.png", normalized=True)

    step("drop tower: brass260 and ss302 at 3 and 4 m/s, plastic and hertz" + ("" if quick else
                                                                              ", and its lateral extent"))
    seeds = droptower.SEED_CASES if not quick else [dict(case, cells=8) for case in droptower.SEED_CASES]
    runs = droptower.drop_towers(seeds + ([] if quick else droptower.extent_cases()))  # side by side; the
    # extent series' 36-cell run is the first seed case, run once
    drops = runs[:len(seeds)]
    summary["drop_tower"] = [{k: r[k] for k in droptower.SUMMARY_KEYS} for r in drops]
    _plot.plot_drop_tower(drops, out / "fig2_drop_tower.png")
    if not quick:
        series = droptower.extent_series(known=runs)  # every size among the runs (its 36 cells: a seed case)
        _plot.plot_drop_tower_extent(series, out / "drop_tower_extent.png")
        summary["drop_tower_extent"] = droptower.extent_table(series)

    step("stripe guide, plastic and hertz")
    guides = guide.guides([dict(law=ContactLaw(kind=kind)) for kind in ("plastic", "hertz")])
    for g in guides:
        _plot.animate_guide(g, out / f"fig4_guide_{g['law']}.gif")
    summary["guide"] = {g["law"]: dict(velocity_angle_deg=g["velocity_angle_deg"], window=g["window"],
                                       peak_force_per_layer=g["peak_force_per_layer"]) for g in guides}
    _plot.plot_guide(guides, out / "fig4_guide.png")
    step("done")
    summary["wall_time_s"] = time.perf_counter() - start
    summary["started_at_s"] = timings  # seconds since the start at which each study began
    (out / "summary.json").write_text(json.dumps(_plain(summary), indent=1))
    return summary
