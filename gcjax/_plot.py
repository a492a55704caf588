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
