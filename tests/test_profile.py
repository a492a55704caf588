"""gcjax.profile_compiled: a profiler trace's thunks by source line (gcjax/_profile.py)."""

import inspect

import jax
import jax.numpy as jnp
import pytest

import gcjax
from gcjax._profile import hlo_sources, thunk_times


def _loss(x):
    y = jnp.sin(x) * x  # the line the test expects the sine at
    return jnp.sum(jnp.cumsum(y) ** 2)


def _line_of(text):
    source, first = inspect.getsourcelines(_loss)
    return first + next(k for k, line in enumerate(source) if text in line)


def test_thunk_times_take_nested_events_out_and_skip_the_executor():
    """Exclusive times per thread: a 10 us thunk holding a 4 us one counts 6 us; another thread's events are
    its own; the executor's and Python's events are left out."""
    events = [dict(ph="X", name="outer", ts=0, dur=10, tid=1), dict(ph="X", name="inner", ts=2, dur=4, tid=1),
              dict(ph="X", name="inner", ts=12, dur=3, tid=1), dict(ph="X", name="outer", ts=1, dur=5, tid=2),
              dict(ph="X", name="ThunkExecutor::Execute", ts=0, dur=50, tid=1),
              dict(ph="X", name="$api.py:1 block", ts=0, dur=50, tid=1), dict(ph="i", name="outer", ts=0, tid=1)]
    times = thunk_times(events)
    assert set(times) == {"outer", "inner"}
    assert times["outer"] == [pytest.approx(11e-6), 2] and times["inner"] == [pytest.approx(7e-6), 2]


def test_the_profile_of_a_gradient_names_its_source_lines_forward_and_reverse():
    """The optimised HLO's stack frames map the sine to its line in this file; a profiled call of the gradient
    attributes thunk time to that line in the forward and the reverse part, and every row's time is >= 0."""
    x = jnp.linspace(0.0, 1.0, 4096)
    compiled = jax.jit(jax.grad(_loss)).lower(x).compile()
    sources = hlo_sources(compiled.as_text())
    line = f"test_profile.py:_loss:{_line_of('jnp.sin(x)')}"
    assert line in {source for _, source in sources.values()}
    jax.block_until_ready(compiled(x))
    rows = gcjax.profile_compiled(compiled, x)
    assert rows and all(row["seconds"] >= 0 and row["calls"] >= row["thunks"] >= 1 for row in rows)
    assert rows == sorted(rows, key=lambda row: -row["seconds"])
    assert any(row["source"].startswith("test_profile.py:_loss:") for row in rows)
    assert {"forward", "reverse"} <= {row["phase"] for row in rows}
    # with depth 2 a source names its caller too: the sine's line, then the jitted call in this test
    deeper = {source for _, source in hlo_sources(compiled.as_text(), depth=2).values()}
    assert any(source.startswith(line + " <- test_profile.py:") for source in deeper)
