"""Figures (matplotlib only here): every function writes a file and closes its figure. The backend is
matplotlib's choice (Agg on a machine without a display; a notebook's inline backend is left alone)."""

from __future__ import annotations

import matplotlib
import matplotlib.ticker
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["plot_contact_curve"]


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_contact_curve(params, path, *, title: str = ""):
    """Force-displacement curve like seed Fig. 1a: plastic loading to 2 delta_p, unloading, and Hertz."""
    from ._contact import hertz_force, loading_force, unloading_curve

    import jax.numpy as jnp

    delta_max = 2.0 * float(params.delta_p)
    delta = np.linspace(0.0, delta_max, 800)
    load = np.asarray(loading_force(jnp.asarray(delta), params))
    force_max = float(loading_force(jnp.asarray(delta_max), params))
    k_un, delta_r = (float(x) for x in unloading_curve(jnp.asarray(delta_max), jnp.asarray(force_max), params))
    unload_delta = np.linspace(max(delta_r, 0.0), delta_max, 400)
    unload = k_un * np.maximum(unload_delta - delta_r, 0.0) ** 1.5
    hertz_delta = delta[np.asarray(hertz_force(jnp.asarray(delta), params)) <= 1.5 * force_max]
    fig, ax = plt.subplots(figsize=(6, 4.2))
    um = 1e6
    ax.plot(delta * um, load, color="tab:blue", label="elastic-plastic loading (seed Eq. 3 with pi)")
    ax.plot(unload_delta * um, unload, color="tab:blue", ls="--", label="elastic unloading / reloading")
    ax.plot(hertz_delta * um, np.asarray(hertz_force(jnp.asarray(hertz_delta), params)), color="tab:green",
            label="Hertz (elastic)")
    for x, name in ((float(params.delta_y), r"$\delta_y$"), (float(params.delta_p), r"$\delta_p$")):
        ax.axvline(x * um, color="grey", ls=":", lw=1)
        ax.text(x * um, 0.55 * force_max, " " + name, ha="left", va="center", color="grey")
    ax.set_xlabel(r"overlap $\delta$ (µm)")
    ax.set_ylabel("contact force F (N)")
    ax.set_ylim(0, 1.15 * force_max)
    ax.set_title(title or "Burgoyne-Daraio contact law")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_crystal(lattice, values, path, *, title: str = "", label: str = "peak contact force (N)"):
    """Crystal coloured by a per-particle value: side view (x-z); for 3D the top layer seen from above beneath it,
    on the same x axis."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    values = np.asarray(values, float)
    pos, radius = lattice.positions * 1e3, lattice.radius * 1e3
    three_d = lattice.dimension == 3
    if three_d:  # the side view above the top view, sharing x, each as tall as its extent, so that neither
        # squeezes the other or its labels (side by side, a two-layer drop tower's side view was a strip under its
        # title, its axis label over the top view's)
        extent = np.ptp(pos, axis=0) + 3.0 * radius.max()
        heights = [extent[2], extent[1]]
        # the axes 5.6 inches wide (the colour bar and labels 1.9 more) and as tall as that makes them, at most
        # 8.4 (a tall crystal's then narrower)
        axes_width = min(5.6, 8.4 * extent[0] / sum(heights))
        size = (max(4.5, axes_width + 1.9), axes_width * sum(heights) / extent[0] + 1.6)
        fig, axes = plt.subplots(2, 1, figsize=size, sharex=True, squeeze=False, layout="constrained",
                                 gridspec_kw=dict(height_ratios=heights))
        axes = axes.T
    else:
        fig, axes = plt.subplots(1, 1, figsize=(6, 5.5), squeeze=False)
    vmax = max(float(np.nanmax(values)), 1e-30) if values.size else 1.0
    order = np.argsort(values)  # the largest values drawn last (on top) in projections
    views = [("z (mm)", 0, 2, order)]
    if three_d:
        top = np.flatnonzero(lattice.layer == 0)
        views.append(("y (mm)", 0, 1, top[np.argsort(values[top])]))
    for ax, (yl, a, b, idx) in zip(axes[0], views):
        patches = [Circle((pos[k, a], pos[k, b]), radius[k]) for k in idx]
        collection = PatchCollection(patches, cmap="inferno", edgecolor="0.3", linewidth=0.3)
        collection.set_array(values[idx])
        collection.set_clim(0.0, vmax)
        ax.add_collection(collection)
        ax.set_xlim(pos[:, a].min() - 1.5 * radius.max(), pos[:, a].max() + 1.5 * radius.max())
        ax.set_ylim(pos[:, b].min() - 1.5 * radius.max(), pos[:, b].max() + 1.5 * radius.max())
        ax.set_aspect("equal")
        ax.set_ylabel(yl)
    axes[0][-1].set_xlabel("x (mm)")
    if lattice.dimension == 1:  # one sphere wide: one tick, not three overlapping ones
        axes[0][0].set_xticks([float(np.round(pos[:, 0].mean(), 1))])
    axes[0][0].set_title(title or "peak contact force")
    if three_d:
        axes[0][1].set_title("top layer (impacted face)")
    fig.colorbar(collection, ax=axes[0].tolist(), label=label, shrink=0.8 if not three_d else 1.0)
    fig.savefig(path, dpi=130, bbox_inches="tight")  # no label clipped whatever the crystal's proportions
    plt.close(fig)
    return path


def plot_flat_force(times, force, names, path, *, title: str = "force on the flats"):
    """Force on each flat versus time (seed Fig. 2 style), kN against µs."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, name in enumerate(names):
        ax.plot(np.asarray(times) * 1e6, np.asarray(force)[:, k] / 1e3, label=name)
    ax.set_xlabel("time (µs)")
    ax.set_ylabel("force (kN)")
    ax.set_title(title)
    ax.legend()
    return _save(fig, path)


def _discs(ax, centres, radii, **style):
    """Circles of ``radii`` at ``centres`` (K, 2), in data units, as one collection (no patch per circle)."""
    from matplotlib.collections import EllipseCollection

    diameters = 2.0 * np.asarray(radii)
    return EllipseCollection(diameters, diameters, np.zeros_like(diameters), units="xy", offsets=centres,
                             offset_transform=ax.transData, **style)


