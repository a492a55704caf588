"""Many wave-speed measurements of one crystal structure as one vmapped, compiled program."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._contact import ContactLaw
from .._materials import Material
from .._rollout import default_time_step, make_rollout
from .._simulate import run_batch
from .._scene import make_scene, wave_drive
from .._symmetry import reduce_scene
from .._wavespeed import DRIVE_DURATION, WAVE_OBSERVE, analyse_wave, wave_duration, wave_lattice

__all__ = ["WaveMember", "batch_wave_speeds"]


@dataclasses.dataclass(frozen=True)
class WaveMember:
    """One crystal of a batch: its materials and layout, the drive (force on each layer-1/2 contact, N)
    and the K (N/m) and density (kg/m^3) that normalise its speed (seed Eq. (5))."""

    materials: tuple[Material, ...]
    layout: np.ndarray | None
    force_per_contact: float
    stiffness: float
    density: float
    label: str = ""


def batch_wave_speeds(dim: int, members: list[WaveMember], *, layers: int = 50, width: int | None = None,
                      law: ContactLaw = ContactLaw(), drive_duration: float = DRIVE_DURATION,
                      radius: float = 3.175e-3, symmetry: bool = True, groups=None) -> list[dict]:
    """Wave speeds of every member with one compiled program (``jax.vmap`` over the per-particle
    materials, each member with its own dt and drive, the same number of steps), the batch sharded over
    the local devices (:func:`gcjax.run_batch`; the CLI makes one per core). Where every member is
    uniform across each layer (and ``symmetry``), the program runs on the smallest periodic cell, one
    particle per layer (:func:`gcjax._symmetry.reduce_scene`; tested equal to the full cell). ``groups``: the
    sizes of consecutive groups of ``members`` (default: one group), each measured on the steps its own longest
    member needs, as if it were a batch alone (several studies in one program: one compile instead of several;
    equal to separate batches to round-off, the vectorised loops differing with the batch's size)."""
    lattice = wave_lattice(dim, layers, width=width, radius=radius)
    first = members[0]
    base = make_scene(lattice, list(first.materials), first.layout, law=law,
                      loads=[wave_drive(lattice, first.force_per_contact, duration=drive_duration)])
    scenes = [make_scene(lattice, list(m.materials), m.layout, law=law,
                         loads=[wave_drive(lattice, m.force_per_contact, duration=drive_duration)])
              if m is not first else base for m in members]
    dts = np.array([default_time_step(s) for s in scenes])
    durations = []
    for m in members:
        softest = min(m.materials, key=lambda x: float(x.youngs_modulus))
        probe = Material(youngs_modulus=softest.youngs_modulus, poisson_ratio=softest.poisson_ratio,
                         density=m.density, yield_stress=softest.yield_stress)
        durations.append(wave_duration(lattice, probe, m.force_per_contact, drive_duration=drive_duration,
                                       stiffness=m.stiffness, radius=radius))
    sizes = [len(members)] if groups is None else [int(size) for size in groups]
    if sum(sizes) != len(members) or min(sizes) < 1:
        raise ValueError(f"groups: got {groups!r} for {len(members)} members; give positive sizes that add up to "
                         "the number of members (or None for one group)")
    needed = np.ceil(np.array(durations) / dts).astype(int)
    ends = np.cumsum(sizes)
    group_steps = np.repeat([needed[end - size:end].max() for size, end in zip(sizes, ends)], sizes)
    steps = int(group_steps.max())
    reduced = [reduce_scene(s)[0] for s in scenes] if symmetry else []
    if not reduced or any(r is None for r in reduced):  # the smallest cell only where every member has it
        reduced = scenes
    run = make_rollout(reduced[0], steps=steps, dt=float(dts[0]), observe=WAVE_OBSERVE)
    particles = reduced[0].n_particles
    materials = [s.particle_material() for s in reduced]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.broadcast_to(x, (particles,)) for x in xs]),
                                   *materials)
    scales = jnp.asarray([m.force_per_contact / first.force_per_contact for m in members])
    observables = run_batch(run, batch, jnp.asarray(dts), scales)  # sharded over the host devices
    series = np.asarray(observables.layer_speed)
    results = []
    for k, m in enumerate(members):
        own = int(group_steps[k])  # the steps of its group alone: a longer record could move a layer's peak
        out = analyse_wave(series[k, :own], float(dts[k]), lattice, stiffness=m.stiffness, density=m.density,
                           radius=radius)
        results.append(dict(out, dt=float(dts[k]), steps=own, label=m.label,
                            geometry_factor=lattice.geometry_factor, simulated_particles=particles))
    return results
