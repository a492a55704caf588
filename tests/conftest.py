import os

# the CLI's persistent compilation cache (on by default) stays off in tests (test_cli checks it in
# subprocesses), and so does its one-device-per-core setting: main() called in a test process must not change
# the process's devices
os.environ.pop("GCJAX_CACHE_DIR", None)
os.environ["GCJAX_CACHE"] = "0"
os.environ["GCJAX_HOST_DEVICES"] = "1"

import gcjax  # noqa: E402,F401  (enables float64 before any test builds arrays)


import pytest  # noqa: E402

# Compile-bound tests moved to the slow set (CI runs it) to keep the default run under five minutes on this
# 2-core machine: every one took >= 17 s in the default run of 2026-12-16 (15 min in all that day; the same
# suite took 5 min on 2026-12-15). Most keep siblings in the default run (other parameters, cheaper scenes).
SLOW = {
    "test_gradients.py::test_contact_functions_have_finite_values_and_gradients_everywhere[smoothed]",
    "test_design.py::test_gradient_matches_central_differences[plastic-smoothed]",
    "test_gradients.py::test_rollout_gradients_are_finite_and_match_central_differences[chain-periodic-flat-load-plastic0-small-20]",
    "test_design.py::test_every_design_study_has_a_finite_loss_and_gradient_at_its_initial_logits[stripe_guide-parameters0]",
    "test_gradients.py::test_rollout_gradients_are_finite_and_match_central_differences[hexagonal-periodic-noflat-load-plastic0-large-20]",
    "test_cli.py::test_repeated_command_reuses_the_persistent_compilation_cache",
    "test_fast_accurate.py::test_plastic_chain_converges_with_a_drive_ending_inside_a_step",
    "test_structured.py::test_chain_slices_give_the_bond_table_gradient[load]",
    "test_fast_accurate.py::test_sharded_batch_equals_single_device",
    "test_lattice.py::test_jax_md_loaded_lightly_and_full_import_still_works",
    "test_rollout.py::test_vmap_over_materials_equals_loop",
    "test_scenefile.py::test_run_command_writes_outputs",
    "test_studies.py::test_batched_wave_speeds_equal_single_runs",
    "test_symmetry.py::test_reduced_cell_equals_full_cell[hexagonal, plastic, drive, base, layered]",
    "test_structured.py::test_chain_slices_equal_the_bond_table[impact-plastic0-float64]",
    "test_structured.py::test_chain_slices_equal_the_bond_table[striker-plastic0.02-float64]",
    "test_gradients.py::test_contact_functions_have_finite_values_and_gradients_everywhere[plastic]",
    "test_studies.py::test_study_commands_json",
    "test_rollout.py::test_flat_contact_records_match_a_sphere_bouncing_on_a_flat[plastic]",
    "test_fast_accurate.py::test_no_flats_equals_a_flat_that_never_touches",
    "test_rollout.py::test_energy_balance_closes_with_plasticity_flats_and_loads[hcp]",
    "test_collision.py::test_peak_force_gradient_wrt_yield_stress",
    "test_rollout.py::test_rk4_fourth_order_on_a_precompressed_chain",
    "test_studies.py::test_guide_reduced_runs_both_laws",
    "test_fast_accurate.py::test_rate_path_with_zero_constant_equals_rate_free_path",
    "test_rollout.py::test_float32_close_to_float64[hcp]",
    "test_rollout.py::test_momentum_conserved_with_periodic_sides",
    "test_rollout.py::test_float32_close_to_float64[chain]",
    "test_fast_accurate.py::test_observers_off_do_not_change_the_dynamics",
    "test_rollout.py::test_energy_balance_closes_with_plasticity_flats_and_loads[chain]",
    "test_structured.py::test_chain_slices_equal_the_bond_table[load-hertz0-float64]",
    "test_fast_accurate.py::test_small_strain_equals_exact_on_a_chain",
    "test_structured.py::test_chain_slices_equal_the_bond_table[cell3d-hertz0-float32]",
    "test_gradients.py::test_contact_functions_have_finite_values_and_gradients_everywhere[rate]",
    # issue 12 (2026-12-16: the default run reached 5m16s with them)
    "test_scenefile.py::test_scene_file_striker_and_per_sphere_base_forces",
    "test_impact.py::test_striker_on_a_chain_equals_a_moving_first_bead",
    "test_impact.py::test_random_search_and_cma_es_find_a_hidden_layout",
    "test_impact.py::test_oblique_striker_conserves_momentum_and_energy",
    # 2026-12-17: the default run took 5m46s from a fresh clone on a slow day; the ten slowest default tests
    # (8-21 s each in a serial run) move here, each with siblings left in the default run
    "test_gradients.py::test_contact_functions_have_finite_values_and_gradients_everywhere[hertz]",
    "test_cli.py::test_cli_gives_batches_one_device_per_core",
    # issue 13 item 2 (the neighbour list): compile-bound, 10-60 s each; test_contacts_form_during_the_run...
    # and the cheap ones stay in the default run
    "test_neighbours.py::test_static_bonds_miss_a_striker_from_a_distance",
    "test_neighbours.py::test_equal_to_static_bonds_where_nothing_rearranges[plastic]",
    "test_neighbours.py::test_equal_to_static_bonds_where_nothing_rearranges[hertz]",
    "test_neighbours.py::test_gradients_flow_through_rebuilds",
    "test_neighbours.py::test_overflow_stops_the_run_with_the_fix_and_keeps_what_was_computed",
    "test_scenefile.py::test_run_reports_the_neighbour_list",
    "test_speeds.py::test_stop_speed_in_a_crystal_is_bracketed_and_a_faster_strike_stops",
    "test_speeds.py::test_speeds_command_json",
    "test_speeds.py::test_two_free_spheres_stop_at_the_closed_form_speed[hertz]",
    "test_orientation.py::test_plane_wave_does_not_see_the_stacking",
    "test_orientation.py::test_orientation_command_json",
    # 2026-12-17 (session 10): the default run took 5m07s from a fresh clone with this session's tests; three of
    # them move here, their cheap siblings (the matching, the slot table, the FCC lattices) left in the default run
    "test_neighbours.py::test_contacts_form_during_the_run_and_keep_their_history",
    "test_orientation.py::test_plane_wave_through_fcc_100_equals_the_chain",
    "test_speeds.py::test_speed_scale_equals_a_scene_built_at_that_speed",
    # then 4m48s from a fresh clone of 3c7a138 and 5m03s in the working tree an hour later: the three slowest
    # default tests (15-28 s each) move here too
    "test_gradients.py::test_contact_functions_have_finite_values_and_gradients_everywhere[unguarded]",
    "test_speeds.py::test_two_free_spheres_stop_at_the_closed_form_speed[plastic]",
    "test_structured.py::test_the_step_chooses_slices_for_chains_only",
    "test_scenefile_properties.py::test_valid_scene_files_run_or_stop_cleanly",
    "test_impact.py::test_a_striker_on_a_periodic_crystal_runs_the_whole_cell",
    "test_outputs.py::test_cli_progress_goes_to_stderr_and_quiet_silences_it",
    "test_symmetry.py::test_reduction_reports_why_not",
    "test_fast_accurate.py::test_time_steps_up_to_and_past_the_limit",
    "test_studies.py::test_yield_sweep_reduced_3d",
    "test_fast_accurate.py::test_radius_contrast_and_float32_run",
    "test_fast_accurate.py::test_verlet_is_second_order",
    # 2026-12-17 evening: 5m41s from a fresh clone (4m40s for the same tests an hour before); four 12-16 s
    # tests move here, each with siblings left in the default run
    "test_structured.py::test_chain_slices_equal_the_bond_table[impact-hertz0-float32]",
    "test_symmetry.py::test_reduced_error_names_a_full_particle",
    "test_studies.py::test_density_sweep_reduced",
    "test_outputs.py::test_a_stopped_run_skips_its_remaining_chunks_and_keeps_the_same_records",
    # issue 13 item 5 (friction, session 11): the compile-bound ones (11-51 s each) run here; the rigid-body
    # gross-sliding limit, the angular momentum at 10 deg, the onset, the input checks, the scene file and the
    # sphere-on-flat comparison with LAMMPS stay in the default run
    "test_friction.py::test_angular_momentum_about_the_contact_point_is_kept[30.0]",
    "test_friction.py::test_zero_friction_equals_the_frictionless_path",
    "test_friction.py::test_the_ledger_closes_with_friction_in_a_plastic_crystal",
    "test_friction.py::test_slip_history_moves_with_its_pair_through_rebuilds",
    "test_friction.py::test_gradients_of_the_spin_match_finite_differences",
    "test_friction.py::test_sphere_on_a_sphere_matches_lammps",
    "test_friction.py::test_friction_command_writes_the_comparison",
    # then 4m37s for 210 tests in the working tree: the two slowest (13-14 s) move here too
    "test_friction.py::test_an_oblique_flat_impactor_drags_the_crystal_and_keeps_the_momentum",
    "test_studies.py::test_real_materials_reduced",
    # and 4m52s for 207 (1 skipped) from a fresh clone of 32984c5: three 10-12 s tests move here, with siblings
    # (the other speeds; the stopped-run records of test_outputs; the neighbour list's other tests) left
    "test_neighbours.py::test_a_flat_meets_spheres_that_start_away_from_it",
    "test_fast_accurate.py::test_impact_speeds_stay_stable_or_stop_clearly[0.01]",
    "test_outputs.py::test_a_run_that_stops_gives_one_line_exit_2_and_keeps_its_results",
    # and 5m14s for 256 (1 skipped) from a fresh clone at the end of session 23: the slowest (29 s) moves here; the
    # kernel's reverse passes against their JAX reference and the slices' gradient against the table stay
    "test_structured.py::test_the_compiled_plastic_law_gives_the_jax_gradient_and_vmaps",
    # and 4m41s for 267 (1 skipped) in the working tree in session 29 (5m05s before the kernel was built once for
    # both workers): the float32 2-bond-a-link cell (12 s) moves here; its float64 impact and load siblings stay
    "test_structured.py::test_the_compiled_plastic_law_equals_the_jax_law_on_the_slices[cell2d-float32]",
    # then 4m54s for 266 (1 skipped) from a fresh clone with an empty kernel cache (CI's case; 6m42s with the
    # install): the exact sphere-flat law (11 s) moves here, the smoothed one staying (and test_kernel.py's DEFAULT
    # loses the smoothed hex-periodic bond table, 14 s)
    "test_kernel.py::test_the_sphere_flat_contacts_take_the_kernel_law[exact]",
    # then 5m06s for 264 (1 skipped) from a fresh clone with an empty kernel cache (6m57s with the install) in a
    # slower hour: the slowest default test (48 s, four compiles; the kernel's smoothed-law reverse pass stays in
    # the default run against its JAX reference, test_kernel_reverse_passes_equal_the_jax_reference[smoothed-f32])
    # and the program-sharing check (22 s; simulate_many's bit-for-bit test on two devices stays) move here
    "test_structured.py::test_the_smoothed_law_reverse_pass_in_cpp_gives_the_jax_gradient[impact-f64]",
    "test_fast_accurate.py::test_runs_of_one_structure_share_a_program_and_equal_simulate",
    # then 4m37s for 264 (1 skipped) in the working tree in session 31 (the VM in its slow mode): the kernel's Hertz
    # bond-table gradient (16 s; the lean Hertz kernel gradient of
    # test_without_history_or_peaks_the_first_bond_pass_gives_the_overlaps stays) and the exact law's history kernel
    # against its reference (13 s; the smoothed law's, which shares its reverse pass but the loading curve's, stays)
    "test_kernel.py::test_kernel_gives_the_bond_table_gradient[hex-periodic-law0]",
    "test_kernel.py::test_the_history_kernel_and_its_reverse_pass_equal_the_jax_reference[exact]",
    # then 5m09s and 4m40s for 276 (1 skipped) in the working tree in session 36 (the VM in its slow mode), with two
    # 6 s tests of the chain kernel's blocks added: the bench's cores child sharded on two devices (12 s, three
    # processes; `gcjax bench` runs it too) moves here
    "test_bench.py::test_the_cores_sections_sharded_rollout_equals_the_one_device_rollout",
    # then 4m35s in the working tree and 4m40s from a fresh clone for 309 (1 skipped) in session 43 (a slow spell;
    # 3m24s an hour before), with two chain cases of the history-growing step added: two 10-12 s tests move here,
    # each with siblings in the default run (the kernel's other bond-table scenes; the plastic law's load case)
    "test_kernel.py::test_kernel_equals_the_bond_table[hcp-large-plastic-float64]",
    "test_structured.py::test_the_compiled_plastic_law_equals_the_jax_law_on_the_slices[impact-float64]",
}
# Later default runs (this VM has a normal and a slow mode, the bare plain-JAX stencil at ~9.7 against 24-26
# us/step; the README quotes the latest): 2m35s for 229 (1 skipped) from a fresh clone late on 2026-12-17 (3m42s
# with the install), 2m52s for 234 and 3m15-3m29 for 240 in the working tree on 2026-12-18 (normal mode); then,
# in the slow mode that afternoon, 6m47s for 242, 5m38s for 243 in the working tree and 7m12s from a fresh
# clone, 7m07s for 248 and 7m01s for 250 from fresh clones; 4m28s for 250 in the working tree on 2026-12-19
# (normal mode), then, after that session's compile-time cuts, 3m25s for 253 in the working tree and 4m27s from a
# fresh clone; on the same day in session 22 (the VM ~25 % slower for an hour) 5m20s for 254 in the working tree,
# then 4m01s, and 4m37s from a fresh clone; in session 23 (2026-12-20) 4m08s for 255 in the working tree and 3m13s
# from a fresh clone (slow set: 122 in 12m10s), then 256 in 3m36s from a fresh clone (slow set 12m56s).


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.removeprefix("tests/") in SLOW:
            item.add_marker(pytest.mark.slow)


def pytest_sessionstart(session):
    """Build the compiled kernel once, here, before pytest-xdist starts its workers (its own sessionstart runs
    last), so that the workers load it instead of each building it at once on a fresh machine (16 s with both
    cores, against ~25 s of both cores each)."""
    if not hasattr(session.config, "workerinput"):
        from gcjax import _kernel
        _kernel.available()
