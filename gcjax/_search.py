"""Gradient-free baselines for design studies: random search (the best of N hard layouts) and CMA-ES
(Hansen 2016, arXiv:1604.00772, through ``evosax``), both evaluating whole populations of hard layouts in
one vmapped, compiled program, so that they get the same simulator as the gradient does.

``evaluate(layouts)`` maps a (B, N) integer array of material indices to (B,) objective values (lower is
better; ``inf`` where a layout is infeasible or its run stopped); B is fixed by the caller so one program
serves every batch. Each search returns a :class:`SearchResult` whose ``trace`` holds the best value so far
against the number of simulations and the wall time (compilation included).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

__all__ = ["SearchResult", "random_search", "cma_es_search", "decode_logits"]


@dataclasses.dataclass
class SearchResult:
    layout: np.ndarray  # (N,) the best hard layout found
    value: float  # its objective
    trace: list  # dicts: simulations, seconds, best


def _record(trace, began, simulations, best):
    trace.append(dict(simulations=int(simulations), seconds=time.perf_counter() - began, best=float(best)))


def random_search(evaluate: Callable, sample: Callable, *, batch: int, simulations: int | None = None,
                  seconds: float | None = None, seed: int = 0) -> SearchResult:
    """Best of random hard layouts ``sample(rng, batch)`` (B, N), drawn in batches until ``simulations``
    layouts were evaluated or ``seconds`` of wall time were spent (whichever is given; both: the first)."""
    if simulations is None and seconds is None:
        raise ValueError("random_search: give a budget, simulations or seconds")
    rng = np.random.default_rng(seed)
    began, trace, done = time.perf_counter(), [], 0
    best_value, best_layout = np.inf, None
    while (simulations is None or done < simulations) and (seconds is None or time.perf_counter() - began < seconds):
        layouts = np.asarray(sample(rng, batch))
        values = np.asarray(evaluate(layouts))
        done += batch
        k = int(np.argmin(values))
        if values[k] < best_value:
            best_value, best_layout = float(values[k]), layouts[k].copy()
        _record(trace, began, done, best_value)
    return SearchResult(best_layout, best_value, trace)


def decode_logits(vectors, n_free: int, n_materials: int) -> np.ndarray:
    """(P, n_free (M - 1)) search vectors -> (P, n_free) material indices: argmax over [0, z_1 .. z_{M-1}]
    (material 0's logit fixed at 0, so no direction of the search space is redundant)."""
    z = np.asarray(vectors).reshape(len(vectors), n_free, n_materials - 1)
    return np.concatenate([np.zeros(z.shape[:2] + (1,)), z], axis=2).argmax(axis=2)


def cma_es_search(evaluate: Callable, decode: Callable, mean, *, population: int, sigma: float = 1.0,
                  simulations: int | None = None, seconds: float | None = None, seed: int = 0) -> SearchResult:
    """CMA-ES (``evosax.algorithms.CMA_ES``) over continuous vectors ``decode``d to hard layouts, starting at
    ``mean`` with step size ``sigma``; generations of ``population`` until the budget is spent."""
    try:
        import jax
        import jax.numpy as jnp
        from evosax.algorithms import CMA_ES
    except ImportError as error:  # pragma: no cover - the extra is installed in CI
        raise ImportError("CMA-ES needs evosax: pip install -e '.[design]'") from error
    if simulations is None and seconds is None:
        raise ValueError("cma_es_search: give a budget, simulations or seconds")
    mean = jnp.asarray(mean, dtype=jnp.float64)
    strategy = CMA_ES(population_size=population, solution=mean)
    params = strategy.default_params.replace(std_init=jnp.asarray(sigma))
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    state = strategy.init(init_key, mean, params)
    began, trace, done = time.perf_counter(), [], 0
    best_value, best_layout = np.inf, None
    while (simulations is None or done < simulations) and (seconds is None or time.perf_counter() - began < seconds):
        key, ask_key, tell_key = jax.random.split(key, 3)
        candidates, state = strategy.ask(ask_key, state, params)
        layouts = np.asarray(decode(np.asarray(candidates)))
        values = np.asarray(evaluate(layouts), dtype=np.float64)
        done += population
        k = int(np.argmin(values))
        if values[k] < best_value:
            best_value, best_layout = float(values[k]), layouts[k].copy()
        ranked = np.where(np.isfinite(values), values, np.nan)  # evosax ranks NaN last
        state, _ = strategy.tell(tell_key, candidates, jnp.asarray(ranked), state, params)
        _record(trace, began, done, best_value)
    return SearchResult(best_layout, best_value, trace)
