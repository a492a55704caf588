"""Figures (matplotlib only here, Agg backend: files, never windows)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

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
    """Crystal coloured by a per-particle value: side view (x-z); for 3D also the top layer from above."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    values = np.asarray(values, float)
    pos, radius = lattice.positions * 1e3, lattice.radius * 1e3
    three_d = lattice.kind == "hcp"
    fig, axes = plt.subplots(1, 2 if three_d else 1, figsize=(10 if three_d else 6, 5.5), squeeze=False)
    vmax = max(float(np.nanmax(values)), 1e-30) if values.size else 1.0
    order = np.argsort(values)  # the largest values drawn last (on top) in projections
    views = [("x (mm)", "z (mm)", 0, 2, order)]
    if three_d:
        top = np.flatnonzero(lattice.layer == 0)
        views.append(("x (mm)", "y (mm)", 0, 1, top[np.argsort(values[top])]))
    for ax, (xl, yl, a, b, idx) in zip(axes[0], views):
        patches = [Circle((pos[k, a], pos[k, b]), radius[k]) for k in idx]
        collection = PatchCollection(patches, cmap="inferno", edgecolor="0.3", linewidth=0.3)
        collection.set_array(values[idx])
        collection.set_clim(0.0, vmax)
        ax.add_collection(collection)
        ax.set_xlim(pos[:, a].min() - 1.5 * radius.max(), pos[:, a].max() + 1.5 * radius.max())
        ax.set_ylim(pos[:, b].min() - 1.5 * radius.max(), pos[:, b].max() + 1.5 * radius.max())
        ax.set_aspect("equal")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
    axes[0][0].set_title(title or "peak contact force")
    if three_d:
        axes[0][1].set_title("top layer (impacted face)")
    fig.colorbar(collection, ax=axes[0].tolist(), label=label, shrink=0.8)
    fig.savefig(path, dpi=130)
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


def _guide_axes(ax, result, frame, *, vmax_force, title):
    """One Fig. 4 panel: spheres by material (dark SS440c, light Al2017) tinted red by contact force,
    velocity direction lines (red steel, blue aluminium) scaled by the frame's largest speed."""
    from matplotlib import patheffects
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle

    lat = result["lattice"]
    pos = (lat.positions + result["frame_displacement"][frame]) * 1e3
    r = lat.radius * 1e3
    base = np.where(result["layout"][:, None] == 0, np.array([0.35, 0.35, 0.4]), np.array([0.85, 0.85, 0.88]))
    level = 0.8 * np.clip(result["frame_force"][frame] / max(vmax_force, 1e-30), 0.0, 1.0)[:, None]
    colours = (1 - level) * base + level * np.array([0.95, 0.35, 0.3])
    ax.add_collection(PatchCollection([Circle((x, z), rr) for (x, _, z), rr in zip(pos, r)], facecolor=colours,
                                      edgecolor="0.2", linewidth=0.3))
    v = result["frame_velocity"][frame][:, [0, 2]]
    speed = np.linalg.norm(v, axis=1)
    scale = 1.8 * r.max() / max(speed.max(), 1e-30)
    segments = np.stack([pos[:, [0, 2]], pos[:, [0, 2]] + v * scale], axis=1)
    lines = LineCollection(segments, colors=np.where(result["layout"][:, None] == 0, [[0.6, 0, 0, 1]],
                                                     [[0.0, 0.2, 1.0, 1]]), linewidths=1.6)
    lines.set_path_effects([patheffects.Stroke(linewidth=3, foreground="white"), patheffects.Normal()])
    ax.add_collection(lines)
    ax.set_xlim(pos[:, 0].min() - 2 * r.max(), pos[:, 0].max() + 2 * r.max())
    ax.set_ylim(pos[:, 2].min() - 2 * r.max(), pos[:, 2].max() + 2 * r.max())
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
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


def animate_guide(result, path, *, fps: int = 12):
    """Animated GIF of one guide run (matplotlib's Pillow writer)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, ax = plt.subplots(figsize=(4, 6))
    vmax = float(np.max(result["frame_force"]))

    def draw(frame):
        ax.clear()
        _guide_axes(ax, result, frame, vmax_force=vmax,
                    title=f"{result['law']}: t = {result['frame_time'][frame] * 1e6:.0f} µs")

    animation = FuncAnimation(fig, draw, frames=len(result["frame_time"]))
    animation.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
