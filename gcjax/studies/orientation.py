"""Other crystal orientations (seed section 5: "impacts on different crystal orientations"): the seed's plane
wave (every top-layer sphere driven so that each contact to the next layer carries 2 F_p, periodic sides,
one particle per layer simulated) through crystals cut on different planes, against the plane-wave scaling
V_nD / V_1D = A = sqrt(n_c) cos^2(theta) of PHYSICS.md section 4 (n_c contacts to the next layer at theta to
the drive): the chain (A = 1); 2D hexagonal rows parallel to the face (2 at 30 deg, A = 1.0607); HCP with its
basal plane and FCC with its (111) plane parallel to the face (3 at cos theta = sqrt(2/3), A = 1.1547: the
stacking, ABAB or ABC, does not enter a plane wave); FCC with its (100) face (4 at 45 deg, A = 1).

Three protocols per crystal, each against the chain under the same one: the seed's (a 100 us drive);
the drive's duration scaled by 1 / (sqrt(n_c) cos theta) (the time scale of the reduced chain, under which
the scaling is exact for the linearised kinematics); and that scaled drive with the linearised
(small-strain) kinematics, where the reduction to a chain is exact and the ratio must equal A.
"""

from __future__ import annotations

import math

from .._contact import ContactLaw
from .._wavespeed import DRIVE_DURATION, wave_lattice, wave_speed

__all__ = ["CRYSTALS", "PROTOCOLS", "orientation_speeds"]

CRYSTALS = {  # label -> (dim, orientation of wave_lattice)
    "chain": (1, "hcp"),
    "hexagonal, rows parallel to the face": (2, "hcp"),
    "HCP (0001)": (3, "hcp"),
    "FCC (111)": (3, "fcc111"),
    "FCC (100)": (3, "fcc100"),
}
PROTOCOLS = {  # label -> (drive duration scaled to the reduced chain, small-strain kinematics)
    "seed (100 us drive)": (False, False),
    "scaled drive": (True, False),
    "scaled drive, linearised kinematics": (True, True),
}


def orientation_speeds(material: str = "ss302", *, law: ContactLaw = ContactLaw(), layers: int = 50) -> list[dict]:
    """Per crystal of :data:`CRYSTALS` and protocol of :data:`PROTOCOLS`: the wave speed (m/s, layers
    5-25), its ratio to the chain's under the same protocol, the scaling A and the ratio's deviation from it."""
    rows = []
    for protocol, (scaled, small_strain) in PROTOCOLS.items():
        chain_speed = None
        for label, (dim, orientation) in CRYSTALS.items():
            lattice = wave_lattice(dim, layers, orientation=orientation)
            drive = DRIVE_DURATION / (math.sqrt(lattice.contacts_to_next_layer) * lattice.cos_theta) if scaled \
                else DRIVE_DURATION
            result = wave_speed(dim, material, law=law, layers=layers, orientation=orientation,
                                drive_duration=drive, small_strain=small_strain)
            chain_speed = result["speed"] if dim == 1 else chain_speed
            ratio = result["speed"] / chain_speed
            rows.append(dict(crystal=label, protocol=protocol, material=material, law=law.kind,
                             contacts_to_next_layer=lattice.contacts_to_next_layer,
                             theta_deg=math.degrees(math.acos(lattice.cos_theta)), speed=result["speed"],
                             ratio_to_chain=ratio, geometry_factor=lattice.geometry_factor,
                             deviation=ratio / lattice.geometry_factor - 1.0, drive_duration=drive,
                             simulated_particles=result["simulated_particles"]))
    return rows
