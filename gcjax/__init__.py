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

__version__ = "0.1.0"
