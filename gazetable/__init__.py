"""gazetable: where a child looks at a therapy intervention table.

The parent package holds only the composition root (:mod:`gazetable.cli`); the layers live
in ``gazetable.core``, ``.drivers``, ``.calibration``, ``.service`` and ``.web``.
"""

__version__ = "0.1.0"
