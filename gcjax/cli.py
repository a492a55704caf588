"""The ``gcjax`` command line: argument parsing and printing only; the work lives in the library."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

__all__ = ["main"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2, no usage dump
        raise _UsageError(f"{self.prog}: {message}")


def _positive_float(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{name} must be positive and finite, got {text!r}")
        return value
    return parse


def _tip_fits(text):
    """--cells: spheres a side, at least 6 so that the drop tower's tip (2 diameters from its centre) fits."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cells must be an integer, got {text!r}") from None
    if value < 6:
        raise argparse.ArgumentTypeError(f"--cells must be >= 6 so that the tip's 19 spheres fit, got {text!r}")
    return value


def _json_default(value):
    import numpy as np

    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


def _emit(result: dict, as_json: bool, table_title: str):
    if as_json:
        print(json.dumps(result, default=_json_default))
        return
    print(table_title)
    for key, value in result.items():
        if isinstance(value, float):
            print(f"  {key:<22s} {value:.6g}")
        elif not isinstance(value, (list, tuple)):
            print(f"  {key:<22s} {value}")


def _progress_lines(args):
    """Where a study's progress lines go: stderr, or nowhere under --quiet."""
    if args.quiet:
        return lambda line: None
    from tqdm import tqdm

    return lambda line: tqdm.write(line, file=sys.stderr)  # between the lines of an open bar


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings as one line on stderr, without the source line."""
    print(f"gcjax: warning: {message}", file=sys.stderr)


def _law(args):
    from ._contact import ContactLaw

    return ContactLaw(kind=args.law)


def _cmd_contact(args):
    from ._contact import check_law_validity, contact_parameters
    from ._materials import material

    mat1 = material(args.material)
    mat2 = material(args.material2) if args.material2 else mat1
    radius2 = args.radius2 if args.radius2 else args.radius
    params = contact_parameters(mat1, mat2, args.radius, radius2)
    check_law_validity(params, what=f"contact {mat1.name}-{mat2.name}")
    keys = ("effective_modulus", "effective_radius", "yield_stress", "delta_y", "force_y", "delta_p",
            "force_p", "stiffness", "alpha", "beta", "c1", "c2")
    result = {key: float(getattr(params, key)) for key in keys}
    _emit(result, args.json, f"contact {mat1.name} - {mat2.name} (SI units: Pa, m, N, N/m)")
    if args.plot:
        from ._plot import plot_contact_curve

        plot_contact_curve(params, args.plot, title=f"{mat1.name} - {mat2.name}")
        if not args.json:
            print(f"  figure written to {args.plot}")


def _cmd_collide(args):
    from ._collision import collide

    result = collide(args.material, args.material2, velocity=args.velocity, law=_law(args), wall=args.wall,
                     radius1=args.radius, radius2=args.radius2)
    out = {"restitution": float(result.restitution), "contact_time": float(result.contact_time),
           "peak_force": float(result.peak_force), "max_overlap": float(result.max_overlap)}
    other = "rigid flat" if args.wall else (args.material2 or args.material)
    _emit(out, args.json, f"collision {args.material} - {other} at {args.velocity} m/s ({args.law} law; s, N, m)")


def _cmd_wavespeed(args):
    from ._contact import ContactLaw
    from ._materials import custom_material, material
    from ._wavespeed import wave_speed

    if args.material:
        if any(x is not None for x in (args.density, args.youngs_modulus, args.yield_stress)):
            raise _UsageError("gcjax wavespeed: give either --material or --density/--youngs-modulus/--yield-stress")
        mat = material(args.material)
    else:
        missing = [flag for flag, x in (("--density", args.density), ("--youngs-modulus", args.youngs_modulus),
                                        ("--yield-stress", args.yield_stress)) if x is None]
        if missing:
            raise _UsageError(f"gcjax wavespeed: give --material or all of --density, --youngs-modulus, "
                              f"--yield-stress (missing {', '.join(missing)})")
        mat = custom_material(youngs_modulus=args.youngs_modulus, poisson_ratio=args.poisson, density=args.density,
                              yield_stress=args.yield_stress, name="model")
    from ._wavespeed import ORIENTATIONS

    if args.dim not in ORIENTATIONS[args.orientation]:
        fits = " or ".join(f"{d}D" for d in ORIENTATIONS[args.orientation])
        raise _UsageError(f"gcjax wavespeed: --orientation {args.orientation} is a {fits} crystal; "
                          f"use --dim {ORIENTATIONS[args.orientation][0]}")
    result = wave_speed(args.dim, mat, law=ContactLaw(kind=args.law), layers=args.layers, width=args.width,
                        symmetry=not args.full_cell, orientation=args.orientation)
    keys = ("speed", "local_speeds", "arrival_times", "normalized_speed", "stiffness", "steps", "dt",
            "simulated_particles")
    out = {key: result[key] for key in keys}
    if args.json:
        _emit(out, True, "")
        return
    seed_crystal = args.dim == 1 or (args.dim == 2 and args.orientation == "hcp")  # named by the dimension alone
    crystal = "" if seed_crystal else f", {args.orientation}"
    print(f"wave speed, {args.dim}D{crystal}, {mat.name}, {args.law} law, {args.layers} layers (SI units)")
    print(f"  mean speed (layers 5-25)  {result['speed']:.2f} m/s")
    print(f"  normalised (seed Eq. 5)   {result['normalized_speed']:.4f}")
    print(f"  linear stiffness K        {result['stiffness']:.4g} N/m")
    print(f"  steps x dt                {result['steps']} x {result['dt']:.3g} s")
    print(f"  particles simulated       {result['simulated_particles']} (--full-cell runs the whole periodic cell)")


def _cmd_run(args):
    from pathlib import Path

    from ._scenefile import run_scene_file

    out = args.out or str(Path("results") / Path(args.scene).stem)
    summary = run_scene_file(args.scene, out, frames=args.frames, movie=args.movie)
    print(f"{args.scene}: {summary['scene']['particles']} particles, {summary['steps']} steps of "
          f"{summary['dt']:.3g} s ({summary['wall_time']:.1f} s wall)")
    if "peak_contact_force" in summary:
        print(f"  peak contact force        {summary['peak_contact_force']:.1f} N")
    for name, flat in summary.get("flats", {}).items():
        if "peak_force" in flat:
            print(f"  {name:<12s} peak force {flat['peak_force']:.1f} N, "
                  f"contact {flat['contact_duration'] * 1e6:.1f} µs, "
                  f"{flat['spheres']} spheres touching it, final velocity {flat['final_velocity']:.4g} m/s")
        if "largest_sphere_peak_force" in flat:
            angle = (f", steering angle {flat['steering_angle_deg']:.2f} deg" if "steering_angle_deg" in flat else "")
            print(f"  {name:<12s} largest force from one sphere {flat['largest_sphere_peak_force']:.1f} N "
                  f"(particle {flat['largest_sphere']}){angle}")
    if "striker" in summary:
        v = summary["striker"]["final_velocity"]
        print(f"  striker      final velocity ({v[0]:.4g}, {v[1]:.4g}, {v[2]:.4g}) m/s")
        if "final_spin" in summary["striker"]:
            w = summary["striker"]["final_spin"]
            print(f"  striker      final spin ({w[0]:.4g}, {w[1]:.4g}, {w[2]:.4g}) rad/s")
    if "friction" in summary:
        f = summary["friction"]
        print(f"  friction     mu {f['coefficient']:g} (flats {f['flat_coefficient']:g}): largest spin "
              f"{f['largest_spin']:.4g} rad/s")
    if "contacts" in summary:
        c = summary["contacts"]
        print(f"  contacts     neighbour list (skin {c['skin']:g} R): rebuilt {c['rebuilds']} times, "
              f"{c['listed_at_end']} of {c['capacity']} slots listed at the end")
    if "energy" in summary:
        e = summary["energy"]
        print(f"  energy: kinetic {e['kinetic']:.4g} J, elastic {e['elastic']:.4g} J, dissipated "
              f"{e['dissipated']:.4g} J, work {e['work_of_loads']:.4g} J (balance error {e['balance_error']:.1e})")
    if "wave_speed" in summary:
        print(f"  wave speed (layers 5-25)  {summary['wave_speed']:.1f} m/s")
    extras = [summary["frames"][0]] if "frames" in summary else []
    extras += ["movie.gif"] if "movie" in summary else []
    print(f"  written to {out}/ (summary.json, observables.npz, results.nc, peak_force.png"
          + "".join(f", {name}" for name in extras) + ")")


def _cmd_sweep(args):
    from .studies.sweep import sweeps

    table = sweeps(tuple(dict.fromkeys(args.dim)), tuple(dict.fromkeys(args.vary)), layers=args.layers,
                   symmetry=not args.full_cell)
    keys = ("values", "speeds", "normalized_speeds", "exponent", "exponent_error", "simulated_particles")
    if args.json:
        rows = {f"{dim}D-{vary}": {k: r[k] for k in keys} for (dim, vary), r in table.items()}
        _emit(next(iter(rows.values())) if len(rows) == 1 else rows, True, "")
        return
    for (dim, vary), r in table.items():
        x = "density (kg/m^3)" if vary == "density" else "yield stress (Pa)"
        print(f"{dim}D sweep over {x}, {args.layers} layers, {r['simulated_particles']} particles simulated")
        for value, speed, norm in zip(r["values"], r["speeds"], r["normalized_speeds"]):
            print(f"  {value:12.4g}  V = {speed:8.2f} m/s  V_norm = {norm:.4f}")
        what = "rho" if vary == "density" else "K"
        print(f"  V ~ {what}^a, a = {r['exponent']:.4f} +- {r['exponent_error']:.4f}")


def _cmd_droptower(args):
    from ._contact import ContactLaw

    law = ContactLaw(kind=args.law)
    if args.all:
        _droptower_seed_cases(args)
    elif args.extent:
        _droptower_extent(args, law)
    elif args.orientations:
        _droptower_orientations(args, law)
    else:
        _droptower_one(args, law)


def _droptower_orientations(args, law):
    from pathlib import Path

    from . import _plot
    from .studies import droptower

    cases = droptower.orientation_series(args.material, args.velocity, law=law, cells=args.cells or droptower.CELLS)
    rows = [{k: r[k] for k in droptower.SUMMARY_KEYS} for r in cases]
    out = Path(args.out)
    if _study_outputs(args, "drop_tower_orientation", lambda path: _plot.plot_drop_tower_orientation(cases, path),
                      rows, "cases"):
        return
    print(f"drop tower against crystal orientation: {args.material}, {args.velocity} m/s, {args.law} law")
    print("  layers        spheres  struck  peak (kN)  duration (µs)  rebound (m/s)")
    for r in rows:
        print(f"  {r['orientation']:12s}  {r['particles']:7d}  {r['struck']:6d}  {r['peak_force'] / 1e3:9.2f}"
              f"  {r['duration'] * 1e6:13.1f}  {r['rebound_speed']:13.4f}")
    print(f"  figure {out / 'drop_tower_orientation.png'}")


def _droptower_seed_cases(args):
    from pathlib import Path

    from . import _plot
    from .studies import droptower

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = droptower.seed_cases(cells=args.cells or droptower.CELLS)
    _plot.plot_drop_tower(cases, out / "fig2_drop_tower.png")
    rows = [{k: r[k] for k in droptower.SUMMARY_KEYS} for r in cases]
    (out / "drop_tower.json").write_text(json.dumps(rows, indent=1, default=_json_default))
    if args.json:
        _emit(dict(cases=rows), True, "")
        return
    print("drop tower, seed Fig. 2: material  v (m/s)  law  peak (kN)  duration (µs)  rebound (m/s)")
    for r in rows:
        print(f"  {r['material']:9s} {r['velocity']:4g}  {r['law']:7s} {r['peak_force'] / 1e3:8.2f}"
              f"  {r['duration'] * 1e6:8.1f}  {r['rebound_speed']:8.4f}")
    print(f"  figure {out / 'fig2_drop_tower.png'}")


def _droptower_extent(args, law):
    from pathlib import Path

    from . import _plot
    from .studies import droptower

    series = droptower.extent_series(args.material, args.velocity, law=law, friction=args.friction,
                                     extents=args.sizes or droptower.EXTENTS)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "drop_tower_extent" if args.friction is None else "drop_tower_extent_friction"
    _plot.plot_drop_tower_extent(series, out / f"{name}.png")
    summary = droptower.extent_table(series)
    rows = summary["rows"]
    (out / f"{name}.json").write_text(json.dumps(summary, indent=1, default=_json_default))
    if args.json:
        _emit(summary, True, "")
        return
    rubbing = "" if args.friction is None else f", friction {args.friction:g}"
    print(f"drop tower against lateral extent: {series['material']}, {args.velocity} m/s, {args.law} law{rubbing}, "
          "free edges")
    print("  side  spheres  struck  peak (kN)  duration (µs)  rebound (m/s)  run (s)")
    for row in rows:
        print(f"  {row['cells']:4d}  {row['particles']:7d}  {row['struck']:6d}  {row['peak_force'] / 1e3:9.2f}"
              f"  {row['duration'] * 1e6:13.1f}  {row['rebound_speed']:13.4f}  {row['wall_time']:7.1f}")
    print(f"  converged at {series['converged'] or 'none of these sizes'} (the next size changes the peak and the "
          f"rebound by < {100 * series['tolerance']:g} %); figure {out / (name + '.png')}")


def _droptower_one(args, law):
    from .studies import droptower

    r = droptower.drop_tower(args.material, args.velocity, law=law, cells=args.cells or droptower.CELLS,
                             orientation=args.orientation, friction=args.friction)
    out = dict(peak_force=r["peak_force"], duration=r["duration"], rebound_speed=r["rebound_speed"],
               struck=r["struck"], particles=r["particles"], time=r["time"], force=r["force"])
    if args.json:
        _emit(out, True, "")
        return
    print(f"drop tower: {r['material']}, {args.velocity} m/s, {args.law} law, {r['orientation']} layers, "
          f"{r['cells']} spheres a side, {r['lattice'].n_layers} layers = {r['particles']} spheres, {r['struck']} "
          "under the tip"
          + ("" if args.friction is None else f", friction mu = {args.friction}"))
    print(f"  peak force on the impactor  {r['peak_force']:.1f} N")
    print(f"  impact duration             {r['duration'] * 1e6:.1f} µs (force above 1 % of its peak)")
    print(f"  rebound speed               {r['rebound_speed']:.4f} m/s"
          + ("" if r["separated"] else " (still in contact at the end of the run)"))
    print(f"  dissipated in the spheres   {r['dissipated']:.3f} J")


def _study_outputs(args, name, plot, records, key) -> bool:
    """A study command's files under --out, ``name``.png (``plot(path)``) and ``name``.json (``records``);
    with --json prints ``{key: records}`` and returns True (the command prints nothing else)."""
    from pathlib import Path

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plot(out / f"{name}.png")
    (out / f"{name}.json").write_text(json.dumps(records, indent=1, default=_json_default))
    if args.json:
        _emit({key: records}, True, "")
    return args.json


def _cmd_oblique(args):
    from pathlib import Path

    from . import _plot
    from .studies import oblique

    rows = oblique.oblique_series(tuple(args.angles), speed=args.velocity, friction=args.friction)
    out = Path(args.out)
    keys = ("target", "law", "angle_deg", "peak_force", "duration", "contacts", "normal_impulse", "impulse_angle_deg",
            "base_impulse", "base_angle_deg", "rebound_velocity", "separated", "striker_travel", "friction", "spin")
    table = [{k: r[k] for k in keys} for r in rows]
    name = "oblique" if args.friction is None else "oblique_friction"
    if _study_outputs(args, name, lambda path: _plot.plot_oblique(rows, path), table, "rows"):
        return
    print(f"oblique impacts: SS440c sphere at {args.velocity} m/s on a 13 x 25 SS440c hexagonal crystal on a base"
          + ("" if args.friction is None else f", friction mu = {args.friction}"))
    print("  target  law      angle  peak (N)  duration (µs)  contacts  J_z (mN s)  J angle  base (mN s)  base angle")
    for r in table:
        print(f"  {r['target']:6s}  {r['law']:7s}  {r['angle_deg']:5.1f}  {r['peak_force']:8.1f}  "
              f"{r['duration'] * 1e6:13.1f}  {r['contacts']:8d}  {r['normal_impulse'] * 1e3:10.3f}  "
              f"{r['impulse_angle_deg']:7.2f}  "
              f"{r['base_impulse'] * 1e3:11.3f}  {r['base_angle_deg']:10.2f}")
    print(f"  figure {out / (name + '.png')}")


def _cmd_friction(args):
    from pathlib import Path

    from . import _plot
    from .studies import friction

    study = friction.friction_study(tuple(args.angles), material=args.material, speed=args.velocity,
                                    coefficient=args.coefficient, plastic=not args.hertz_only)
    out = Path(args.out)
    if _study_outputs(args, "friction", lambda path: _plot.plot_friction(study, path), study, "study"):
        return
    print(f"oblique impacts with friction: {args.material} at {args.velocity} m/s, mu = {args.coefficient}, "
          "Hertz normal force + Mindlin (gcjax RK4 against LAMMPS velocity Verlet)")
    print("  case    angle   rebound speed (m/s)    rebound angle (deg)    striker spin (rad/s)   (gcjax / LAMMPS)")
    for r in study["rows"]:
        ours, theirs = r["hertz"], r.get("lammps")
        cells = []
        for key, digits in (("speed", 5), ("angle_deg", 3), ("spin", 3)):
            cell = f"{ours[key][0]:.{digits}f}"
            cells.append(cell if theirs is None else f"{cell} / {theirs[key][0]:.{digits}f}")
        print(f"  {r['case']:6s}  {r['angle_deg']:5.1f}   " + "   ".join(f"{c:21s}" for c in cells))
    for case, worst in study["largest_difference"].items():
        print(f"  largest difference, {case}: speed {worst['speed']:.1e} of v, angle {worst['angle_deg']:.1e} deg, "
              f"striker spin {worst['striker_spin']:.1e} (relative)")
    if not study["lammps"]:
        print("  LAMMPS is not installed: gcjax only (pip install -e '.[bench]' adds it)")
    print(f"  figure {out / 'friction.png'}")


def _cmd_speeds(args):
    from pathlib import Path

    from . import _plot
    from ._contact import ContactLaw
    from .studies import speeds

    results = speeds.stop_speeds(tuple(args.materials), law=ContactLaw(kind=args.law), tolerance=args.tolerance)
    out = Path(args.out)
    if _study_outputs(args, "stop_speeds", lambda path: _plot.plot_stop_speeds(results, path), results, "results"):
        return
    print(f"head-on strike on a 9 x 15 hexagonal crystal of the same material ({args.law} law, neighbour list): "
          "the speed at which the range check (0.5 r*) stops the run")
    print("  material  completes at  stops at   two free spheres  0.1 r*: crystal  free pair  striker peak force  "
          "rebuilds")
    for r in results:
        print(f"  {r['material']:8s}  {r['speed_completed']:8.1f} m/s  {r['speed_stopped']:6.1f} m/s  "
              f"{r['pair_stop_speed']:12.1f} m/s  {r['validity_speed']:10.1f} m/s  {r['validity_pair_speed']:5.1f} m/s  "
              f"{r['striker_peak_force'] / 1e3:14.1f} kN  {r['rebuilds']:8d}")
    print(f"  past it: {results[0]['stop_message']}")
    print(f"  figure {out / 'stop_speeds.png'}")


def _cmd_orientation(args):
    from pathlib import Path

    from . import _plot
    from ._contact import ContactLaw
    from .studies import orientation

    rows = orientation.orientation_speeds(args.material, law=ContactLaw(kind=args.law))
    out = Path(args.out)
    if _study_outputs(args, "orientation", lambda path: _plot.plot_orientations(rows, path), rows, "rows"):
        return
    print(f"plane-wave speed against the crystal orientation ({args.material}, {args.law} law, 2 F_p per contact)")
    print("  crystal                                n_c  theta   protocol                              V (m/s)  "
          "V/V_chain  A       deviation")
    for r in rows:
        print(f"  {r['crystal']:38s} {r['contacts_to_next_layer']:3d}  {r['theta_deg']:5.1f}  {r['protocol']:36s}  "
              f"{r['speed']:7.1f}  {r['ratio_to_chain']:9.6f}  {r['geometry_factor']:.4f}  {100 * r['deviation']:+.4f} %")
    print(f"  figure {out / 'orientation.png'}")


def _cmd_guide(args):
    from ._contact import ContactLaw
    from .studies.guide import guide

    r = guide(law=ContactLaw(kind=args.law))
    out = dict(velocity_angle_deg=r["velocity_angle_deg"], peak_force_per_layer=r["peak_force_per_layer"])
    if args.json:
        _emit(out, True, "")
        return
    print(f"30 degree stripe guide, {args.law} law")
    print(f"  momentum-weighted velocity angle in the stripes  {r['velocity_angle_deg']:.2f} deg "
          f"(window {r['window'][0] * 1e6:.1f}-{r['window'][1] * 1e6:.1f} µs)")
    print("  peak force per layer (kN): " + " ".join(f"{f / 1e3:.1f}" for f in r["peak_force_per_layer"]))


def _cmd_paper(args):
    from .studies.paper import run_paper

    summary = run_paper(args.out, progress=_progress_lines(args))
    print(f"all studies done in {summary['wall_time_s']:.0f} s; figures and summary.json in {args.out}/")


def _cmd_design(args):
    from .studies.design import cli_summary, replot_study, run_study

    if args.replot:
        print(f"redrew {replot_study(args.study, args.out)}")
        return
    summary = run_study(args.study, args.out, resume=args.resume,
                        progress=_progress_lines(args))
    out = cli_summary(summary)
    if args.json:
        _emit(out, True, "")
        return
    print(f"design study {summary['study']} ({summary['kind']}), {summary['iterations']} iterations, "
          f"{summary['wall_time']:.0f} s")
    for name, value in summary["hard_objectives"].items():
        shown = "the run left the contact law's range" if value is None else f"{value:.6g}"
        print(f"  {name:<24s} hard objective {shown}")
    for name, row in out.get("gradient_free", {}).items():
        print(f"  {name:<24s} best hard objective {row['best']:.6g} ({row['simulations']} simulations, "
              f"{row['seconds']:.0f} s)")
    if "robustness" in out:
        print("  robustness (spread over speed +-20 %, impact +-1 sphere, dt/2): "
              + ", ".join(f"{k} {v:.4g}" for k, v in out["robustness"]["spread"].items()))


def _cmd_kernel_variant(args):
    from pathlib import Path

    from . import _kernel
    from ._bench import kernel_variant

    if not _kernel.available():
        raise _UsageError(f"bench --kernel-variant: the compiled bond kernel is not available here: {_kernel.status()}")
    rows = kernel_variant(args.kernel_variant, flags=args.kernel_flags.split(), quick=args.quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "kernel_variant.json").write_text(json.dumps(dict(source=str(args.kernel_variant),
                                                             flags=args.kernel_flags, rows=rows), indent=1))
    if args.json:
        _emit(dict(rows=rows), True, "")
        return
    print(f"{'scene':<30s} {'case':<58s} {'kernel us':>10s} {'variant us':>10s} {'ratio':>6s} {'max rel diff':>12s}")
    for row in rows:
        times = f"{row['kernel_seconds_per_step'] * 1e6:10.2f} {row['variant_seconds_per_step'] * 1e6:10.2f}"
        print(f"{row['scene']:<30s} {row['case'][:58]:<58s} {times} {row['ratio']:6.3f} "
              f"{row['max_relative_difference']:12.1e}")
    print(f"ratio: variant / kernel, each its least of nine rounds timed in turn; kernel_variant.json in {out}/")


def _cmd_bench(args):
    from ._bench import run_bench

    if args.kernel_variant is not None:
        if args.only is not None:
            raise _UsageError("bench: --only and --kernel-variant: give one (the variant runs its own scenes)")
        return _cmd_kernel_variant(args)
    sections = None if args.only is None else [name.strip() for name in args.only.split(",") if name.strip()]
    report = run_bench(args.out, quick=args.quick, sections=sections, progress=_progress_lines(args))
    if args.json:
        _emit({k: report[k] for k in ("work_precision_summary", "cost_exponents", "specialisation", "peers",
                                      "gradients", "batching", "step_cost", "progress_cost", "wave_front_window",
                                      "wall_time_s",
                                      "section_wall_time_s")
               if k in report}, True, "")
        return
    took = sum(report["section_wall_time_s"][name] for name in (sections or report["section_wall_time_s"]))
    print(f"benchmarks done in {took:.0f} s; bench.json and figures in {args.out}/")
    for key, row in report.get("work_precision_summary", {}).items():
        print(f"  {key:<28s} order {row['observed_order']:.2f}, error at default dt {row['error_at_default_dt']:.2e}")
    for row in report.get("step_cost", []):
        print(f"  {row['scene']}, {row['case']}: {row['seconds_per_step'] * 1e6:.1f} us/step "
              f"({row['ratio_to_stencil']:.1f}x the bare stencil), {row['fusions_per_step']} fusions and "
              f"{row.get('thunks_per_step', '?')} thunks per step, compile {row['compile_s']:.1f} s")
    for row in report.get("progress_cost", []):
        print(f"  progress reports on/off, {row['scene']}: {row['ratio_on_to_off']:.3f}x "
              f"({row['seconds_per_step_on'] * 1e6:.1f} vs {row['seconds_per_step_off'] * 1e6:.1f} us/step)")
    for name, row in report.get("specialisation", {}).items():
        print(f"  {name:<56s} {row['speedup']:.2f}x")
    if "wave_front_window" in report:
        window = report["wave_front_window"]
        print(f"  wave-front window ({window['particles']}-bead chain): {window['speedup']:.2f}x "
              f"({window['speedup_with_compile']:.2f}x with compile)")
    if "stability" in report:
        for label, row in report["stability"]["limits"].items():
            print(f"  {label}: stable to {row['stable_over_estimate']:.2f}x the estimated RK4 limit, "
                  f"energy within 1e-3 to {row['accurate_over_estimate']:.2f}x")
        for row in report["stability"]["energy_drift"]:
            print(f"  energy drift, {row['steps']:.0e} steps, {row['law']} {row['integrator']} {row['dtype']}: "
                  f"{row['max_drift']:.1e}")
    if "peers" in report:
        peers = report["peers"]
        print(f"  speed-up over plain NumPy (Hertz chain): {peers['speedup_over_numpy']:.1f}x")
        if isinstance(peers["lammps"], str):
            print(f"  {peers['lammps']}")
        else:
            for row in peers["lammps"]:
                print(f"  LAMMPS, {row['scene']}: Verlet runs agree to {row['verlet_agreement_with_lammps']:.1e}; "
                      f"gcjax RK4 {row['speedup_over_lammps_at_equal_error']:.1f}x faster at equal error, "
                      f"{row['speedup_over_lammps_same_dt']:.2f}x at the same dt")


def _parser():
    parser = _Parser(prog="gcjax", description="Impacts on elastic-plastic granular crystals (SI units).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("contact", help="per-contact parameters of the Burgoyne-Daraio law")
    p.add_argument("material", help="ss440c, ss302, al2017 or brass260 (case-insensitive)")
    p.add_argument("material2", nargs="?", default=None, help="second material (default: the first)")
    p.add_argument("--radius", type=_positive_float("--radius"), default=3.175e-3, help="m (default 3.175e-3)")
    p.add_argument("--radius2", type=_positive_float("--radius2"), default=None, help="m (default: --radius)")
    p.add_argument("--plot", metavar="FILE.png", help="write the force-displacement curve (seed Fig. 1a)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=_cmd_contact)

    p = sub.add_parser("collide", help="head-on collision of two spheres or of a sphere on a flat")
    p.add_argument("material")
    p.add_argument("material2", nargs="?", default=None)
    p.add_argument("--velocity", type=_positive_float("--velocity"), required=True,
                   help="relative approach speed, m/s")
    p.add_argument("--law", choices=("plastic", "hertz"), default="plastic")
    p.add_argument("--wall", action="store_true", help="sphere of MATERIAL on a fixed rigid flat")
    p.add_argument("--radius", type=_positive_float("--radius"), default=3.175e-3)
    p.add_argument("--radius2", type=_positive_float("--radius2"), default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_collide)

    p = sub.add_parser("wavespeed", help="the seed's wave-speed measurement (sections 2, 4.2)")
    p.add_argument("--dim", type=int, choices=(1, 2, 3), required=True)
    p.add_argument("--material", help="a Table-1 material, or give --density, --youngs-modulus, --yield-stress")
    p.add_argument("--density", type=_positive_float("--density"), help="kg/m^3")
    p.add_argument("--youngs-modulus", type=_positive_float("--youngs-modulus"), help="Pa")
    p.add_argument("--yield-stress", type=_positive_float("--yield-stress"), help="Pa")
    p.add_argument("--poisson", type=float, default=0.3)
    p.add_argument("--law", choices=("plastic", "hertz"), default="plastic")
    p.add_argument("--layers", type=int, default=50)
    p.add_argument("--width", type=int, default=None, help="2D: spheres per row (5); 3D: cell nx (3)")
    p.add_argument("--orientation", choices=("hcp", "rows_normal", "basal_normal", "fcc111", "fcc100"), default="hcp",
                   help="hcp: the seed's crystal (2D rows, 3D HCP basal planes parallel to the face); 2D rows_normal: "
                        "close-packed rows along the drive; 3D basal_normal: HCP (11-20) face; 3D fcc111, fcc100: "
                        "FCC with that face normal to the drive")
    p.add_argument("--full-cell", action="store_true",
                   help="simulate the whole periodic cell (default: one particle per layer, the same plane wave)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_wavespeed)

    p = sub.add_parser("sweep", help="seed Fig. 3a-b: wave speed against density and yield stress (all by default)")
    p.add_argument("--dim", type=int, choices=(1, 2, 3), nargs="+", default=[1, 2, 3],
                   help="dimensions (default: 1 2 3; one compiled program per dimension)")
    p.add_argument("--vary", choices=("density", "yield"), nargs="+", default=["density", "yield"],
                   help="varied quantities (default: both)")
    p.add_argument("--layers", type=int, default=50)
    p.add_argument("--full-cell", action="store_true",
                   help="simulate the whole periodic cell (default: one particle per layer, the same plane wave)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_sweep)

    p = sub.add_parser("droptower", help="seed Fig. 2: two HCP layers struck by a 2.3 kg flat")
    p.add_argument("--material", default="brass260")
    p.add_argument("--velocity", type=_positive_float("--velocity"), default=3.0, help="m/s")
    p.add_argument("--law", choices=("plastic", "hertz"), default="plastic")
    p.add_argument("--all", action="store_true",
                   help="the seed's eight cases (2 materials x 3, 4 m/s x plastic, hertz): fig2_drop_tower.png "
                        "and drop_tower.json under --out")
    p.add_argument("--cells", type=_tip_fits, default=None,
                   help="spheres a side (default: the converged extent, gcjax.studies.droptower.CELLS)")
    p.add_argument("--extent", action="store_true",
                   help="grow the sample through droptower.EXTENTS until the peak force and rebound speed "
                        "change by < 1 %%; writes drop_tower_extent.png/.json under --out "
                        "(drop_tower_extent_friction.* with --friction)")
    p.add_argument("--sizes", type=_tip_fits, nargs="+", default=None,
                   help="--extent: the sizes (spheres a side) to grow through (default: droptower.EXTENTS)")
    p.add_argument("--orientation", choices=("hcp", "fcc100", "basal_normal"), default="hcp",
                   help="the sample: two close-packed layers (the seed's; FCC (111) is the same), two square FCC "
                        "(100) layers, or three layers of HCP with its basal plane normal to the face")
    p.add_argument("--orientations", action="store_true",
                   help="every orientation: drop_tower_orientation.png/.json under --out")
    p.add_argument("--friction", type=float, default=None,
                   help="Coulomb coefficient of every contact, tip and base included (default: frictionless)")
    p.add_argument("--out", default="results/drop_tower")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_droptower)

    p = sub.add_parser("oblique", help="oblique sphere impacts on a 2D crystal against the impact angle")
    p.add_argument("--angles", type=float, nargs="+", default=[0.0, 15.0, 30.0, 45.0, 60.0],
                   help="degrees from the surface normal, each in [0, 90)")
    p.add_argument("--velocity", type=_positive_float("--velocity"), default=5.0, help="m/s")
    p.add_argument("--friction", type=float, default=None,
                   help="Coulomb coefficient of every contact (default: frictionless); writes oblique_friction.*")
    p.add_argument("--out", default="results/oblique")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_oblique)

    p = sub.add_parser("friction", help="oblique sphere-flat and sphere-sphere impacts with friction, against "
                                        "LAMMPS (Hertz + Mindlin)")
    p.add_argument("--angles", nargs="+", type=float, default=[10.0, 20.0, 30.0, 40.0, 50.0, 60.0],
                   help="impact angles from the normal, degrees")
    p.add_argument("--material", default="ss440c")
    p.add_argument("--velocity", type=_positive_float("--velocity"), default=1.0, help="impact speed, m/s")
    p.add_argument("--coefficient", type=float, default=0.3, help="Coulomb friction coefficient mu")
    p.add_argument("--hertz-only", action="store_true", help="skip the plastic-law runs")
    p.add_argument("--out", default="results/friction")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_friction)

    p = sub.add_parser("speeds", help="the impact speed at which the contact law's range check stops a run, per "
                                      "material")
    p.add_argument("--materials", nargs="+", default=["ss440c", "ss302", "al2017", "brass260"])
    p.add_argument("--law", choices=("plastic", "hertz"), default="plastic")
    p.add_argument("--tolerance", type=_positive_float("--tolerance"), default=0.01,
                   help="relative width of the bracket on the stop speed")
    p.add_argument("--out", default="results/speeds")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_speeds)

    p = sub.add_parser("orientation", help="the plane-wave speed through crystals cut on other planes (FCC (111), "
                                           "(100)) against the scaling")
    p.add_argument("--material", default="ss302")
    p.add_argument("--law", choices=("plastic", "hertz"), default="plastic")
    p.add_argument("--out", default="results/orientation")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_orientation)

    p = sub.add_parser("guide", help="seed Fig. 4: the 30 degree stripe guide")
    p.add_argument("--law", choices=("plastic", "hertz"), default="plastic")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_guide)

    p = sub.add_parser("paper", help="run every study of the seed and write figures and summary.json")
    p.add_argument("--out", default="results/paper")
    p.set_defaults(run=_cmd_paper)

    p = sub.add_parser("design", help="optimise a material layout (a study file in design/)")
    p.add_argument("study")
    p.add_argument("--out", default=None, help="output folder (default: results/ beside the study file)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in the output folder")
    p.add_argument("--replot", action="store_true",
                   help="only redraw design.png from the output folder's result.json and history.json")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_design)

    from ._bench import SECTIONS

    p = sub.add_parser("bench", help="benchmarks: speed against error, step cost, gradients, scaling, peers")
    p.add_argument("--quick", action="store_true",
                   help="smaller sizes (all sections in 2.5-5 minutes here, the VM's fast and slow spells)")
    p.add_argument("--out", default="results/bench")
    p.add_argument("--only", default=None, metavar="SECTION[,SECTION]",
                   help=f"run only these sections ({', '.join(SECTIONS)}), merged into an existing bench.json")
    p.add_argument("--kernel-variant", default=None, metavar="FILE",
                   help="instead of the sections: time a changed copy of gcjax/_bonds.cc against the kernel in one "
                        "process (step-cost scenes; --quick: the 100-sphere crystals) and write kernel_variant.json")
    p.add_argument("--kernel-flags", default="", metavar="FLAGS",
                   help="with --kernel-variant: compiler flags added to the kernel's for the variant's build")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=_cmd_bench)

    p = sub.add_parser("run", help="run a scene file (TOML; format in the README)")
    p.add_argument("scene")
    p.add_argument("--out", help="output folder (default results/<scene name>)")
    p.add_argument("--frames", choices=("extxyz", "vtk"), default=None,
                   help="also write the stored frames for OVITO (extxyz, via ase) or ParaView (vtk: .vtu + .pvd, "
                        "via meshio); about 100 frames unless the scene sets [observe] frames_every")
    p.add_argument("--movie", action="store_true", help="also write movie.gif, the crystal coloured by contact force")
    p.set_defaults(run=_cmd_run)
    for command in sub.choices.values():
        command.add_argument("--quiet", action="store_true", help="no progress bars or progress lines (stderr)")
    return parser


CACHE_MAX_BYTES = 2 ** 30  # the least recently used programs go beyond this (JAX's LRU eviction)


def compilation_cache_dir(*, measuring: bool = False) -> str | None:
    """Where the CLI keeps JAX's persistent compilation cache, so that a repeated command does not compile
    again (measured: a 3D rollout's compile 2.2 s -> 0.36 s on the second run; ``gcjax run`` of the drop tower
    12.9 -> 9.6 s): ``$GCJAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/gcjax/jax`` (``~/.cache/gcjax/jax``);
    ``GCJAX_CACHE=0`` turns it off (None). ``measuring`` (``gcjax bench``, which reports compile times): off
    unless ``GCJAX_CACHE=1`` or ``GCJAX_CACHE_DIR`` asks for it."""
    if os.environ.get("GCJAX_CACHE_DIR"):
        return os.environ["GCJAX_CACHE_DIR"]
    switch = os.environ.get("GCJAX_CACHE", "")
    if switch == "0" or (measuring and not switch):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "gcjax", "jax")


def _enable_compilation_cache(*, measuring: bool = False) -> None:
    """Point JAX's persistent compilation cache at :func:`compilation_cache_dir` (capped at
    ``CACHE_MAX_BYTES``). jaxlib 0.10 on CPUs with AVX-512 logs two spurious ERROR lines ("could lead to
    SIGILL") for every program it loads from the cache, because it takes LLVM's tuning flags
    ``+prefer-no-gather/+prefer-no-scatter`` for required CPU features (jax issue 38445, openxla issue
    44565; the program is the one compiled on this machine), so while the cache is on XLA's C++ log shows
    only fatal messages, unless ``TF_CPP_MIN_LOG_LEVEL=0`` asks for every message (jax itself sets it to 1)."""
    path = compilation_cache_dir(measuring=measuring)
    if path is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)  # every rollout worth keeping
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    if os.environ.get("TF_CPP_MIN_LOG_LEVEL") != "0":
        try:
            from jax._src.lib import utils  # the setter behind jax_logging_level, for the C++ log alone

            utils.absl_set_min_log_level(3)
        except (ImportError, AttributeError):  # another jaxlib: its lines show, nothing else changes
            pass


def _run(args) -> None:
    import warnings

    from ._progress import set_progress
    from ._simulate import use_host_cores

    use_host_cores()  # one XLA device per core, before the first computation: batches use both
    _enable_compilation_cache(measuring=args.run is _cmd_bench)
    with warnings.catch_warnings():  # restores the warning display and the progress setting afterwards
        warnings.showwarning = _show_warning
        set_progress(False if args.quiet else None)
        try:
            args.run(args)
        finally:
            set_progress(None)


def main(argv=None) -> int:
    try:
        _run(_parser().parse_args(argv))
    except _UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except (ValueError, KeyError, FileNotFoundError) as error:
        print(f"gcjax: error: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:  # SimulationError, OptimizationError: a run that stopped, one line
        from ._design import OptimizationError
        from ._rollout import SimulationError

        if not isinstance(error, (SimulationError, OptimizationError)):
            raise
        print(f"gcjax: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
