"""gcjax: a differentiable JAX simulator of impacts on elastic-plastic granular crystals.

Importing gcjax enables float64 in JAX (``jax_enable_x64``): accuracy claims are made in float64,
and float32 is offered per simulation where the tests bound its error.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._collision import CollisionResult as CollisionResult
from ._collision import collide as collide
from ._collision import collision_observables as collision_observables
from ._collision import hertz_contact_time as hertz_contact_time
from ._contact import ContactLaw as ContactLaw
from ._contact import ContactParameters as ContactParameters
from ._contact import check_law_validity as check_law_validity
from ._contact import contact_force as contact_force
from ._contact import contact_parameters as contact_parameters
from ._contact import dissipated_energy as dissipated_energy
from ._contact import effective_modulus as effective_modulus
from ._contact import hertz_force as hertz_force
from ._contact import loading_force as loading_force
from ._contact import loading_work as loading_work
from ._contact import stored_energy as stored_energy
from ._contact import unloading_curve as unloading_curve
from ._contact import rate_factor as rate_factor
from ._contact import update_history as update_history
from ._contact import wall_force as wall_force
from ._contact import wall_parameters as wall_parameters
from ._materials import MATERIALS as MATERIALS
from ._materials import Material as Material
from ._materials import custom_material as custom_material
from ._materials import material as material
from ._materials import mix_materials as mix_materials
from ._materials import sphere_mass as sphere_mass


from ._analysis import fit_power_law as fit_power_law
from ._analysis import layer_arrival_times as layer_arrival_times
from ._analysis import series_arrival_times as series_arrival_times
from ._analysis import local_wave_speeds as local_wave_speeds
from ._analysis import mean_wave_speed as mean_wave_speed
from ._analysis import momentum_weighted_angle as momentum_weighted_angle
from ._analysis import normalized_speed as normalized_speed
from ._lattice import Lattice as Lattice
from ._lattice import chain as chain
from ._lattice import fcc as fcc
from ._lattice import hcp as hcp
from ._lattice import hexagonal as hexagonal
from ._rollout import Frames as Frames
from ._rollout import Observables as Observables
from ._rollout import Observe as Observe
from ._rollout import SimulationError as SimulationError
from ._rollout import SimulationResult as SimulationResult
from ._rollout import default_time_step as default_time_step
from ._rollout import make_rollout as make_rollout
from ._simulate import run_batch as run_batch
from ._simulate import use_host_cores as use_host_cores
from ._simulate import simulate as simulate
from ._simulate import simulate_many as simulate_many
from ._rollout import stability_limit as stability_limit
from ._neighbours import NeighbourList as NeighbourList
from ._friction import Friction as Friction
from ._scene import Flat as Flat
from ._scene import Load as Load
from ._scene import Scene as Scene
from ._scene import Striker as Striker
from ._scene import striker_position as striker_position
from ._scene import base_flat as base_flat
from ._scene import flat_contacts as flat_contacts
from ._scene import hexagon as hexagon
from ._scene import central_sphere as central_sphere
from ._scene import impactor as impactor
from ._scene import make_scene as make_scene
from ._scene import wave_drive as wave_drive
from ._scenefile import load_scene_file as load_scene_file
from ._scenefile import run_scene_file as run_scene_file
from ._export import frame_fields as frame_fields
from ._export import write_frames as write_frames
from ._progress import set_progress as set_progress
from ._results import load_result as load_result
from ._results import save_result as save_result
from ._results import to_dataset as to_dataset
from ._validity import ValidityWarning as ValidityWarning
from ._validity import validity_limits as validity_limits
from ._validity import validity_problems as validity_problems
from ._wavespeed import wave_lattice as wave_lattice
from ._wavespeed import analyse_wave as analyse_wave
from ._wavespeed import wave_scene as wave_scene
from ._wavespeed import wave_speed as wave_speed


from ._design import Design as Design
from ._design import OptimizationError as OptimizationError
from ._design import OptimizationResult as OptimizationResult
from ._design import flat_peak_force as flat_peak_force
from ._design import fraction_penalty as fraction_penalty
from ._design import mass_penalty as mass_penalty
from ._design import optimize as optimize
from ._profile import profile_compiled as profile_compiled
from ._design import particle_peak_force as particle_peak_force
from ._design import side_momentum as side_momentum
from ._design import smooth_max as smooth_max
from ._design import steering_angle as steering_angle
from ._design import transmitted_impulse as transmitted_impulse
from ._design import weighted_sum as weighted_sum

__version__ = "0.1.0"
from ._design import transmitted_angle as transmitted_angle
from ._design import base_patch as base_patch
from ._design import patch_peak_force as patch_peak_force
from ._design import patch_impulse as patch_impulse
from ._design import region_kinetic_energy as region_kinetic_energy
