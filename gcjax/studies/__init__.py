"""The seed paper's studies (sections 4.1-4.3), built from the core; each returns plain data (numbers
and arrays) and leaves figures to :mod:`gcjax._plot`."""