def _guide_frame(result, frame, vmax_force):
    """What a Fig. 4 panel shows at ``frame``: sphere centres (K, 2) in mm (x, z), their colours (dark SS440c,
    light Al2017, tinted red by contact force), the velocity lines (K, 2, 2) scaled by the frame's largest speed,
    and the axis limits."""
    lat = result["lattice"]
    pos = (lat.positions + result["frame_displacement"][frame])[:, [0, 2]] * 1e3
    r = lat.radius.max() * 1e3
    base = np.where(result["layout"][:, None] == 0, np.array([0.35, 0.35, 0.4]), np.array([0.85, 0.85, 0.88]))
    level = 0.8 * np.clip(result["frame_force"][frame] / max(vmax_force, 1e-30), 0.0, 1.0)[:, None]
    colours = (1 - level) * base + level * np.array([0.95, 0.35, 0.3])
    v = result["frame_velocity"][frame][:, [0, 2]]
    scale = 1.8 * r / max(float(np.linalg.norm(v, axis=1).max()), 1e-30)
    segments = np.stack([pos, pos + v * scale], axis=1)
    limits = (pos[:, 0].min() - 2 * r, pos[:, 0].max() + 2 * r), (pos[:, 1].min() - 2 * r, pos[:, 1].max() + 2 * r)
    return pos, colours, segments, limits


def _guide_axes(ax, result, frame, *, vmax_force, title):
    """One Fig. 4 panel (:func:`_guide_frame`): the spheres, and the velocity lines red (steel) or blue
    (aluminium) over a white halo (a wider white collection below them; per-line path effects would make Agg
    draw each segment on its own, 3/4 of a GIF's rendering time). Returns the artists that
    :func:`_update_guide_axes` moves."""
    from matplotlib.collections import LineCollection

    pos, colours, segments, limits = _guide_frame(result, frame, vmax_force)
    discs = ax.add_collection(_discs(ax, pos, result["lattice"].radius * 1e3, facecolors=colours, edgecolors="0.2",
                                     linewidths=0.3))
    halo = ax.add_collection(LineCollection(segments, colors="white", linewidths=3))
    lines = ax.add_collection(LineCollection(segments, linewidths=1.6,
                                             colors=np.where(result["layout"][:, None] == 0, [[0.6, 0, 0, 1]],
                                                             [[0.0, 0.2, 1.0, 1]])))
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)
    return discs, halo, lines


def _update_guide_axes(ax, artists, result, frame, *, vmax_force, title):
    """:func:`_guide_axes`'s panel moved to ``frame`` in place (the animation's frames)."""
    discs, halo, lines = artists
    pos, colours, segments, limits = _guide_frame(result, frame, vmax_force)
    discs.set_offsets(pos)
    discs.set_facecolor(colours)
    halo.set_segments(segments)
    lines.set_segments(segments)
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_title(title, fontsize=9)


def plot_guide(results, path, *, times_us=(40, 70, 100)):
    """Seed Fig. 4 (a), (b): the guide at a few times for each law, and (c) peak force maps."""
    fig, axes = plt.subplots(len(results), len(times_us) + 1, figsize=(3.2 * (len(times_us) + 1), 5.2 * len(results)),
                             squeeze=False)
    for row, result in zip(axes, results):
        vmax = float(np.max(result["frame_force"]))
        for ax, t in zip(row[:-1], times_us):
            frame = int(np.argmin(np.abs(result["frame_time"] * 1e6 - t)))
            _guide_axes(ax, result, frame, vmax_force=vmax,
                        title=f"{result['law']}: t = {result['frame_time'][frame] * 1e6:.0f} µs")
        ax = row[-1]
        lat = result["lattice"]
        sc = ax.scatter(lat.positions[:, 0] * 1e3, lat.positions[:, 2] * 1e3, c=result["peak_force"] / 1e3,
                        s=55, cmap="inferno", edgecolors=np.where(result["layout"] == 0, "0.1", "0.7"))
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{result['law']}: peak force, angle {result['velocity_angle_deg']:.1f}°", fontsize=9)
        fig.colorbar(sc, ax=ax, label="kN", shrink=0.6)
    return _save(fig, path)


def _write_gif(fig, update, count, path, *, fps: int, dpi: float | None = None):
    """Animated GIF of ``count`` frames, ``update(k)`` setting ``fig`` to frame k: one canvas draw a frame, and each
    frame reduced to its own 256 colours by Pillow's fast octree. For the guide's 133 frames: 3.4 against ~10 s with
    matplotlib's ``PillowWriter``, which draws every frame twice (the animation's draw, then the writer's) and
    reduces the colours by median cut (23 against 4 ms a frame)."""
    from PIL import Image

    if dpi is not None:
        fig.set_dpi(dpi)
    frames = []
    for k in range(count):
        update(k)
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
        frames.append(Image.fromarray(rgb).quantize(method=Image.Quantize.FASTOCTREE))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    plt.close(fig)
    return path


def animate_guide(result, path, *, fps: int = 12):
    """Animated GIF of one guide run."""
    fig, ax = plt.subplots(figsize=(4, 6))
    vmax = float(np.max(result["frame_force"]))

    def title(frame):
        return f"{result['law']}: t = {result['frame_time'][frame] * 1e6:.0f} µs"

    artists = _guide_axes(ax, result, 0, vmax_force=vmax, title=title(0))

    def draw(frame):
        _update_guide_axes(ax, artists, result, frame, vmax_force=vmax, title=title(frame))

    return _write_gif(fig, draw, len(result["frame_time"]), path, fps=fps)


def animate_frames(result, path, *, title: str = "", fps: int = 12, dpi: int = 80):
    """Animated GIF of the stored frames of a :class:`gcjax.SimulationResult`: the crystal seen from the
    side (x-z; in 3D every sphere projected, the most loaded drawn on top), each sphere coloured by the sum
    of the contact-force magnitudes on it at that frame (one colour scale for the whole run)."""
    from ._export import frame_fields

    times, fields = frame_fields(result)
    lat = result.scene.lattice
    radius = lat.radius * 1e3
    vmax = max(max(float(f["contact_force"].max()) for f in fields), 1e-30)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    pos = lat.positions * 1e3
    ax.set_xlim(pos[:, 0].min() - 1.5 * radius.max(), pos[:, 0].max() + 1.5 * radius.max())
    ax.set_ylim(pos[:, 2].min() - 1.5 * radius.max(), pos[:, 2].max() + 1.5 * radius.max())
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    norm = matplotlib.colors.Normalize(0.0, vmax)
    fig.colorbar(matplotlib.cm.ScalarMappable(norm, "inferno"), ax=ax, label="contact force on the sphere (N)",
                 shrink=0.8)
    drawn = []

    def draw(k):
        force = fields[k]["contact_force"]
        order = np.argsort(force)
        centre = fields[k]["position"] * 1e3
        collection = _discs(ax, centre[order][:, [0, 2]], radius[order], cmap="inferno", norm=norm, edgecolors="0.3",
                            linewidths=0.3)
        collection.set_array(force[order])
        while drawn:
            drawn.pop().remove()
        drawn.append(ax.add_collection(collection))
        ax.set_title(f"{title}  t = {times[k] * 1e6:.1f} µs".strip())

    return _write_gif(fig, draw, len(times), path, fps=fps, dpi=dpi)


