"""acfnet — AcfNet (AAAI 2020): adaptive unimodal cost volume filtering for deep stereo matching.

Importing this package is cheap: it does not import Ray, MLflow or matplotlib. Sub-packages:
``reference`` (NumPy oracle), ``functional`` (torch), ``models``, ``data``, ``engine``, ``evaluation``,
``bench``.
"""

__version__ = "0.1.0"
