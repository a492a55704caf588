"""Comparing two rollouts' records (Observables) field by field, for the tests of the fast paths."""

import jax
import numpy as np


def assert_records_close(a, b, tolerance):
    """Every record of Observables ``a`` equal to ``b``'s to ``tolerance`` of each field's largest value."""
    for name, x_, y_ in zip(a._fields, a, b):
        for x, y in zip(jax.tree_util.tree_leaves(x_), jax.tree_util.tree_leaves(y_)):
            x, y = np.asarray(x, float), np.asarray(y, float)
            scale = np.nanmax(np.abs(y), initial=0.0) or 1.0
            np.testing.assert_allclose(x, y, rtol=0, atol=tolerance * scale, err_msg=name)
