"""The seed paper's studies (sections 4.1-4.3), built from the core; each returns plain data (numbers
and arrays) and leaves figures to :mod:`gcjax._plot`."""

import inspect as _inspect


def defaults_of(function) -> dict:
    """The keyword defaults of ``function``'s signature: what a study's case (a dict of its arguments, run side by
    side with others) takes for the arguments it does not give."""
    parameters = _inspect.signature(function).parameters.items()
    return {name: p.default for name, p in parameters if p.default is not p.empty}
