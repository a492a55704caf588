"""Progress bars (``tqdm``, on stderr) for long rollouts, sweeps, studies and design iterations.

A bar appears only once its work has run for ``DELAY`` seconds (short work prints nothing) and never on
stdout, so ``--json`` output stays one JSON object. :func:`set_progress` (the CLI's ``--quiet``) or
``GCJAX_PROGRESS=0`` turns every bar off.

A compiled rollout reports from inside its ``lax.scan`` through ``jax.debug.callback`` every 1 % of its
steps (``make_rollout(progress=True)``; ``simulate`` turns it on for rollouts of at least ``MIN_WORK``
particle-steps); the callback goes to the innermost bar opened by :func:`rollout_progress`.
"""

from __future__ import annotations

import contextlib
import os
import sys

__all__ = ["set_progress", "progress_enabled", "progress_bar", "rollout_progress", "report_step", "REPORTS",
           "MIN_WORK"]

DELAY = 2.0  # s of work before a bar appears
REPORTS = 100  # reports over a rollout: every 1 % of its steps
MIN_WORK = 2e6  # particle-steps below which a rollout reports nothing by default (about 1 s here; each
# report costs ~1 ms of host round trip, measured: 100 of them are 20 % of a 0.5 s run, nothing of a long one)
_state = {"enabled": None}
_active = []  # bars of the rollouts running now, innermost last


def set_progress(enabled: bool | None) -> None:
    """Turn progress bars on or off for this process (None: back to the default, ``GCJAX_PROGRESS``)."""
    _state["enabled"] = enabled


def progress_enabled() -> bool:
    if _state["enabled"] is not None:
        return _state["enabled"]
    return os.environ.get("GCJAX_PROGRESS", "1") not in ("0", "")


def progress_bar(iterable=None, *, total=None, desc: str = "", unit: str = "it"):
    """A ``tqdm`` bar on stderr that shows after ``DELAY`` s, or a silent one when progress is off."""
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, delay=DELAY, file=sys.stderr, leave=False,
                disable=not progress_enabled(), dynamic_ncols=True)


@contextlib.contextmanager
def rollout_progress(steps: int, desc: str = "rollout"):
    """A bar over ``steps`` steps fed by :func:`report_step` from the compiled loop while it is open."""
    bar = progress_bar(total=steps, desc=desc, unit="step")
    _active.append(bar)
    try:
        yield bar
    finally:
        _active.remove(bar)
        bar.close()


def report_step(step) -> None:
    """``jax.debug.callback`` target: the rollout reached ``step``."""
    if _active:
        bar = _active[-1]
        bar.update(max(int(step) - bar.n, 0))
