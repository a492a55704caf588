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