_DIM_COLOURS = {1: "tab:blue", 2: "tab:orange", 3: "tab:purple"}


def plot_sweep(results, path, *, vary: str):
    """Seed Fig. 3a/3b: speed against density or K per dimension with the power-law fit (solid) and
    the 1D fit scaled by A = 3/(2 sqrt 2), 2/sqrt 3 (dashed)."""
    fig, ax = plt.subplots(figsize=(6, 4.3))
    one = next((r for r in results if r["dim"] == 1), None)
    for r in results:
        x = r["values"] if vary == "density" else r["stiffness"]
        grid = np.geomspace(x.min(), x.max(), 100)
        colour = _DIM_COLOURS[r["dim"]]
        ax.plot(x, r["speeds"], "o", color=colour, label=f"{r['dim']}D: a = {r['exponent']:.3f} ± {r['exponent_error']:.3f}")
        ax.plot(grid, r["prefactor"] * grid ** r["exponent"], "-", color=colour, lw=1)
        if one is not None and r["dim"] > 1:
            ax.plot(grid, r["geometry_factor"] * one["prefactor"] * grid ** one["exponent"], "--", color=colour, lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("density (kg/m³)" if vary == "density" else "linear stiffness K (N/m)")
    ax.set_ylabel("wave speed, layers 5-25 (m/s)")
    ax.set_title("V ∝ ρ^a" if vary == "density" else "V ∝ K^a" + "   (dashed: 1D fit × A)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_real_materials(results, path, *, normalized: bool):
    """Seed Fig. 3c/3d: local speed layer by layer per material and dimension (raw or Eq. 5)."""
    dims = [d for d in (1, 2, 3) if d in results]
    fig, axes = plt.subplots(1, len(dims), figsize=(4.2 * len(dims), 3.8), sharey=True, squeeze=False)
    key = "normalized_local_speeds" if normalized else "local_speeds"
    for ax, dim in zip(axes[0], dims):
        for label, r in results[dim].items():
            ax.plot(np.arange(1, len(r[key]) + 1), r[key], "-" if "/" not in label else "--", label=label, lw=1.2)
        ax.set_xlim(1, 30)
        ax.axvspan(5, 25, color="0.92", zorder=0)
        ax.set_xlabel("layer")
        ax.set_title(f"{dim}D")
    axes[0][0].set_ylabel("V / (A sqrt(K/(R ρ)))" if normalized else "local speed (m/s)")
    if normalized:
        axes[0][0].set_ylim(0.7, 1.2)
    else:
        axes[0][0].set_ylim(0, 2000)
    axes[0][-1].legend(fontsize=7)
    return _save(fig, path)


def plot_drop_tower(results, path):
    """Seed Fig. 2: force on the impactor against time; plastic solid, Hertz dashed."""
    materials = sorted({r["material"] for r in results})
    fig, axes = plt.subplots(1, len(materials), figsize=(5.2 * len(materials), 3.8), squeeze=False, sharey=True)
    colours = {3.0: "tab:blue", 4.0: "tab:red"}
    for ax, name in zip(axes[0], materials):
        for r in results:
            if r["material"] != name:
                continue
            ax.plot(r["time"] * 1e6, r["force"] / 1e3, "-" if r["law"] == "plastic" else "--",
                    color=colours.get(r["velocity"], "k"), label=f"{r['velocity']:g} m/s, {r['law']}")
        ax.set_xlabel("time (µs)")
        ax.set_title(name)
        ax.legend(fontsize=8)
    last = max(r["time"][np.flatnonzero(r["force"] > 0.01 * r["force"].max())[-1]] for r in results)
    for ax in axes[0]:
        ax.set_xlim(0, 1.15e6 * last)
    axes[0][0].set_ylabel("force on the impactor (kN)")
    return _save(fig, path)


def _draw_layout(ax, lattice, layout, materials, title):
    """The spheres of ``lattice`` coloured by material index (one colour per candidate material); of a 3D
    crystal, the section |y - y_last| < 0.8 R through the last particle (the striker, if any)."""
    from matplotlib.collections import PatchCollection
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Circle

    pos, r, layout = lattice.positions * 1e3, lattice.radius * 1e3, np.asarray(layout)
    if lattice.dimension == 3:
        section = np.abs(pos[:, 1] - pos[-1, 1]) < 0.8 * r
        pos, r, layout = pos[section], r[section], layout[section]
        title = f"{title}\nsection y = {pos[-1, 1]:.1f} mm"
    horizontal, vertical = 0, 2  # x across, z (the drive axis) up; a chain is a column
    cmap = ListedColormap(["0.25", "0.85", "tab:orange", "tab:cyan"][: len(materials)])
    patches = PatchCollection([Circle((p[horizontal], p[vertical]), rr) for p, rr in zip(pos, r)], cmap=cmap,
                              edgecolor="0.3", linewidth=0.3)
    patches.set_array(np.asarray(layout, float))
    patches.set_clim(-0.5, len(materials) - 0.5)
    ax.add_collection(patches)
    ax.set_xlim(pos[:, horizontal].min() - 2 * r.max(), pos[:, horizontal].max() + 2 * r.max())
    ax.set_ylim(pos[:, vertical].min() - 2 * r.max(), pos[:, vertical].max() + 2 * r.max())
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_ylabel("z (mm)")
    if lattice.kind == "chain":  # every bead at x = 0
        ax.set_xticks([])
    else:
        ax.set_xlabel("x (mm)")
    bar = ax.figure.colorbar(patches, ax=ax, ticks=range(len(materials)), shrink=0.7)
    bar.ax.set_yticklabels(materials)


def plot_design(lattice, layout, history, hard, path, *, materials, title=""):
    """A design study at a glance: the hard layout, the objective history, and the hard objectives."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), gridspec_kw=dict(width_ratios=[1.1, 1, 1.2]))
    _draw_layout(axes[0], lattice, layout, materials, f"{title}: optimised layout")
    axes[1].plot([h["iteration"] for h in history], [h["objective"] for h in history], "o-")
    axes[1].set_xlabel("iteration")
    axes[1].xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    axes[1].set_ylabel("soft objective")
    axes[1].set_title("optimisation")
    names = [n if hard[n] is not None else f"{n} (run left the law's range)" for n in hard]
    axes[2].barh(names, [hard[n] if hard[n] is not None else 0.0 for n in hard],
                 color=["tab:green"] + ["0.6"] * (len(names) - 1))
    axes[2].invert_yaxis()
    _value_labels(axes[2], [hard[n] for n in hard])
    axes[2].set_xlabel("objective, hard materials, exact law\n(lower is better)")
    return _save(fig, path)


def _value_labels(ax, values):
    """Each horizontal bar's value beyond its end (bars that differ by less than a bar's width stay readable);
    the x range widened to hold the labels."""
    for k, value in enumerate(values):
        if value is not None:
            ax.annotate(f"{value:.5g}", (value, k), xytext=(3 if value >= 0 else -3, 0), textcoords="offset points",
                        va="center", ha="left" if value >= 0 else "right", fontsize=8)
    shown = [v for v in values if v is not None]
    if shown:
        low, high = min(min(shown), 0.0), max(max(shown), 0.0)
        ax.set_xlim(low - 0.2 * (high - low) * (low < 0), high + 0.15 * (high - low))


def _search_curves(ax, summary, history, *, against):
    """Best hard objective so far against wall time or simulations: gradient (multi-start Adam, then the
    polish), CMA-ES and random search; the baselines as horizontal lines."""
    starts = summary["starts"]
    best = np.minimum.accumulate([h["hard_best"] for h in history])
    x = [h["elapsed"] for h in history] if against == "seconds" else starts * np.arange(1, len(history) + 1)
    polish = summary.get("polish", [])
    if polish:
        x = list(x) + ([p["elapsed"] for p in polish] if against == "seconds" else
                       [x[-1] + summary.get("population", 16) * (k + 1) for k in range(len(polish))])
        best = np.minimum.accumulate(list(best) + [p["objective"] for p in polish])
    ax.step(x, best, where="post", color="tab:green", lw=2, label="gradient (Adam, starts, polish)")
    for name, colour in (("cma_es", "tab:purple"), ("random_search", "tab:brown")):
        trace = summary.get("gradient_free", {}).get(name, {}).get("trace", [])
        if trace:
            ax.step([t[against] for t in trace], [t["best"] for t in trace], where="post", color=colour,
                    label=name.replace("_", " ").replace("cma es", "CMA-ES"))
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # spans under two decades: no crowded labels
    hard = summary["hard_objectives"]
    feasible = {name: row["feasible"] for name, row in summary.get("metrics", {}).items()}
    shown = [n for n in hard if n != "optimised" and hard[n] is not None and feasible.get(n, True)]
    best = min(shown, key=lambda n: hard[n]) if shown else None
    for name in shown:
        if name in ("uniform SS440c", "30 deg stripes", best):
            ax.axhline(hard[name], color="0.5", lw=0.8, ls="--")
            ax.annotate(name, (ax.get_xlim()[0], hard[name]), fontsize=7, color="0.4", va="bottom")
    ax.set_xlabel("wall time, s (compilation included)" if against == "seconds" else
                  "simulations (a gradient counts one per start)")
    ax.set_ylabel("best hard objective (exact law)")
    ax.legend(fontsize=7)


def plot_search_design(scene, layout, history, summary, path):
    """A multi-start design study: the optimised layout, the convergence of every start, the gradient against
    CMA-ES and random search (wall time and simulations), and where the study has impact metrics the peak
    force along the base and the study's measure for every layout (else the hard objectives)."""
    from ._scene import flat_contacts

    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    where = "at 0 mm" if scene.lattice.kind == "chain" else "on top"
    _draw_layout(axes[0, 0], scene.lattice, layout, summary["materials"],
                 f"{summary['study']}: optimised layout\n(the striker {where})")
    ax = axes[0, 1]
    for k in range(summary["starts"]):
        ax.plot([h["iteration"] for h in history], [h["objectives"][k] for h in history], lw=1,
                label=f"start {k} (soft)")
    ax.plot([h["iteration"] for h in history], [h["hard_best"] for h in history], "k.-", lw=1.5,
            label="best hard projection")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective")
    ax.set_title("convergence (sharpness raised over the iterations)")
    ax.legend(fontsize=6)
    _search_curves(axes[0, 2], summary, history, against="seconds")
    axes[0, 2].set_title("gradient against gradient-free, same wall time")
    _search_curves(axes[1, 0], summary, history, against="simulations")
    if "metrics" not in summary or "base_peak_forces" not in summary["metrics"]["optimised"]:
        hard = summary["hard_objectives"]
        names = list(hard)
        for ax in axes[1, 1:]:
            ax.axis("off")
        ax = fig.add_subplot(2, 3, (5, 6))
        ax.barh(names, [hard[n] if hard[n] is not None else 0.0 for n in names],
                color=["tab:green"] + ["0.6"] * (len(names) - 1))
        ax.invert_yaxis()
        _value_labels(ax, [hard[n] for n in names])
        ax.set_xlabel("objective, hard materials, exact law (lower is better)")
        return _save(fig, path)
    particle, _, _ = flat_contacts(scene)
    positions = scene.lattice.positions
    radial = scene.lattice.dimension == 3  # a 3D plate: force against the distance from the impact axis
    x = (np.linalg.norm(positions[particle, :2] - positions[-1, :2], axis=1) if radial else positions[particle, 0]) * 1e3
    order = np.argsort(x)
    ax = axes[1, 1]
    for name, colour in (("optimised", "tab:green"), ("uniform SS440c", "k"), ("30 deg stripes", "tab:blue"),
                         ("30 deg slabs", "tab:blue"), ("uniform Al2017", "0.6")):
        row = summary["metrics"].get(name)
        if row is not None and row["base_peak_forces"] is not None:
            ax.plot(x[order], np.asarray(row["base_peak_forces"])[order], "." if radial else ".-", color=colour,
                    label=name)
    ax.axvline(0.0 if radial else positions[-1, 0] * 1e3, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("distance of the base sphere from the impact axis, mm" if radial
                  else "x of the base sphere, mm (dotted: the impact)")
    ax.set_ylabel("peak force on the base, N")
    ax.legend(fontsize=7)
    ax = axes[1, 2]
    rows = summary["metrics"]
    names = list(rows)
    key = "steering_angle_deg" if summary["kind"] == "steer" else "protected_peak_force"
    ax.barh(names, [rows[n][key] if rows[n]["ok"] else 0.0 for n in names],
            color=["tab:green"] + ["0.6"] * (len(names) - 1))
    ax.invert_yaxis()
    _value_labels(ax, [rows[n][key] if rows[n]["ok"] else None for n in names])
    ax.set_xlabel({"steering_angle_deg": "steering angle, deg", "protected_peak_force": "protected peak force, N"}[key])
    ax.set_title("hard layouts, exact law")
    return _save(fig, path)


def plot_bench(report, out):
    """Benchmark figures: work-precision, throughput, gradient cost, batching, stability, peers."""
    from pathlib import Path

    out = Path(out)
    if "work_precision" in report:
        rows = report["work_precision"]
        scenes = sorted({r["scene"] for r in rows})
        fig, axes = plt.subplots(1, len(scenes), figsize=(4.6 * len(scenes), 3.8), squeeze=False)
        for ax, scene in zip(axes[0], scenes):
            for integrator, marker in (("rk4", "o-"), ("verlet", "s--")):
                sel = sorted((r for r in rows if r["scene"] == scene and r["integrator"] == integrator),
                             key=lambda r: r["seconds"])
                for key, colour in (("state_error", "tab:blue"), ("peak_force_error", "tab:red"),
                                    ("arrival_error", "tab:green")):
                    ax.loglog([r["seconds"] for r in sel], [max(r[key], 1e-16) for r in sel], marker, color=colour,
                              label=f"{integrator}: {key.replace('_', ' ')}", ms=4, lw=1)
            ax.axhline(1e-4, color="0.5", lw=0.8, ls=":")
            ax.set_xlabel("wall time (s)")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_title(scene)
        axes[0][0].set_ylabel("relative error vs converged RK4")
        axes[0][-1].legend(fontsize=6)
        _save(fig, out / "work_precision.png")

    if "throughput" in report:
        rows = report["throughput"]
        fig, ax = plt.subplots(figsize=(6, 4))
        for dim, colour in (("1D", "tab:blue"), ("2D", "tab:orange"), ("3D", "tab:purple")):
            for dtype, style in (("float64", "o-"), ("float32", "s--")):
                sel = [r for r in rows if r["dim"] == dim and r["dtype"] == dtype]
                ax.loglog([r["particles"] for r in sel], [r["particle_steps_per_second"] for r in sel], style,
                          color=colour, label=f"{dim} {dtype}", ms=4)
        ax.set_xlabel("particles")
        ax.set_ylabel("particle-steps per second (RK4)")
        ax.legend(fontsize=7)
        _save(fig, out / "throughput.png")

    if "cores" in report:
        rows = report["cores"]
        fig, ax = plt.subplots(figsize=(6, 4))
        for mode, style in (("both cores, one device", "o-"), ("two devices, sharded", "s--"), ("one core", "k:")):
            sel = sorted((r for r in rows if r["mode"] == mode), key=lambda r: r["particles"])
            ax.semilogx([r["particles"] for r in sel], [r["speedup_over_one_core"] for r in sel], style, label=mode)
        ax.set_xlabel("particles (3D HCP, Hertz)")
        ax.set_ylabel("speed-up of a step over one core")
        ax.set_title("one rollout on this machine's two cores", fontsize=9)
        ax.legend(fontsize=7)
        _save(fig, out / "cores.png")

    if "side_by_side" in report and "skipped" not in report["side_by_side"][0]:
        rows = report["side_by_side"]
        fig, ax = plt.subplots(figsize=(6, 4))
        x = np.arange(len(rows))
        ways = [("one_after_the_other", "one after the other, each on both cores"),
                ("side_by_side", "side by side, one per host device")]
        if "one_program_two_threads_seconds_per_run_step" in rows[0]:  # since session 34
            ways.append(("one_program_two_threads", "side by side, one program called by two threads"))
        width = 0.8 / len(ways)
        for k, (way, label) in enumerate(ways):
            ax.bar(x + (k - (len(ways) - 1) / 2) * width, [1e6 * r[f"{way}_seconds_per_run_step"] for r in rows],
                   width, label=label)
        for k, r in enumerate(rows):
            ax.annotate(f"{r['speedup']:.2f}x", (k, 1e6 * r["one_after_the_other_seconds_per_run_step"]),
                        ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, [f"{r['particles']} spheres" for r in rows])
        ax.set_ylabel("wall time per step of one run (us)")
        ax.set_title("two drop-tower runs (plastic, its observers) on this machine's two cores", fontsize=9)
        ax.set_ylim(0, 1.35e6 * max(r["one_after_the_other_seconds_per_run_step"] for r in rows))
        ax.legend(fontsize=7, loc="upper right")
        _save(fig, out / "side_by_side.png")

    if "gradients" in report:
        rows = report["gradients"]
        fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.8))
        for scene, colour in (("1D chain", "tab:blue"), ("3D HCP", "tab:purple")):
            for scheme, style in (("none", "o-"), ("step", "^-."), ("sqrt", "s--")):
                sel = [r for r in rows if r["scheme"] == scheme and r["scene"] == scene]
                if not sel:
                    continue
                label = f"{scene}, {scheme}"
                axes[0].loglog([r["steps"] for r in sel], [r["gradient_temp_bytes"] / 2 ** 20 for r in sel], style,
                               color=colour, label=label)
                axes[1].semilogx([r["steps"] for r in sel], [r["time_ratio"] for r in sel], style, color=colour,
                                 label=label)
        axes[0].set_xlabel("steps T")
        axes[0].set_ylabel("gradient temporaries (MiB)")
        target = axes[1].axhline(3.0, color="0.5", ls=":", lw=0.8, label="target 3x (issue 11)")
        axes[1].legend(handles=[target], fontsize=7)
        steps = sorted({r["steps"] for r in rows})
        for ax in axes:
            ax.set_xticks(steps, [f"{s:g}" for s in steps])
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        axes[1].set_xlabel("steps T")
        axes[1].set_ylabel("gradient time / forward time")
        axes[0].legend(fontsize=7)
        _save(fig, out / "gradients.png")

    if "batching" in report:
        rows = report["batching"]
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for mode, marker in (("vmap", "o-"), ("lax.map", "s--")):  # rows before 2026-12-24 have no mode: vmap
            chosen = [r for r in rows if r.get("mode", "vmap") == mode]
            if chosen:
                ax.semilogx([r["batch"] for r in chosen], [r["seconds_per_simulation"] for r in chosen], marker,
                            base=2, label=mode + (" (run_batch's, compiled bond kernel)" if mode == "lax.map" else ""))
        ax.set_xlabel("batch size (copies of a 100-sphere crystal, one device)")
        ax.set_ylabel("seconds per simulation")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=8)
        _save(fig, out / "batching.png")

    if "stability" in report:
        stability = report["stability"]
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for (label, row), colour in zip(stability["limits"].items(), ("tab:blue", "tab:purple")):
            factors, errors, stopped = (np.asarray(row[k], float) for k in ("factors", "ledger_errors", "stopped"))
            ran = stopped == 0
            axes[0].loglog(factors[ran], np.maximum(errors[ran], 1e-16), "o-", color=colour, ms=3, lw=1, label=label)
            axes[0].loglog(factors[~ran], np.full(int(np.sum(~ran)), 3.0), "x", color=colour, ms=5)
        axes[0].axvline(1.0, color="0.3", lw=0.8, ls="--")
        axes[0].axvline(1.0 / 20.0, color="0.3", lw=0.8, ls=":")
        axes[0].set_xlabel("dt / estimated RK4 limit (dotted: default, dashed: estimate)")
        axes[0].set_ylabel("energy-ledger error over 4000 steps (x: stopped)")
        axes[0].legend(fontsize=7)
        for row in stability["energy_drift"]:
            axes[1].bar(f"{row['law']}\n{row['integrator']} {row['dtype']}", max(abs(row["max_drift"]), 1e-16))
        axes[1].set_yscale("log")
        axes[1].set_ylabel(f"max energy-ledger drift, {stability['energy_drift'][0]['steps']:.0e} steps")
        axes[1].tick_params(axis="x", labelsize=7)
        _save(fig, out / "stability.png")

    if "peers" in report:
        lammps = report["peers"].get("lammps")
        if isinstance(lammps, list):
            fig, axes = plt.subplots(1, len(lammps), figsize=(4.8 * len(lammps), 3.8), squeeze=False)
            for ax, row in zip(axes[0], lammps):
                runs = row["lammps_runs"]
                ax.loglog([r["seconds"] for r in runs], [r["error"] for r in runs], "s-", color="tab:gray",
                          label="LAMMPS (velocity Verlet), dt, dt/2, dt/4")
                ax.loglog([runs[0]["seconds"], row["lammps_seconds_at_gcjax_rk4_error"]],
                          [runs[0]["error"], row["gcjax_rk4_error"]], ":", color="tab:gray",
                          label="LAMMPS, dt^2 extrapolated")
                ax.loglog([row["gcjax_rk4_seconds"]], [row["gcjax_rk4_error"]], "o", color="tab:blue",
                          label="gcjax RK4, dt")
                ax.loglog([row["gcjax_verlet_seconds"]], [row["gcjax_verlet_error"]], "^", color="tab:orange",
                          label="gcjax velocity Verlet, dt")
                ax.set_title(f"{row['scene']}: {row['particles']} spheres, {row['steps']} steps", fontsize=9)
                ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
                ax.set_xlabel("wall time (s)")
                ax.set_ylabel("final-velocity error vs RK4 at dt/8")
            axes[0][0].legend(fontsize=7)
            _save(fig, out / "peers.png")

    if "wave_front_window" in report:
        window = report["wave_front_window"]
        fig, ax = plt.subplots(figsize=(5, 3.6))
        chunks = np.arange(1, window["chunks"] + 1)
        ax.step(chunks, window["windows"], where="mid", label="window (particles simulated)")
        ax.axhline(window["particles"], color="0.4", ls="--", label="whole chain")
        ax.set_xlabel("chunk of the run")
        ax.set_ylabel("particles")
        ax.set_title(f"wave-front window: {window['speedup']:.2f}x run time, "
                     f"{window['speedup_with_compile']:.2f}x with compile", fontsize=9)
        ax.legend(fontsize=7)
        _save(fig, out / "window.png")
    if "step_cost" in report:
        _plot_step_cost(report["step_cost"], out / "step_cost.png")
    if "symmetry" in report:
        _plot_symmetry(report["symmetry"], out / "symmetry.png")


