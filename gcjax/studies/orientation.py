"""Other crystal orientations (seed section 5: "impacts on different crystal orientations"): the seed's plane
wave (every top-layer sphere driven so that each contact to the next layer carries 2 F_p, periodic sides,
one particle per layer simulated) through crystals cut on different planes, against the plane-wave scaling
V_nD / V_1D = A = sqrt(n_c) cos^2(theta) of PHYSICS.md section 4 (n_c contacts to the next layer at theta to
the drive): the chain (A = 1); 2D hexagonal rows parallel to the face (2 at 30 deg, A = 1.0607); HCP with its
basal plane and FCC with its (111) plane parallel to the face (3 at cos theta = sqrt(2/3), A = 1.1547: the
stacking, ABAB or ABC, does not enter a plane wave); FCC with its (100) face (4 at 45 deg, A = 1). And two
crystals with close-packed rows along the drive, which touch the layer after next as well (layers R apart:
n_c at 60 deg to the next layer, 1 straight down to the one after): the 2D hexagonal crystal with its rows
normal to the face (n_c = 2) and HCP with its basal plane normal to the face (the (11-20) face, n_c = 4). No
chain reduction exists for them; their A is the linear long-wave ratio (h / 2R) sqrt(sum_m n_m m^2 cos^2
theta_m) of :attr:`gcjax.Lattice.geometry_factor` (1.0607 and 1.1180), which a plane wave of a non-linear law
need not follow: the study measures by how much it does not.

Three protocols per crystal, each against the chain under the same one: the seed's (a 100 us drive);
the drive's duration scaled by 1 / (sqrt(n_c) cos theta) (the time scale of the reduced chain, under which
the scaling is exact for the linearised kinematics; in general (h / 2R) / A, the long wave's time to cross a
layer over the chain's, which is the same number where only the next layer is touched); and that scaled drive with the linearised
(small-strain) kinematics, where the reduction to a chain is exact and the ratio must equal A.
"""

from __future__ import annotations

import math

from .._contact import ContactLaw
from .._wavespeed import DRIVE_DURATION, wave_lattice, wave_speed

__all__ = ["CRYSTALS", "PROTOCOLS", "drive_scale", "orientation_speeds"]

CRYSTALS = {  # label -> (dim, orientation of wave_lattice)
    "chain": (1, "hcp"),
    "hexagonal, rows parallel to the face": (2, "hcp"),
    "hexagonal, rows normal to the face": (2, "rows_normal"),
    "HCP (0001)": (3, "hcp"),
    "HCP (11-20), basal plane normal": (3, "basal_normal"),
    "FCC (111)": (3, "fcc111"),
    "FCC (100)": (3, "fcc100"),
}
PROTOCOLS = {  # label -> (drive duration scaled to the reduced chain, small-strain kinematics)
    "seed (100 us drive)": (False, False),
    "scaled drive": (True, False),
    "scaled drive, linearised kinematics": (True, True),
}


def drive_scale(lattice) -> float:
    """The scaled protocol's drive duration over the seed's: 1 / (sqrt(n_c) cos theta), the reduced chain's time
    scale (PHYSICS.md section 4), or (h / 2R) / A where contacts reach beyond the next layer."""
    if lattice.plane_wave_is_a_chain:
        return 1.0 / (math.sqrt(lattice.contacts_to_next_layer) * lattice.cos_theta)
    return lattice.layer_spacing / (2.0 * float(lattice.radius.max())) / lattice.geometry_factor


def orientation_speeds(material: str = "ss302", *, law: ContactLaw = ContactLaw(), layers: int = 50) -> list[dict]:
    """Per crystal of :data:`CRYSTALS` and protocol of :data:`PROTOCOLS`: the wave speed (m/s, layers
    5-25), its ratio to the chain's under the same protocol, the scaling A and the ratio's deviation from it."""
    rows = []
    for protocol, (scaled, small_strain) in PROTOCOLS.items():
        chain_speed = None
        for label, (dim, orientation) in CRYSTALS.items():
            lattice = wave_lattice(dim, layers, orientation=orientation)
            drive = DRIVE_DURATION * drive_scale(lattice) if scaled else DRIVE_DURATION
            result = wave_speed(dim, material, law=law, layers=layers, orientation=orientation,
                                drive_duration=drive, small_strain=small_strain)
            chain_speed = result["speed"] if dim == 1 else chain_speed
            ratio = result["speed"] / chain_speed
            rows.append(dict(crystal=label, protocol=protocol, material=material, law=law.kind,
                             contacts_to_next_layer=lattice.contacts_to_next_layer,
                             theta_deg=math.degrees(math.acos(lattice.cos_theta)), speed=result["speed"],
                             ratio_to_chain=ratio, geometry_factor=lattice.geometry_factor,
                             reduces_to_chain=lattice.plane_wave_is_a_chain,
                             farther_contacts=[list(f) for f in lattice.farther_contacts],
                             deviation=ratio / lattice.geometry_factor - 1.0, drive_duration=drive,
                             simulated_particles=result["simulated_particles"]))
    return rows
