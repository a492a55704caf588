"""Where a compiled program's time goes, by source line: a ``jax.profiler`` trace of one call, each XLA thunk's
exclusive time (its nested thunks' taken out) attributed to the innermost gcjax (else user) frame of the HLO
instruction it runs (the optimised module's ``stack_frame_id`` metadata and its FileNames / FunctionNames /
FileLocations / StackFrames tables), split into the forward and the reverse (``transpose``) parts.

The profiler adds a fixed cost per thunk (a traced gradient of the bench's 3D crystal took 2x its untraced
time, 2026-12-20), so small thunks weigh more than they cost: read the shares as a map, and time a change without
the profiler (README, Performance: the 3D gradient's profile and what it led to).
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile

import jax

__all__ = ["profile_compiled"]


def _table(hlo: str, name: str) -> dict:
    """One of the module's metadata tables, ``id -> text``, or empty where the module has none."""
    match = re.search(rf"^{name}\n(.*?)(?:\n\n|\Z)", hlo, re.S | re.M)
    if match is None:
        return {}
    rows = (line.split(" ", 1) for line in match.group(1).splitlines() if line.strip())
    return {int(key): value for key, value in rows}


def _fields(text: str) -> dict:
    """``{file_location_id=3 parent_frame_id=1}`` -> ``{"file_location_id": 3, "parent_frame_id": 1}``."""
    return {key: int(value) for key, value in re.findall(r"(\w+)=(\d+)", text)}


def hlo_sources(hlo: str, *, depth: int = 1) -> dict:
    """``instruction name -> (phase, "file:function:line")`` for every instruction of the optimised HLO text
    ``hlo`` with a stack frame: the innermost frame in gcjax (else the innermost frame), with ``depth`` > 1 that
    many frames from there outwards joined by " <- "; phase "reverse" where its op name says it is transposed,
    else "forward"."""
    paths = {k: v.strip('"') for k, v in _table(hlo, "FileNames").items()}
    functions = {k: v.strip('"') for k, v in _table(hlo, "FunctionNames").items()}
    locations = {k: _fields(v) for k, v in _table(hlo, "FileLocations").items()}
    frames = {k: _fields(v) for k, v in _table(hlo, "StackFrames").items()}

    def frame_chain(frame_id):
        while frame_id in frames:
            location = locations[frames[frame_id]["file_location_id"]]
            yield location
            parent = frames[frame_id]["parent_frame_id"]
            if parent in (0, frame_id):
                return
            frame_id = parent

    package = os.path.dirname(os.path.abspath(__file__))
    sources = {}
    for line in hlo.splitlines():
        match = re.match(r"\s*(?:ROOT )?%(\S+) = .*stack_frame_id=(\d+)", line)
        if match is None:
            continue
        chain = list(frame_chain(int(match.group(2))))
        if not chain:
            continue
        inside = [loc for loc in chain if os.path.abspath(paths[loc["file_name_id"]]).startswith(package)]
        op_name = re.search(r'op_name="([^"]*)"', line)
        phase = "reverse" if op_name and "transpose(" in op_name.group(1) else "forward"
        sources[match.group(1)] = (phase, " <- ".join(
            f"{os.path.basename(paths[loc['file_name_id']])}:{functions[loc['function_name_id']]}:{loc['line']}"
            for loc in (inside or chain)[:depth]))
    return sources


def thunk_times(events) -> dict:
    """``thunk name -> [exclusive seconds, calls]`` from a perfetto trace's complete events ("ph": "X"):
    per thread, each event's duration less those of the events nested in it; the executor's and Python's own
    events (names "ThunkExecutor..." and "$...") are left out."""
    by_thread = collections.defaultdict(list)
    for event in events:
        name = event.get("name", "")
        if event.get("ph") == "X" and not name.startswith("$") and "ThunkExecutor" not in name:
            by_thread[event.get("tid")].append(dict(event, exclusive=event["dur"]))
    totals = collections.defaultdict(lambda: [0.0, 0])
    for thread in by_thread.values():
        thread.sort(key=lambda e: (e["ts"], -e["dur"]))
        open_events = []
        for event in thread:
            while open_events and open_events[-1]["ts"] + open_events[-1]["dur"] <= event["ts"]:
                open_events.pop()
            if open_events:
                open_events[-1]["exclusive"] -= event["dur"]
            open_events.append(event)
        for event in thread:
            totals[event["name"]][0] += event["exclusive"] * 1e-6  # microseconds
            totals[event["name"]][1] += 1
    return dict(totals)


def profile_compiled(compiled, *args, depth: int = 1) -> list[dict]:
    """Profile one call ``compiled(*args)`` of a compiled program (``jax.jit(f).lower(...).compile()``; run it
    once before, so that nothing is left to warm up): rows ``dict(phase, source, seconds, thunks, calls)``, the
    exclusive thunk time summed per source line and phase (``thunks``: distinct HLO instructions, ``calls``:
    their executions), largest first; ``depth``: the gcjax frames named per source (2: a kernel call's caller
    too, see :func:`hlo_sources`); thunks without a source (copies XLA inserted) as source "(no source: copy)"
    and the like."""
    sources = hlo_sources(compiled.as_text(), depth=depth)
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*args))
        trace = glob.glob(os.path.join(folder, "plugins", "profile", "*", "perfetto_trace.json.gz"))
        if not trace:
            raise RuntimeError(f"jax.profiler wrote no perfetto trace under {folder}")
        with gzip.open(trace[0]) as handle:
            data = json.load(handle)
    events = data["traceEvents"] if isinstance(data, dict) else data
    rows = collections.defaultdict(lambda: dict(seconds=0.0, thunks=0, calls=0))
    for name, (seconds, calls) in thunk_times(events).items():
        name = name.removeprefix("end: ")  # an asynchronous thunk's completion: the same instruction
        phase, source = sources.get(name, ("forward", f"(no source: {name.rsplit('.', 1)[0]})"))
        row = rows[(phase, source)]
        row["seconds"] += seconds
        row["thunks"] += 1
        row["calls"] += calls
    out = [dict(phase=phase, source=source, **row) for (phase, source), row in rows.items()]
    return sorted(out, key=lambda row: -row["seconds"])