def _plot_symmetry(rows, path):
    """Per-step time of the wave-speed scene on its whole periodic cell and on one sphere per layer."""
    fig, ax = plt.subplots(figsize=(7.5, 2.6))
    labels, times = [], []
    for r in rows:
        for name in ("full", "reduced"):
            count = r["particles"] if name == "full" else r["reduced_particles"]
            labels.append(f"{r['dim']}D {name} cell ({count} spheres)")
            times.append(r[f"{name}_seconds_per_step"] * 1e6)
    notes = []
    for r in rows:
        notes += ["", f"  {r['speedup']:.1f}x faster, layer speeds equal to {r['max_layer_speed_difference']:.0e}"]
    _step_bars(ax, labels, times, ["tab:blue", "tab:green"] * len(rows), notes,
               "time per RK4 step (us, median), wave-speed scene, SS302, plastic law")
    _save(fig, path)


def _step_bars(ax, labels, times, colours, notes, xlabel):
    """Horizontal log-scale bars of per-step times (us) with a note at the end of each bar."""
    ax.barh(range(len(times)), times, color=colours)
    for k, note in enumerate(notes):
        ax.text(times[k], k, note, va="center", fontsize=7)
    ax.set_yticks(range(len(times)), labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlim(right=max(times) * 3000)  # room for the longest bar's note
    ax.set_xlabel(xlabel)


def _plot_step_cost(rows, path):
    """Per-step time against the bare stencil, with the passes over memory (fusions) and thunks of each step."""
    fig, ax = plt.subplots(figsize=(12, 0.42 * len(rows) + 1.4))
    labels = [f"{r['scene']}: {r['case']}".replace("compiled bond kernel, compiled step", "kernel's table step")
              .replace("compiled bond kernel", "bond kernel") for r in rows]
    times = [r["seconds_per_step"] * 1e6 for r in rows]
    colours = ["tab:gray" if "peer" in r["case"] else "tab:green" if "slices" in r["case"]
               else "tab:orange" if "kernel" in r["case"] else "tab:blue"
               for r in rows]
    notes = [f"  {t:.0f} us, {r['ratio_to_stencil']:.1f}x, {r['fusions_per_step']} fusions, "
             f"{r.get('thunks_per_step', '?')} thunks, compile {r['compile_s']:.1f} s" for t, r in zip(times, rows)]
    _step_bars(ax, labels, times, colours, notes,
               "time per RK4 step (us; least of five rounds timed in turn)\nratio to the bare stencil, fusions and"
               " thunks a step, compile time\n(a step of at most 8 thunks runs on the calling thread)")
    _save(fig, path)



def plot_drop_tower_extent(series, path):
    """The drop tower against the sample's lateral extent: force traces (left), peak force and rebound
    speed against spheres a side (right), the converged size marked."""
    rows = series["rows"]
    fig, (traces, values) = plt.subplots(1, 2, figsize=(11, 4))
    colours = plt.cm.viridis(np.linspace(0.0, 0.9, len(rows)))
    for row, colour in zip(rows, colours):
        traces.plot(row["time"] * 1e6, row["force"] / 1e3, color=colour,
                    label=f"{row['cells']} x {row['cells']} ({row['particles']} spheres)")
    traces.set_xlabel("time (µs)")
    traces.set_ylabel("force on the impactor (kN)")
    traces.set_xlim(0, 1e6 * max(row["time"][np.flatnonzero(row["force"] > 0)[-1]] for row in rows) * 1.1)
    traces.legend(fontsize=7)
    rubbing = "" if series.get("friction") is None else f", friction {series['friction']:g}"
    traces.set_title(f"{series['material']}, {series['velocity']:g} m/s, {series['law']}{rubbing}, free edges")
    cells = [row["cells"] for row in rows]
    values.plot(cells, [row["peak_force"] / 1e3 for row in rows], "o-", color="tab:blue")
    values.set_xlabel("spheres a side")
    values.set_ylabel("peak force (kN)", color="tab:blue")
    rebound = values.twinx()
    rebound.plot(cells, [row["rebound_speed"] for row in rows], "s--", color="tab:red")
    rebound.set_ylabel("rebound speed (m/s)", color="tab:red")
    for axis, key, scale in ((values, "peak_force", 1e-3), (rebound, "rebound_speed", 1.0)):
        # at least +-2 % of the last size's value: a series flat to 1e-7 should look flat, not noisy
        last = scale * rows[-1][key]
        low, high = axis.get_ylim()
        axis.set_ylim(min(low, last - 0.02 * abs(last)), max(high, last + 0.02 * abs(last)))
        axis.ticklabel_format(axis="y", useOffset=False)
    if series["converged"] is not None:
        values.axvline(series["converged"], color="0.5", lw=0.8)
        values.set_title(f"converged at {series['converged']} a side: the next size changes both by "
                         f"< {100 * series['tolerance']:g} %", fontsize=9)
    return _save(fig, path)


def plot_drop_tower_orientation(cases, path):
    """The drop tower against the two layers' crystal: force on the impactor against time, one line per
    orientation, with the spheres under the tip (and "punched through" where the impactor left them still
    moving down)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    names = {"hcp": "HCP (0001) = FCC (111): close-packed, 2 layers", "fcc100": "FCC (100): square, 2 layers",
             "basal_normal": "HCP (11-20): basal plane normal, 3 layers"}
    for r in cases:
        through = r["rebound_speed"] < 0  # the impactor lost its spheres still moving down
        ax.plot(r["time"] * 1e6, r["force"] / 1e3,
                label=f"{names.get(r['orientation'], r['orientation'])}: {r['struck']} under the tip, "
                      f"peak {r['peak_force'] / 1e3:.1f} kN" + (", punched through" if through else ""))
    last = max(r["time"][np.flatnonzero(r["force"] > 0.01 * r["force"].max())[-1]] for r in cases)
    ax.set_xlim(0, 1.15e6 * last)
    ax.set_ylim(0, 1.45e-3 * max(r["peak_force"] for r in cases))  # room for the legend above the traces
    ax.set_xlabel("time (µs)")
    ax.set_ylabel("force on the impactor (kN)")
    first = cases[0]
    ax.set_title(f"drop tower, {first['cells']} x {first['cells']} spheres a close-packed layer: {first['material']}, "
                 f"{first['velocity']:g} m/s, {first['law']}", fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_oblique(rows, path):
    """Oblique impacts against the angle from the surface normal: the striker's peak contact force, the
    impact duration, the normal impulse delivered and the impulse on the base, and the direction of the
    delivered impulse and of the base centroid; one line per target and law."""
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    styles = {("valley", "plastic"): ("tab:blue", "-"), ("valley", "hertz"): ("tab:blue", "--"),
              ("sphere", "plastic"): ("tab:red", "-"), ("sphere", "hertz"): ("tab:red", "--")}
    for (target, law), (colour, line) in styles.items():
        mine = [r for r in rows if r["target"] == target and r["law"] == law]
        if not mine:
            continue
        angle = [r["angle_deg"] for r in mine]
        label = f"on a {target}, {law}"
        axes[0].plot(angle, [r["peak_force"] for r in mine], line, color=colour, marker="o", label=label)
        axes[1].plot(angle, [r["duration"] * 1e6 for r in mine], line, color=colour, marker="o")
        again = [r for r in mine if r["contacts"] > 1]
        axes[1].plot([r["angle_deg"] for r in again], [r["duration"] * 1e6 for r in again], "o", ms=12,
                     mfc="none", color=colour)
        axes[2].plot(angle, [r["normal_impulse"] * 1e3 for r in mine], line, color=colour, marker="o")
        axes[2].plot(angle, [r["base_impulse"] * 1e3 for r in mine], line, color=colour, marker="s", alpha=0.5)
        axes[3].plot(angle, [r["impulse_angle_deg"] for r in mine], line, color=colour, marker="o")
        axes[3].plot(angle, [r["base_angle_deg"] for r in mine], line, color=colour, marker="s", alpha=0.5)
    angles = sorted({r["angle_deg"] for r in rows})
    axes[3].plot(angles, angles, ":", color="0.5", label="incidence")
    titles = ("striker: largest contact force (N)", "first touch to last separation (µs); ring: 2 contacts",
              "impulse (mN s): delivered J_z (o), on the base (s)",
              "direction (deg): delivered J (o), base centroid (s)")
    for ax, title in zip(axes, titles):
        ax.set_xlabel("impact angle from the normal (deg)")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    axes[3].legend(fontsize=7)
    mu = rows[0].get("friction")
    fig.suptitle("frictionless spheres" if mu is None else f"friction μ = {mu} on every contact", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_stop_speeds(results, path):
    """Largest overlap of a head-on strike (delta / 0.5 r*, the range check's ratio) against the striker's
    speed, one colour per material: the runs of the search (filled: completed, open: stopped), the ratio of
    the law's range of validity (0.1 r*) and the stop (1); dashed verticals at the closed-form speed of two
    free spheres reaching 0.5 r*."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for k, result in enumerate(results):
        colour = f"C{k}"
        runs = result["runs"]
        speed = np.array([r["speed"] for r in runs])
        ratio = np.array([r["peak_overlap_ratio"] for r in runs])
        stopped = np.array([r["stopped"] for r in runs])
        ax.plot(speed[~stopped], ratio[~stopped], "o-", color=colour, ms=4,
                label=f"{result['material']}: stops at {result['speed_completed']:.0f}-{result['speed_stopped']:.0f} m/s")
        ax.plot(speed[stopped], ratio[stopped], "o", mfc="none", color=colour)
        ax.axvline(result["pair_stop_speed"], ls="--", color=colour, lw=0.8)
        ax.axvline(result["validity_pair_speed"], ls=":", color=colour, lw=0.8)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.2, color="0.5", lw=0.8)
    ax.text(0.02, 0.93, "the range check stops the run (0.5 r*)", fontsize=7, transform=ax.transAxes)
    ax.text(0.02, 0.205, " the law's range of validity (0.1 r*)", fontsize=7, va="bottom", color="0.4",
            transform=ax.get_yaxis_transform())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("striker speed (m/s)")
    ax.set_ylabel("largest overlap / (0.5 r*)")
    ax.set_title("head-on strike on a crystal of the same material (plastic law);\n"
                 "dashed: two free spheres reach 0.5 r*, dotted: they reach 0.1 r*", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def plot_orientations(rows, path):
    """Plane-wave speed over the chain's against the crystal orientation, one marker per protocol, with the
    scaling A = sqrt(n_c) cos^2(theta) (black bars; dashed: the linear long-wave ratio of crystals with contacts
    two layers down, which no chain reduction makes exact); right: each protocol's deviation from A (%)."""
    crystals = list(dict.fromkeys(r["crystal"] for r in rows))
    protocols = list(dict.fromkeys(r["protocol"] for r in rows))
    fig, (ax, dev) = plt.subplots(1, 2, figsize=(14, 4.6))
    x = np.arange(len(crystals))
    factor = {r["crystal"]: r["geometry_factor"] for r in rows}
    chain_like = {r["crystal"]: r.get("reduces_to_chain", True) for r in rows}
    labelled = set()
    for k, name in enumerate(crystals):
        exact = chain_like[name]
        label = "A = sqrt(n_c) cos²θ" if exact else "A: linear long-wave ratio (contacts 2 layers down)"
        ax.plot([k - 0.3, k + 0.3], [factor[name]] * 2, "k-" if exact else "k--", lw=2,
                label=None if label in labelled else label)
        labelled.add(label)
    for p, (protocol, marker) in enumerate(zip(protocols, "osd")):
        mine = {r["crystal"]: r for r in rows if r["protocol"] == protocol}
        offset = (p - 1) * 0.15
        ax.plot(x + offset, [mine[c]["ratio_to_chain"] for c in crystals], marker, ls="none", label=protocol)
        dev.plot(x + offset, [100 * mine[c]["deviation"] for c in crystals], marker, ls="none", label=protocol)
    labels = [c.replace(", rows parallel to the face", "\n(rows ∥ face)").replace(", rows normal to the face",
              "\n(rows ⊥ face)").replace(", basal plane normal", "\n(basal ⊥ face)") for c in crystals]
    for axis in (ax, dev):
        axis.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("V / V_chain (same protocol)")
    ax.set_title(f"plane wave at 2 F_p per contact, {rows[0]['material']}, {rows[0]['law']} law", fontsize=9)
    ax.legend(fontsize=7)
    dev.axhline(0.0, color="k", lw=0.8)
    dev.set_ylabel("(V / V_chain) / A - 1 (%)")
    dev.set_title("deviation from the scaling", fontsize=9)
    return _save(fig, path)


def plot_friction(study, path, *, radius=0.003175):
    """Oblique impacts with friction against the impact angle, for a sphere on a rigid flat (top: its rebound
    angle) and on a free sphere (bottom: the struck sphere's angle): the striker's spin R w / v, gcjax (Hertz,
    plastic) lines, LAMMPS markers, the rigid-body Coulomb answer dotted; right: gcjax - LAMMPS (Hertz)."""
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.2))
    for row_axes, case in zip(axes, ("flat", "sphere")):
        rows = [r for r in study["rows"] if r["case"] == case]
        angle = np.array([r["angle_deg"] for r in rows])
        speed = study["speed"]
        moved = 0 if case == "flat" else 1  # the sphere whose direction is shown
        for law, style in (("hertz", "-"), ("plastic", "--")):
            if law not in rows[0]:
                continue
            row_axes[0].plot(angle, [r[law]["angle_deg"][moved] for r in rows], style, color="C0",
                             label=f"gcjax, {law}")
            row_axes[1].plot(angle, [r[law]["spin"][0] * radius / speed for r in rows], style, color="C0",
                             label=f"gcjax, {law}")
        if "rigid" in rows[0]:
            row_axes[0].plot(angle, [r["rigid"]["angle_deg"][0] for r in rows], ":", color="k",
                             label="rigid body, Coulomb (e = 1)")
            row_axes[1].plot(angle, [r["rigid"]["spin"][0] * radius / speed for r in rows], ":", color="k",
                             label="rigid body, Coulomb (e = 1)")
        if study["lammps"]:
            row_axes[0].plot(angle, [r["lammps"]["angle_deg"][moved] for r in rows], "o", mfc="none", color="C3",
                             label="LAMMPS (Hertz + Mindlin)")
            row_axes[1].plot(angle, [r["lammps"]["spin"][0] * radius / speed for r in rows], "o", mfc="none",
                             color="C3", label="LAMMPS (Hertz + Mindlin)")
            for key, marker, label in (("speed", "o-", "rebound speed / v"), ("angle_deg", "s-", "rebound angle (deg)"),
                                       ("striker_spin", "^-", "spin (relative)")):
                row_axes[2].semilogy(angle, [max(r["difference"][key], 1e-9) for r in rows], marker, ms=4, label=label)
            if "difference_lammps_arm" in rows[0]:
                row_axes[2].semilogy(angle, [max(r["difference_lammps_arm"]["striker_spin"], 1e-9) for r in rows],
                                     "^:", ms=4, color="C2", mfc="none", label="spin, with LAMMPS's torque arm")
            row_axes[2].axhline(0.01, color="k", lw=0.8)
            row_axes[2].text(angle[0], 0.011, "1 % (the issue's bar)", fontsize=7)
        else:
            row_axes[2].text(0.5, 0.5, "LAMMPS not installed (pip install -e '.[bench]')", ha="center",
                             transform=row_axes[2].transAxes)
        title = "sphere on a rigid flat" if case == "flat" else "sphere on a free sphere"
        row_axes[0].set_title(f"{title}: rebound angle" if case == "flat" else f"{title}: the struck sphere's angle",
                              fontsize=9)
        row_axes[1].set_title(f"{title}: the striker's spin", fontsize=9)
        row_axes[2].set_title("|gcjax - LAMMPS| (Hertz)", fontsize=9)
        row_axes[0].set_ylabel("rebound angle from the normal (deg)")
        row_axes[1].set_ylabel("R ω / v")
        row_axes[2].set_ylabel("difference")
        for ax in row_axes:
            ax.set_xlabel("impact angle from the normal (deg)")
            ax.legend(fontsize=7)
    fig.suptitle(f"oblique impacts with friction: {study['material']} spheres at {study['speed']} m/s, "
                 f"μ = {study['coefficient']}", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
